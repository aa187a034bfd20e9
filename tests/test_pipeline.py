"""PointTracker: ids, ages, loss, re-detection, forward-backward check, feature reuse, and the
issue's long-term measurement on a generated sequence with exact ground truth."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

import cvdeeppt
from cvdeeppt import InputError, PointTracker, Tracks
from cvdeeppt.api import get_tracker
from cvdeeppt.model import RECEPTIVE_FIELD
from tests.sequence import make_sequence

# lk_track.py's parameters: the baseline is literally what OpenCV users run
LK_TRACK_PARAMS = dict(winSize=(15, 15), maxLevel=2,
                       criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03))


@pytest.fixture(scope="module")
def short():
    """12 frames, 120x160, moderate motion: for the behaviour tests."""
    return make_sequence(12, 120, 160, seed=3, motion=0.6, highlights=0)


# -- behaviour (KLT inside, so it does not depend on the weights) ---------------------------------

def test_ids_ages_scores_and_history(short):
    tracker = PointTracker(max_points=80, min_points=40, method="klt", lk_params=LK_TRACK_PARAMS)
    first = tracker.update(short.frames[0])
    assert isinstance(first, Tracks) and 0 < len(first) <= 80
    assert first.points.dtype == np.float32 and first.points.shape == (len(first), 2)
    assert first.ids.dtype == np.int64 and (first.ages == 0).all() and (first.scores == 1).all()
    assert first.cv2_points().shape == (len(first), 1, 2)
    seen = {}
    for t, frame in enumerate(short.frames[1:], 1):
        tracks = tracker.update(frame)
        assert tracker.frame_index == t
        assert len(np.unique(tracks.ids)) == len(tracks)
        assert not set(tracker.lost.ids) & set(tracks.ids)  # lost ones are gone
        for i, age in zip(tracks.ids, tracks.ages):
            if i in seen:
                assert age == seen[i] + 1  # one more frame tracked
        seen = dict(zip(tracks.ids, tracks.ages))
        assert ((tracks.scores >= 0) & (tracks.scores <= 1)).all()
    hist = tracker.histories
    assert set(hist) == set(tracks.ids)
    for i, age in zip(tracks.ids, tracks.ages):
        entries = hist[int(i)]
        assert len(entries) == age + 1
        assert [e[0] for e in entries] == list(range(tracker.frame_index - age, tracker.frame_index + 1))
        np.testing.assert_allclose(entries[-1][1:3], tracks.points[tracks.ids == i][0])
    paths = tracker.paths(5)
    assert len(paths) == len(tracks) and all(p.shape[1] == 2 and len(p) <= 5 for p in paths)
    assert [len(p) for p in tracker.paths(np.int64(1))] == [1] * len(tracks)
    assert [len(p) for p in tracker.paths()] == [len(hist[int(i)]) for i in tracks.ids]
    for bad in (0, -1, 2.5, "a", True):
        with pytest.raises(InputError, match="length: expected an int"):
            tracker.paths(bad)


def test_lost_points_are_reported_once_and_removed(short):
    tracker = PointTracker(max_points=60, min_points=0, method="klt")
    before = tracker.update(short.frames[0])
    other = np.full_like(short.frames[1], 128)  # a blank frame: nothing can be tracked into it
    after = tracker.update(other)
    assert len(tracker.lost) + len(after) == len(before)
    assert len(tracker.lost) > 0
    assert set(tracker.lost.ids) <= set(before.ids)
    lost_pos = {i: p for i, p in zip(tracker.lost.ids, tracker.lost.points)}
    for i, p in zip(before.ids, before.points):
        if i in lost_pos:  # the last good position, not the failed estimate
            np.testing.assert_array_equal(lost_pos[i], p)
    assert set(tracker.lost_histories) == set(tracker.lost.ids)
    tracker.update(other)
    assert not set(tracker.lost.ids) & set(lost_pos)  # reported once


def test_redetection_keeps_min_distance_and_max_points(short):
    tracker = PointTracker(max_points=150, min_points=140, min_distance=9, method="klt")
    first = tracker.update(short.frames[0])
    half = short.frames[1].copy()
    half[:, :80] = 128  # the points on the left half are lost, so it detects again
    redetected = 0
    for frame in [half] + short.frames[2:5]:
        tracks = tracker.update(frame)
        assert len(tracks) <= 150
        new = tracks.ages == 0
        redetected += new.sum()
        if new.any():  # new points keep min_distance from each other and from the live ones
            p = tracks.points
            d = np.linalg.norm(p[new][:, None] - p[None], axis=2)
            d[:, np.flatnonzero(new)] += np.eye(new.sum()) * 1e9
            assert d.min() >= 9 - 1e-4
            assert tracks.ids[new].min() > first.ids.max()  # fresh ids
    assert len(tracker.lost) >= 0 and redetected > 0


def test_a_min_distance_beyond_the_image_keeps_one_point_per_detection(short):
    """Past the diagonal every distance is the same; cv2.goodFeaturesToTrack crashed the process on 3e9 (the
    klt detector) and cv2.circle refused the radius of the mask around live points (both detectors). In a
    child process, so that a crash fails this test alone."""
    import subprocess
    import sys

    code = ("import numpy as np; from cvdeeppt import PointTracker; from tests.sequence import make_sequence\n"
            "s = make_sequence(4, 120, 160, seed=3, motion=0.6, highlights=0)\n"
            "for method in ('klt', 'deep'):\n"
            "    for d in (3e9, 1e300):\n"
            "        t = PointTracker(max_points=50, min_points=50, min_distance=d, method=method,\n"
            "                         model='deeppt_fast')\n"
            "        print(method, d, [len(t.update(f)) for f in s.frames])\n")
    root = __import__("pathlib").Path(__file__).resolve().parents[1]
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=root)
    assert run.returncode == 0, run.stderr[-2000:]
    lines = run.stdout.split("\n")[:4]
    assert all(line.endswith("[1, 1, 1, 1]") for line in lines), run.stdout


def test_no_redetection_while_enough_points(short):
    tracker = PointTracker(max_points=50, min_points=5, method="klt", lk_params=LK_TRACK_PARAMS)
    ids0 = set(tracker.update(short.frames[0]).ids)
    for frame in short.frames[1:4]:
        assert set(tracker.update(frame).ids) <= ids0


def test_forward_backward_check_drops_inconsistent_points(short):
    rng = np.random.default_rng(0)
    noise = rng.integers(0, 255, short.frames[0].shape, dtype=np.uint8)
    plain = PointTracker(max_points=60, min_points=0, method="klt")
    fb = PointTracker(max_points=60, min_points=0, method="klt", fb_check=True, fb_threshold=1.0)
    kept = []
    for tr in (plain, fb):
        ids0 = set(tr.update(short.frames[0]).ids)
        kept.append(len(ids0 & set(tr.update(noise).ids)))  # (all lost: it detects anew on the noise)
    assert kept[1] < kept[0]
    fb2 = PointTracker(max_points=60, min_points=0, method="klt", fb_check=True, lk_params=LK_TRACK_PARAMS)
    fb2.update(short.frames[0])
    n0 = len(fb2.tracks)
    assert len(fb2.update(short.frames[1])) > 0.8 * n0  # a consistent pair keeps most


def test_bgr_frames_and_buffer_reuse(short):
    gray_tr = PointTracker(max_points=40, min_points=0, method="klt")
    bgr_tr = PointTracker(max_points=40, min_points=0, method="klt")
    buf = np.empty(short.frames[0].shape + (3,), np.uint8)
    for frame in short.frames[:3]:
        a = gray_tr.update(frame)
        buf[...] = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR)
        b = bgr_tr.update(buf)
        buf[...] = 0  # the caller reuses its buffer: the tracker must have kept its own copy
        np.testing.assert_allclose(a.points, b.points, atol=1e-4)


def test_bad_frames_and_parameters(short):
    tracker = PointTracker(method="klt")
    tracker.update(short.frames[0])
    with pytest.raises(InputError, match="frame: expected the size of the previous frames"):
        tracker.update(np.zeros((50, 60), np.uint8))
    with pytest.raises(InputError, match="frame: expected dtype uint8"):
        tracker.update(short.frames[0].astype(np.float32))
    for kwargs, match in [(dict(max_points=0), "max_points"), (dict(min_points=600), "min_points"),
                          (dict(method="sift"), "method"), (dict(detector="orb"), "detector"),
                          (dict(quality_level=0), "quality_level"), (dict(lk_params=[1]), "lk_params"),
                          (dict(fb_threshold=-1), "fb_threshold"), (dict(history=-2), "history"),
                          # (0 was taken, and every point then failed d < 0, even a perfect one)
                          (dict(fb_threshold=0), "fb_threshold: expected a finite float > 0"),
                          (dict(lk_params=dict(flags=cv2.OPTFLOW_USE_INITIAL_FLOW)), "OPTFLOW_USE_INITIAL_FLOW"),
                          (dict(lk_params=dict(flags=cv2.OPTFLOW_LK_GET_MIN_EIGENVALS)), "the tracks' scores")]:
        with pytest.raises(InputError, match=match):
            PointTracker(**kwargs)


def test_min_points_follows_max_points_unless_given():
    assert PointTracker(method="klt").min_points == 200  # the paper-loop defaults: 500 and 200
    assert PointTracker(max_points=1000, method="klt").min_points == 200  # as before, wherever 200 fitted
    assert PointTracker(max_points=50, method="klt").min_points == 50  # (was an error: 200 > 50)
    assert PointTracker(max_points=50, min_points=50, method="klt").min_points == 50
    with pytest.raises(InputError, match=r"min_points: expected an int in \[0, 50\], got 51"):
        PointTracker(max_points=50, min_points=51)


def test_history_length_is_bounded(short):
    tracker = PointTracker(max_points=30, min_points=0, method="klt", history=3, lk_params=LK_TRACK_PARAMS)
    for frame in short.frames[:6]:
        tracker.update(frame)
    assert all(len(h) <= 3 for h in tracker.histories.values())
    assert max(len(h) for h in tracker.histories.values()) == 3


def test_klt_method_stays_opencv_under_the_plugin(short, monkeypatch):
    calls = []
    monkeypatch.setattr(get_tracker(), "track", lambda *a, **k: calls.append(1))
    with cvdeeppt.installed(replace=True):
        tracker = PointTracker(max_points=40, min_points=0, method="klt")
        tracker.update(short.frames[0])
        assert len(tracker.update(short.frames[1])) > 0
    assert calls == []


# -- Deep-PT inside ---------------------------------------------------------------------------

@pytest.mark.parametrize("fb_check", [False, True])
def test_tower_runs_once_per_new_frame(monkeypatch, fb_check):
    """Tracking t->t+1 then t+1->t+2 reuses frame t+1's features; detection and the backward check
    reuse them too: at most one tower pass per pyramid level per frame, in output pixels (a level may
    come whole or in tiles, ``lazy_tile``, each computed once; besides the batches of 19x19 query
    patches of the scale search, which make no map)."""
    seq = make_sequence(5, 96, 128, seed=11 + fb_check, highlights=0)  # frames no other test has cached
    deep = get_tracker()
    outputs = []
    tower = deep.tower

    def counted(x):
        y = tower(x)
        if tuple(x.shape[1:]) != (1, RECEPTIVE_FIELD, RECEPTIVE_FIELD):
            outputs.append(y.shape[0] * y.shape[2] * y.shape[3])
        return y

    monkeypatch.setattr(deep, "tower", counted)
    tracker = PointTracker(max_points=60, min_points=60, fb_check=fb_check)
    for frame in seq.frames:
        tracker.update(frame)
    top = deep.max_level(seq.shape, 3)
    area = sum(((96 + 2**k - 1) // 2**k) * ((128 + 2**k - 1) // 2**k) for k in deep._levels(top))
    assert outputs and sum(outputs) <= len(seq) * area, (sum(outputs), len(seq) * area)


def test_doc_example_runs():
    import doctest

    from cvdeeppt import pipeline

    assert doctest.testmod(pipeline).failed == 0


def test_deep_tracker_smoke(short):
    tracker = PointTracker(max_points=50, min_points=20)
    for frame in short.frames[:3]:
        tracks = tracker.update(frame)
        assert 0 < len(tracks) <= 50 and tracks.points.dtype == np.float32
        assert ((tracks.scores >= 0) & (tracks.scores <= 1)).all()


# -- Measured: long-term tracking with ground truth (the numbers) -------------------------

N_STEPS = 60          # frames tracked after the first one
CHECKPOINTS = (10, 30, 60)
TOL = 2.0             # px
MARGIN = 3.0          # a point whose true position is closer than this to the border is not counted


def correct_since_birth(records: list[Tracks], seq, birth: int, ids: np.ndarray, points: np.ndarray,
                        until: int, tol: float = TOL) -> tuple[np.ndarray, np.ndarray]:
    """For tracks ``ids`` born at frame ``birth`` at ``points`` (K, 2): which are still tracked correctly
    at frame ``until`` and which can be counted.

    ``correct[k]`` = the track is alive in every frame ``birth..until`` and ``|p_t - truth_t| <= tol``
    in each, truth_t = ``seq.transfer(birth, points, t)``; ``counted[k]`` = its true position stays at
    least ``MARGIN`` px inside the image in every one of those frames (a point that leaves the view
    cannot be tracked, so it is neither a success nor a failure).
    """
    correct = np.ones(len(ids), bool)
    counted = np.ones(len(ids), bool)
    for t in range(birth, until + 1):
        truth = seq.transfer(birth, points, t)
        counted &= seq.inside(truth, MARGIN)
        rec = records[t]
        pos = dict(zip(rec.ids.tolist(), rec.points))
        for k, i in enumerate(ids.tolist()):
            if correct[k]:
                p = pos.get(i)
                correct[k] = p is not None and np.linalg.norm(p - truth[k]) <= tol
    return correct & counted, counted


def survival(records: list[Tracks], seq, k: int) -> float:
    """Share of the first frame's points still tracked within ``TOL`` px (in every frame) at frame ``k``:
    ``#correct / #counted`` (see :func:`correct_since_birth`)."""
    ok, counted = correct_since_birth(records, seq, 0, records[0].ids, records[0].points.astype(np.float64), k)
    return ok.sum() / max(counted.sum(), 1)


