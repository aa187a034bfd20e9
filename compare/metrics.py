"""Benchmark metrics: pure functions of arrays, each with its formula.

Notation: ``p`` predicted position ``(N, 2)``, ``g`` ground-truth position ``(N, 2)``,
``s`` status ``(N,)`` bool (True = the method says it tracked the point), ``[.]`` the indicator.
Errors of non-finite predictions are ``inf``: they count as misses at every threshold.
Shares are fractions in ``[0, 1]``; an empty input gives NaN.
"""
from __future__ import annotations

from typing import Dict, Iterable, Sequence

import numpy as np

__all__ = [
    "FLOW_THRESHOLDS",
    "TRACK_THRESHOLDS",
    "endpoint_error",
    "accuracy",
    "kept_share",
    "accuracy_kept",
    "median_error",
    "flow_summary",
    "apply_homography",
    "backprojection_error",
    "inlier_share",
    "mis_summary",
    "track_summary",
    "epipolar_error",
    "stereo_summary",
    "accuracy_curve",
]

#: Thresholds (px) of the flow-set accuracies ``acc1, acc2, acc3, acc5``.
FLOW_THRESHOLDS = (1, 2, 3, 5)
#: Thresholds (px) of the track accuracies ``track_acc1, track_acc2, track_acc4, track_acc8``.
TRACK_THRESHOLDS = (1, 2, 4, 8)


