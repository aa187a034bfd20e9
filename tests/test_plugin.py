"""The cv2 plug-in (install / uninstall / installed), an unmodified lk_track-style loop running on
Deep-PT through it, and the class form SparseDeepOpticalFlow."""
from __future__ import annotations

import doctest

import cv2
import numpy as np
import pytest

import cvdeeppt
from cvdeeppt import InputError, SparseDeepOpticalFlow, calcOpticalFlowDeep, goodFeaturesToTrackDeep, plugin
from cvdeeppt.api import get_tracker
from tests.conftest import textured_image
from tests.sequence import make_sequence

OPENCV_FLOW = cv2.calcOpticalFlowPyrLK
OPENCV_FEATURES = cv2.goodFeaturesToTrack


@pytest.fixture(autouse=True)
def _always_uninstalled():
    cvdeeppt.uninstall()
    yield
    cvdeeppt.uninstall()
    assert cv2.calcOpticalFlowPyrLK is OPENCV_FLOW and cv2.goodFeaturesToTrack is OPENCV_FEATURES


@pytest.fixture(scope="module")
def pair():
    img = textured_image(120, 160, seed=4)
    nxt = cv2.warpAffine(img, np.float32([[1, 0, 1.5], [0, 1, -2.0]]), (160, 120), borderMode=cv2.BORDER_REFLECT)
    return img, nxt


def test_install_adds_and_uninstall_restores_exactly():
    cvdeeppt.install()
    assert cv2.calcOpticalFlowDeep is calcOpticalFlowDeep
    assert cv2.goodFeaturesToTrackDeep is goodFeaturesToTrackDeep
    assert cv2.calcOpticalFlowPyrLK is OPENCV_FLOW  # not replaced without replace=True
    cvdeeppt.install(replace=True)
    assert cv2.calcOpticalFlowPyrLK is not OPENCV_FLOW and cv2.goodFeaturesToTrack is not OPENCV_FEATURES
    cvdeeppt.install(replace=True)  # twice is harmless
    cvdeeppt.install(replace=False)  # back to adding only
    assert cv2.calcOpticalFlowPyrLK is OPENCV_FLOW and cv2.goodFeaturesToTrack is OPENCV_FEATURES
    cvdeeppt.install(replace=True)
    cvdeeppt.uninstall()
    assert cv2.calcOpticalFlowPyrLK is OPENCV_FLOW and cv2.goodFeaturesToTrack is OPENCV_FEATURES
    assert not hasattr(cv2, "calcOpticalFlowDeep") and not hasattr(cv2, "goodFeaturesToTrackDeep")
    cvdeeppt.uninstall()  # twice is harmless
    assert plugin.opencv_function("calcOpticalFlowPyrLK") is OPENCV_FLOW
    with pytest.raises(InputError, match="name"):
        plugin.opencv_function("remap")


def test_context_manager_nests_and_restores_on_error():
    with cvdeeppt.installed():
        assert hasattr(cv2, "calcOpticalFlowDeep") and cv2.calcOpticalFlowPyrLK is OPENCV_FLOW
        with cvdeeppt.installed(replace=True):
            assert cv2.calcOpticalFlowPyrLK is not OPENCV_FLOW
        assert cv2.calcOpticalFlowPyrLK is OPENCV_FLOW and hasattr(cv2, "calcOpticalFlowDeep")
    assert not hasattr(cv2, "calcOpticalFlowDeep")
    with pytest.raises(RuntimeError):
        with cvdeeppt.installed(replace=True):
            raise RuntimeError("boom")
    assert cv2.calcOpticalFlowPyrLK is OPENCV_FLOW and not hasattr(cv2, "goodFeaturesToTrackDeep")


def test_replaced_functions_give_deep_results_and_internal_calls_reach_opencv(pair):
    """Deep-PT's own Lucas-Kanade refinement calls cv2.calcOpticalFlowPyrLK: under replace=True that
    call must still reach OpenCV (no recursion, the same numbers)."""
    prev, nxt = pair
    pts = cv2.goodFeaturesToTrack(prev, 30, 0.01, 7)
    ref = calcOpticalFlowDeep(prev, nxt, pts, None)
    ref_features = goodFeaturesToTrackDeep(prev, 30, 0.01, 7)
    with cvdeeppt.installed(replace=True):
        out = cv2.calcOpticalFlowPyrLK(prev, nxt, pts, None)
        direct = calcOpticalFlowDeep(prev, nxt, pts, None)
        features = cv2.goodFeaturesToTrack(prev, 30, 0.01, 7, gradientSize=3)
    for a, b, c in zip(ref, out, direct):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    np.testing.assert_array_equal(features, ref_features)


