"""Fuzzing the public entry points with hypothesis: shapes, dtypes, layouts and values.

For every drawn input: no crash, no hang (an alarm per example), only :class:`cvdeeppt.InputError`
(with a message naming an argument, what was expected and what came) or
:class:`cvdeeppt.WeightsError` for weight files; outputs in the documented shapes and dtypes; inputs
byte-identical afterwards (cv2's output buffers excepted, which are written as cv2 writes them).
Images are at most 64x64 so an example takes milliseconds; ``derandomize=True`` makes every run draw
the same examples.
"""
from __future__ import annotations

import re
import signal
from contextlib import contextmanager

import cv2
import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cvdeeppt
from cvdeeppt import (
    InputError,
    WeightsError,
    calcOpticalFlowDeep,
    goodFeaturesToTrackDeep,
)

FUZZ = settings(derandomize=True, deadline=None, database=None, max_examples=100,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
FLOW_ARGS = {"prevImg", "nextImg", "prevPts", "nextPts", "winSize", "maxLevel", "criteria", "flags",
             "minEigThreshold"}
FEATURE_ARGS = {"image", "maxCorners", "qualityLevel", "minDistance", "mask"}
INIT, EIG = cv2.OPTFLOW_USE_INITIAL_FLOW, cv2.OPTFLOW_LK_GET_MIN_EIGENVALS
MESSAGE = re.compile(r"^(\w+): expected .+got ", re.DOTALL)
SECONDS_PER_EXAMPLE = 30


class Hang(Exception):
    pass


@contextmanager
def no_hang(seconds: int = SECONDS_PER_EXAMPLE):
    """Fail the example (instead of blocking the run) when it takes longer than ``seconds``."""
    def alarm(signum, frame):
        raise Hang(f"an example took more than {seconds} s")

    old = signal.signal(signal.SIGALRM, alarm)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def check_message(exc: InputError, names: set[str]) -> None:
    m = MESSAGE.match(str(exc))
    assert m and m.group(1) in names, str(exc)


def snapshot(values) -> list:
    return [(v.dtype, v.shape, v.flags.writeable, v.tobytes()) if isinstance(v, np.ndarray) else None
            for v in values]


# -- strategies ------------------------------------------------------------------------------------

def _content(rng: np.random.Generator, kind: str, shape: tuple) -> np.ndarray:
    """Grey levels 0..255 (float64) of one of a few kinds of image."""
    if 0 in shape:
        return np.zeros(shape)
    if kind == "noise" or len(shape) not in (2, 3):
        return rng.integers(0, 256, shape).astype(np.float64)
    if kind == "smooth":
        small = rng.integers(0, 256, (max(1, shape[0] // 4 + 1), max(1, shape[1] // 4 + 1)) + shape[2:])
        out = cv2.resize(small.astype(np.float32), (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)
        return np.clip(out.reshape(shape), 0, 255).astype(np.float64)
    if kind == "constant":
        return np.full(shape, float(rng.integers(0, 256)))
    return rng.choice([0.0, 255.0], size=shape)  # saturated


def _layout(img: np.ndarray, layout: str) -> np.ndarray:
    if layout == "strided" and img.ndim >= 2:
        big = np.repeat(img, 2, axis=1)
        return big[:, ::2]
    if layout == "fortran":
        return np.asfortranarray(img)
    if layout == "read-only":
        out = img.copy()
        out.setflags(write=False)
        return out
    return img


_BAD_DTYPES = [np.uint16, np.float32, np.float64, np.int8, np.bool_, np.int32]


def _sometimes(draw, one_in: int) -> bool:
    return draw(st.integers(0, one_in - 1)) == 0


@st.composite
def image_pairs(draw, max_side: int = 64, valid: bool = False):
    """(H, W[, C]) uint8 pairs, the second a shifted first, in several layouts; unless ``valid``,
    now and then something cv2 would not take (another dtype, shape, size, a list)."""
    side = st.integers(1, max_side) | st.integers(max_side // 2, max_side)  # tiny ones too, mostly not
    h, w = draw(side), draw(side)
    channels = draw(st.sampled_from([None, None, None, 1, 3, 4]))
    shape = (h, w) if channels is None else (h, w, channels)
    dtype = np.uint8
    if not valid and _sometimes(draw, 4):
        what = draw(st.sampled_from(["empty", "shape", "dtype"]))
        if what == "empty":
            shape = (0, w) + shape[2:] if draw(st.booleans()) else (h, 0) + shape[2:]
        elif what == "shape":
            shape = draw(st.sampled_from([(w,), (1, h, w, 1), (h, w, 2), (h, w, 5)]))
        else:
            dtype = draw(st.sampled_from(_BAD_DTYPES))
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 16)))
    kind = draw(st.sampled_from(["noise", "smooth", "smooth", "constant", "saturated"]))
    with np.errstate(invalid="ignore", over="ignore"):
        prev = _content(rng, kind, shape).astype(dtype)
    dx, dy = draw(st.integers(-3, 3)), draw(st.integers(-3, 3))
    nxt = np.roll(prev, (dy, dx), axis=(0, 1)) if prev.ndim >= 2 else prev.copy()
    if not valid and _sometimes(draw, 6):
        change = draw(st.sampled_from(["size", "dtype", "channels", "list"]))
        if change == "size" and nxt.ndim >= 2:
            nxt = nxt[: max(0, nxt.shape[0] - 1)]
        elif change == "dtype":
            nxt = nxt.astype(np.float32)
        elif change == "channels" and nxt.ndim == 2:
            nxt = np.dstack([nxt] * 3)
        elif change == "list":
            nxt = nxt.tolist()
    layout = draw(st.sampled_from(["plain", "plain", "strided", "fortran", "read-only"]))
    prev = _layout(prev, layout)
    if isinstance(nxt, np.ndarray):
        nxt = _layout(nxt, layout)
    return prev, nxt


_SPECIAL = [np.nan, np.inf, -np.inf, 1e9, -1e30, 3e38, -0.5, 0.0, -1.0, 63.5, 64.0]


@st.composite
def point_arrays(draw, n=None, size: tuple = (64, 64), valid: bool = False):
    """float32 (N, 2) / (N, 1, 2) / (1, N, 2) points, mostly in or near an image of ``size`` (H, W), a
    few special values (NaN, inf, huge, on the border); unless ``valid``, now and then another dtype,
    shape or a list."""
    n = draw(st.integers(0, 12)) if n is None else n
    limit = float(max(size[:2], default=1)) + 0.5
    near = st.floats(-1.0, limit, width=32)
    coords = draw(hnp.arrays(np.float32, (n, 2), elements=_or_bad(near, st.sampled_from(_SPECIAL).map(np.float32),
                                                                   6)))
    shape = draw(st.sampled_from([(n, 2), (n, 1, 2), (1, n, 2)]))
    dtype = draw(st.sampled_from(["float32"] * 5 + [">f4"]))
    if not valid and _sometimes(draw, 5):
        shape = draw(st.sampled_from([shape, (n, 1, 1, 2), (2 * n,), (n, 2, 1)]))
        dtype = draw(st.sampled_from(["float32", "float64", "int32", "float16", "object"]))
    with np.errstate(invalid="ignore", over="ignore"):
        pts = coords.reshape(shape).astype(dtype)
    if not valid and _sometimes(draw, 15):
        return pts.tolist()
    if _sometimes(draw, 5):
        pts = pts.copy()
        pts.setflags(write=False)
    return pts


def _or_bad(good, bad, one_in: int = 8):
    """Mostly ``good``; one draw in ``one_in`` from ``bad``."""
    return st.integers(0, one_in - 1).flatmap(lambda i: bad if i == 0 else good)


GOOD_WIN = st.tuples(st.integers(3, 31), st.integers(3, 31))
BAD_WIN = st.sampled_from([(2, 2), (3, 1), (-5, 9), (1100, 1100), (5.0, 5.0), 5, None, (2 ** 40, 3), (5, 5, 5),
                           "21x21"])
GOOD_LEVEL = st.integers(0, 5) | st.sampled_from([16, 1000, 2 ** 31 - 1, np.int64(2)])
BAD_LEVEL = st.sampled_from([-1, 2 ** 31, 1.5, True, None])
GOOD_CRIT = st.sampled_from([(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 10, 0.03)]) | st.tuples(
    st.integers(-1, 4), st.integers(-1, 40), st.floats(-1, 1))
BAD_CRIT = st.sampled_from([3, (3, 10), ("a", 1, 1.0), (3.5, 10, 0.1), (3, 2 ** 40, 0.1), None, (3, 10, np.nan),
                            (3, 10, np.inf)])
GOOD_FLAGS = st.sampled_from([0, 0, INIT, EIG, INIT | EIG, 1024])
BAD_FLAGS = st.sampled_from([-1, 2 ** 31, 1.0, None])
GOOD_EIG = st.floats(-1, 1) | st.just(1e-4)
BAD_EIG = st.sampled_from([np.nan, np.inf, "1e-4", None])
win_sizes, max_levels = _or_bad(GOOD_WIN, BAD_WIN), _or_bad(GOOD_LEVEL, BAD_LEVEL)
criterias, flag_values, thresholds = _or_bad(GOOD_CRIT, BAD_CRIT), _or_bad(GOOD_FLAGS, BAD_FLAGS), \
    _or_bad(GOOD_EIG, BAD_EIG)


# -- calcOpticalFlowDeep ---------------------------------------------------------------------------

def _check_flow(out, prev, pts, flags, guess=None):
    """The documented outputs of calcOpticalFlowDeep for these (valid) inputs."""
    n = np.size(pts) // 2
    if n == 0:
        assert out == (None, None, None)
        return
    new, status, err = out
    p = np.asarray(pts, np.float32).reshape(-1, 2)
    # the guesses' buffer where they were written in place; else prevPts' shape, (N, 2) for (N, 2, 1) as cv2
    shape = np.shape(guess) if new is guess else (n, 2) if np.shape(pts)[1:] == (2, 1) else np.shape(pts)
    assert new.shape == shape and new.dtype == np.float32
    assert status.shape == (n, 1) and status.dtype == np.uint8 and set(np.unique(status)) <= {0, 1}
    assert err.shape == (n, 1) and err.dtype == np.float32 and np.isfinite(err).all() and (err >= 0).all()
    if not flags & EIG:
        assert (err <= 1).all()
    found = status.ravel() == 1
    q = new.reshape(-1, 2)
    h, w = prev.shape[:2]
    assert not (found & ~((q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1))).any()
    with np.errstate(invalid="ignore"):
        outside = ~np.isfinite(p).all(1) | (p[:, 0] < -1) | (p[:, 0] > w) | (p[:, 1] < -1) | (p[:, 1] > h)
    assert not (found & outside).any()
    np.testing.assert_array_equal(q[outside], p[outside])  # returned as given


def _run_flow(prev, nxt, pts, guess, win, level, crit, flags, min_eig, buffers):
    n = np.size(pts) // 2 if isinstance(pts, np.ndarray) else 0
    status = np.full((n, 1), 7, np.uint8) if buffers else None
    err = np.full((n, 1), -1, np.float32) if buffers else None
    args = (prev, nxt, pts, guess, status, err)
    before = snapshot(args)
    try:
        with no_hang():
            out = calcOpticalFlowDeep(prev, nxt, pts, guess, status, err, win, level, crit, flags, min_eig)
    except InputError as exc:
        check_message(exc, FLOW_ARGS)
        assert snapshot(args) == before
        return None
    after = snapshot(args)
    for i, (b, a) in enumerate(zip(before, after)):
        if i >= 3 and args[i] is not None and out[i - 3] is args[i]:
            continue  # an output buffer, written as cv2 writes it
        assert a == b, f"argument {i} was modified"
    return out


@settings(FUZZ, max_examples=150)
@given(pair=image_pairs(), pts=point_arrays(), guess=st.none() | point_arrays(), win=win_sizes, level=max_levels,
       crit=criterias, flags=flag_values, min_eig=thresholds, buffers=st.booleans())
def test_calc_optical_flow_deep_any_input(pair, pts, guess, win, level, crit, flags, min_eig, buffers):
    """Anything at all: InputError naming the argument, or the documented outputs."""
    out = _run_flow(*pair, pts, guess, win, level, crit, flags, min_eig, buffers)
    if out is not None:
        _check_flow(out, pair[0], pts, flags, guess)


@settings(FUZZ, max_examples=100)
@given(pair=image_pairs(valid=True), data=st.data(), win=GOOD_WIN, level=GOOD_LEVEL, crit=GOOD_CRIT,
       flags=GOOD_FLAGS, min_eig=GOOD_EIG, buffers=st.booleans())
def test_calc_optical_flow_deep_valid_input(pair, data, win, level, crit, flags, min_eig, buffers):
    """Anything cv2 would take (and NaN, inf, huge or outside points): it never raises."""
    size = pair[0].shape
    pts = data.draw(point_arrays(size=size, valid=True))
    n = np.size(pts) // 2
    # (the guesses are also the output buffer: cv2 takes them writable, in native byte order, as a copy gives;
    # of no points, none: cv2 refuses an empty array of numpy's 0 strides as a buffer)
    guess = data.draw(point_arrays(n=n, size=size, valid=True)).reshape(np.shape(pts)).astype(np.float32) \
        if flags & INIT and n else None
    out = _run_flow(*pair, pts, guess, win, level, crit, flags, min_eig, buffers)
    assert out is not None
    _check_flow(out, pair[0], pts, flags, guess)


# -- goodFeaturesToTrackDeep -----------------------------------------------------------------------

@st.composite
def masks(draw, shape):
    kind = draw(st.sampled_from(["none", "none", "uint8", "bool", "hw1", "size", "float", "list"]))
    if kind == "none" or len(shape) < 2:
        return None
    hw = tuple(shape[:2])
    rng = np.random.default_rng(draw(st.integers(0, 2 ** 16)))
    m = (rng.random(hw) < draw(st.floats(0, 1))).astype(np.uint8) * 255
    return {"uint8": m, "bool": m > 0, "hw1": m[..., None], "size": m[:-1] if hw[0] else m,
            "float": m.astype(np.float32), "list": m.tolist()}[kind]


@FUZZ
@given(pair=image_pairs(), data=st.data(),
       max_corners=_or_bad(st.integers(-3, 40) | st.just(np.int32(5)), st.sampled_from([2 ** 31, 2.5, None])),
       quality=_or_bad(st.floats(1e-3, 1) | st.just(1), st.sampled_from([0, -0.5, 1.5, np.nan, np.inf, "0.1", None])),
       min_dist=_or_bad(st.floats(0, 20) | st.just(1e300), st.sampled_from([-1.0, np.nan, np.inf, "3", None])))
def test_good_features_to_track_deep(pair, data, max_corners, quality, min_dist):
    image = pair[0]
    mask = data.draw(masks(np.shape(image)))
    args = (image, mask)
    before = snapshot(args)
    try:
        with no_hang():
            out = goodFeaturesToTrackDeep(image, max_corners, quality, min_dist, mask=mask)
    except InputError as exc:
        check_message(exc, FEATURE_ARGS)
        assert snapshot(args) == before
        return
    assert snapshot(args) == before
    if out is None:
        return
    h, w = image.shape[:2]
    assert out.dtype == np.float32 and out.ndim == 3 and out.shape[1:] == (1, 2) and len(out) > 0
    pts = out.reshape(-1, 2)
    assert ((pts >= 0) & (pts < [w, h])).all()
    if max_corners > 0:
        assert len(pts) <= max_corners
    if mask is not None:
        m = np.asarray(mask).reshape(h, w)
        assert (m[pts[:, 1].astype(int), pts[:, 0].astype(int)] != 0).all()
    if len(pts) > 1 and min_dist > 0:
        d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
        assert d.min() >= min_dist - 1e-6


# -- SparseDeepOpticalFlow and PointTracker --------------------------------------------------------

@settings(FUZZ, max_examples=60)
@given(win=win_sizes, level=max_levels, crit=criterias, flags=flag_values, min_eig=thresholds,
       pair=image_pairs(), pts=point_arrays())
def test_sparse_deep_optical_flow(win, level, crit, flags, min_eig, pair, pts):
    try:
        flow = cvdeeppt.SparseDeepOpticalFlow.create(win, level, crit, flags, min_eig)
    except InputError as exc:
        check_message(exc, FLOW_ARGS | {"crit"})
        return
    assert flow.getWinSize() == tuple(int(v) for v in win) and flow.getMaxLevel() == level
    guess = pts if flags & INIT else None
    before = snapshot((*pair, pts))
    try:
        with no_hang():
            out = flow.calc(pair[0], pair[1], pts, guess)
    except InputError as exc:
        check_message(exc, FLOW_ARGS)
    else:
        n = np.size(pts) // 2
        assert out == (None, None, None) if n == 0 else out[1].shape == (n, 1)
        if guess is not None and out[0] is guess:
            return  # the initial guesses were the output buffer, as in cv2
    assert snapshot((*pair, pts)) == before


TRACKER_ARGS = {"max_points", "min_points", "min_distance", "quality_level", "fb_check", "fb_threshold", "history",
                "method", "lk_params", "detector", "block_size", "model", "device"}


@st.composite
def tracker_params(draw):
    """PointTracker keywords: mostly usable (min_points <= max_points), each one now and then not."""
    max_points = draw(_or_bad(st.integers(1, 60), st.sampled_from([0, -1, 2 ** 31, 1.5])))
    good_min = st.integers(0, max_points) if isinstance(max_points, int) and max_points >= 0 else st.just(0)
    params = {"max_points": max_points,
              "min_points": draw(_or_bad(st.none() | good_min, st.sampled_from([-1, 61, 2.0])))}
    for key, strategy in {
        "min_distance": _or_bad(st.floats(0, 10), st.sampled_from([-1.0, np.nan, "7"])),
        "quality_level": _or_bad(st.floats(1e-3, 1), st.sampled_from([0.0, 1.2, np.nan])),
        "fb_check": _or_bad(st.booleans(), st.sampled_from([1, "yes", np.array([True])])),
        "history": _or_bad(st.none() | st.integers(0, 5), st.sampled_from([-1, 2.5])),
        "method": _or_bad(st.sampled_from(["deep", "klt"]), st.sampled_from(["lk", 3])),
        "lk_params": _or_bad(st.none() | st.fixed_dictionaries({}, optional={
            "winSize": win_sizes, "maxLevel": max_levels, "criteria": criterias,
            "flags": _or_bad(st.just(0), st.sampled_from([INIT, EIG, -1])),  # (EIG: the scores would be eigenvalues)
            "minEigThreshold": thresholds}), st.sampled_from([[1], {"winsize": (3, 3)}])),
    }.items():
        if draw(st.booleans()):
            params[key] = draw(strategy)
    return params


@settings(FUZZ, max_examples=60)
@given(params=tracker_params(), pair=image_pairs(max_side=48), bad_frame=st.integers(0, 3))
def test_point_tracker(params, pair, bad_frame):
    try:
        tracker = cvdeeppt.PointTracker(**params)
    except InputError as exc:
        check_message(exc, TRACKER_ARGS | FLOW_ARGS)
        return
    prev, nxt = pair
    frames = [prev, nxt, prev]
    for i, frame in enumerate(frames):
        before, index = snapshot([frame]), tracker.frame_index
        try:
            with no_hang():
                tracks = tracker.update(frame if i != bad_frame else np.zeros((3, 3), np.float32))
        except InputError as exc:
            check_message(exc, {"frame"})
            assert tracker.frame_index == index  # a refused frame changes nothing
            continue
        assert snapshot([frame]) == before
        h, w = np.shape(frame)[:2]
        assert len(tracks) <= tracker.max_points and len(np.unique(tracks.ids)) == len(tracks)
        assert tracks.points.dtype == np.float32 and tracks.points.shape == (len(tracks), 2)
        p = tracks.points
        assert ((p >= 0) & (p <= [w - 1, h - 1])).all()
        assert ((tracks.scores >= 0) & (tracks.scores <= 1)).all() and (tracks.ages >= 0).all()


# -- weights files -------------------------------------------------------------------------------

GOOD = cvdeeppt.weights.weights_path("deeppt").read_bytes()
SHA = cvdeeppt.weights.WEIGHTS["deeppt"][1]


@st.composite
def weight_files(draw):
    kind = draw(st.sampled_from(["truncated", "flipped", "random", "empty"]))
    if kind == "truncated":
        return GOOD[: draw(st.integers(0, len(GOOD) - 1))]
    if kind == "flipped":
        data = bytearray(GOOD)
        # distinct (byte, bit) flips: two flips of the same bit would give the packaged file back
        for pos, bit in draw(st.sets(st.tuples(st.integers(0, len(GOOD) - 1), st.integers(0, 7)), min_size=1,
                                     max_size=4)):
            data[pos] ^= 1 << bit
        return bytes(data)
    if kind == "random":
        return draw(st.binary(max_size=4096))
    return b""


@pytest.mark.filterwarnings("ignore::UserWarning:torch._weights_only_unpickler")  # torch on damaged pickles
@settings(FUZZ, max_examples=60)
@given(data=weight_files())
def test_load_pretrained_on_damaged_files(data, tmp_path_factory):
    path = tmp_path_factory.mktemp("w") / "weights.pt"
    path.write_bytes(data)
    with no_hang(), pytest.raises(WeightsError, match="sha256 of .* expected"):
        cvdeeppt.load_pretrained(path=path, sha256=SHA)
    try:
        with no_hang():
            model = cvdeeppt.load_pretrained(path=path)  # without the digest, the loader's own checks
    except WeightsError as exc:
        assert str(exc).startswith(f"weights file {str(path)!r}") and "weights_only=False" not in str(exc), exc
    else:  # a flipped bit inside a tensor still makes a well-formed file of the right architecture
        assert isinstance(model, cvdeeppt.model.DeepPT) and not model.training
