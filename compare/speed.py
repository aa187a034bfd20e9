"""``python -m compare.speed``: Deep-PT against forward-backward KLT and DIS, timed side by side.

Every number comes from one run on this machine: the methods are called in turn on the same
frames, so a busy moment slows them all; the ratios are what to read. Both packaged models run:
``deep`` (``model="deeppt"``) and ``deep_fast`` (``model="deeppt_fast"``). Prints, and writes to
``--out`` (``speed.json``, ``speed.md``):

1. per call on a 1242x375 sequence with 1000 points, in video mode (each call's ``prev`` is the
   last call's ``next``: Deep-PT reuses that frame's cached features) and cold (nothing cached),
   with the ratio to KLT-FB and points per second;
2. where Deep-PT's cold call spends its time, per model and precision (the default ``auto``, and
   ``mixed`` and ``fp32`` for ``deeppt``), and where a video-mode call does, by section (tower, window searches,
   Lucas-Kanade, neighbour lookups, the scale search's resized query patches, the rest), per model;
3. detection on new 1242x375 frames (the median over the headline's frames): ``goodFeaturesToTrackDeep``
   (tower and detector head) per model against ``cv2.goodFeaturesToTrack``;
4. video-mode cost against the number of points (100 to 10 000) and the image size
   (320x240 to 1920x1080), with the growth exponent (1 = linear);
5. the peak resident memory of a fresh process tracking 10 000 points on a 1920x1080 pair, per
   model and precision.

Frames are rendered (``compare.datasets.synthetic``: a KITTI-like street scene, zoomed a little
more each frame); ``--kitti ROOT`` takes the first KITTI pair's left image instead. ``--option
KEY=VALUE`` (as ``python -m compare``'s) builds every Deep-PT tracker of the run with that option
(the stage table's and the memory runs' precisions stay theirs). ``--win-size`` and ``--max-level``
(as ``python -m compare``'s) set KLT-FB's and Deep-PT's ``winSize`` and ``maxLevel`` (default 21 and 3;
lk_track's are 15 and 2).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from .datasets.synthetic import render_kitti_pair
from .report import make_out_folder
from . import methods as _methods
from .methods import (LK_PARAMS, PACKAGED_MODELS, MethodUnavailable, get_method, options_json, parse_deep_options,
                      set_deep_options)

__all__ = ["main", "make_frames", "make_points"]

SIZES = ((320, 240), (640, 480), (1242, 375), (1280, 720), (1920, 1080))
POINTS = (100, 300, 1000, 3000, 10000)
HEADLINE = ((1242, 375), 1000)
MEMORY_CASE = ((1920, 1080), 10000)
MEMORY_TARGET_MB = 1500
DETECT_CORNERS = 1000
# (model, precision); "mixed" is what "auto" gives on CPUs without native bf16
MEMORY_RUNS = (("deeppt", "auto"), ("deeppt", "mixed"), ("deeppt", "fp32"), ("deeppt_fast", "auto"))
TARGETS = {"video": 3.0, "cold": 6.0}  # issue 5: at most this many times KLT-FB
METHODS = ("deep", "deep_fast", "klt_fb", "dis")
DEEP_MODELS = {"deep": "deeppt", **PACKAGED_MODELS}  # method -> packaged model
#: sections of a video-mode call -> the DeepTracker methods timed for them (on whole images none calls
#: another; on pairs tracked in blocks the refinement's logit check takes patches, counted twice): the
#: tower of the new image; every window search (the neighbour and scale searches' too); OpenCV's
#: Lucas-Kanade calls of the refinement and the texture measure, with the refinement's local
#: normalisation and logit check; the nearest-neighbour lookups (neighbour search, fallback); the
#: scale search's query vectors (resized patches)
SECTIONS = {
    "tower": ("features",),
    "window searches": ("_search",),
    "Lucas-Kanade": ("_refine", "_min_eig"),
    "neighbour lookups": ("_neighbour_flow",),
    "resized query patches": ("_patch_features",),
}


def make_frames(size, n_frames: int, seed: int = 0, base: Optional[np.ndarray] = None) -> List[np.ndarray]:
    """``n_frames`` gray ``(H, W)`` uint8 frames of ``size`` ``(W, H)``, each zoomed 1 % more than the last.

    ``base`` (a gray image) is resized to ``size``; by default a KITTI-like street scene is rendered.
    """
    w, h = size
    if base is None:  # rendered at most at KITTI's size (rendering is memory-hungry), then resized
        img, _, _, _, _ = render_kitti_pair(np.random.default_rng(seed), size=(min(w, 1242), min(h, 375)))
        base = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    base = cv2.resize(base, (w, h), interpolation=cv2.INTER_AREA if w * h < base.size else cv2.INTER_LINEAR)
    frames = []
    for k in range(n_frames):
        m = cv2.getRotationMatrix2D((w / 2, h / 2), 0.0, 1.0 + 0.01 * k)
        m[:, 2] += (0.5 * k, 0.25 * k)
        frames.append(cv2.warpAffine(base, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT))
    return frames


def make_points(gray: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``(n, 1, 2)`` float32: Shi-Tomasi corners first, topped up with uniform random points."""
    pts = cv2.goodFeaturesToTrack(gray, n, 0.001, 3)
    pts = np.zeros((0, 1, 2), np.float32) if pts is None else pts
    if len(pts) < n:
        h, w = gray.shape
        rng = np.random.default_rng(seed)
        extra = rng.uniform((8, 8), (w - 9, h - 9), (n - len(pts), 2)).astype(np.float32)
        pts = np.concatenate([pts, extra[:, None]])
    return np.ascontiguousarray(pts[:n], np.float32)


