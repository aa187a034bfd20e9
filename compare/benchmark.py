"""Run the methods over datasets and collect the metrics (the engine behind ``python -m compare``)."""
from __future__ import annotations

import logging
import zlib
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence

import numpy as np
from tqdm import tqdm

from .datasets.base import Dataset, HomographySample
from .datasets.io import DatasetError
from .methods import METHOD_NAMES, MethodUnavailable, get_method, to_gray
from .metrics import (backprojection_error, endpoint_error, epipolar_error, flow_summary, mis_summary, stereo_summary,
                      track_summary)
from .protocols import (MOTION_JUMP, STEREO_MIN_MATCHES, run_flow_pair, run_homography_pair, run_stereo_pair,
                        run_tracks, stereo_margin)

__all__ = ["DatasetResult", "Qualitative", "load_methods", "evaluate", "pair_rng"]

_log = logging.getLogger("compare")


@dataclass
class Qualitative:
    """One pair kept for the qualitative figure: ``image`` ``(H, W)`` uint8 gray image 1, ``p0``
    ``(N, 2)`` points, ``gt`` ``(N, 2)`` true positions, ``pred`` per method ``(N, 2)``; ``errors`` per
    method ``(N,)`` px where the error is not the distance to ``gt`` (stereo pairs: the epipolar error),
    with ``what`` naming it."""

    name: str
    image: np.ndarray
    p0: np.ndarray
    gt: np.ndarray
    pred: Dict[str, np.ndarray]
    errors: Optional[Dict[str, np.ndarray]] = None
    what: str = "of the truth"


@dataclass
class DatasetResult:
    """Metrics of every method on one dataset.

    Attributes
    ----------
    name, kind, family : str
        As in :class:`~compare.datasets.base.Dataset`.
    metrics : dict
        ``{subset: {method: {metric: value}}}`` (what goes into ``results.json``).
    errors : dict
        ``{method: (N,) float64}`` errors of all points of the main subset, for the accuracy curve
        (end-point error for flow/homography sets, back-projection error for MIS, epipolar error for
        stereo pairs).
    qualitative : Qualitative or None
    n_items : int
        Pairs (or MIS pairs and track sequences) that were evaluated.
    """

    name: str
    kind: str
    family: str
    metrics: Dict[str, Dict[str, Dict[str, float]]] = field(default_factory=dict)
    errors: Dict[str, np.ndarray] = field(default_factory=dict)
    qualitative: Optional[Qualitative] = None
    n_items: int = 0


def pair_rng(seed: int, dataset: str, item: str) -> np.random.Generator:
    """Generator for one pair: depends on the seed and the names only, not on the run order."""
    return np.random.default_rng([int(seed), zlib.crc32(f"{dataset}/{item}".encode())])


def load_methods(names: Sequence[str]) -> tuple:
    """Resolve method names to callables.

    Returns
    -------
    methods : dict
        ``{name: function}`` for the available ones, in :data:`~compare.methods.METHOD_NAMES` order.
    unavailable : dict
        ``{name: reason}``.
    """
    methods, unavailable = {}, {}
    for name in sorted(set(names), key=lambda m: METHOD_NAMES.index(m) if m in METHOD_NAMES else 99):
        try:
            methods[name] = get_method(name)
        except MethodUnavailable as e:
            unavailable[name] = str(e)
            _log.warning("method %s is unavailable and is left out: %s", name, e)
    return methods, unavailable


class _Acc:
    """Point-wise accumulator for one dataset: errors, status and subset masks per method."""

    def __init__(self):
        self.err: Dict[str, List[np.ndarray]] = {}
        self.status: Dict[str, List[np.ndarray]] = {}
        self.seconds: Dict[str, List[float]] = {}
        self.masks: Dict[str, List[np.ndarray]] = {}

    def add(self, method: str, err, status, seconds, masks: Dict[str, np.ndarray]):
        self.err.setdefault(method, []).append(err)
        self.status.setdefault(method, []).append(status)
        self.seconds.setdefault(method, []).extend(seconds)
        for k, m in masks.items():
            self.masks.setdefault((method, k), []).append(m)

    def cat(self, method: str, subset: str):
        err = np.concatenate(self.err[method])
        st = np.concatenate(self.status[method])
        m = np.concatenate(self.masks[(method, subset)])
        return err[m], st[m], self.seconds[method]


