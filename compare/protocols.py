"""Evaluation protocols: which points each method gets, and their ground truth.

- Flow sets (KITTI, Sintel, FlyingChairs) and homography sets (HPatches, MIS pairs): points at Harris
  corners and SIFT keypoints of image 1 (detected where ground truth exists: valid flow, or a
  homography image inside image 2), each moved by a seeded uniform offset of up to
  :data:`POINT_OFFSET` px per axis, kept where the ground truth at the moved point is valid, at
  most ``n`` per pair (a seeded random subset when there are more).
- Flow sets also report the points at a motion boundary (``jump>X``, :func:`flow_jump`).
- MIS tracks: the annotated tracks, started at their first visible frame and tracked frame to frame.
- Rectified stereo pairs (real data without tracks): points at Harris corners and SIFT keypoints of
  the left image, moved as above, tracked from the left image to the right one, and kept where their
  match can lie inside the right image (see :func:`stereo_margin`); a method's result is judged by the
  epipolar geometry alone (same row, positive disparity; :func:`~compare.metrics.epipolar_error`).

All methods see the same points and the same gray images.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import cv2
import numpy as np

from .datasets.base import FlowSample, HomographySample, Tracks
from .metrics import apply_homography
from .methods import to_gray

__all__ = ["MOTION_JUMP", "JUMP_RADIUS", "POINT_OFFSET", "STEREO_MIN_MATCHES",
           "PairRun", "TrackRun", "detect_candidates", "flow_gt_at",
           "flow_jump", "run_flow_pair", "run_homography_pair", "run_stereo_pair", "run_tracks", "pad_to",
           "stereo_margin"]

#: Largest offset (px, per axis) by which a detected point is moved before tracking (the paper's
#: "points near Harris corners and SIFT keypoints").
POINT_OFFSET = 2.0

#: A flow-set point is at a motion boundary (the ``jump>X`` subset) where the true flow of the valid
#: pixels within :data:`JUMP_RADIUS` px of it (larger coordinate: a 19 x 19 square, Deep-PT's receptive
#: field) spans more than this (px, larger coordinate of max - min).
MOTION_JUMP = 10.0
JUMP_RADIUS = 9

#: A rectified pair is evaluated where at least this many SIFT matches bound its disparities
#: (:func:`stereo_margin`).
STEREO_MIN_MATCHES = 20
_FAR = np.float32(1e30)  # stands for no value in the max / min filters of flow_jump

Method = Callable[[np.ndarray, np.ndarray, np.ndarray], Tuple[np.ndarray, np.ndarray, float]]


@dataclass
class PairRun:
    """What every method did on one pair.

    Attributes
    ----------
    p0 : numpy.ndarray
        ``(N, 2)`` float32 points in image 1.
    gt : numpy.ndarray
        ``(N, 2)`` float64 true positions in image 2.
    pred, status, seconds : dict
        Per method: ``(N, 2)`` float32 positions, ``(N,)`` bool, seconds of the call.
    failed : dict
        Per method that raised: the message.
    jump : numpy.ndarray or None
        ``(N,)`` float64 span of the true flow around each point (:func:`flow_jump`; flow sets only).
    """

    p0: np.ndarray
    gt: np.ndarray
    pred: Dict[str, np.ndarray] = field(default_factory=dict)
    status: Dict[str, np.ndarray] = field(default_factory=dict)
    seconds: Dict[str, float] = field(default_factory=dict)
    failed: Dict[str, str] = field(default_factory=dict)
    jump: Optional[np.ndarray] = None

    @property
    def motion(self) -> np.ndarray:
        """``(N,)`` float64 true displacement length ``||gt - p0||`` px."""
        return np.linalg.norm(self.gt - self.p0, axis=1)


def detect_candidates(gray: np.ndarray, n: int, mask: Optional[np.ndarray] = None) -> np.ndarray:
    """Harris corners (``cv2.goodFeaturesToTrack``, ``useHarrisDetector=True``) and SIFT keypoints.

    Parameters
    ----------
    gray : numpy.ndarray
        ``(H, W)`` uint8.
    n : int
        Each detector returns at most ``2 n`` points (the caller keeps at most ``n``).
    mask : numpy.ndarray, optional
        ``(H, W)`` bool: detect only there (where the ground truth exists, for flow sets the valid
        mask dilated by 3 px), so that sparse ground truth such as KITTI's (LiDAR points over a
        third of the image) still yields up to ``n`` points.

    Returns
    -------
    numpy.ndarray
        ``(M, 2)`` float32 ``(x, y)``, Harris first.
    """
    m = None if mask is None else np.asarray(mask, bool).astype(np.uint8)
    h = cv2.goodFeaturesToTrack(gray, maxCorners=2 * n, qualityLevel=0.001, minDistance=5, mask=m,
                                blockSize=3, useHarrisDetector=True, k=0.04)
    harris = np.zeros((0, 2), np.float32) if h is None else h.reshape(-1, 2)
    kps = cv2.SIFT_create(nfeatures=2 * n).detect(gray, m)
    sift = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    return np.concatenate([harris, sift]).astype(np.float32)


def _moved(cands: np.ndarray, shape, rng: np.random.Generator) -> np.ndarray:
    p = cands + rng.uniform(-POINT_OFFSET, POINT_OFFSET, cands.shape).astype(np.float32)
    h, w = shape[:2]
    ok = (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
    return p[ok]


def _choose(n: int, m: int, rng: np.random.Generator) -> np.ndarray:
    idx = np.arange(m) if m <= n else rng.choice(m, n, replace=False)
    return np.sort(idx)


def flow_gt_at(flow: np.ndarray, valid: np.ndarray, pts: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Ground-truth flow at sub-pixel points.

    Bilinear interpolation where the four surrounding pixels are valid and their flows agree within
    1 px (a smooth surface); otherwise the nearest pixel's flow when that pixel is valid (so a
    motion boundary or sparse KITTI ground truth is never blended); otherwise not available.

    Parameters
    ----------
    flow : numpy.ndarray
        ``(H, W, 2)`` float32.
    valid : numpy.ndarray
        ``(H, W)`` bool.
    pts : numpy.ndarray
        ``(N, 2)`` ``(x, y)`` inside ``[0, W-1] x [0, H-1]``.

    Returns
    -------
    uv : numpy.ndarray
        ``(N, 2)`` float64 flow (0 where not available).
    ok : numpy.ndarray
        ``(N,)`` bool.
    """
    h, w = valid.shape
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    x0 = np.clip(np.floor(p[:, 0]).astype(int), 0, w - 1)
    y0 = np.clip(np.floor(p[:, 1]).astype(int), 0, h - 1)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    fx, fy = (p[:, 0] - x0)[:, None], (p[:, 1] - y0)[:, None]
    f = flow.astype(np.float64)
    corners = [f[y0, x0], f[y0, x1], f[y1, x0], f[y1, x1]]
    v4 = valid[y0, x0] & valid[y0, x1] & valid[y1, x0] & valid[y1, x1]
    stack = np.stack(corners)
    spread = (stack.max(0) - stack.min(0)).max(-1)
    bil = (corners[0] * (1 - fx) * (1 - fy) + corners[1] * fx * (1 - fy)
           + corners[2] * (1 - fx) * fy + corners[3] * fx * fy)
    xn = np.clip(np.rint(p[:, 0]).astype(int), 0, w - 1)
    yn = np.clip(np.rint(p[:, 1]).astype(int), 0, h - 1)
    use_bil = v4 & (spread <= 1.0)
    near_ok = valid[yn, xn]
    uv = np.where(use_bil[:, None], bil, f[yn, xn])
    ok = (use_bil | near_ok) & np.isfinite(uv).all(-1)
    uv[~ok] = 0
    return uv, ok


