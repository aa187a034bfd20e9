"""``python -m compare``: benchmark Deep-PT against KLT, forward-backward KLT and DIS.

With no dataset it runs on an embedded default (KITTI-format and MIS-format sets generated on the
fly, written to a temporary folder and read back through the same readers). Writes ``results.json``,
``run.json``, ``report.md`` and PNG plots into ``--out`` and prints the tables.
"""
from __future__ import annotations

import argparse
import logging
import platform
import shlex
import sys
import tempfile
import time
from pathlib import Path
from typing import List, Optional

import cv2
import numpy as np
from tqdm import tqdm

from .benchmark import evaluate, load_methods
from .datasets import (DatasetError, read_chairs, read_hpatches, read_kitti, read_mis, read_sintel, read_stereo_sets,
                       write_default)
from .methods import (DEFAULT_METHODS, LK_PARAMS, METHOD_NAMES, PACKAGED_MODELS, MethodUnavailable,
                      options_json, parse_deep_options, set_deep_options, set_deep_weights)
from .report import NO_PLOTS, make_out_folder, markdown_tables, plots_available, write_outputs

__all__ = ["main", "build_parser", "DEFAULT_POINTS", "DEFAULT_POINTS_EMBEDDED"]

#: Points per pair (cap) on real data, and on the embedded default.
DEFAULT_POINTS = 1000
DEFAULT_POINTS_EMBEDDED = 500

_log = logging.getLogger("compare")


class _TqdmHandler(logging.Handler):
    """Log lines through tqdm.write so they do not break the progress bar."""

    def emit(self, record):
        try:
            tqdm.write(self.format(record), file=sys.stderr)
        except Exception:  # logging must never end the run
            self.handleError(record)


def _methods_arg(text: str) -> List[str]:
    names = [m.strip() for m in text.split(",") if m.strip()]
    bad = [m for m in names if m not in METHOD_NAMES]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"unknown method(s) {bad or text!r}; choose from {','.join(METHOD_NAMES)}")
    return names


