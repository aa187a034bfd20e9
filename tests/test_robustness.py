"""Robustness: a bad-input battery checked against OpenCV itself, tiny inputs, threads, determinism,
unsafe weight files and no network.

Every row of ``FLOW_CASES`` / ``FEATURE_CASES`` states an input, what ``cv2.calcOpticalFlowPyrLK`` /
``cv2.goodFeaturesToTrack`` does with it (asserted here against the installed OpenCV, per major
version: 5.1 and 4.14 were checked) and what cvdeeppt does (asserted: the exception class and a
message naming the argument, what was expected and what came, or the documented behaviour). The
README's "Robustness" tables are generated from these rows (``python -m tests.test_robustness``) and
a test keeps them equal.
"""
from __future__ import annotations

import pickle
import signal
import subprocess
import sys
import textwrap
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

import cvdeeppt
from cvdeeppt import InputError, calcOpticalFlowDeep, goodFeaturesToTrackDeep
from tests.conftest import textured_image

ROOT = Path(__file__).resolve().parents[1]
CV_MAJOR = int(cv2.__version__.split(".")[0])
H, W = 64, 80
PREV = textured_image(H, W, seed=5)
NEXT = cv2.warpAffine(PREV, np.float32([[1, 0, 2], [0, 1, -1]]), (W, H), borderMode=cv2.BORDER_REFLECT)
PTS = np.float32([[20, 20], [40, 30], [60, 45]]).reshape(-1, 1, 2)
FLOW_BASE = {"prevImg": PREV, "nextImg": NEXT, "prevPts": PTS, "nextPts": None}
FEATURE_BASE = {"image": PREV, "maxCorners": 20, "qualityLevel": 0.01, "minDistance": 3}
INIT = cv2.OPTFLOW_USE_INITIAL_FLOW


def _with_nan(row: int, value: float) -> np.ndarray:
    pts = PTS.copy()
    pts[row, 0, 0] = value
    return pts


def _strided(img: np.ndarray) -> np.ndarray:
    view = np.repeat(img, 2, axis=1)[:, ::2]
    assert not view.flags.c_contiguous and np.array_equal(view, img)
    return view


def _matrix(pts: np.ndarray) -> np.ndarray:
    with warnings.catch_warnings():  # numpy discourages np.matrix; users still have them
        warnings.simplefilter("ignore", PendingDeprecationWarning)
        return np.matrix(pts)


def _read_only(img: np.ndarray) -> np.ndarray:
    out = img.copy()
    out.setflags(write=False)
    return out


# -- what a call is expected to do -----------------------------------------------------------------

@dataclass(frozen=True)
class Raises:
    """The call raises: ``cv2.error`` for OpenCV, :class:`InputError` matching ``match`` for cvdeeppt."""

    text: str = "raises"
    match: str | None = None


@dataclass(frozen=True)
class Returns:
    """The call returns the contract's layout: for the flow, ``(nextPts, status, err)`` with ``nextPts``
    float32 in prevPts' shape and ``(N, 1)`` uint8 / float32 status and err; for the detector,
    ``(N, 1, 2)`` float32 or None.

    ``lost``: rows that must come back with status 0, their coordinates ``as_given`` (as in prevPts;
    NaN where NaN). ``same_as``: overrides of the base call whose result must be identical.
    ``none``: the result is None / ``(None, None, None)``. ``differs_from``: the result moves more
    than 1 px from this call's (cv2 misreading its input). ``count``: the detector's number of points.
    """

    text: str
    lost: tuple = ()
    as_given: bool = True
    same_as: dict | None = None
    none: bool = False
    differs_from: dict | None = None
    count: int | None = None


@dataclass(frozen=True)
class Crashes:
    """The process dies with SIGSEGV (run in a subprocess)."""

    text: str = "crashes the process (segmentation fault)"


@dataclass(frozen=True)
class Hangs:
    """The call never returns (run in a subprocess, killed after a few seconds)."""

    text: str = "hangs (still running after 8 s, then killed)"


@dataclass(frozen=True)
class Case:
    id: str
    what: str                 # the input, in words (README)
    args: dict                # overrides of FLOW_BASE / FEATURE_BASE
    cv2: object               # expectation, or {major version: expectation}
    ours: object
    func: str = "flow"        # "flow" or "features"

    def kwargs(self) -> dict:
        """The call's arguments; arrays that a call may write (cv2 fills ``nextPts`` in place) are fresh
        copies, read-only and strided ones are kept as they are (nothing writes to those)."""
        out = {**(FLOW_BASE if self.func == "flow" else FEATURE_BASE), **self.args}
        return {k: v.copy() if isinstance(v, np.ndarray) and v.flags.writeable and v.flags.c_contiguous else v
                for k, v in out.items()}

    def cv2_expectation(self):
        return self.cv2.get(CV_MAJOR) if isinstance(self.cv2, dict) else self.cv2

    def cv2_text(self) -> str:
        if isinstance(self.cv2, dict):
            return f"{self.cv2[5].text}; 4.14: {self.cv2[4].text}"
        return self.cv2.text