def test_doc_examples_run():
    result = doctest.testmod(plugin, optionflags=doctest.ELLIPSIS)
    assert result.failed == 0 and result.attempted > 0


# -- an existing pipeline, unmodified, on Deep-PT -----------------------------------------------

def lk_track_loop(frames):
    """The structure of OpenCV's samples/python/lk_track.py (written anew, not copied): detect every
    ``detect_interval`` frames with ``cv.goodFeaturesToTrack(**feature_params)``, track forward and back
    with ``cv.calcOpticalFlowPyrLK(**lk_params)``, keep points with ``d < 1``. Yields the tracks (lists
    of (x, y), at most ``track_len``) after each frame."""
    cv = cv2  # the module, looked up at call time, as a script that did ``import cv2 as cv``
    lk_params = dict(winSize=(15, 15), maxLevel=2,
                     criteria=(cv.TERM_CRITERIA_EPS | cv.TERM_CRITERIA_COUNT, 10, 0.03))
    feature_params = dict(maxCorners=500, qualityLevel=0.3, minDistance=7, blockSize=7)
    track_len, detect_interval = 10, 5
    tracks = []
    prev_gray = None
    for frame_idx, frame in enumerate(frames):
        frame_gray = cv.cvtColor(frame, cv.COLOR_BGR2GRAY)
        if len(tracks) > 0:
            img0, img1 = prev_gray, frame_gray
            p0 = np.float32([tr[-1] for tr in tracks]).reshape(-1, 1, 2)
            p1, _st, _err = cv.calcOpticalFlowPyrLK(img0, img1, p0, None, **lk_params)
            p0r, _st, _err = cv.calcOpticalFlowPyrLK(img1, img0, p1, None, **lk_params)
            d = abs(p0 - p0r).reshape(-1, 2).max(-1)
            good = d < 1
            new_tracks = []
            for tr, (x, y), good_flag in zip(tracks, p1.reshape(-1, 2), good):
                if not good_flag:
                    continue
                tr.append((x, y))
                if len(tr) > track_len:
                    del tr[0]
                new_tracks.append(tr)
            tracks = new_tracks
        if frame_idx % detect_interval == 0:
            mask = np.zeros_like(frame_gray)
            mask[:] = 255
            for x, y in [np.int32(tr[-1]) for tr in tracks]:
                cv.circle(mask, (int(x), int(y)), 5, 0, -1)
            p = cv.goodFeaturesToTrack(frame_gray, mask=mask, **feature_params)
            if p is not None:
                for x, y in np.float32(p).reshape(-1, 2):
                    tracks.append([(x, y)])
        prev_gray = frame_gray
        yield frame_idx, tracks


def _check_against_truth(seq, frames):
    """Run the loop; for every track with a full ``track_len`` history compare its newest position with
    the true position of its oldest one (9 frames of tracking). Returns the errors (px) and how many
    tracks were alive per frame."""
    errors, alive = [], []
    for t, tracks in lk_track_loop(frames):
        alive.append(len(tracks))
        full = [tr for tr in tracks if len(tr) == 10]
        if full:
            start = np.float64([tr[0] for tr in full])
            truth = seq.transfer(t - 9, start, t)
            newest = np.float64([tr[-1] for tr in full])
            errors.extend(np.linalg.norm(newest - truth, axis=1)[seq.inside(truth, 3)].tolist())
    return np.asarray(errors), alive


@pytest.fixture(scope="module")
def lk_sequence():
    seq = make_sequence(21, 120, 160, seed=7, motion=0.8, highlights=0)
    return seq, [cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in seq.frames]


def test_lk_track_loop_reference_with_opencv(lk_sequence):
    """The ground-truth check itself, with OpenCV's KLT: what the Deep-PT run below must also meet."""
    seq, frames = lk_sequence
    errors, alive = _check_against_truth(seq, frames)
    assert len(errors) >= 100 and min(alive[1:]) > 0
    assert (errors <= 2).mean() > 0.9 and np.median(errors) < 1.0, (np.median(errors), (errors <= 2).mean())