def flow_jump(flow: np.ndarray, valid: np.ndarray, pts: np.ndarray, radius: int = JUMP_RADIUS) -> np.ndarray:
    """How much the true flow varies around each point: over the valid pixels within ``radius`` px
    (larger coordinate) of the point's nearest pixel, the larger coordinate of max - min (px).

    Parameters
    ----------
    flow : numpy.ndarray
        ``(H, W, 2)`` float32.
    valid : numpy.ndarray
        ``(H, W)`` bool.
    pts : numpy.ndarray
        ``(N, 2)`` ``(x, y)``.
    radius : int

    Returns
    -------
    numpy.ndarray
        ``(N,)`` float64, 0 where no pixel around the point is valid.
    """
    h, w = valid.shape
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    valid = np.asarray(valid, bool)
    span = np.zeros((h, w), np.float32)
    for c in range(2):
        f = flow[..., c]  # (invalid pixels, NaN or not, are replaced before the filters see them)
        hi = cv2.dilate(np.where(valid, f, -_FAR).astype(np.float32), k)
        lo = cv2.erode(np.where(valid, f, _FAR).astype(np.float32), k)
        span = np.maximum(span, hi - lo)
    span[cv2.dilate(valid.astype(np.uint8), k) == 0] = 0  # nothing valid around
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    x = np.clip(np.rint(p[:, 0]).astype(int), 0, w - 1)
    y = np.clip(np.rint(p[:, 1]).astype(int), 0, h - 1)
    return span[y, x].astype(np.float64)