GOT = "got array of shape"
FLOW_CASES = [
    # prevPts
    Case("pts-float64", "prevPts float64", {"prevPts": PTS.astype(np.float64)}, Raises(),
         Raises("InputError: prevPts: expected dtype float32", rf"prevPts: expected dtype float32 .*{GOT} "
                r"\(3, 1, 2\) and dtype float64")),
    Case("pts-int32", "prevPts int32", {"prevPts": PTS.astype(np.int32)}, Raises(),
         Raises("InputError: prevPts: expected dtype float32", r"prevPts: expected dtype float32 .*dtype int32")),
    Case("pts-object", "prevPts of dtype object", {"prevPts": PTS.astype(object)}, Raises(),
         Raises("InputError: prevPts: expected dtype float32", r"prevPts: expected dtype float32 .*dtype object")),
    Case("pts-list", "prevPts a list of pairs", {"prevPts": PTS.reshape(-1, 2).tolist()}, Raises(),
         Raises("InputError: prevPts: expected a float32 array", r"prevPts: expected a float32 array .*got list")),
    Case("pts-last-dim-3", "prevPts (N, 3)", {"prevPts": np.zeros((3, 3), np.float32)}, Raises(),
         Raises("InputError: prevPts: expected shape (N, 2), (N, 1, 2), (1, N, 2) or (N, 2, 1)",
                rf"prevPts: expected shape \(N, 2\), \(N, 1, 2\), \(1, N, 2\) or \(N, 2, 1\), {GOT} \(3, 3\)")),
    Case("pts-3d-wrong", "prevPts (2, 3, 2)", {"prevPts": np.zeros((2, 3, 2), np.float32)}, Raises(),
         Raises("InputError: prevPts: expected shape ...", rf"prevPts: expected shape .*{GOT} \(2, 3, 2\)")),
    Case("pts-bare-pair", "prevPts (2,), one bare point", {"prevPts": np.float32([20, 20])},
         {5: Returns("tracks it as one point, nextPts (1, 2)"), 4: Raises()},
         Raises("InputError: prevPts: expected shape ...", rf"prevPts: expected shape .*{GOT} \(2,\)")),
    Case("pts-big-endian", "prevPts float32, big-endian", {"prevPts": PTS.astype(">f4")},
         {5: Returns("tracks"), 4: Returns("misreads the bytes: wrong positions", differs_from={})},
         Returns("tracks (converted to native order)", same_as={})),
    Case("pts-strided", "prevPts a strided view, (N, 3)[:, :2]",
         {"prevPts": np.pad(PTS.reshape(-1, 2), ((0, 0), (0, 1)))[:, :2]},
         Raises(), Returns("tracks, as a contiguous copy", same_as={"prevPts": PTS.reshape(-1, 2)})),
    Case("pts-matrix", "prevPts an np.matrix (N, 2)", {"prevPts": _matrix(PTS.reshape(-1, 2))}, Returns("tracks"),
         Returns("tracks, as the plain array", same_as={"prevPts": PTS.reshape(-1, 2)})),
    Case("pts-empty-bad-images", "empty prevPts with float32 images",
         {"prevPts": np.zeros((0, 2), np.float32), "prevImg": PREV.astype(np.float32),
          "nextImg": NEXT.astype(np.float32)},
         Returns("(None, None, None): the images are not checked", none=True),
         Raises("InputError: prevImg: expected dtype uint8", r"prevImg: expected dtype uint8 .*float32")),
    Case("pts-nan", "a NaN point", {"prevPts": _with_nan(1, np.nan)}, Returns("status 0, returned as given",
         lost=(1,)), Returns("status 0, returned as given", lost=(1,))),
    Case("pts-inf", "an infinite point", {"prevPts": _with_nan(1, np.inf)},
         Returns("status 0, returned as given", lost=(1,)), Returns("status 0, returned as given", lost=(1,))),
    Case("pts-huge", "a point at x = 1e9", {"prevPts": _with_nan(1, 1e9)},
         Returns("status 0, returned as given", lost=(1,)), Returns("status 0, returned as given", lost=(1,))),
    Case("pts-float32-max", "a point at x = 3e38", {"prevPts": _with_nan(1, 3e38)},
         Returns("status 0, returned as given", lost=(1,)), Returns("status 0, returned as given", lost=(1,))),
    # images
    Case("img-empty", "images (0, 0)", {"prevImg": np.zeros((0, 0), np.uint8), "nextImg": np.zeros((0, 0), np.uint8)},
         {5: Raises(), 4: Hangs()},
         Raises("InputError: prevImg: expected a non-empty image", rf"prevImg: expected a non-empty image, {GOT} "
                r"\(0, 0\)")),
    Case("img-float32", "images float32", {"prevImg": PREV.astype(np.float32), "nextImg": NEXT.astype(np.float32)},
         Raises(), Raises("InputError: prevImg: expected dtype uint8",
                          rf"prevImg: expected dtype uint8 \(an 8-bit image\), {GOT} \(64, 80\) and dtype float32")),
    Case("img-uint16", "images uint16", {"prevImg": PREV.astype(np.uint16) * 256, "nextImg": NEXT.astype(np.uint16)},
         Raises(), Raises("InputError: prevImg: expected dtype uint8", r"prevImg: expected dtype uint8 .*uint16")),
    Case("img-bool", "images bool", {"prevImg": PREV > 128, "nextImg": NEXT > 128}, Raises(),
         Raises("InputError: prevImg: expected dtype uint8", r"prevImg: expected dtype uint8 .*dtype bool")),
    Case("img-bgra", "images (H, W, 4) BGRA", {"prevImg": np.dstack([PREV] * 4), "nextImg": np.dstack([NEXT] * 4)},
         Returns("tracks (on all 4 channels)"), Returns("tracks (converted to grey)", same_as={})),
    Case("img-2-channels", "images (H, W, 2)", {"prevImg": np.dstack([PREV] * 2), "nextImg": np.dstack([NEXT] * 2)},
         Returns("tracks (on both channels)"),
         Raises("InputError: prevImg: expected shape (H, W) grey, (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA",
                rf"prevImg: expected shape \(H, W\) grey, .*BGRA, {GOT} \(64, 80, 2\)")),
    Case("img-1d", "images 1-D (W,)", {"prevImg": PREV[0].copy(), "nextImg": NEXT[0].copy()},
         Returns("status 0 for every point (a W x 1 image)", lost=(0, 1, 2), as_given=False),
         Raises("InputError: prevImg: expected shape ...", rf"prevImg: expected shape .*{GOT} \(80,\)")),
    Case("img-hw1", "images (H, W) and (H, W, 1)", {"nextImg": NEXT[:, :, None]}, Returns("tracks"),
         Returns("tracks", same_as={})),
    Case("img-sizes", "images of different sizes", {"nextImg": NEXT[:50]}, Raises(),
         Raises("InputError: nextImg: expected the shape of prevImg",
                r"nextImg: expected the shape of prevImg \(64, 80\) \(same size and type\), got \(50, 80\)")),
    Case("img-types", "grey prevImg, BGR nextImg", {"nextImg": cv2.cvtColor(NEXT, cv2.COLOR_GRAY2BGR)}, Raises(),
         Raises("InputError: nextImg: expected the shape of prevImg",
                r"nextImg: expected the shape of prevImg \(64, 80\) .*got \(64, 80, 3\)")),
    Case("img-dtypes", "uint8 prevImg, uint16 nextImg", {"nextImg": NEXT.astype(np.uint16)}, Raises(),
         Raises("InputError: nextImg: expected dtype uint8", r"nextImg: expected dtype uint8 .*uint16")),
    Case("img-list", "images as lists", {"prevImg": PREV.tolist(), "nextImg": NEXT.tolist()}, Raises(),
         Raises("InputError: prevImg: expected a numpy uint8 image",
                r"prevImg: expected a numpy uint8 image .*got list")),
    Case("img-strided", "non-contiguous image views", {"prevImg": _strided(PREV), "nextImg": _strided(NEXT)},
         Returns("tracks"), Returns("tracks, as the contiguous images", same_as={})),
    Case("img-read-only", "read-only images and points", {"prevImg": _read_only(PREV), "nextImg": _read_only(NEXT),
                                                         "prevPts": _read_only(PTS)},
         Returns("tracks"), Returns("tracks, as writable ones", same_as={})),
    # nextPts with OPTFLOW_USE_INITIAL_FLOW
    Case("init-missing", "USE_INITIAL_FLOW, nextPts None", {"flags": INIT}, Raises(),
         Raises("InputError: nextPts: expected the initial guesses",
                r"nextPts: expected the initial guesses \(flags has OPTFLOW_USE_INITIAL_FLOW\), got None")),
    Case("init-length", "USE_INITIAL_FLOW, nextPts of 1 point for 3", {"flags": INIT, "nextPts": PTS[:1].copy()},
         Raises(), Raises("InputError: nextPts: expected 3 points",
                          r"nextPts: expected 3 points \(as prevPts\) with OPTFLOW_USE_INITIAL_FLOW, got 1")),
    Case("init-float64", "USE_INITIAL_FLOW, nextPts float64", {"flags": INIT, "nextPts": PTS.astype(np.float64)},
         Raises(), Raises("InputError: nextPts: expected dtype float32", r"nextPts: expected dtype float32 .*float64")),
    Case("init-nan", "USE_INITIAL_FLOW, a NaN guess", {"flags": INIT, "nextPts": _with_nan(1, np.nan)},
         Returns("status 0, nextPts the guess", lost=(1,), as_given=False),
         Returns("status 0, nextPts = prevPts", lost=(1,))),
    Case("init-far", "USE_INITIAL_FLOW, a guess at x = 1e9", {"flags": INIT, "nextPts": _with_nan(1, 1e9)},
         Returns("status 0, nextPts the guess", lost=(1,), as_given=False),
         Returns("status 0, nextPts = prevPts", lost=(1,))),
    # maxLevel, winSize, criteria, flags, minEigThreshold
    Case("level-negative", "maxLevel -1", {"maxLevel": -1}, Raises(),
         Raises(r"InputError: maxLevel: expected an int in [0, 2147483647]",
                r"maxLevel: expected an int in \[0, 2147483647\], got -1")),
    Case("level-1000", "maxLevel 1000", {"maxLevel": 1000}, Returns("tracks"),
         Returns("tracks, as maxLevel 3 (levels stop at 24 px)", same_as={"maxLevel": 3})),
    Case("level-int-max", "maxLevel 2**31 - 1", {"maxLevel": 2 ** 31 - 1}, Raises("raises (getMatRef assertion)"),
         Returns("tracks, as maxLevel 3", same_as={"maxLevel": 3})),
    Case("level-beyond-int", "maxLevel 2**31", {"maxLevel": 2 ** 31}, Raises(),
         Raises("InputError: maxLevel: expected an int in ...", r"maxLevel: expected an int in \[0, 2147483647\], "
                r"got 2147483648")),
    Case("level-float", "maxLevel 1.5", {"maxLevel": 1.5}, Raises(),
         Raises("InputError: maxLevel: expected an int", r"maxLevel: expected an int, got float 1.5")),
    Case("win-2", "winSize (2, 2)", {"winSize": (2, 2)}, Raises(),
         Raises("InputError: winSize: expected both sides in [3, 1024]",
                r"winSize: expected both sides in \[3, 1024\] \(cv2 needs > 2\), got \(2, 2\)")),
    Case("win-huge", "winSize (1100, 1100)", {"winSize": (1100, 1100)},
         Returns("tracks (every pyramid level is padded by the window)"),
         Raises("InputError: winSize: expected both sides in [3, 1024]", r"winSize: expected both sides in \[3, "
                r"1024\] .*got \(1100, 1100\)")),
    Case("win-float", "winSize (5.0, 5.0)", {"winSize": (5.0, 5.0)}, Raises(),
         Raises("InputError: winSize: expected a pair of ints", r"winSize: expected a pair of ints \(width, height\), "
                r"got tuple \(5.0, 5.0\)")),
    Case("criteria-short", "criteria (3, 10)", {"criteria": (3, 10)}, Raises(),
         Raises("InputError: criteria: expected a tuple (type, maxCount, epsilon)",
                r"criteria: expected a tuple \(type, maxCount, epsilon\), got tuple \(3, 10\)")),
    Case("criteria-nan", "criteria epsilon NaN", {"criteria": (3, 10, float("nan"))}, Returns("tracks"),
         Raises("InputError: criteria: expected a finite epsilon", r"criteria: expected a finite epsilon, got tuple "
                r"\(3, 10, nan\)")),
    Case("flags-negative", "flags -1", {"flags": -1}, Raises("raises (read as USE_INITIAL_FLOW)"),
         Raises("InputError: flags: expected an int in [0, 2147483647]", r"flags: expected an int in \[0, "
                r"2147483647\], got -1")),
    Case("min-eig-nan", "minEigThreshold NaN", {"minEigThreshold": float("nan")}, Returns("tracks"),
         Raises("InputError: minEigThreshold: expected a finite float",
                r"minEigThreshold: expected a finite float, got nan")),
]