def _clear_deep_cache(model: str, method: Optional[str] = None) -> None:
    """Empty the feature cache ``method`` (or the API, for ``model``) tracks with."""
    from cvdeeppt.api import get_tracker

    tracker = _methods._ABLATION_TRACKERS.get(method)  # deep and deep_fast run through their own with --option
    (tracker or get_tracker(model)).clear_cache()


def _time_sequence(methods: Dict[str, Callable], frames, pts, bar, cold: bool) -> Dict[str, float]:
    """Median seconds per call over consecutive frame pairs, the methods interleaved.

    Video mode drops each method's first call (it fills the cache); cold clears Deep-PT's cache
    before every call.
    """
    times: Dict[str, list] = {m: [] for m in methods}
    for i in range(1, len(frames)):
        for name, fn in methods.items():
            if cold and name in DEEP_MODELS:
                _clear_deep_cache(DEEP_MODELS[name], name)
            _, _, dt = fn(frames[i - 1], frames[i], pts)
            if cold or i > 1:
                times[name].append(dt)
            bar.update(1)
    return {m: float(np.median(t)) for m, t in times.items()}


def _dtypes(tracker) -> str:
    """The tracker's compute dtype, and its feature maps' where they differ (``"float32, maps float16"``)."""
    name = str(tracker.dtype).replace("torch.", "")
    store = str(tracker.store_dtype).replace("torch.", "")
    return name if store == name else f"{name}, maps {store}"


def _profile(frames, pts, runs, options=None) -> Dict[str, Dict[str, float]]:
    """Seconds of Deep-PT's stages in one cold call on the first pair, per ``(model, precision)`` of
    ``runs`` (``options``: further ``DeepTracker`` options; the run's precision wins): the tower of each
    image (the feature maps the call computes, whole levels or tiles, timed inside it; not the scale
    search's query patches) and the rest of the call (matching, score head, refinement, checks)."""
    from cvdeeppt import DeepTracker

    out = {}
    a, b = frames[0], frames[1]
    p = pts.reshape(-1, 2)
    kw = dict(max_level=LK_PARAMS["maxLevel"], win_size=LK_PARAMS["winSize"], criteria=LK_PARAMS["criteria"])
    for model, prec in runs:
        tr = DeepTracker(model, **{**(options or {}), "precision": prec})
        tr.track(a, b, p[:16], **kw)  # one-off set-up
        tr.clear_cache()
        stage = {tr.pyramid(a): "tower_prev", tr.pyramid(b): "tower_next"}  # (the call finds them cached)
        row = {"dtype": _dtypes(tr), "tower_prev": 0.0, "tower_next": 0.0}
        features = tr.features

        def timed(pyr, *args, _row=row, _stage=stage, _features=features, **kwargs):
            t0 = time.perf_counter()
            try:
                return _features(pyr, *args, **kwargs)
            finally:
                if pyr in _stage:
                    _row[_stage[pyr]] += time.perf_counter() - t0

        tr.features = timed
        t0 = time.perf_counter()
        tr.track(a, b, p, **kw)
        row["total"] = time.perf_counter() - t0
        row["match_score_refine"] = row["total"] - row["tower_prev"] - row["tower_next"]
        out[f"{model} {prec}"] = row
    return out