def pad_to(img: np.ndarray, shape) -> np.ndarray:
    """Crop or zero-pad ``img`` at the bottom/right to ``shape[:2]`` (pixel coordinates unchanged)."""
    h, w = shape[:2]
    out = np.zeros((h, w) + img.shape[2:], img.dtype)
    hh, ww = min(h, img.shape[0]), min(w, img.shape[1])
    out[:hh, :ww] = img[:hh, :ww]
    return out


def _run_methods(run: PairRun, g1: np.ndarray, g2: np.ndarray, methods: Dict[str, Method]) -> PairRun:
    if len(run.p0) == 0:  # nothing to track (the caller skips the pair): cv2's trackers reject empty input
        return run
    pts = run.p0.reshape(-1, 1, 2).astype(np.float32)
    for name, fn in methods.items():
        try:
            p, s, t = fn(g1, g2, pts)
        except Exception as e:  # a broken method must not end the run
            run.failed[name] = f"{type(e).__name__}: {e}"
            continue
        run.pred[name] = np.asarray(p, np.float32).reshape(-1, 2)
        run.status[name] = np.asarray(s, bool).reshape(-1)
        run.seconds[name] = float(t)
    return run


def run_flow_pair(sample: FlowSample, methods: Dict[str, Method], n: int,
                  rng: np.random.Generator) -> PairRun:
    """Flow-set protocol on one pair (see the module docstring); returns a :class:`PairRun`."""
    g1, g2 = to_gray(sample.image1), to_gray(sample.image2)
    support = cv2.dilate(sample.valid.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0  # KITTI's is sparse
    cand = _moved(detect_candidates(g1, n, support), g1.shape, rng)
    uv, ok = flow_gt_at(sample.flow, sample.valid, cand)
    cand, uv = cand[ok], uv[ok]
    idx = _choose(n, len(cand), rng)
    p0 = cand[idx]
    run = PairRun(p0, p0.astype(np.float64) + uv[idx], jump=flow_jump(sample.flow, sample.valid, p0))
    return _run_methods(run, g1, g2, methods)


def stereo_margin(left: np.ndarray, right: np.ndarray) -> Optional[float]:
    """The largest disparity of a rectified pair, as the protocol bounds it: the 99th percentile of the
    disparities ``x_left - x_right > 0`` of SIFT matches (Lowe's ratio 0.75) within 2 px of their row;
    None with fewer than :data:`STEREO_MIN_MATCHES` such matches (the pair is then not evaluated). A left
    point nearer than this to the left border may have its match beyond the right image's border, so
    the protocol draws none there (the margin comes from SIFT, which is none of the compared methods).

    Parameters
    ----------
    left, right : numpy.ndarray
        ``(H, W)`` uint8 gray.

    Returns
    -------
    float or None
        px, more than 0.
    """
    sift = cv2.SIFT_create(nfeatures=4000)
    k1, d1 = sift.detectAndCompute(left, None)
    k2, d2 = sift.detectAndCompute(right, None)
    if d1 is None or d2 is None or len(k1) < 2 or len(k2) < 2:
        return None
    matches = [m for m in cv2.BFMatcher(cv2.NORM_L2).knnMatch(d1, d2, k=2)
               if len(m) == 2 and m[0].distance < 0.75 * m[1].distance]
    p1 = np.array([k1[m[0].queryIdx].pt for m in matches], np.float64).reshape(-1, 2)
    p2 = np.array([k2[m[0].trainIdx].pt for m in matches], np.float64).reshape(-1, 2)
    d = p1[:, 0] - p2[:, 0]
    d = d[(np.abs(p2[:, 1] - p1[:, 1]) <= 2.0) & (d > 0)]
    return float(np.percentile(d, 99)) if len(d) >= STEREO_MIN_MATCHES else None


def run_stereo_pair(left: np.ndarray, right: np.ndarray, methods: Dict[str, Method], n: int,
                    rng: np.random.Generator, margin: float) -> PairRun:
    """Rectified-stereo protocol on one pair (see the module docstring): points of the left image
    (:func:`detect_candidates`, moved by up to :data:`POINT_OFFSET` px) at least ``margin`` px (its
    :func:`stereo_margin`) from its left border, tracked into the right image; returns a
    :class:`PairRun` whose ``gt`` is the points themselves (the truth is unknown: only its row, the
    point's own, and that it lies to the left; see :func:`~compare.metrics.epipolar_error`)."""
    g1, g2 = to_gray(left), to_gray(right)
    support = np.zeros(g1.shape, bool)
    support[:, min(g1.shape[1], int(np.ceil(margin + POINT_OFFSET))):] = True
    cand = _moved(detect_candidates(g1, n, support), g1.shape, rng)
    cand = cand[cand[:, 0] >= margin]
    p0 = cand[_choose(n, len(cand), rng)]
    return _run_methods(PairRun(p0, p0.astype(np.float64)), g1, g2, methods)


def run_homography_pair(sample: HomographySample, methods: Dict[str, Method], n: int,
                        rng: np.random.Generator) -> PairRun:
    """Homography protocol on one pair: points on image 1, truth ``H p``, kept where that lies
    inside image 2. Where the two differ in size, both are padded at the bottom and right to the
    larger height and width by repeating their last row and column (coordinates unchanged; no points
    or truths lie there, and a zero band would put a false edge into the pyramids' windows)."""
    g1, g2 = to_gray(sample.image1), to_gray(sample.image2)
    h2, w2 = g2.shape
    seen = cv2.warpPerspective(np.ones((h2, w2), np.uint8), sample.homography, g1.shape[::-1],
                               flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP) > 0  # H p inside image 2
    cand = _moved(detect_candidates(g1, n, seen), g1.shape, rng)
    gt = apply_homography(sample.homography, cand)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(gt).all(-1) & (gt[:, 0] >= 0) & (gt[:, 0] <= w2 - 1) & (gt[:, 1] >= 0) & (gt[:, 1] <= h2 - 1)
    idx = _choose(n, int(ok.sum()), rng)
    p0, gt = cand[ok][idx], gt[ok][idx]
    if g2.shape != g1.shape:  # (image 2 cut to image 1's size dropped the truth of points beyond it)
        hh, ww = max(g1.shape[0], h2), max(g1.shape[1], w2)
        g1, g2 = (cv2.copyMakeBorder(g, 0, hh - g.shape[0], 0, ww - g.shape[1], cv2.BORDER_REPLICATE) for g in (g1, g2))
    return _run_methods(PairRun(p0, gt), g1, g2, methods)


@dataclass
class TrackRun:
    """Frame-to-frame tracking of annotated tracks by every method.

    Attributes
    ----------
    gt : numpy.ndarray
        ``(T, F, 2)`` annotated positions; ``visible`` ``(T, F)`` bool; ``start`` ``(T,)`` int first
        visible frame; ``evaluated`` ``(T, F)`` bool frames after ``start``.
    pred : dict
        Per method ``(T, F, 2)`` float32 positions (the start frame holds the annotation).
    alive : dict
        Per method ``(T,)`` bool: status 1 on every step.
    seconds : dict
        Per method, list of seconds per call (one call per frame step).
    failed : dict
        Per method that raised: the message.
    """

    gt: np.ndarray
    visible: np.ndarray
    start: np.ndarray
    evaluated: np.ndarray
    pred: Dict[str, np.ndarray] = field(default_factory=dict)
    alive: Dict[str, np.ndarray] = field(default_factory=dict)
    seconds: Dict[str, List[float]] = field(default_factory=dict)
    failed: Dict[str, str] = field(default_factory=dict)


def run_tracks(frames: List[np.ndarray], tracks: Tracks, methods: Dict[str, Method], n: int,
               rng: np.random.Generator) -> Optional[TrackRun]:
    """Track at most ``n`` annotated tracks frame to frame from their first visible frame.

    Each method is chained on its own output (its position at frame f is its input for frame f+1),
    as a tracker runs; a point it marks lost keeps being tracked (so accuracy counts the position
    returned) but the track no longer counts as surviving. Returns None when no track has a
    visible start with a later frame.
    """
    F = min(len(frames), tracks.positions.shape[1])
    vis = tracks.visible[:, :F]
    has = vis.any(1)
    start = np.where(has, vis.argmax(1), F)
    usable = np.flatnonzero(start < F - 1)
    if usable.size == 0:
        return None
    sel = usable[_choose(n, usable.size, rng)]
    gt, vis, start = tracks.positions[sel, :F].astype(np.float64), vis[sel], start[sel]
    evaluated = np.arange(F)[None, :] > start[:, None]
    run = TrackRun(gt, vis, start, evaluated)
    grays = [to_gray(f) for f in frames[:F]]
    for name, fn in methods.items():
        pred = np.full(gt.shape, np.nan, np.float32)
        alive = np.ones(len(sel), bool)
        secs = []
        try:
            for f in range(F - 1):
                starting = start == f
                pred[starting, f] = gt[starting, f]
                act = np.flatnonzero(start <= f)
                pts = pred[act, f].reshape(-1, 1, 2).astype(np.float32)
                p, s, t = fn(grays[f], grays[f + 1], pts)
                pred[act, f + 1] = np.asarray(p, np.float32).reshape(-1, 2)
                alive[act] &= np.asarray(s, bool).reshape(-1)
                secs.append(float(t))
        except Exception as e:  # a broken method must not end the run
            run.failed[name] = f"{type(e).__name__}: {e}"
            continue
        run.pred[name], run.alive[name], run.seconds[name] = pred, alive, secs
    return run