MASK = np.zeros((H, W), np.uint8)
MASK[10:50, 10:60] = 255
FEATURE_CASES = [
    Case("gf-bgr", "a BGR image", {"image": cv2.cvtColor(PREV, cv2.COLOR_GRAY2BGR)}, Raises(),
         Returns("detects (converted to grey)", same_as={}), func="features"),
    Case("gf-bgra", "a BGRA image", {"image": np.dstack([PREV] * 4)}, Raises(),
         Returns("detects (converted to grey)", same_as={}), func="features"),
    Case("gf-float32", "a float32 image", {"image": PREV.astype(np.float32)}, Returns("detects"),
         Raises("InputError: image: expected dtype uint8", rf"image: expected dtype uint8 \(an 8-bit image\), {GOT} "
                r"\(64, 80\) and dtype float32"), func="features"),
    Case("gf-uint16", "a uint16 image", {"image": PREV.astype(np.uint16)}, Raises(),
         Raises("InputError: image: expected dtype uint8", r"image: expected dtype uint8 .*uint16"), func="features"),
    Case("gf-empty", "an empty (0, 0) image", {"image": np.zeros((0, 0), np.uint8)}, Returns("None", none=True),
         Raises("InputError: image: expected a non-empty image", rf"image: expected a non-empty image, {GOT} "
                r"\(0, 0\)"), func="features"),
    Case("gf-quality-0", "qualityLevel 0", {"qualityLevel": 0.0}, Raises(),
         Raises("InputError: qualityLevel: expected a float in (0, 1]",
                r"qualityLevel: expected a float in \(0, 1\], got 0.0"), func="features"),
    Case("gf-quality-negative", "qualityLevel -0.5", {"qualityLevel": -0.5}, Raises(),
         Raises("InputError: qualityLevel: expected a float in (0, 1]",
                r"qualityLevel: expected a float in \(0, 1\], got -0.5"), func="features"),
    Case("gf-quality-nan", "qualityLevel NaN", {"qualityLevel": float("nan")}, Raises(),
         Raises("InputError: qualityLevel: expected a float in (0, 1]",
                r"qualityLevel: expected a float in \(0, 1\], got nan"), func="features"),
    Case("gf-quality-1.5", "qualityLevel 1.5", {"qualityLevel": 1.5}, Returns("None", none=True),
         Raises("InputError: qualityLevel: expected a float in (0, 1]",
                r"qualityLevel: expected a float in \(0, 1\], got 1.5"), func="features"),
    Case("gf-quality-str", "qualityLevel '0.01' (a string)", {"qualityLevel": "0.01"}, Raises(),
         Raises("InputError: qualityLevel: expected a float", r"qualityLevel: expected a float, got str '0.01'"),
         func="features"),
    Case("gf-distance-negative", "minDistance -1", {"minDistance": -1.0}, Raises(),
         Raises("InputError: minDistance: expected a finite float >= 0",
                r"minDistance: expected a finite float >= 0, got -1.0"), func="features"),
    Case("gf-distance-inf", "minDistance inf", {"minDistance": float("inf")}, Crashes(),
         Raises("InputError: minDistance: expected a finite float >= 0",
                r"minDistance: expected a finite float >= 0, got inf"), func="features"),
    Case("gf-distance-1e300", "minDistance 1e300", {"minDistance": 1e300}, Crashes(),
         Returns("the strongest point only", count=1), func="features"),
    Case("gf-distance-tiny", "minDistance 1e-308", {"minDistance": 1e-308},
         Returns("as minDistance 0", same_as={"minDistance": 0.0}),
         Returns("as minDistance 0 (distinct pixels are 1 px apart)", same_as={"minDistance": 0.0}), func="features"),
    Case("gf-corners-negative", "maxCorners -5", {"maxCorners": -5}, Raises(),
         Returns("no limit (as maxCorners 0)", same_as={"maxCorners": 0}), func="features"),
    Case("gf-corners-float", "maxCorners 2.5", {"maxCorners": 2.5}, Raises(),
         Raises("InputError: maxCorners: expected an int", r"maxCorners: expected an int, got float 2.5"),
         func="features"),
    Case("gf-mask-size", "mask of another size", {"mask": np.ones((10, 10), np.uint8)}, Raises(),
         Raises("InputError: mask: expected uint8 or bool of shape (64, 80)",
                rf"mask: expected uint8 or bool of shape \(64, 80\) \(the image's size\), {GOT} \(10, 10\)"),
         func="features"),
    Case("gf-mask-transposed", "mask (W, H)", {"mask": np.ones((W, H), np.uint8)}, Raises(),
         Raises("InputError: mask: expected uint8 or bool of shape (64, 80)", rf"mask: expected .*{GOT} \(80, 64\)"),
         func="features"),
    Case("gf-mask-float", "mask float32", {"mask": MASK.astype(np.float32)}, Raises(),
         Raises("InputError: mask: expected uint8 or bool ...", r"mask: expected uint8 or bool .*dtype float32"),
         func="features"),
    Case("gf-mask-int8", "mask int8", {"mask": MASK.astype(np.int8)}, Raises(),
         Raises("InputError: mask: expected uint8 or bool ...", r"mask: expected uint8 or bool .*dtype int8"),
         func="features"),
    Case("gf-mask-3-channels", "mask (H, W, 3)", {"mask": np.dstack([MASK] * 3)}, Raises(),
         Raises("InputError: mask: expected uint8 or bool ...", rf"mask: expected .*{GOT} \(64, 80, 3\)"),
         func="features"),
    Case("gf-mask-bool", "mask bool", {"mask": MASK > 0}, {5: Returns("detects"), 4: Raises()},
         Returns("detects, as the uint8 mask", same_as={"mask": MASK}), func="features"),
    Case("gf-mask-hw1", "mask (H, W, 1)", {"mask": MASK[:, :, None]}, Returns("detects"),
         Returns("detects, as the (H, W) mask", same_as={"mask": MASK}), func="features"),
]
CASES = FLOW_CASES + FEATURE_CASES