def _flow_like(ds: Dataset, methods, n, seed, max_motion, failed, bar) -> DatasetResult:
    res = DatasetResult(ds.name, ds.kind, ds.family)
    acc, per_pair = _Acc(), {}
    sub_motion = f"motion<={max_motion:g}"
    sub_jump = f"jump>{MOTION_JUMP:g}"
    subsets = ["all", sub_motion]
    for item in ds.items:
        bar.set_postfix_str(f"{ds.name} {item.name}", refresh=False)
        try:
            sample = item.load()
        except DatasetError as e:
            _log.warning("%s; pair skipped", e)
            bar.update(1)
            continue
        active = {k: v for k, v in methods.items() if k not in failed}
        rng = pair_rng(seed, ds.name, item.name)
        if ds.kind == "flow":
            run = run_flow_pair(sample, active, n, rng)
        else:
            run = run_homography_pair(sample, active, n, rng)
        _note_failures(run.failed, failed, ds.name, item.name)
        if len(run.p0) == 0:
            _log.warning("%s %s: no point with valid ground truth; pair skipped", ds.name, item.name)
            bar.update(1)
            continue
        res.n_items += 1
        motion = run.motion
        for m in run.pred:
            err = endpoint_error(run.pred[m], run.gt)
            masks = {"all": np.ones(len(err), bool), sub_motion: motion <= max_motion}
            if run.jump is not None:
                masks[sub_jump] = run.jump > MOTION_JUMP
            acc.add(m, err, run.status[m], [run.seconds[m]], masks)
            if ds.kind == "homography":
                per_pair.setdefault(item.name, {})[m] = flow_summary(err, run.status[m], [run.seconds[m]])
        if res.qualitative is None and run.pred:
            res.qualitative = Qualitative(f"{ds.name} {item.name}", to_gray(sample.image1), run.p0, run.gt,
                                          dict(run.pred))
        bar.update(1)
    if ds.kind == "flow":
        subsets.append(sub_jump)
    for subset in subsets:
        res.metrics[subset] = {m: flow_summary(*acc.cat(m, subset)) for m in acc.err if m not in failed}
    res.metrics.update({k: {m: v for m, v in d.items() if m not in failed} for k, d in per_pair.items()})
    res.errors = {m: np.concatenate(acc.err[m]) for m in acc.err if m not in failed}
    return res


def _note_failures(new: Dict[str, str], failed: Dict[str, str], ds: str, item: str):
    for m, msg in new.items():
        if m not in failed:
            failed[m] = f"{ds} {item}: {msg}"
            _log.error("method %s failed on %s %s (%s); it is left out of the rest of the run", m, ds, item, msg)


def _mis(ds: Dataset, methods, n, seed, failed, bar) -> DatasetResult:
    res = DatasetResult(ds.name, ds.kind, ds.family)
    acc = _Acc()
    track_runs = []
    for seq in ds.items:
        try:
            frames = seq.load_frames()
        except DatasetError as e:
            _log.warning("%s; sequence skipped", e)
            bar.update(len(seq.homographies) + (seq.tracks is not None))
            continue
        for i, j, H in seq.homographies:
            name = f"{seq.name} {i}-{j}"
            bar.set_postfix_str(f"{ds.name} {name}", refresh=False)
            if i >= len(frames) or j >= len(frames):
                _log.warning("%s %s: frame index beyond the %d frames read; pair skipped", ds.name, name, len(frames))
                bar.update(1)
                continue
            active = {k: v for k, v in methods.items() if k not in failed}
            run = run_homography_pair(HomographySample(frames[i], frames[j], H), active, n,
                                      pair_rng(seed, ds.name, name))
            _note_failures(run.failed, failed, ds.name, name)
            bar.update(1)
            if len(run.p0) == 0:
                _log.warning("%s %s: no point maps inside frame %d; pair skipped", ds.name, name, j)
                continue
            res.n_items += 1
            for m in run.pred:
                err = backprojection_error(H, run.p0, run.pred[m])
                acc.add(m, err, run.status[m], [run.seconds[m]], {"all": np.ones(len(err), bool)})
            if res.qualitative is None and run.pred:
                res.qualitative = Qualitative(f"{ds.name} {name}", to_gray(frames[i]), run.p0, run.gt,
                                              dict(run.pred))
        if seq.tracks is not None:
            bar.set_postfix_str(f"{ds.name} {seq.name} tracks", refresh=False)
            active = {k: v for k, v in methods.items() if k not in failed}
            tr = run_tracks(frames, seq.tracks, active, n, pair_rng(seed, ds.name, seq.name + " tracks"))
            bar.update(1)
            if tr is None:
                _log.warning("%s %s: no annotated track with a later frame; tracks skipped", ds.name, seq.name)
                continue
            _note_failures(tr.failed, failed, ds.name, seq.name)
            res.n_items += 1
            track_runs.append(tr)
    if acc.err:
        res.metrics["homography"] = {m: mis_summary(*acc.cat(m, "all")) for m in acc.err if m not in failed}
        res.errors = {m: np.concatenate(acc.err[m]) for m in acc.err if m not in failed}
    if track_runs:
        res.metrics["tracks"] = {}
        for m in methods:
            runs = [t for t in track_runs if m in t.pred]
            if m in failed or not runs:
                continue
            F = max(t.gt.shape[1] for t in runs)

            def padf(a, fill):
                w = [(0, 0), (0, F - a.shape[1])] + [(0, 0)] * (a.ndim - 2)
                return np.pad(a, w, constant_values=fill)
            res.metrics["tracks"][m] = track_summary(
                np.concatenate([padf(t.pred[m], np.nan) for t in runs]),
                np.concatenate([padf(t.gt, np.nan) for t in runs]),
                np.concatenate([padf(t.visible, False) for t in runs]),
                np.concatenate([padf(t.evaluated, False) for t in runs]),
                np.concatenate([t.alive[m] for t in runs]),
                [s for t in runs for s in t.seconds[m]])
    return res


