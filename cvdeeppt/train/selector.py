"""``python -m cvdeeppt.train.selector``: fit a packaged model's learned deep-vs-DIS choice (``dis_select``).

The tracker runs with its DIS hypothesis off on generated driving-like pairs (compare's KITTI-like
generator, rendered in memory with a seed of its own), at points the benchmark's flow protocol picks,
with the benchmark's KLT parameters. Per point it records the selector's features
(:data:`cvdeeppt.selector.FEATURES`) and both answers' errors against the exact flow. A logistic
regression on the standardised features learns whether DIS's position is the nearer (errors capped at
``--cap`` px; each point weighted by how much nearer, plus ``--floor``). It writes the JSON file the
tracker loads (its provenance inside) and prints its sha256 for :data:`cvdeeppt.selector.SELECTORS`.

``--weights FILE`` fits them for weights you trained (``python -m cvdeeppt.train``'s ``deeppt.pt``) instead
of a packaged model: run it twice (the second time with ``--finest-scale 0``) and give both files to
``cvdeeppt.DeepTracker(model, selectors=(first, fine))`` or to ``python -m compare --weights FILE
--selector FIRST --selector FINE``. Every file records the fingerprint of the weights it was fitted
for, which the tracker checks.
"""
from __future__ import annotations

import argparse
import hashlib
import os
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ..selector import DisSelector
from ..tracker import DeepTracker, _fingerprint
from ..weights import WEIGHTS, WeightsError, load_pretrained

__all__ = ["collect", "fit"]


def collect(tracker: DeepTracker, pairs: int, seed: int, points: int, progress: bool = True,
            finest: int | None = None):
    """Features ``(n, len(FEATURES))`` and the tracker's and DIS's errors ``(n,)`` (px) of the points the
    DIS hypothesis may move, on ``pairs`` generated pairs of seed ``seed``, ``points`` per pair.
    ``tracker`` must have its DIS hypothesis off (``dis_check=0``). ``finest``: DIS at that finest scale
    (the candidate of the tracker's ``dis_fine``; None: preset MEDIUM's own)."""
    from compare.datasets.base import FlowSample
    from compare.datasets.synthetic import render_kitti_pair
    from compare.methods import LK_PARAMS
    from compare.protocols import run_flow_pair, to_gray

    if tracker.options["dis_check"] != 0:
        raise ValueError("collect: expected a tracker with dis_check=0 (its results before the DIS hypothesis)")
    rows, e_track, e_dis = [], [], []
    for i in tqdm(range(pairs), desc="pairs", disable=not progress, dynamic_ncols=True):
        img1, img2, flow, valid, _ = render_kitti_pair(np.random.default_rng([seed, 2015, i]))
        sample = FlowSample(img1, img2, flow, valid)
        run = run_flow_pair(sample, {}, points, np.random.default_rng([seed, 7, i]))
        g1, g2 = to_gray(img1), to_gray(img2)
        p = run.p0.astype(np.float64)
        r = tracker.track(g1, g2, run.p0.astype(np.float32), max_level=LK_PARAMS["maxLevel"],
                          win_size=LK_PARAMS["winSize"], criteria=LK_PARAMS["criteria"])
        est = r.points.astype(np.float64)
        q, back, sel = tracker._dis_candidates(g1, g2, p, est, LK_PARAMS["winSize"], finest=finest)
        rows.append(tracker._dis_features(g1, g2, p, est, q, back, r.found, r.score, LK_PARAMS["winSize"], sel))
        e_track.append(np.linalg.norm(est[sel] - run.gt[sel], axis=1))
        e_dis.append(np.linalg.norm(q[sel] - run.gt[sel], axis=1))
    return np.concatenate(rows), np.concatenate(e_track), np.concatenate(e_dis)