def births(records: list[Tracks]):
    """``{frame: (ids, points)}`` of the tracks detected at each frame (age 0)."""
    out = {}
    for t, rec in enumerate(records):
        new = rec.ages == 0
        if new.any():
            out[t] = (rec.ids[new], rec.points[new].astype(np.float64))
    return out


def survival_after_birth(records: list[Tracks], seq, horizon: int, reinit_only: bool = False) -> tuple[float, int]:
    """Share of the tracks born at any frame ``b <= len - 1 - horizon`` (only ``b > 0`` with
    ``reinit_only``) still tracked correctly ``horizon`` frames later, and how many were counted."""
    ok_all, counted_all = 0, 0
    for b, (ids, pts) in births(records).items():
        if (reinit_only and b == 0) or b + horizon > len(records) - 1:
            continue
        ok, counted = correct_since_birth(records, seq, b, ids, pts, b + horizon)
        ok_all, counted_all = ok_all + ok.sum(), counted_all + counted.sum()
    return ok_all / max(counted_all, 1), int(counted_all)


@pytest.fixture(scope="module")
def long_run():
    """The 61-frame sequence (frame 0 + 60 steps) at 240x320, three loops run side by side so that the
    two Deep-PT loops share each frame's features (computed once, cached by content):
    Deep-PT with its detector, Deep-PT re-initialised from cv2.goodFeaturesToTrack, and the
    lk_track baseline (cv2 KLT + forward-backward check, cv2.goodFeaturesToTrack)."""
    seq = make_sequence(N_STEPS + 1, 240, 320, seed=0)
    loops = {
        "deep": PointTracker(max_points=200, min_points=100),
        "deep_cv2_detector": PointTracker(max_points=200, min_points=100, detector="cv2"),
        "klt_fb": PointTracker(max_points=200, min_points=100, method="klt", fb_check=True,
                               lk_params=LK_TRACK_PARAMS),
    }
    records = {name: [] for name in loops}
    for frame in seq.frames:
        for name, tracker in loops.items():
            records[name].append(tracker.update(frame))
    return seq, records