def _timed(fn: Callable, spent: Dict[str, float], section: str) -> Callable:
    def run(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            spent[section] += time.perf_counter() - t0
    return run


def _sections(frames, pts, models, options=None) -> Dict[str, Dict[str, float]]:
    """Seconds per video-mode call by :data:`SECTIONS` (and the rest), per packaged model
    (``options``: ``DeepTracker`` options).

    The tracker's own methods are wrapped with timers on one instance; the first call (which fills
    the cache) is not counted.
    """
    from cvdeeppt import DeepTracker

    kw = dict(max_level=LK_PARAMS["maxLevel"], win_size=LK_PARAMS["winSize"], criteria=LK_PARAMS["criteria"])
    p = pts.reshape(-1, 2)
    out = {}
    for model in models:
        tr = DeepTracker(model, **(options or {}))
        spent = dict.fromkeys(SECTIONS, 0.0)
        for section, names in SECTIONS.items():
            for name in names:
                setattr(tr, name, _timed(getattr(tr, name), spent, section))
        tr.track(frames[0], frames[1], p, **kw)
        spent.update(dict.fromkeys(SECTIONS, 0.0))
        total = 0.0
        for i in range(2, len(frames)):
            t0 = time.perf_counter()
            tr.track(frames[i - 1], frames[i], p, **kw)
            total += time.perf_counter() - t0
        calls = len(frames) - 2
        row = {k: v / calls for k, v in spent.items()}
        row["the rest"] = total / calls - sum(row.values())
        row["total"] = total / calls
        out[model] = row
    return out


def _detection(frames) -> Dict[str, float]:
    """Median seconds of one detection of up to 1000 corners per frame: cv2's and Deep-PT's per model
    (features not cached: each frame is new to the detector)."""
    import cvdeeppt

    times: Dict[str, list] = {"cv2": [], **{m: [] for m in DEEP_MODELS.values()}}
    for frame in frames:
        t0 = time.perf_counter()
        cv2.goodFeaturesToTrack(frame, DETECT_CORNERS, 0.01, 7)
        times["cv2"].append(time.perf_counter() - t0)
        for model in DEEP_MODELS.values():
            _clear_deep_cache(model)
            t0 = time.perf_counter()
            cvdeeppt.goodFeaturesToTrackDeep(frame, DETECT_CORNERS, 0.01, 7, model=model)
            times[model].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


def _peak_rss_mb() -> float:
    """This process's peak resident set (VmHWM: it starts afresh at exec, unlike ru_maxrss, which a
    child inherits from a large parent on Linux)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    scale = 1 if sys.platform == "darwin" else 1024  # bytes on macOS, KiB elsewhere
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * scale / 2**20


def _memory_child(size, n: int, model: str, precision: str, options=None) -> None:
    """Run in a fresh process: peak RSS (MB) before and after one cold Deep-PT call; prints JSON."""
    from cvdeeppt import DeepTracker

    tracker = DeepTracker(model, **{**(options or {}), "precision": precision})
    frames = make_frames(size, 2)
    pts = make_points(frames[0], n).reshape(-1, 2)
    tracker.track(frames[0][:64, :64], frames[1][:64, :64], pts[:4] % 60)  # one-off set-up
    before = _peak_rss_mb()
    t0 = time.perf_counter()
    tracker.track(frames[0], frames[1], pts, max_level=LK_PARAMS["maxLevel"], win_size=LK_PARAMS["winSize"],
                  criteria=LK_PARAMS["criteria"])
    seconds = time.perf_counter() - t0
    peak = _peak_rss_mb()
    print(json.dumps({"baseline_mb": before, "peak_mb": peak, "seconds": seconds,
                      "dtype": _dtypes(tracker)}))


def _memory(size, n: int, model: str, precision: str, option_args: Sequence[str] = (),
            lk_args: Sequence[str] = ()) -> Dict[str, float]:
    cmd = [sys.executable, "-m", "compare.speed", "--memory-child", f"{size[0]}x{size[1]}", str(n), model, precision]
    cmd += [a for text in option_args for a in ("--option", text)] + list(lk_args)
    r = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=900)
    if r.returncode != 0:
        raise RuntimeError(f"memory run failed ({r.returncode}): {r.stderr.strip()[-500:]}")
    return json.loads(r.stdout.strip().splitlines()[-1])


def _exponent(xs: Sequence[float], ts: Sequence[float]) -> float:
    """Least-squares slope of log(time) against log(x): 1 is linear, below 1 better than linear."""
    lx, lt = np.log(np.asarray(xs, float)), np.log(np.asarray(ts, float))
    return float(np.polyfit(lx, lt, 1)[0])


def _fmt_ms(s: float) -> str:
    return f"{1000 * s:.1f}"


def _table(header: Sequence[str], rows: List[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m compare.speed",
                                description="Time Deep-PT against forward-backward KLT and DIS, side by side.")
    p.add_argument("--repeats", type=int, default=5, metavar="K",
                   help="timed calls per case (median; default 5)")
    p.add_argument("--kitti", metavar="ROOT", help="use the first left image of a KITTI 2015 training folder")
    p.add_argument("--quick", action="store_true",
                   help="two sizes and point counts, 1 repeat, no fp32 profile, no memory runs (a smoke test)")
    p.add_argument("--no-memory", action="store_true", help="skip the peak-memory runs")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="a Deep-PT tracker option (cvdeeppt.DEFAULTS) for both models, as python -m compare's; may be "
                        "given several times (e.g. fb_check=0, scales= for no scale search); the stage table's and "
                        "the memory runs' precisions stay theirs")
    p.add_argument("--win-size", type=int, default=None, metavar="PX",
                   help="Lucas-Kanade window side, 3 to 1024, for every method that takes it, as python -m "
                        f"compare's (default {LK_PARAMS['winSize'][0]}; lk_track uses 15)")
    p.add_argument("--max-level", type=int, default=None, metavar="L",
                   help="pyramid levels, 0 to 16, for every method that takes it, as python -m compare's "
                        f"(default {LK_PARAMS['maxLevel']}; lk_track uses 2)")
    p.add_argument("--out", default="compare_results/speed", metavar="DIR", help="where speed.json/.md go")
    p.add_argument("--memory-child", nargs=4, metavar=("WxH", "N", "MODEL", "PRECISION"), help=argparse.SUPPRESS)
    return p


def _lk_args(args) -> List[str]:
    """The ``--win-size`` / ``--max-level`` arguments given, for a memory child."""
    return ([] if args.win_size is None else ["--win-size", str(args.win_size)]) + (
        [] if args.max_level is None else ["--max-level", str(args.max_level)])


def _base_image(kitti: Optional[str]) -> Optional[np.ndarray]:
    if not kitti:
        return None
    paths = sorted(Path(kitti).glob("**/image_2/*_10.png"))
    if not paths:
        raise ValueError(f"--kitti: no image_2/*_10.png under {kitti}")
    img = cv2.imread(str(paths[0]), cv2.IMREAD_GRAYSCALE)
    if img is None:  # (not the rendered frames instead, without a word)
        raise ValueError(f"--kitti: cannot read {paths[0]} as an image")
    return img


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        options = parse_deep_options(args.option)
    except ValueError as e:
        print(e, file=sys.stderr)
        return 2
    if args.win_size is not None and not 3 <= args.win_size <= 1024:
        print(f"--win-size: expected a side of 3 to 1024 px, got {args.win_size}", file=sys.stderr)
        return 2
    if args.max_level is not None and not 0 <= args.max_level <= 16:
        print(f"--max-level: expected 0 to 16, got {args.max_level}", file=sys.stderr)
        return 2
    saved = dict(LK_PARAMS)
    if args.win_size is not None:
        LK_PARAMS["winSize"] = (args.win_size, args.win_size)
    if args.max_level is not None:
        LK_PARAMS["maxLevel"] = args.max_level
    try:
        return _main_with_lk(args, options)
    finally:
        LK_PARAMS.update(saved)  # later callers of compare.methods get the defaults again


def _main_with_lk(args, options) -> int:
    if args.memory_child:
        w, h = (int(v) for v in args.memory_child[0].split("x"))
        _memory_child((w, h), int(args.memory_child[1]), args.memory_child[2], args.memory_child[3], options)
        return 0
    if args.repeats < 1:
        print("--repeats must be at least 1", file=sys.stderr)
        return 2
    if options:
        try:
            set_deep_options(options)
        except MethodUnavailable as e:
            print(f"cannot time Deep-PT: {e}", file=sys.stderr)
            return 1
        except Exception as e:  # a value the tracker refuses: its message names the option
            print(f"--option: {e}", file=sys.stderr)
            return 2
    try:
        try:
            base = _base_image(args.kitti)
        except ValueError as e:
            print(e, file=sys.stderr)
            return 2
        why = make_out_folder(args.out)  # checked last (a bad argument leaves no folder); made before any timing
        if why:
            print(f"--out {args.out}: {why}", file=sys.stderr)
            return 2
        return _main(args, options, base)
    finally:
        if options:
            set_deep_options(None)  # later callers of compare.methods get the defaults


def _main(args, options, base: Optional[np.ndarray]) -> int:
    try:
        methods = {m: get_method(m) for m in METHODS}
    except MethodUnavailable as e:
        print(f"cannot time Deep-PT: {e}", file=sys.stderr)
        return 1
    import torch

    repeats = 1 if args.quick else args.repeats
    sizes = SIZES[:2] if args.quick else SIZES
    counts = POINTS[:2] if args.quick else POINTS
    machine = {"cpu": platform.processor() or platform.machine(), "cores": _cores(),
               "torch_threads": torch.get_num_threads(), "cv2_threads": cv2.getNumThreads(),
               "torch": torch.__version__, "opencv": cv2.__version__, "python": platform.python_version()}
    n_calls = len(methods) * (2 * repeats + 1 + (len(sizes) + len(counts)) * (repeats + 1))
    result: Dict[str, object] = {"machine": machine, "repeats": repeats, "deep_options": options_json(options),
                                 "lk_params": options_json(LK_PARAMS)}
    with tqdm(total=n_calls, unit="call", leave=False, file=sys.stderr) as bar:
        size, n = HEADLINE
        frames = make_frames(size, repeats + 2, base=base)
        pts = make_points(frames[0], n)
        head = {"video": _time_sequence(methods, frames, pts, bar, cold=False),
                "cold": _time_sequence(methods, frames[:repeats + 1], pts, bar, cold=True)}
        result["headline"] = {"size": size, "points": n, **head}
        runs = [("deeppt", "auto"), ("deeppt_fast", "auto")] + ([] if args.quick else [("deeppt", "mixed"),
                                                                                      ("deeppt", "fp32")])
        result["profile"] = _profile(frames, pts, runs, options)
        result["sections"] = _sections(frames, pts, list(DEEP_MODELS.values()), options)
        # warm: each model's first detection pays oneDNN's set-up for the detector's shapes
        _detection(frames[:1])
        result["detection"] = _detection(frames[1:])
        result["detection_frames"] = len(frames) - 1
        by_points = {}
        for k in counts:
            by_points[k] = _time_sequence(methods, frames, make_points(frames[0], k), bar, cold=False)
        result["by_points"] = by_points
        by_size = {}
        for s in sizes:
            f = make_frames(s, repeats + 2, base=base)
            by_size[f"{s[0]}x{s[1]}"] = _time_sequence(methods, f, make_points(f[0], n), bar, cold=False)
        result["by_size"] = by_size
    if not (args.quick or args.no_memory):
        result["memory"] = {"size": MEMORY_CASE[0], "points": MEMORY_CASE[1],
                            "runs": {f"{m} {p}": _memory(*MEMORY_CASE, m, p, args.option, _lk_args(args))
                                     for m, p in MEMORY_RUNS}}
    text = report(result, sizes, counts)
    print(text)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "speed.json").write_text(json.dumps(result, indent=2, default=str))
    (out / "speed.md").write_text(text + "\n")
    print(f"\nwritten: {out / 'speed.md'}, {out / 'speed.json'}")
    return 0


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def report(result: dict, sizes, counts) -> str:
    """The markdown tables of a run's ``result``."""
    m = result["machine"]
    parts = [f"Machine: {m['cpu']}, {m['cores']} cores; torch {m['torch']} ({m['torch_threads']} threads), "
             f"OpenCV {m['opencv']} ({m['cv2_threads']} threads). Median of {result['repeats']} calls."]
    lk = result.get("lk_params")
    if lk:
        parts.append(f"KLT-FB's and Deep-PT's winSize {tuple(lk['winSize'])}, maxLevel {lk['maxLevel']}.")
    if result.get("deep_options"):
        parts.append("Deep-PT options: " + ", ".join(f"{k}={v}" for k, v in result["deep_options"].items()) + ".")
    h = result["headline"]
    rows = []
    for mode in ("video", "cold"):
        ref = h[mode]["klt_fb"]
        for name in METHODS:
            t = h[mode][name]
            rows.append([mode, name, _fmt_ms(t), f"{t / ref:.1f}", f"{h['points'] / t:,.0f}"])
    parts.append(f"\n### Per call: {h['size'][0]}x{h['size'][1]}, {h['points']} points\n\n"
                 + _table(["mode", "method", "ms / call", "x KLT-FB", "points / s"], rows))
    verdict = [f"{mode}: {d} is {h[mode][d] / h[mode]['klt_fb']:.1f}x KLT-FB (target <= {t:.0f}x, "
               f"{'met' if h[mode][d] <= t * h[mode]['klt_fb'] else 'not met'})"
               for d in DEEP_MODELS for mode, t in TARGETS.items()]
    parts.append("\n" + "; ".join(verdict) + ".")
    prof = result["profile"]
    rows = [[stage] + [_fmt_ms(prof[p][stage]) for p in prof]
            for stage in ("tower_prev", "tower_next", "match_score_refine", "total")]
    parts.append("\n### Deep-PT cold call, by stage (ms)\n\n"
                 + _table(["stage"] + [f"{p} ({prof[p]['dtype']})" for p in prof], rows))
    sec = result["sections"]
    rows = [[name] + [_fmt_ms(sec[m][name]) for m in sec] for name in next(iter(sec.values()))]
    calls = f"{result['repeats']} call" + ("s" if result["repeats"] > 1 else "")
    parts.append(f"\n### Deep-PT video-mode call, by section (ms; mean of {calls})\n\n"
                 + _table(["section"] + list(sec), rows))
    det = result["detection"]
    rows = [["cv2.goodFeaturesToTrack" if k == "cv2" else f"goodFeaturesToTrackDeep, {k}", _fmt_ms(v),
             f"{v / det['cv2']:.1f}"] for k, v in det.items()]
    parts.append(f"\n### Detection: {h['size'][0]}x{h['size'][1]}, up to {DETECT_CORNERS} corners, a new frame "
                 f"(median of {result['detection_frames']} frames)\n\n"
                 + _table(["detector", "ms", "x cv2"], rows))
    for key, title, label in (("by_points", "points", "points"), ("by_size", "image size", "size")):
        data = result[key]
        keys = list(data)
        rows = [[str(k)] + [_fmt_ms(data[k][name]) for name in METHODS]
                + [f"{data[k][d] / data[k]['klt_fb']:.1f}" for d in DEEP_MODELS] for k in keys]
        x = list(counts) if key == "by_points" else [w * hh for w, hh in sizes]
        exps = {name: _exponent(x, [data[k][name] for k in keys]) for name in METHODS}
        rows.append(["growth exponent"] + [f"{exps[name]:.2f}" for name in METHODS] + [""] * len(DEEP_MODELS))
        parts.append(f"\n### Video mode against {title} (ms / call)\n\n"
                     + _table([label] + list(METHODS) + [f"{d} / KLT-FB" for d in DEEP_MODELS], rows))
    if "memory" in result:
        mem = result["memory"]
        rows = [[f"{p} ({r['dtype']})", f"{r['peak_mb']:.0f}", f"{r['peak_mb'] - r['baseline_mb']:.0f}",
                 f"{r['seconds']:.2f}", "met" if r["peak_mb"] < MEMORY_TARGET_MB else "not met"]
                for p, r in mem["runs"].items()]
        parts.append(f"\n### Peak memory: {mem['size'][0]}x{mem['size'][1]} pair, {mem['points']:,} points, one cold "
                     "call in a fresh process\n\n"
                     + _table(["model, precision", "peak RSS (MB)", "above the loaded library (MB)", "seconds",
                               f"< {MEMORY_TARGET_MB} MB"], rows))
    return "\n".join(parts)


if __name__ == "__main__":
    sys.exit(main())