def _stereo(ds: Dataset, methods, n, seed, failed, bar) -> DatasetResult:
    res = DatasetResult(ds.name, ds.kind, ds.family)
    acc = _Acc()
    for item in ds.items:
        bar.set_postfix_str(f"{ds.name} {item.name}", refresh=False)
        try:
            left, right = item.load()
        except DatasetError as e:
            _log.warning("%s; pair skipped", e)
            bar.update(1)
            continue
        margin = stereo_margin(to_gray(left), to_gray(right))
        if margin is None:
            _log.warning("%s %s: fewer than %d SIFT matches on their rows, so its disparities (and where a point's "
                         "match lies inside the right image) are unknown; pair skipped", ds.name, item.name,
                         STEREO_MIN_MATCHES)
            bar.update(1)
            continue
        active = {k: v for k, v in methods.items() if k not in failed}
        run = run_stereo_pair(left, right, active, n, pair_rng(seed, ds.name, item.name), margin)
        _note_failures(run.failed, failed, ds.name, item.name)
        bar.update(1)
        if len(run.p0) == 0:
            _log.warning("%s %s: no corner or keypoint at least %.1f px (its largest disparity) from the left border; "
                         "pair skipped", ds.name, item.name, margin)
            continue
        res.n_items += 1
        errors = {m: epipolar_error(run.p0, run.pred[m]) for m in run.pred}
        for m, err in errors.items():
            acc.add(m, err, run.status[m], [run.seconds[m]], {"all": np.ones(len(err), bool)})
        if res.qualitative is None and run.pred:
            res.qualitative = Qualitative(f"{ds.name} {item.name}", to_gray(left), run.p0, run.gt, dict(run.pred),
                                          errors, "of the epipolar line")
    if acc.err:
        res.metrics["epipolar"] = {m: stereo_summary(*acc.cat(m, "all")) for m in acc.err if m not in failed}
        res.errors = {m: np.concatenate(acc.err[m]) for m in acc.err if m not in failed}
    return res


def _n_items(ds: Dataset) -> int:
    if ds.kind == "mis":
        return sum(len(s.homographies) + (s.tracks is not None) for s in ds.items)
    return len(ds.items)


def evaluate(datasets: Sequence[Dataset], methods: Dict[str, object], points: int, seed: int = 0,
             max_motion: float = 18.0, progress: bool = True) -> tuple:
    """Run ``methods`` on every dataset.

    Parameters
    ----------
    datasets : sequence of Dataset
    methods : dict
        ``{name: function}`` (see :func:`load_methods`).
    points : int
        At most this many points per pair (tracks per MIS sequence).
    seed : int
        Seeds the point offsets and subsets (per pair, see :func:`pair_rng`).
    max_motion : float
        Bound (px) of the ``motion<=X`` subset of flow and homography sets.
    progress : bool
        Show a tqdm bar over pairs (on stderr).

    Returns
    -------
    results : list of DatasetResult
    failed : dict
        ``{method: message}`` for methods that raised during the run (left out of all results).
    """
    failed: Dict[str, str] = {}
    out = []
    with tqdm(total=sum(_n_items(d) for d in datasets), unit="pair", disable=not progress,
              dynamic_ncols=True, leave=False) as bar:
        for ds in datasets:
            if ds.kind == "mis":
                r = _mis(ds, methods, points, seed, failed, bar)
            elif ds.kind == "stereo":
                r = _stereo(ds, methods, points, seed, failed, bar)
            else:
                r = _flow_like(ds, methods, points, seed, max_motion, failed, bar)
            if r.n_items == 0:
                _log.warning("%s (%s): nothing could be evaluated", ds.name, ds.root)
            out.append(r)
    for r in out:  # a method that failed later in the run is removed from earlier datasets too
        for sub in r.metrics.values():
            for m in failed:
                sub.pop(m, None)
        for m in failed:
            r.errors.pop(m, None)
            if r.qualitative is not None:
                r.qualitative.pred.pop(m, None)
    return out, failed
