"""The paper's tracking loop as one object: detect, track frame to frame, drop lost points, detect again.

:class:`PointTracker` is what lk_track.py writes by hand, with Deep-PT (or OpenCV's KLT, for
comparison) inside. Each frame goes through :meth:`PointTracker.update`:

1. the live points are tracked from the previous frame (Deep-PT reuses the previous frame's feature
   pyramid: the tower runs once per new frame, see :class:`~cvdeeppt.tracker.DeepTracker`);
2. optionally they are tracked back and kept only where they return within ``fb_threshold`` px;
3. points with status 0 (for Deep-PT: outside the image, peak on the search-window border, a
   tracking score under the threshold, or failing the tracker's own forward-backward check), or
   leaving the image, are reported once in
   :attr:`PointTracker.lost` and removed;
4. when fewer than ``min_points`` are alive, new points are detected (``goodFeaturesToTrackDeep``,
   or ``cv2.goodFeaturesToTrack`` for ``detector="cv2"``) at least ``min_distance`` px away from the
   live ones, up to ``max_points`` in all.

Coordinates are (x, y) pixels, (0, 0) the centre of the top-left pixel, as in OpenCV.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from . import api
from .api import InputError, _describe, _gray
from .plugin import opencv_function

__all__ = ["PointTracker", "Tracks"]

_METHODS = ("deep", "klt")
_DETECTORS = ("deep", "cv2")


@dataclass(frozen=True, eq=False)
class Tracks:
    """``N`` tracks at one frame, as parallel arrays (row ``i`` of each is track ``ids[i]``).

    Attributes
    ----------
    ids : ndarray
        ``(N,)`` int64, stable track ids, increasing in order of detection (never reused).
    points : ndarray
        ``(N, 2)`` float32, (x, y) pixels. For lost tracks: the last position that was tracked
        correctly (the failed step's estimate is not kept).
    ages : ndarray
        ``(N,)`` int32, frames tracked since the detection (0 on the frame of detection).
    scores : ndarray
        ``(N,)`` float32 in [0, 1]: the last tracking score (1.0 on the frame of detection); for
        lost tracks, the score of the step that lost them (0 when the tracker could not track at all).
        Deep-PT: the score head's output (``1 - err`` of ``calcOpticalFlowDeep``); KLT:
        ``1 - err / 255``, err being OpenCV's mean absolute patch difference.
    """

    ids: np.ndarray
    points: np.ndarray
    ages: np.ndarray
    scores: np.ndarray

    def __len__(self) -> int:
        return len(self.ids)

    def cv2_points(self) -> np.ndarray:
        """The points as OpenCV wants them: ``(N, 1, 2)`` float32."""
        return self.points.reshape(-1, 1, 2)

    @staticmethod
    def empty() -> Tracks:
        return Tracks(np.zeros(0, np.int64), np.zeros((0, 2), np.float32), np.zeros(0, np.int32),
                      np.zeros(0, np.float32))


class PointTracker:
    """A re-initialising sparse point tracker for video (the paper's pipeline).

    Parameters
    ----------
    max_points : int
        At most this many live points; a detection adds up to ``max_points - live``.
    min_points : int or None
        Detect again when fewer than this many are alive (the paper's epsilon). ``0 <= min_points
        <= max_points``; the first frame is always detected. ``None`` (the default): 200, or
        ``max_points`` where that is fewer.
    min_distance : float
        New points keep at least this distance (px) from each other and from the live points.
    quality_level : float
        In (0, 1]: the detector's threshold relative to the image's best response.
    fb_check : bool
        Also track each point back to the previous frame and drop it when it does not return within
        ``fb_threshold`` px (lk_track's ``d < 1`` check). Doubles the matching cost; with Deep-PT it
        does not run the network again (both frames' features are cached), and it repeats the check
        that Deep-PT's status already includes (``DeepTracker`` option ``fb_check``), so it is only
        worth it with another threshold or with KLT.
    fb_threshold : float
        Finite, > 0: a point is kept where its forward-backward distance (max over x and y, px) is
        under it, as lk_track's ``d < 1``.
    history : int or None
        Entries kept per track in :attr:`histories` (the last ``history``); ``None`` keeps all.
    method : "deep" or "klt"
        ``"deep"``: :func:`~cvdeeppt.calcOpticalFlowDeep`; ``"klt"``: OpenCV's
        ``cv2.calcOpticalFlowPyrLK`` (always OpenCV's, even when the plug-in replaced it).
    lk_params : dict, optional
        Keyword arguments for the flow function (``winSize``, ``maxLevel``, ``criteria``, ``flags``,
        ``minEigThreshold``), as lk_track's ``lk_params``, checked here as the function checks them
        (``flags`` without ``OPTFLOW_USE_INITIAL_FLOW`` or ``OPTFLOW_LK_GET_MIN_EIGENVALS``, which would turn
        the scores into eigenvalues). Default: the functions' own defaults.
    detector : None, "deep" or "cv2"
        Which detector re-initialises: ``goodFeaturesToTrackDeep`` or OpenCV's
        ``cv2.goodFeaturesToTrack``. ``None``: ``"deep"`` for ``method="deep"``, ``"cv2"`` for
        ``method="klt"``.
    block_size : int
        ``blockSize`` of ``cv2.goodFeaturesToTrack`` (lk_track's 7); unused by the deep detector.
    model : str, DeepPT or DeepTracker
        Packaged weights for Deep-PT (``"deeppt"`` or the lighter ``"deeppt_fast"``), a model instance,
        or a :class:`~cvdeeppt.DeepTracker` with its own options (as for
        :func:`~cvdeeppt.calcOpticalFlowDeep`).
    device : None, "cpu", "cuda" or "auto"
        Where the network runs (None with a ``DeepTracker``).

    Examples
    --------
    >>> import cvdeeppt
    >>> tracker = cvdeeppt.PointTracker(max_points=500, min_points=200)
    >>> for frame in frames:  # doctest: +SKIP
    ...     tracks = tracker.update(frame)  # tracks.ids, .points (N, 2), .ages, .scores
    ...     gone = tracker.lost             # the tracks lost in this frame, reported once
    ...     paths = tracker.paths(10)       # recent (n, 2) paths, for drawing
    """

    def __init__(self, max_points: int = 500, min_points: int | None = None, min_distance: float = 7,
                 quality_level: float = 0.01, fb_check: bool = False, fb_threshold: float = 1.0,
                 history: int | None = None, method: str = "deep", lk_params: dict | None = None,
                 detector: str | None = None, block_size: int = 7, model="deeppt", device=None) -> None:
        self.max_points = api._int("max_points", max_points, 1, api._INT_MAX)
        self.min_points = (min(200, self.max_points) if min_points is None
                           else api._int("min_points", min_points, 0, self.max_points))
        self.min_distance = _float("min_distance", min_distance, 0.0)
        self.quality_level = _float("quality_level", quality_level, 0.0)
        if not 0 < self.quality_level <= 1:
            raise InputError(f"quality_level: expected a float in (0, 1], got {self.quality_level}")
        if not isinstance(fb_check, (bool, np.bool_)):
            raise InputError(f"fb_check: expected a bool, got {_describe(fb_check)}")
        self.fb_check = bool(fb_check)
        self.fb_threshold = _float("fb_threshold", fb_threshold, 0.0)
        if self.fb_threshold == 0:  # (kept where d < fb_threshold, as lk_track's d < 1: 0 would drop every point)
            raise InputError("fb_threshold: expected a finite float > 0 (points are kept where they return within "
                             "less than it), got 0.0")
        self.history = None if history is None else api._int("history", history, 0)
        if not isinstance(method, str) or method not in _METHODS:
            raise InputError(f"method: expected one of {_METHODS}, got {_describe(method)}")
        self.method = method
        if detector is None:
            detector = "deep" if method == "deep" else "cv2"
        if not isinstance(detector, str) or detector not in _DETECTORS:
            raise InputError(f"detector: expected None or one of {_DETECTORS}, got {_describe(detector)}")
        self.detector = detector
        if lk_params is not None and not isinstance(lk_params, dict):
            raise InputError(f"lk_params: expected a dict of calcOpticalFlowPyrLK keywords, got {_describe(lk_params)}")
        self.lk_params = _lk_params(lk_params or {})
        self.block_size = api._int("block_size", block_size, 1, api._INT_MAX)
        api._check_model_device(model, device)
        self.model = model
        self.device = device
        self.reset()

    # -- state -------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every track and the previous frame (track ids keep increasing): the next frame starts
        afresh, and may have another size. The tracks alive now are not reported in :attr:`lost`; read
        :attr:`histories` first to keep them."""
        self._prev: np.ndarray | None = None
        self._ids = np.zeros(0, np.int64)
        self._pts = np.zeros((0, 2), np.float32)
        self._ages = np.zeros(0, np.int32)
        self._scores = np.zeros(0, np.float32)
        self._hist: dict[int, deque] = {}
        self._next_id = getattr(self, "_next_id", 0)
        self._frame_index = -1
        self.lost = Tracks.empty()
        self.lost_histories: dict[int, list] = {}

    @property
    def frame_index(self) -> int:
        """Index of the last frame given to :meth:`update` (0 for the first; -1 before any)."""
        return self._frame_index

    @property
    def tracks(self) -> Tracks:
        """The live tracks after the last :meth:`update` (what it returned)."""
        return Tracks(self._ids.copy(), self._pts.copy(), self._ages.copy(), self._scores.copy())

    @property
    def histories(self) -> dict[int, list[tuple[int, float, float, float]]]:
        """Live tracks' histories: ``{track id: [(frame_index, x, y, score), ...]}``, oldest first
        (at most ``history`` entries each). Lost tracks' histories move to :attr:`lost_histories`
        for one update."""
        return {int(i): list(self._hist[int(i)]) for i in self._ids}

    def paths(self, length: int | None = None) -> list[np.ndarray]:
        """Each live track's recent path for drawing: ``(n_i, 2)`` float32 (x, y), oldest first,
        at most ``length`` (an int >= 1) positions (all that are kept when ``None``); in the order of
        :attr:`tracks`."""
        if length is not None:
            length = api._int("length", length, 1)
        out = []
        for i in self._ids:
            h = self._hist[int(i)]
            entries = list(h)[-length:] if length else list(h)
            out.append(np.array([(e[1], e[2]) for e in entries], np.float32).reshape(-1, 2))
        return out

    # -- the loop --------------------------------------------------------------------------------
    def update(self, frame) -> Tracks:
        """Track the live points into ``frame``, drop the lost ones, detect new ones when needed.

        Parameters
        ----------
        frame : ndarray
            ``(H, W)`` grey or ``(H, W, 3)`` BGR uint8; every frame the same size. Not modified.

        Returns
        -------
        Tracks
            The live tracks in ``frame`` (also :attr:`tracks`). The tracks lost in this step are in
            :attr:`lost` (and their histories in :attr:`lost_histories`) until the next update.

        Raises
        ------
        InputError
            When ``frame`` is not a uint8 image, or its size differs from the previous frames'.
        """
        gray = _gray("frame", frame)
        if np.shares_memory(gray, frame):  # keep our own copy: callers reuse their frame buffers
            gray = gray.copy()
        if self._prev is not None and gray.shape != self._prev.shape:
            raise InputError(f"frame: expected the size of the previous frames {self._prev.shape} (reset() "
                             f"first to start afresh at another size), got {_describe(frame)}")
        self._frame_index += 1
        self.lost = Tracks.empty()
        self.lost_histories = {}
        if self._prev is not None and len(self._ids):
            self._track(self._prev, gray)
        if len(self._ids) < max(self.min_points, 1):
            self._detect(gray)
        self._prev = gray
        return self.tracks

    def _flow(self, prev: np.ndarray, nxt: np.ndarray, pts: np.ndarray):
        """``(N, 2)`` -> new ``(N, 2)`` float32, found ``(N,)`` bool, score ``(N,)`` float32."""
        p = np.ascontiguousarray(pts, np.float32).reshape(-1, 1, 2)
        if self.method == "deep":
            new, st, err = api.calcOpticalFlowDeep(prev, nxt, p, None, **self.lk_params, model=self.model,
                                                   device=self.device)
            score = 1.0 - err.ravel()
        else:
            new, st, err = opencv_function("calcOpticalFlowPyrLK")(prev, nxt, p, None, **self.lk_params)
            score = np.clip(1.0 - err.ravel() / 255.0, 0.0, 1.0)
        new = new.reshape(-1, 2)
        found = st.ravel() > 0
        h, w = prev.shape
        found &= np.isfinite(new).all(1)
        found &= (new[:, 0] >= 0) & (new[:, 0] <= w - 1) & (new[:, 1] >= 0) & (new[:, 1] <= h - 1)
        score = np.where(found | (score > 0), score, 0.0).astype(np.float32)
        return new.astype(np.float32), found, score

    def _track(self, prev: np.ndarray, gray: np.ndarray) -> None:
        new, good, score = self._flow(prev, gray, self._pts)
        if self.fb_check and good.any():
            back, back_ok, _ = self._flow(gray, prev, new)
            d = np.abs(back - self._pts).max(1)
            good &= back_ok & (d < self.fb_threshold)
        if (~good).any():
            gone = ~good
            self.lost = Tracks(self._ids[gone], self._pts[gone], self._ages[gone], score[gone])
            for i in self.lost.ids:
                self.lost_histories[int(i)] = list(self._hist.pop(int(i)))
        self._ids, self._pts = self._ids[good], new[good]
        self._ages, self._scores = self._ages[good] + 1, score[good]
        for i, (x, y), s in zip(self._ids, self._pts, self._scores):
            self._hist[int(i)].append((self._frame_index, float(x), float(y), float(s)))

    def _detect(self, gray: np.ndarray) -> None:
        want = self.max_points - len(self._ids)
        if want <= 0:
            return
        mask = np.full(gray.shape, 255, np.uint8)
        # beyond the image's diagonal every distance is the same (one point per image, a circle over all of
        # it), and cv2 cannot take more: a radius past C int and cv2.goodFeaturesToTrack's grid crash on it
        reach = min(self.min_distance, float(np.ceil(np.hypot(*gray.shape[:2]))) + 1.0)
        radius = int(np.ceil(reach))
        if radius > 0:
            for x, y in np.rint(self._pts).astype(int):
                cv2.circle(mask, (int(x), int(y)), radius, 0, -1)
        if self.detector == "deep":
            found = api.goodFeaturesToTrackDeep(gray, want, self.quality_level, self.min_distance, mask=mask,
                                                model=self.model, device=self.device)
        else:
            found = opencv_function("goodFeaturesToTrack")(gray, want, self.quality_level, reach,
                                                          mask=mask, blockSize=self.block_size)
        if found is None:
            return
        new = found.reshape(-1, 2).astype(np.float32)
        if len(self._pts) and self.min_distance > 0:  # the mask is a rasterised circle: make it exact
            d2 = ((new[:, None, :] - self._pts[None, :, :]) ** 2).sum(-1).min(1)
            new = new[d2 >= self.min_distance ** 2]
        n = len(new)
        if n == 0:
            return
        ids = np.arange(self._next_id, self._next_id + n, dtype=np.int64)
        self._next_id += n
        self._ids = np.concatenate([self._ids, ids])
        self._pts = np.concatenate([self._pts, new])
        self._ages = np.concatenate([self._ages, np.zeros(n, np.int32)])
        self._scores = np.concatenate([self._scores, np.ones(n, np.float32)])
        for i, (x, y) in zip(ids, new):
            h = deque(maxlen=self.history)
            h.append((self._frame_index, float(x), float(y), 1.0))
            self._hist[int(i)] = h


_LK_KEYS = ("winSize", "maxLevel", "criteria", "flags", "minEigThreshold")


def _lk_params(params: dict) -> dict:
    """Check ``lk_params`` once, when the tracker is made (not at the second frame): the known keys,
    each value as :func:`~cvdeeppt.calcOpticalFlowDeep` checks it; no ``OPTFLOW_USE_INITIAL_FLOW``
    (the tracker has no guesses to give) or ``OPTFLOW_LK_GET_MIN_EIGENVALS`` (the scores come from err).
    Returns the checked values, ``maxLevel`` capped at 31 (the same pyramid; OpenCV's KLT fails to
    allocate larger ones)."""
    unknown = sorted(str(k) for k in params if k not in _LK_KEYS)
    if unknown:
        raise InputError(f"lk_params: expected keys among {list(_LK_KEYS)}, got {unknown}")
    out = {}
    if "winSize" in params:
        out["winSize"] = api._win_size(params["winSize"])
    if "maxLevel" in params:
        out["maxLevel"] = min(api._int("maxLevel", params["maxLevel"], 0, api._MAX_LEVEL_LIMIT), api._LEVELS_CAP)
    if "criteria" in params:
        out["criteria"] = api._criteria(params["criteria"])
    if "flags" in params:
        out["flags"] = api._int("flags", params["flags"], 0, api._INT_MAX)
        if out["flags"] & cv2.OPTFLOW_USE_INITIAL_FLOW:
            raise InputError(f"lk_params: expected flags without OPTFLOW_USE_INITIAL_FLOW (PointTracker has no "
                             f"initial guesses), got {out['flags']}")
        if out["flags"] & cv2.OPTFLOW_LK_GET_MIN_EIGENVALS:
            raise InputError(f"lk_params: expected flags without OPTFLOW_LK_GET_MIN_EIGENVALS (the tracks' scores "
                             f"come from err, which that flag turns into a minimum eigenvalue), got {out['flags']}")
    if "minEigThreshold" in params:
        out["minEigThreshold"] = api._min_eig(params["minEigThreshold"])
    return out


def _float(name: str, value, low: float) -> float:
    out = api._real(name, value)
    if not np.isfinite(out) or out < low:
        raise InputError(f"{name}: expected a finite float >= {low}, got {out}")
    return out