def test_lk_track_loop_runs_on_deep_pt_under_replace(lk_sequence, monkeypatch):
    seq, frames = lk_sequence
    deep = get_tracker()
    counts = {"track": 0, "detect": 0}
    track, trackability = deep.track, deep.trackability

    def counted_track(*a, **k):
        counts["track"] += 1
        return track(*a, **k)

    def counted_detect(*a, **k):
        counts["detect"] += 1
        return trackability(*a, **k)

    monkeypatch.setattr(deep, "track", counted_track)
    monkeypatch.setattr(deep, "trackability", counted_detect)
    with cvdeeppt.installed(replace=True):
        errors, alive = _check_against_truth(seq, frames)
    n = len(frames)
    steps_with_tracks = sum(1 for a in alive[:-1] if a > 0)
    assert counts["detect"] == len(range(0, n, 5))  # every detect_interval-th frame, all by Deep-PT
    assert counts["track"] == 2 * steps_with_tracks  # forward and backward, all by Deep-PT
    assert len(errors) >= 100, f"only {len(errors)} full-length tracks (alive per frame: {alive})"
    assert (errors <= 2).mean() > 0.9 and np.median(errors) < 1.0, \
        f"median {np.median(errors):.2f} px, {(errors <= 2).mean():.3f} within 2 px over 9 frames"


# -- the class form -----------------------------------------------------------------------------

def test_class_form_matches_function_and_cv2_shape(pair):
    prev, nxt = pair
    pts = cv2.goodFeaturesToTrack(prev, 20, 0.01, 7)
    flow = SparseDeepOpticalFlow.create((15, 15), 2, (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03))
    out = flow.calc(prev, nxt, pts, None)
    ref = calcOpticalFlowDeep(prev, nxt, pts, None, winSize=(15, 15), maxLevel=2,
                              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03))
    klt = cv2.SparsePyrLKOpticalFlow.create().calc(prev, nxt, pts, None)
    for a, b, k in zip(out, ref, klt):
        np.testing.assert_array_equal(a, b)
        assert a.shape == k.shape and a.dtype == k.dtype
    buf = np.zeros_like(pts), np.zeros((len(pts), 1), np.uint8), np.zeros((len(pts), 1), np.float32)
    res = flow.calc(prev, nxt, pts, *buf)
    assert all(r is b for r, b in zip(res, buf))
    assert flow.calc(prev, nxt, np.zeros((0, 1, 2), np.float32), None) == (None, None, None)


def test_class_form_getters_and_setters_like_cv2():
    ours, theirs = SparseDeepOpticalFlow.create(), cv2.SparsePyrLKOpticalFlow.create()
    assert ours.getWinSize() == tuple(theirs.getWinSize())
    assert ours.getMaxLevel() == theirs.getMaxLevel()
    assert ours.getTermCriteria() == tuple(theirs.getTermCriteria())
    assert ours.getFlags() == theirs.getFlags()
    assert ours.getMinEigThreshold() == pytest.approx(theirs.getMinEigThreshold())
    ours.setWinSize((31, 25))
    ours.setMaxLevel(1)
    ours.setTermCriteria((cv2.TERM_CRITERIA_COUNT, 5, 0.5))
    ours.setFlags(cv2.OPTFLOW_LK_GET_MIN_EIGENVALS)
    ours.setMinEigThreshold(1e-3)
    assert (ours.getWinSize(), ours.getMaxLevel(), ours.getTermCriteria(), ours.getFlags(),
            ours.getMinEigThreshold()) == ((31, 25), 1, (cv2.TERM_CRITERIA_COUNT, 5, 0.5),
                                           cv2.OPTFLOW_LK_GET_MIN_EIGENVALS, 1e-3)
    assert "SparseDeepOpticalFlow" in ours.getDefaultName() and not ours.empty()
    for call, match in [(lambda: ours.setWinSize((2, 2)), "winSize"), (lambda: ours.setMaxLevel(-1), "maxLevel"),
                        (lambda: ours.setTermCriteria(3), "crit"), (lambda: ours.setFlags(1.5), "flags"),
                        (lambda: ours.setMinEigThreshold("x"), "minEigThreshold"),
                        (lambda: SparseDeepOpticalFlow.create(winSize=5), "winSize")]:
        with pytest.raises(InputError, match=match):
            call()