# -- running a case ----------------------------------------------------------------------------------

def _cv2_call(case: Case, kwargs: dict):
    if case.func == "flow":
        return cv2.calcOpticalFlowPyrLK(**kwargs)
    return cv2.goodFeaturesToTrack(**kwargs)


def _ours_call(case: Case, kwargs: dict):
    if case.func == "flow":
        return calcOpticalFlowDeep(**kwargs)
    return goodFeaturesToTrackDeep(**kwargs)


_SUBPROCESS = textwrap.dedent("""
    import pickle, sys
    import cv2
    func, kwargs = pickle.load(open(sys.argv[1], "rb"))
    print("ready", flush=True)
    getattr(cv2, func)(**kwargs)
    print("returned", flush=True)
""")


def _cv2_in_subprocess(case: Case, kwargs: dict, tmp_path: Path, timeout: float | None):
    """Run the OpenCV call in a fresh interpreter (for crashes and hangs)."""
    path = tmp_path / "call.pkl"
    func = "calcOpticalFlowPyrLK" if case.func == "flow" else "goodFeaturesToTrack"
    path.write_bytes(pickle.dumps((func, kwargs)))
    return subprocess.run([sys.executable, "-c", _SUBPROCESS, str(path)], capture_output=True, text=True,
                          timeout=timeout, check=False)