def build_parser() -> argparse.ArgumentParser:
    """The command-line parser (names kept stable: users and scripts call them)."""
    p = argparse.ArgumentParser(
        prog="python -m compare",
        description="Benchmark Deep-PT (cvdeeppt) against KLT, forward-backward KLT and DIS. With no dataset, "
                    "runs on an embedded default generated on the fly.")
    g = p.add_argument_group("datasets (each may be given several times)")
    g.add_argument("--kitti", metavar="ROOT", action="append", default=[],
                   help="KITTI Flow 2015/2012 root (or its training/ folder)")
    g.add_argument("--kitti-gt", choices=("occ", "noc"), default="occ",
                   help="KITTI ground truth: flow_occ (default) or flow_noc")
    g.add_argument("--mis", metavar="ROOT", action="append", default=[],
                   help="MIS sequences: folders with frames/ (or a video) and homographies.txt and/or tracks.csv")
    g.add_argument("--sintel", metavar="ROOT", action="append", default=[], help="MPI-Sintel root (clean and final)")
    g.add_argument("--chairs", metavar="ROOT", action="append", default=[],
                   help="FlyingChairs folder (searched recursively)")
    g.add_argument("--hpatches", metavar="ROOT", action="append", default=[],
                   help="HPatches sequence folder or a folder of sequences")
    g.add_argument("--stereo", metavar="ROOT", action="append", default=[],
                   help="stereo pairs, rectified left/NAME and right/NAME and/or a side-by-side video with "
                        "calibration.yaml (real data without tracks, checked by their epipolar lines)")
    p.add_argument("--methods", type=_methods_arg, default=list(DEFAULT_METHODS),
                   help=f"comma-separated, from {','.join(METHOD_NAMES)} (default: {','.join(DEFAULT_METHODS)})")
    p.add_argument("--weights", metavar="FILE", default=None,
                   help="Deep-PT weights file (deeppt.pt from python -m cvdeeppt.train) for deep and its variants, "
                        "not deep_fast (default: the packaged weights)")
    p.add_argument("--selector", metavar="FILE", action="append", default=[],
                   help="with --weights: a learned DIS selector file fitted for those weights (python -m "
                        "cvdeeppt.train.selector --weights FILE); twice: the first, then the finest-scale-0 one "
                        "(default: none, the DIS rules)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a Deep-PT tracker option (cvdeeppt.DEFAULTS) for deep, deep_fast and the variants, which keep "
                        "their own change; may be given several times (e.g. klt_hypothesis=true, fb_check=0, "
                        "scales=0.8,1.25; scales= for none)")
    p.add_argument("--max-motion", type=float, default=18.0, metavar="PX",
                   help="bound of the small-motion subset (default 18 px, the paper's training range)")
    p.add_argument("--points", type=int, default=None, metavar="N",
                   help=f"at most N points per pair (default {DEFAULT_POINTS}; {DEFAULT_POINTS_EMBEDDED} "
                        f"on the embedded default)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the point offsets and subsets (default 0)")
    p.add_argument("--criteria", type=float, nargs=2, default=None, metavar=("COUNT", "EPS"),
                   help="Lucas-Kanade termination for every method that takes it (KLT's search, Deep-PT's "
                        "refinement): at most COUNT iterations, a step under EPS px (default lk_track's 10 0.03; "
                        "cv2's own default is 30 0.01)")
    p.add_argument("--win-size", type=int, default=None, metavar="PX",
                   help="Lucas-Kanade window side, 3 to 1024, for every method that takes it (default 21; lk_track "
                        "uses 15)")
    p.add_argument("--max-level", type=int, default=None, metavar="L",
                   help="pyramid levels, 0 to 16, for every method that takes it (default 3; lk_track uses 2)")
    p.add_argument("--out", default="compare_results", metavar="DIR", help="output folder (default compare_results/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def _unique(name: str, taken: set) -> str:
    out, k = name, 2
    while out in taken:
        out, k = f"{name}_{k}", k + 1
    taken.add(out)
    return out


def _read_all(args) -> list:
    datasets, taken = [], set()
    readers = [("kitti", lambda r: [read_kitti(r, args.kitti_gt)]), ("sintel", read_sintel),
               ("chairs", lambda r: [read_chairs(r)]), ("hpatches", lambda r: [read_hpatches(r)]),
               ("mis", lambda r: [read_mis(r)]), ("stereo", read_stereo_sets)]
    for key, reader in readers:
        for root in getattr(args, key):
            try:
                found = reader(root)
            except DatasetError as e:
                _log.warning("--%s: %s; skipped, the run goes on with the rest", key, e)
                continue
            except OSError as e:
                _log.warning("--%s %s: %s; skipped, the run goes on with the rest", key, root, e)
                continue
            for ds in found:
                ds.name = _unique(ds.name, taken)
                datasets.append(ds)
    return datasets


def main(argv: Optional[List[str]] = None) -> int:
    """Run the benchmark; returns the exit status (0 ok, 1 nothing could run, 2 bad arguments, 130
    interrupted)."""
    args = build_parser().parse_args(argv)
    handler = _TqdmHandler()
    handler.setFormatter(logging.Formatter("compare: %(levelname)s: %(message)s"))
    _log.addHandler(handler)
    _log.setLevel(logging.INFO)
    _log.propagate = False
    try:
        return _run(args, argv)
    except KeyboardInterrupt:  # Ctrl-C: a line, not a traceback (the results are written at the end only)
        _log.error("interrupted: no results written")
        return 130
    finally:
        _log.removeHandler(handler)
        _log.propagate = True


def _run(args, argv) -> int:
    t0 = time.perf_counter()
    given = any(getattr(args, k) for k in ("kitti", "mis", "sintel", "chairs", "hpatches", "stereo"))
    if args.points is not None and args.points <= 0:
        _log.error("--points must be positive, got %d", args.points)
        return 2
    if args.seed < 0:
        _log.error("--seed must be 0 or more, got %d", args.seed)
        return 2
    if args.criteria is not None:
        count, eps = args.criteria
        if not (np.isfinite(count) and 1 <= count <= 2**31 - 1 and count == int(count) and np.isfinite(eps)
                and eps >= 0):
            _log.error("--criteria: expected an integer COUNT of 1 to 2**31 - 1 and a finite EPS >= 0, got %g %g",
                       count, eps)
            return 2
    if args.win_size is not None and not 3 <= args.win_size <= 1024:
        _log.error("--win-size: expected a side of 3 to 1024 px, got %d", args.win_size)
        return 2
    if args.max_level is not None and not 0 <= args.max_level <= 16:
        _log.error("--max-level: expected 0 to 16, got %d", args.max_level)
        return 2
    if not (np.isfinite(args.max_motion) and args.max_motion > 0):
        _log.error("--max-motion: expected a finite number of px > 0, got %g", args.max_motion)
        return 2
    options = {}
    if args.option and not any(m.startswith("deep") for m in args.methods):
        # not read either: the options' kinds come from cvdeeppt, which a classical-only run does not need
        _log.warning("--option: no Deep-PT method among --methods, so the options are not used")
    else:
        try:
            options = parse_deep_options(args.option)
        except ValueError as e:
            _log.error("%s", e)
            return 2
    if args.selector and args.weights is None:
        _log.error("--selector: selector files are for weights of your own; give --weights FILE too")
        return 2
    if len(args.selector) > 2:
        _log.error("--selector: expected at most 2 files (the first, the finest-scale-0 one), got %d",
                   len(args.selector))
        return 2
    points = args.points or (DEFAULT_POINTS if given else DEFAULT_POINTS_EMBEDDED)
    weights = None
    if options:
        try:
            set_deep_options(options)
        except MethodUnavailable:
            options = {}  # load_methods reports it
        except Exception as e:  # a value the tracker refuses: its message names the option
            _log.error("--option: %s", e)
            return 2
    runs_deep = any(m.startswith("deep") and m not in PACKAGED_MODELS for m in args.methods)  # what --weights changes
    if args.weights is not None and not runs_deep:
        _log.warning("--weights %s%s: neither deep nor a variant of it among --methods, so it is not used",
                     args.weights, " (and --selector)" if args.selector else "")
    if runs_deep:
        try:
            weights = set_deep_weights(args.weights, args.selector)
        except MethodUnavailable:
            weights = None  # load_methods reports it
        except Exception as e:  # a file that is not a Deep-PT weights file (or selector for it): say so, run nothing
            _log.error("--weights %s%s: %s", args.weights, "".join(f" --selector {f}" for f in args.selector), e)
            if options:
                set_deep_options(None)  # later callers of compare.methods get the defaults
            return 2
    saved = dict(LK_PARAMS)
    if args.criteria is not None:
        LK_PARAMS["criteria"] = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, int(args.criteria[0]),
                                 float(args.criteria[1]))
    if args.win_size is not None:
        LK_PARAMS["winSize"] = (args.win_size, args.win_size)
    if args.max_level is not None:
        LK_PARAMS["maxLevel"] = args.max_level
    try:
        return _run_with(args, argv, t0, given, points, weights, options)
    finally:
        LK_PARAMS.update(saved)  # later callers of compare.methods get the defaults again
        if options:
            set_deep_options(None)
        if weights is not None and weights["path"] is not None:
            set_deep_weights(None)  # later callers of compare.methods get the packaged weights again