def endpoint_error(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """End-point error ``e_i = ||p_i - g_i||_2``.

    Parameters
    ----------
    pred, gt : numpy.ndarray
        ``(N, 2)`` positions (any float dtype).

    Returns
    -------
    numpy.ndarray
        ``(N,)`` float64; ``inf`` where ``pred`` is not finite.
    """
    pred = np.asarray(pred, np.float64).reshape(-1, 2)
    gt = np.asarray(gt, np.float64).reshape(-1, 2)
    if pred.shape != gt.shape:
        raise ValueError(f"pred {pred.shape} and gt {gt.shape} differ")
    with np.errstate(invalid="ignore", over="ignore"):
        e = np.sqrt(((pred - gt) ** 2).sum(-1))
    e[~np.isfinite(e)] = np.inf
    return e


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if x.size else float("nan")


def accuracy(err: np.ndarray, k: float) -> float:
    """Share of points within ``k`` px: ``acc_k = (1/N) sum_i [e_i <= k]`` over all points."""
    err = np.asarray(err, np.float64)
    return _mean(err <= k)


def kept_share(status: np.ndarray) -> float:
    """Share the method kept: ``kept = (1/N) sum_i [s_i]``."""
    return _mean(np.asarray(status, bool))


def accuracy_kept(err: np.ndarray, status: np.ndarray, k: float) -> float:
    """Accuracy of the kept points: ``sum_i [s_i][e_i <= k] / sum_i [s_i]`` (NaN when none kept)."""
    err, status = np.asarray(err, np.float64), np.asarray(status, bool)
    return _mean(err[status] <= k)


def median_error(err: np.ndarray) -> float:
    """Median end-point error over all points, ``median_i e_i`` (lost points included)."""
    err = np.asarray(err, np.float64)
    return float(np.median(err)) if err.size else float("nan")


def flow_summary(err: np.ndarray, status: np.ndarray, seconds: Sequence[float]) -> Dict[str, float]:
    """The flow-set metrics of one method on one subset.

    Parameters
    ----------
    err : numpy.ndarray
        ``(N,)`` end-point errors (px) of all sampled points.
    status : numpy.ndarray
        ``(N,)`` bool.
    seconds : sequence of float
        Wall time of each call.

    Returns
    -------
    dict
        ``acc1, acc2, acc3, acc5`` (:func:`accuracy`, all points, a lost point counts with the position
        returned), ``kept`` (:func:`kept_share`), ``acc1_kept``, ``acc3_kept`` (:func:`accuracy_kept` at 1 and 3 px),
        ``median_epe`` (:func:`median_error`), ``seconds`` (mean seconds per call), ``n_points`` (N).
    """
    out = {f"acc{k}": accuracy(err, k) for k in FLOW_THRESHOLDS}
    out["kept"] = kept_share(status)
    out["acc1_kept"] = accuracy_kept(err, status, 1)
    out["acc3_kept"] = accuracy_kept(err, status, 3)
    out["median_epe"] = median_error(err)
    out["seconds"] = _mean(np.asarray(list(seconds), np.float64))
    out["n_points"] = int(np.asarray(err).size)
    return out


def apply_homography(H: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Map points through a homography: ``(x', y') = (h1 . x~, h2 . x~) / (h3 . x~)``, ``x~ = (x, y, 1)``.

    Parameters
    ----------
    H : numpy.ndarray
        ``(3, 3)``.
    pts : numpy.ndarray
        ``(N, 2)`` (or ``(N, 1, 2)``) ``(x, y)``.

    Returns
    -------
    numpy.ndarray
        ``(N, 2)`` float64 (``inf``/NaN where the point maps to infinity).
    """
    p = np.asarray(pts, np.float64).reshape(-1, 2)
    q = np.concatenate([p, np.ones((len(p), 1))], 1) @ np.asarray(H, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:3]


def backprojection_error(H: np.ndarray, src: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """The paper's MIS error: tracked points mapped back through the ground truth,
    ``e_i = || H^-1(q_i) - p_i ||_2``.

    Parameters
    ----------
    H : numpy.ndarray
        ``(3, 3)`` ground truth mapping frame-i pixels to frame j.
    src : numpy.ndarray
        ``(N, 2)`` points ``p_i`` in frame i.
    tracked : numpy.ndarray
        ``(N, 2)`` tracked positions ``q_i`` in frame j.

    Returns
    -------
    numpy.ndarray
        ``(N,)`` float64 px in frame i; ``inf`` where not finite.
    """
    back = apply_homography(np.linalg.inv(np.asarray(H, np.float64)), tracked)
    return endpoint_error(back, src)


def inlier_share(err: np.ndarray, thr: float) -> float:
    """Inlier share ``(1/N) sum_i [e_i <= thr]`` (the same formula as :func:`accuracy`)."""
    return accuracy(err, thr)


def mis_summary(err: np.ndarray, status: np.ndarray, seconds: Sequence[float]) -> Dict[str, float]:
    """The MIS homography metrics of one method.

    Parameters
    ----------
    err : numpy.ndarray
        ``(N,)`` back-projection errors (:func:`backprojection_error`) of all sampled points.
    status : numpy.ndarray
        ``(N,)`` bool.
    seconds : sequence of float
        Wall time of each call.

    Returns
    -------
    dict
        ``backproj_mean``, ``backproj_std``: mean and (population) standard deviation of ``e_i`` over
        the kept points (``s_i`` True: the points the method reports as tracked, as in the paper);
        ``backproj_median``: median over all points; ``inlier3``, ``inlier5``: :func:`inlier_share` at
        3 and 5 px over all points (a lost point counts with the position returned); ``kept``;
        ``seconds`` (mean per call); ``n_points``.
    """
    err, status = np.asarray(err, np.float64), np.asarray(status, bool)
    kept = err[status]
    return {
        "backproj_mean": _mean(kept),
        "backproj_std": float(np.std(kept)) if kept.size else float("nan"),
        "backproj_median": median_error(err),
        "inlier3": inlier_share(err, 3),
        "inlier5": inlier_share(err, 5),
        "kept": kept_share(status),
        "seconds": _mean(np.asarray(list(seconds), np.float64)),
        "n_points": int(err.size),
    }


def track_summary(pred: np.ndarray, gt: np.ndarray, visible: np.ndarray, evaluated: np.ndarray,
                  alive: np.ndarray, seconds: Sequence[float]) -> Dict[str, float]:
    """Metrics of frame-to-frame tracking against annotated tracks.

    Parameters
    ----------
    pred, gt : numpy.ndarray
        ``(T, F, 2)`` predicted and annotated positions per track and frame.
    visible : numpy.ndarray
        ``(T, F)`` bool, annotation present and visible.
    evaluated : numpy.ndarray
        ``(T, F)`` bool, frames a prediction was made for (after the track's start frame).
    alive : numpy.ndarray
        ``(T,)`` bool, the track kept status 1 on every step to the last frame.
    seconds : sequence of float

    Returns
    -------
    dict
        ``track_acc{k}`` for k in :data:`TRACK_THRESHOLDS`: share of entries ``(t, f)`` with
        ``visible & evaluated`` whose error ``||pred - gt||`` is ``<= k``; ``survival``:
        ``(1/T) sum_t [alive_t]``; ``seconds`` (mean per call); ``n_tracks`` T; ``n_points`` (entries).
    """
    m = np.asarray(visible, bool) & np.asarray(evaluated, bool)
    err = endpoint_error(np.asarray(pred)[m], np.asarray(gt)[m])
    out = {f"track_acc{k}": accuracy(err, k) for k in TRACK_THRESHOLDS}
    out["survival"] = kept_share(alive)
    out["seconds"] = _mean(np.asarray(list(seconds), np.float64))
    out["n_tracks"] = int(np.asarray(alive).size)
    out["n_points"] = int(err.size)
    return out


def epipolar_error(src: np.ndarray, tracked: np.ndarray) -> np.ndarray:
    """The rectified-stereo error of a left point ``p_i`` tracked to ``q_i`` in the right image: its
    distance from the epipolar line, ``e_i = |q_iy - p_iy|``, where the disparity ``p_ix - q_ix`` is
    positive, ``inf`` elsewhere (a point at or right of where it was is wrong: nothing in front of a
    rectified pair has a disparity of 0 or less). A necessary condition only: a wrong match on the
    right row, left of the point, has ``e_i = 0``.

    Parameters
    ----------
    src, tracked : numpy.ndarray
        ``(N, 2)`` ``(x, y)``.

    Returns
    -------
    numpy.ndarray
        ``(N,)`` float64 px; ``inf`` where the disparity is not positive or ``tracked`` not finite.
    """
    p = np.asarray(src, np.float64).reshape(-1, 2)
    q = np.asarray(tracked, np.float64).reshape(-1, 2)
    if p.shape != q.shape:
        raise ValueError(f"src {p.shape} and tracked {q.shape} differ")
    with np.errstate(invalid="ignore"):
        e = np.abs(q[:, 1] - p[:, 1])
        e[~((p[:, 0] - q[:, 0]) > 0) | ~np.isfinite(e)] = np.inf
    return e


def stereo_summary(err: np.ndarray, status: np.ndarray, seconds: Sequence[float]) -> Dict[str, float]:
    """The rectified-stereo metrics of one method.

    Parameters
    ----------
    err : numpy.ndarray
        ``(N,)`` :func:`epipolar_error` of all sampled points.
    status : numpy.ndarray
        ``(N,)`` bool.
    seconds : sequence of float
        Wall time of each call.

    Returns
    -------
    dict
        ``epi1, epi2, epi3, epi5``: share of all points on the epipolar line within k px, at a positive
        disparity (:func:`accuracy` of ``err``; a lost point counts with the position returned);
        ``kept``; ``epi1_kept`` (:func:`accuracy_kept` at 1 px); ``disparity_positive``: share at a positive
        disparity; ``median_epi``: :func:`median_error` of ``err`` (``inf`` counted as such: ``inf``
        where at least half the points are not at a positive disparity, null in ``results.json``);
        ``seconds`` (mean per call); ``n_points``.
    """
    err, status = np.asarray(err, np.float64), np.asarray(status, bool)
    out = {f"epi{k}": accuracy(err, k) for k in FLOW_THRESHOLDS}
    out["kept"] = kept_share(status)
    out["epi1_kept"] = accuracy_kept(err, status, 1)
    out["disparity_positive"] = _mean(np.isfinite(err))
    out["median_epi"] = median_error(err)
    out["seconds"] = _mean(np.asarray(list(seconds), np.float64))
    out["n_points"] = int(err.size)
    return out


def accuracy_curve(err: np.ndarray, thresholds: Iterable[float]) -> np.ndarray:
    """``acc(k)`` for each threshold ``k`` (see :func:`accuracy`); returns ``(K,)`` float64."""
    err = np.asarray(err, np.float64)
    return np.array([accuracy(err, k) for k in thresholds], np.float64)