def _check_returns(case: Case, expect: Returns, out, call):
    kwargs = case.kwargs()
    if case.func == "features":
        if expect.none:
            assert out is None
            return
        assert out is not None and out.dtype == np.float32 and out.ndim == 3 and out.shape[1:] == (1, 2)
        assert expect.count is None or len(out) == expect.count
    else:
        if expect.none:
            assert out == (None, None, None)
            return
        pts, status, err = out
        n = kwargs["prevPts"].size // 2
        assert status.shape == (n, 1) and status.dtype == np.uint8
        assert err.shape == (n, 1) and err.dtype == np.float32
        assert pts.dtype == np.float32 and pts.size == 2 * n
        given = np.asarray(kwargs["prevPts"], np.float32).reshape(-1, 2)
        for row in expect.lost:
            assert status[row, 0] == 0, row
            if expect.as_given:
                np.testing.assert_array_equal(pts.reshape(-1, 2)[row], given[row])
    for other, same in ((expect.same_as, True), (expect.differs_from, False)):
        if other is None:
            continue
        ref = call({**(FLOW_BASE if case.func == "flow" else FEATURE_BASE), **other})
        a = out if case.func == "features" else out[0]
        b = ref if case.func == "features" else ref[0]
        if same:
            np.testing.assert_array_equal(a.reshape(-1, 2), b.reshape(-1, 2))
            if case.func == "flow":
                np.testing.assert_array_equal(out[1], ref[1])
                np.testing.assert_array_equal(out[2], ref[2])
        else:
            assert np.abs(a.reshape(-1, 2) - b.reshape(-1, 2)).max() > 1


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_cv2_does_what_the_table_says(case, tmp_path):
    expect = case.cv2_expectation()
    if expect is None:
        pytest.skip(f"no expectation recorded for OpenCV {CV_MAJOR}.x")
    kwargs = case.kwargs()
    if isinstance(expect, Crashes):
        run = _cv2_in_subprocess(case, kwargs, tmp_path, timeout=60)
        assert run.returncode == -signal.SIGSEGV, (run.returncode, run.stdout, run.stderr[-500:])
    elif isinstance(expect, Hangs):
        with pytest.raises(subprocess.TimeoutExpired):
            _cv2_in_subprocess(case, kwargs, tmp_path, timeout=8)
    elif isinstance(expect, Raises):
        with pytest.raises(cv2.error):
            _cv2_call(case, kwargs)
    else:
        _check_returns(case, expect, _cv2_call(case, kwargs), lambda kw: _cv2_call(case, kw))


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_cvdeeppt_does_what_the_table_says(case):
    kwargs = case.kwargs()
    before = {k: (v.copy(), v.flags.writeable) for k, v in kwargs.items() if isinstance(v, np.ndarray)}
    if isinstance(case.ours, Raises):
        with pytest.raises(InputError, match=case.ours.match) as info:
            _ours_call(case, kwargs)
        assert isinstance(info.value, TypeError) and isinstance(info.value, ValueError)
    else:
        out = _ours_call(case, kwargs)
        _check_returns(case, case.ours, out, lambda kw: _ours_call(case, kw))
        if case.func == "flow" and out[0] is kwargs["nextPts"]:
            del before["nextPts"]  # the output buffer, written as cv2 writes it
    for k, (copy, writeable) in before.items():  # nothing else given is modified
        assert kwargs[k].dtype == copy.dtype and kwargs[k].tobytes() == copy.tobytes(), k
        assert kwargs[k].flags.writeable == writeable, k