def _run_with(args, argv, t0, given, points, weights, options) -> int:
    # the last argument checked, once the others passed (a bad one leaves no folder); made now, so that a
    # folder that cannot be written ends the run before it starts, not after it
    why = make_out_folder(args.out)
    if why:
        _log.error("--out %s: %s", args.out, why)
        return 2
    methods, unavailable = load_methods(args.methods)
    if not methods:
        _log.error("no method can run (%s)", "; ".join(unavailable.values()))
        return 1
    if not plots_available():  # said before the run, not after it
        _log.warning("%s; the tables, results.json and report.md are written as usual", NO_PLOTS)
    with tempfile.TemporaryDirectory(prefix="compare_default_") as tmp:
        if given:
            datasets = _read_all(args)
            if not datasets:
                _log.error("none of the given datasets could be read; nothing to do")
                return 1
        else:
            kroot, mroot = write_default(tmp, seed=args.seed)
            datasets = [read_kitti(kroot, args.kitti_gt, name="default_kitti"), read_mis(mroot, name="default_mis")]
        results, failed = evaluate(datasets, methods, points, seed=args.seed, max_motion=args.max_motion,
                                   progress=not args.no_progress)
    argv_list = sys.argv[1:] if argv is None else list(argv)
    run_info = {
        "command": "python -m compare " + " ".join(shlex.quote(a) for a in argv_list),
        "embedded_default": not given,
        "methods": [m for m in methods if m not in failed],
        "unavailable": unavailable,
        "failed": failed,
        "deep_weights": weights,
        "deep_fast_weights": _packaged_weights(PACKAGED_MODELS["deep_fast"]) if "deep_fast" in methods else None,
        "deep_options": options_json(options),
        "points": points, "seed": args.seed, "max_motion": args.max_motion, "kitti_gt": args.kitti_gt,
        "lk_params": options_json(LK_PARAMS),
        "datasets": [{"name": d.name, "root": "(generated)" if not given else str(d.root), "items": len(d.items)}
                     for d in datasets],
        "seconds_total": round(time.perf_counter() - t0, 2),
        "versions": {"python": platform.python_version(), "numpy": np.__version__, "opencv": cv2.__version__},
    }
    if any(m.startswith("deep") for m in methods):
        try:
            import cvdeeppt
            import torch
            run_info["versions"].update(cvdeeppt=getattr(cvdeeppt, "__version__", "?"), torch=torch.__version__)
            # each packaged model's own option values (a --weights file's model takes cvdeeppt.DEFAULTS)
            run_info["model_defaults"] = {k: options_json(v) for k, v in cvdeeppt.MODEL_DEFAULTS.items()}
        except Exception:  # versions are informative only
            pass
    files = write_outputs(results, run_info, args.out)
    print(markdown_tables(results), end="")
    print(f"\nwritten to {Path(args.out)}/: " + ", ".join(sorted(p.name for p in files.values())))
    if not any(r.metrics and any(r.metrics.values()) for r in results):
        _log.error("nothing could be evaluated on any dataset (see the warnings above)")
        return 1
    return 0


def _packaged_weights(name: str):
    """``{"path": None, "sha256"}`` of packaged weights ``name`` (what run.json records for them)."""
    from cvdeeppt.weights import WEIGHTS

    return {"path": None, "sha256": WEIGHTS[name][1]}


if __name__ == "__main__":
    sys.exit(main())