def test_deep_keeps_more_points_correctly_than_klt_fb(long_run):
    seq, records = long_run
    table = {name: [survival(records[name], seq, k) for k in CHECKPOINTS] for name in ("deep", "klt_fb")}
    msg = "share of first-frame points within 2 px after " + ", ".join(map(str, CHECKPOINTS)) + " frames: " + \
        "; ".join(f"{name} " + "/".join(f"{v:.3f}" for v in vals) for name, vals in table.items())
    print(msg)
    for i, k in enumerate(CHECKPOINTS):
        assert table["deep"][i] > table["klt_fb"][i], msg


def test_deep_detector_points_survive_longer_than_cv2_detector_points(long_run):
    seq, records = long_run
    horizon = 20
    deep, n_deep = survival_after_birth(records["deep"], seq, horizon)
    cv2_det, n_cv2 = survival_after_birth(records["deep_cv2_detector"], seq, horizon)
    re_deep, rn_deep = survival_after_birth(records["deep"], seq, horizon, reinit_only=True)
    re_cv2, rn_cv2 = survival_after_birth(records["deep_cv2_detector"], seq, horizon, reinit_only=True)
    msg = (f"tracked correctly {horizon} frames after detection (Deep-PT tracking): goodFeaturesToTrackDeep "
           f"{deep:.3f} of {n_deep} (re-initialised only {re_deep:.3f} of {rn_deep}); cv2.goodFeaturesToTrack "
           f"{cv2_det:.3f} of {n_cv2} (re-initialised only {re_cv2:.3f} of {rn_cv2})")
    print(msg)
    assert n_deep >= 50 and n_cv2 >= 50, msg
    assert deep > cv2_det, msg