def markdown_tables() -> str:
    """The README's robustness tables, from the rows above."""
    out = []
    for title, cases in (("cv2.calcOpticalFlowPyrLK", FLOW_CASES), ("cv2.goodFeaturesToTrack", FEATURE_CASES)):
        ours = "cvdeeppt.calcOpticalFlowDeep" if title.endswith("PyrLK") else "cvdeeppt.goodFeaturesToTrackDeep"
        out.append(f"| input | `{title}` (OpenCV 5.1; 4.14 where it differs) | `{ours}` |")
        out.append("|---|---|---|")
        for c in cases:
            out.append(f"| {c.what} | {c.cv2_text()} | {c.ours.text} |")
        out.append("")
    return "\n".join(out).rstrip("\n") + "\n"


def test_readme_table_is_the_tested_one():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    assert markdown_tables() in readme, "README's robustness tables differ: python -m tests.test_robustness"


# -- tiny inputs -----------------------------------------------------------------------------------

@pytest.mark.parametrize("shape", [(1, 1), (2, 2), (1, 40), (40, 1), (16, 16)])
def test_tiny_images_track_and_detect_without_error(shape):
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, shape, dtype=np.uint8)
    pts = np.float32([[0, 0], [shape[1] - 1, shape[0] - 1], [shape[1] + 3, 0]]).reshape(-1, 1, 2)
    ref = cv2.calcOpticalFlowPyrLK(img, img, pts, None)
    out = calcOpticalFlowDeep(img, img, pts, None)
    for r, o in zip(ref, out):
        assert o.shape == r.shape and o.dtype == r.dtype
    status = out[1].ravel()
    assert status[2] == 0  # outside
    new = out[0].reshape(-1, 2)
    inside = (new[:, 0] >= 0) & (new[:, 0] <= shape[1] - 1) & (new[:, 1] >= 0) & (new[:, 1] <= shape[0] - 1)
    assert not (status.astype(bool) & ~inside).any()
    corners = goodFeaturesToTrackDeep(img, 10, 0.01, 1)
    if corners is not None:
        c = corners.reshape(-1, 2)
        assert corners.dtype == np.float32 and (c >= 0).all()
        assert (c[:, 0] < shape[1]).all() and (c[:, 1] < shape[0]).all()


def test_16x16_pair_tracks_a_known_shift_like_cv2():
    img = textured_image(48, 48, seed=7)[16:32, 16:32].copy()
    nxt = np.roll(img, 2, axis=1)
    pts = np.float32([[8, 8]])
    ref, ref_st, _ = cv2.calcOpticalFlowPyrLK(img, nxt, pts, None)
    out, st, _ = calcOpticalFlowDeep(img, nxt, pts, None)
    assert ref_st[0, 0] == 1 and np.abs(ref - [10, 8]).max() < 0.5
    assert st[0, 0] == 1 and np.abs(out - [10, 8]).max() < 0.5


@pytest.mark.parametrize("shape", [(2,), (1, 2), (1, 1, 2)], ids=["bare", "N2", "N12"])
def test_a_single_point(shape):
    many = calcOpticalFlowDeep(PREV, NEXT, PTS)
    one = PTS[1].reshape(shape).copy()
    if shape == (2,):
        with pytest.raises(InputError, match=r"prevPts: expected shape"):
            calcOpticalFlowDeep(PREV, NEXT, one)
        return
    pts, st, err = calcOpticalFlowDeep(PREV, NEXT, one)
    assert pts.shape == shape and st.shape == (1, 1) and err.shape == (1, 1)
    np.testing.assert_allclose(pts.reshape(2), many[0][1].reshape(2), atol=1e-3)  # batching does not matter
    assert st[0, 0] == many[1][1, 0] == 1


# -- threads, the cache, determinism -----------------------------------------------------------------

def _sequence(seed: int, n: int = 4) -> list[np.ndarray]:
    base = textured_image(H + 20, W + 20, seed=seed)
    return [base[10 + i:10 + i + H, 10 + 2 * i:10 + 2 * i + W].copy() for i in range(n)]