def fit(X: np.ndarray, e_track: np.ndarray, e_dis: np.ndarray, cap: float = 3.0, floor: float = 0.05,
        l2: float = 1e-3, steps: int = 3000, lr: float = 1.0) -> DisSelector:
    """Weighted logistic regression (full-batch gradient descent, L2 ``l2`` on the coefficients and the
    intercept) of "DIS is nearer" on ``X`` standardised; see the module docstring."""
    if len(X) == 0:
        raise ValueError("fit: no points")
    mean, scale = X.mean(0), X.std(0) + 1e-9
    Z = np.c_[(X - mean) / scale, np.ones(len(X))]
    a, b = np.minimum(e_track, cap), np.minimum(e_dis, cap)
    y = (b < a).astype(np.float64)
    weight = np.abs(a - b) + floor
    w = np.zeros(Z.shape[1])
    for _ in range(steps):
        pr = 1.0 / (1.0 + np.exp(-np.clip(Z @ w, -60, 60)))
        w -= lr * (Z.T @ ((pr - y) * weight) / weight.sum() + l2 * w)
    return DisSelector(mean, scale, w[:-1], float(w[-1]))


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m cvdeeppt.train.selector", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    which = p.add_mutually_exclusive_group()
    which.add_argument("--model", default=None, choices=sorted(WEIGHTS), help="packaged model (default deeppt)")
    which.add_argument("--weights", metavar="FILE", default=None,
                       help="a weights file of your own (python -m cvdeeppt.train's deeppt.pt) instead of --model")
    p.add_argument("--out", required=True, help="JSON file to write (cvdeeppt/weights/dis_select_MODEL.json)")
    p.add_argument("--pairs", type=int, default=64, help="generated pairs (default 64)")
    p.add_argument("--seed", type=int, default=11, help="their seed (default 11; the embedded benchmark uses 0)")
    p.add_argument("--points", type=int, default=1000, help="points per pair (default 1000)")
    p.add_argument("--cap", type=float, default=3.0, help="errors capped at this (px, default 3)")
    p.add_argument("--floor", type=float, default=0.05, help="weight added to every point (default 0.05)")
    p.add_argument("--l2", type=float, default=1e-3, help="L2 penalty (default 1e-3)")
    p.add_argument("--finest-scale", type=int, default=None, choices=[0],
                   help="fit the selector of DIS at this finest scale (0: the tracker's dis_fine candidate; "
                        "default: preset MEDIUM's own, dis_select's)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    for name in ("pairs", "points"):
        if getattr(args, name) < 1:
            p.error(f"argument --{name}: expected an int >= 1, got {getattr(args, name)}")
    for name in ("cap", "floor", "l2"):
        if not np.isfinite(getattr(args, name)) or getattr(args, name) < 0:
            p.error(f"argument --{name}: expected a finite number >= 0, got {getattr(args, name)}")
    if args.cap == 0:  # every error capped to 0: nothing to learn (and with --floor 0 NaN coefficients)
        p.error("argument --cap: expected a number > 0, got 0.0")
    if args.seed < 0:
        p.error(f"argument --seed: expected an int >= 0, got {args.seed}")
    out = Path(args.out)  # checked now, not after the tracking
    if out.is_dir() or not args.out:
        p.error(f"argument --out: expected a file name for the JSON file, got {args.out!r}")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        p.error(f"argument --out: cannot make the folder {str(out.parent)!r} ({exc.strerror or exc})")
    if not os.access(out.parent, os.W_OK | os.X_OK) or (out.exists() and not os.access(out, os.W_OK)):
        p.error(f"argument --out: cannot write {args.out!r}")
    t0 = time.perf_counter()
    if args.weights is not None:
        try:
            data = Path(args.weights).read_bytes()
            weights_sha256 = hashlib.sha256(data).hexdigest()
            # checked against the digest just taken, so the file loaded is the file recorded
            model = load_pretrained(path=args.weights, sha256=weights_sha256)
        except (OSError, WeightsError) as exc:
            p.error(f"argument --weights: {exc}")
    else:
        args.model = args.model or "deeppt"
        model, weights_sha256 = args.model, WEIGHTS[args.model][1]
    tracker = DeepTracker(model, dis_check=0.0)
    X, e_track, e_dis = collect(tracker, args.pairs, args.seed, args.points, progress=not args.no_progress,
                                finest=args.finest_scale)
    sel = fit(X, e_track, e_dis, args.cap, args.floor, args.l2)
    moved = sel.probability(X) > tracker.options["dis_select"]
    err = np.where(moved, e_dis, e_track)
    provenance = {
        "command": "python -m cvdeeppt.train.selector " + " ".join(sys.argv[1:] if argv is None else argv),
        "model": args.model, "weights": args.weights, "model_sha256": weights_sha256,
        "weights_fingerprint": _fingerprint(tracker.net), "finest_scale": args.finest_scale,
        "pairs": args.pairs, "seed": args.seed,
        "points": int(len(X)), "cap": args.cap, "floor": args.floor, "l2": args.l2,
        "seconds": round(time.perf_counter() - t0, 1), "precision": tracker.options["precision"],
        "opencv": cv2.__version__, "torch": torch.__version__, "machine": platform.machine(),
        "train_within_1px": {"tracker": float(np.mean(e_track < 1)), "dis": float(np.mean(e_dis < 1)),
                             "chosen": float(np.mean(err < 1))},
        "train_within_3px": {"tracker": float(np.mean(e_track < 3)), "dis": float(np.mean(e_dis < 3)),
                             "chosen": float(np.mean(err < 3))},
    }
    sel = DisSelector(sel.mean, sel.scale, sel.coef, sel.intercept, provenance)
    text = sel.to_json()
    out.write_text(text, encoding="utf-8")
    print(f"{len(X)} points: within 1 px tracker {provenance['train_within_1px']['tracker']:.3f}, "
          f"DIS {provenance['train_within_1px']['dis']:.3f}, chosen {provenance['train_within_1px']['chosen']:.3f}; "
          f"within 3 px {provenance['train_within_3px']['tracker']:.3f} / {provenance['train_within_3px']['dis']:.3f}"
          f" / {provenance['train_within_3px']['chosen']:.3f}")
    print(f"selector written to {out} (sha256 {hashlib.sha256(text.encode('utf-8')).hexdigest()}, "
          f"{provenance['seconds']} s)")
    if args.weights is not None:
        print("use it with these weights: cvdeeppt.DeepTracker(model, selectors=(FIRST, FINE)), the first fitted "
              "without --finest-scale, the second with --finest-scale 0")


if __name__ == "__main__":
    main()