def test_two_threads_with_refilled_buffers_match_sequential_calls():
    """Two video loops at once on the shared model and feature cache, each reading its frames into one
    buffer refilled in place (as ``cap.read(frame)`` does): the results equal sequential calls on
    fresh arrays, so no call ever saw another image's features."""
    videos = [_sequence(21), _sequence(22)]
    pts = np.float32([[20, 20], [40, 30], [60, 45], [30, 50]]).reshape(-1, 1, 2)
    expected = [[calcOpticalFlowDeep(v[i].copy(), v[i + 1].copy(), pts) for i in range(len(v) - 1)] for v in videos]
    cvdeeppt.api.get_tracker().clear_cache()
    results: list[list] = [[], []]
    errors: list[BaseException] = []
    start = threading.Barrier(2)

    def loop(k: int) -> None:
        try:
            prev, frame = np.empty((H, W), np.uint8), np.empty((H, W), np.uint8)
            prev[...] = videos[k][0]
            start.wait()
            for _round in range(2):
                for i in range(1, len(videos[k])):
                    frame[...] = videos[k][i]  # the same buffer, new content
                    results[k].append(calcOpticalFlowDeep(prev, frame, pts))
                    prev[...] = frame
                prev[...] = videos[k][0]
        except BaseException as exc:  # noqa: BLE001 - reported below, in the main thread
            errors.append(exc)

    threads = [threading.Thread(target=loop, args=(k,)) for k in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    for k in (0, 1):
        assert len(results[k]) == 2 * len(expected[k])
        for got, want in zip(results[k], expected[k] * 2):
            for a, b in zip(got, want):
                np.testing.assert_array_equal(a, b)


def test_cache_entry_is_a_copy_and_keyed_by_content():
    tracker = cvdeeppt.api.get_tracker()
    buf = PREV.copy()
    first = tracker.pyramid(buf)
    buf[...] = NEXT  # refilled in place
    second = tracker.pyramid(buf)
    assert second is not first
    np.testing.assert_array_equal(first.levels[0], PREV)  # the cached entry kept the old content
    np.testing.assert_array_equal(second.levels[0], NEXT)
    assert tracker.pyramid(NEXT.copy()) is second  # same content, another buffer: the same entry


def test_same_call_twice_gives_identical_outputs_on_cpu():
    kwargs = {"winSize": (15, 15), "maxLevel": 2}
    a = calcOpticalFlowDeep(PREV, NEXT, PTS, None, **kwargs)
    b = calcOpticalFlowDeep(PREV, NEXT, PTS, None, **kwargs)  # features from the cache
    cvdeeppt.api.get_tracker().clear_cache()
    c = calcOpticalFlowDeep(PREV, NEXT, PTS, None, **kwargs)  # features computed again
    d = calcOpticalFlowDeep(PREV, NEXT, PTS, None, **kwargs, model=cvdeeppt.load_pretrained())  # another model
    for other in (b, c, d):
        for x, y in zip(a, other):
            np.testing.assert_array_equal(x, y)
    f1 = goodFeaturesToTrackDeep(PREV, 30, 0.01, 3)
    cvdeeppt.api.get_tracker().clear_cache()
    np.testing.assert_array_equal(f1, goodFeaturesToTrackDeep(PREV, 30, 0.01, 3))


def test_model_instances_do_not_pile_up_trackers():
    """A fresh model per call (``model=load_pretrained()`` in a loop) keeps at most four trackers."""
    for _ in range(6):
        calcOpticalFlowDeep(PREV, NEXT, PTS[:1], model=cvdeeppt.load_pretrained())
    assert sum(not isinstance(k[0], str) for k in cvdeeppt.api._trackers) <= 4


def test_point_tracker_runs_are_identical():
    frames = _sequence(23, 5)

    def run():
        tracker = cvdeeppt.PointTracker(max_points=40, min_points=20, min_distance=4)
        return [tracker.update(f) for f in frames]

    for x, y in zip(run(), run()):
        np.testing.assert_array_equal(x.ids, y.ids)
        np.testing.assert_array_equal(x.points, y.points)
        np.testing.assert_array_equal(x.scores, y.scores)


# -- other entry points: model, device, the tracker's parameters ---------------------------------------

@pytest.mark.parametrize("kwargs, match", [
    ({"model": "nope"},
     r"model: expected one of \['deeppt', 'deeppt_fast'\] or a DeepPT or DeepTracker instance, got 'nope'"),
    ({"model": 3},
     r"model: expected one of \['deeppt', 'deeppt_fast'\] or a DeepPT or DeepTracker instance, got int 3"),
    ({"device": "tpu0"}, r"device: expected None, 'auto', 'cpu' or 'cuda', got 'tpu0'"),
    ({"device": 0.5}, r"device: expected None, 'auto', 'cpu' or 'cuda', got float 0.5"),
    pytest.param({"device": "cuda"}, r"device: expected a device that is available here \(CUDA is not\)",
                 marks=pytest.mark.skipif("__import__('torch').cuda.is_available()", reason="CUDA is here")),
])
@pytest.mark.parametrize("entry", ["flow", "features", "class", "pipeline"])
def test_model_and_device_are_checked_at_every_entry(entry, kwargs, match):
    with pytest.raises(InputError, match=match):
        if entry == "flow":
            calcOpticalFlowDeep(PREV, NEXT, PTS, **kwargs)
        elif entry == "features":
            goodFeaturesToTrackDeep(PREV, 10, 0.01, 3, **kwargs)
        elif entry == "class":
            cvdeeppt.SparseDeepOpticalFlow.create(**kwargs)
        else:
            cvdeeppt.PointTracker(**kwargs)


@pytest.mark.parametrize("lk_params, match", [
    ({"winsize": (21, 21)}, r"lk_params: expected keys among \['winSize', .*\], got \['winsize'\]"),
    ({"winSize": (2, 2)}, r"winSize: expected both sides in \[3, 1024\]"),
    ({"maxLevel": -1}, r"maxLevel: expected an int in \[0, 2147483647\], got -1"),
    ({"criteria": (3, 10)}, r"criteria: expected a tuple"),
    ({"flags": cv2.OPTFLOW_USE_INITIAL_FLOW}, r"lk_params: expected flags without OPTFLOW_USE_INITIAL_FLOW"),
    ({"minEigThreshold": float("nan")}, r"minEigThreshold: expected a finite float, got nan"),
])
@pytest.mark.parametrize("method", ["deep", "klt"])
def test_point_tracker_checks_lk_params_when_made(method, lk_params, match):
    with pytest.raises(InputError, match=match):
        cvdeeppt.PointTracker(method=method, lk_params=lk_params)


def test_point_tracker_huge_max_level_reaches_opencv_capped():
    """maxLevel up to 2**31 - 1 is accepted; OpenCV's KLT (method="klt") gets at most 31 levels, which
    it can allocate (it raises std::bad_alloc for 2**30)."""
    tracker = cvdeeppt.PointTracker(max_points=20, min_points=10, method="klt", lk_params={"maxLevel": 2 ** 31 - 1})
    assert tracker.lk_params["maxLevel"] == 31
    tracker.update(PREV)
    assert len(tracker.update(NEXT)) > 0


@pytest.mark.parametrize("setter, value, match", [
    ("setWinSize", (2, 2), r"winSize: expected both sides in \[3, 1024\]"),
    ("setMaxLevel", -1, r"maxLevel: expected an int in \[0, 2147483647\]"),
    ("setTermCriteria", (3, 10), r"crit: expected a tuple \(type, maxCount, epsilon\)"),
    ("setTermCriteria", (3, 10, float("inf")), r"crit: expected a finite epsilon"),
    ("setFlags", -1, r"flags: expected an int in \[0, 2147483647\], got -1"),
    ("setMinEigThreshold", "1e-4", r"minEigThreshold: expected a float, got str '1e-4'"),
])
def test_class_form_setters_check_like_the_function(setter, value, match):
    flow = cvdeeppt.SparseDeepOpticalFlow.create()
    with pytest.raises(InputError, match=match):
        getattr(flow, setter)(value)


# -- weights: nothing unsafe is loaded -----------------------------------------------------------------

class _Payload:
    """Unpickling this would create ``path`` (what a malicious weights file would do, harmlessly)."""

    def __init__(self, path: str) -> None:
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_a_pickle_that_runs_code_is_refused_and_never_runs(tmp_path):
    import torch

    marker = tmp_path / "was-executed"
    evil = tmp_path / "evil.pt"
    good = torch.load(cvdeeppt.weights.weights_path("deeppt"), weights_only=True)
    torch.save({"config": good["config"], "state_dict": good["state_dict"], "extra": _Payload(str(marker))}, evil)
    with pytest.raises(cvdeeppt.WeightsError, match="not a Deep-PT weights file"):
        cvdeeppt.load_pretrained(path=evil)
    assert not marker.exists()


def test_a_config_asking_for_a_huge_network_is_refused_without_building_it(tmp_path):
    import torch

    good = torch.load(cvdeeppt.weights.weights_path("deeppt"), weights_only=True)
    path = tmp_path / "huge.pt"
    torch.save({"config": {"channels": 200_000, "out_channels": 64}, "state_dict": good["state_dict"]}, path)
    with pytest.raises(cvdeeppt.WeightsError, match="tensors do not match the config"):
        cvdeeppt.load_pretrained(path=path)  # built for real, this would ask for hundreds of GB
    wrong = dict(good["state_dict"])
    key = next(iter(wrong))
    wrong[key] = torch.zeros(3)
    torch.save({"config": good["config"], "state_dict": wrong}, path)
    with pytest.raises(cvdeeppt.WeightsError, match="tensors do not match"):
        cvdeeppt.load_pretrained(path=path)


# -- no network, from the first import on ----------------------------------------------------------

_NO_NETWORK = textwrap.dedent("""
    import socket, sys
    attempts = []

    def refuse(*args, **kwargs):
        attempts.append(repr(args)[:100])
        raise OSError("network access blocked by the test")

    class Blocked(socket.socket):
        def __init__(self, *args, **kwargs):
            refuse(*args)

    def audit(event, args):  # C-level socket use too (the monkeypatches only see Python calls)
        if event in ("socket.__new__", "socket.connect", "socket.getaddrinfo", "socket.gethostbyname"):
            refuse(event, *args[:2])

    socket.socket = Blocked
    socket.create_connection = refuse
    socket.getaddrinfo = refuse
    sys.addaudithook(audit)

    import numpy as np
    import cv2
    import cvdeeppt
    from cvdeeppt.weights import load_pretrained
    load_pretrained("deeppt")
    img = np.random.default_rng(0).integers(0, 256, (48, 64), dtype=np.uint8)
    img = cv2.GaussianBlur(img, (5, 5), 1.5)
    pts = cvdeeppt.goodFeaturesToTrackDeep(img, 20, 0.01, 3)
    nxt, status, err = cvdeeppt.calcOpticalFlowDeep(img, np.roll(img, 1, axis=1), pts, None)
    tracker = cvdeeppt.PointTracker(max_points=20, min_points=10)
    tracker.update(img)
    tracker.update(np.roll(img, 1, axis=1))
    with cvdeeppt.installed(replace=True):
        cv2.calcOpticalFlowPyrLK(img, img, pts, None)
    print("tracked", int(status.sum()), "of", len(pts))
    print("attempts", attempts)
    sys.exit(1 if attempts else 0)
""")


def test_no_network_from_import_to_tracking():
    run = subprocess.run([sys.executable, "-c", _NO_NETWORK], capture_output=True, text=True, cwd=ROOT, timeout=300,
                         check=False)
    assert run.returncode == 0, run.stdout + run.stderr[-2000:]
    assert "attempts []" in run.stdout and "tracked" in run.stdout


def test_the_socket_block_itself_works():
    """The block above is not vacuous: a connection attempt under it is seen and refused."""
    code = _NO_NETWORK.split("import numpy as np")[0] + textwrap.dedent("""
        try:
            socket.create_connection(("example.org", 80), timeout=1)
        except OSError:
            pass
        try:
            import _socket
            _socket.socket()
        except OSError:
            pass
        print("attempts", len(attempts))
    """)
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=False)
    assert "attempts 2" in run.stdout, run.stdout + run.stderr


if __name__ == "__main__":
    print(markdown_tables(), end="")
