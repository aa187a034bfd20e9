"""Outputs of a benchmark run: ``results.json``, ``report.md`` tables and PNG plots.

The paper's published numbers (Parchami & Sayed, "Deep Feature Tracker") are shown beside ours:
:data:`PAPER_KITTI` under KITTI-layout sets and :data:`PAPER_MIS` under MIS sets. They were
measured on the real KITTI 2015 training set (about 30K points) and on da Vinci sequences, not on
the data of this run.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import cv2
import numpy as np

from .benchmark import DatasetResult, Qualitative
from .metrics import FLOW_THRESHOLDS, TRACK_THRESHOLDS, accuracy_curve

__all__ = ["PAPER_KITTI", "PAPER_MIS", "CORRECT_PX", "results_dict", "write_json", "markdown_tables",
           "plot_accuracy", "plot_seconds", "draw_qualitative", "write_outputs"]

#: Paper, KITTI Flow 2015: accuracy (share) within 1 / 2 / 3 px.
PAPER_KITTI = {
    "Deep-PT (paper)": {"acc1": 0.7822, "acc2": 0.8878, "acc3": 0.9042},
    "FB-KLT (paper)": {"acc1": 0.5393, "acc2": 0.6548, "acc3": 0.7061},
}
#: Paper, MIS (da Vinci): back-projection error under ground-truth homographies and inlier share
#: (at the paper's own threshold).
PAPER_MIS = {
    "Deep-PT (paper)": {"backproj": "2.71 ± 2.81", "inliers": "82"},
    "Lowe / AMA / Cho / HMA (paper)": {"backproj": "—", "inliers": "34–40"},
}
#: A point is drawn green (correct) in the qualitative figure within this many px of the truth.
CORRECT_PX = 3.0


def make_out_folder(out: Path | str) -> Optional[str]:
    """Make the results folder ``out`` (and its parents) now, before a run: None when it is there and
    writable, else why not, in words for an ``--out`` message (the folder is then neither made nor changed)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        return "expected a folder, and that is a file"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return f"cannot make that folder ({e.strerror or e})"
    if not os.access(out, os.W_OK | os.X_OK):
        return "cannot write into that folder"
    return None


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    if isinstance(v, (float, np.floating)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v


def results_dict(results: Sequence[DatasetResult]) -> Dict:
    """``{dataset: {subset: {method: {metric: value}}}}`` with NaN / inf as None (JSON null)."""
    return {r.name: _clean(r.metrics) for r in results}


def write_json(obj, path: Path | str) -> None:
    """Write ``obj`` as indented JSON (NaN / inf become null)."""
    Path(path).write_text(json.dumps(_clean(obj), indent=2) + "\n")


def _pct(v) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{100 * v:.1f}"


def _px(v) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.2f}"


def _ms(v) -> str:
    return "—" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{1000 * v:.1f}"


def _flow_table(sub: Dict[str, Dict], paper: bool) -> List[str]:
    head = ["method"] + [f"{k} px" for k in FLOW_THRESHOLDS] + ["kept", "1 px (kept)", "median EPE px",
                                                                "ms/call", "points"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, v in sub.items():
        lines.append("| " + " | ".join([m] + [_pct(v[f"acc{k}"]) for k in FLOW_THRESHOLDS] + [
            _pct(v["kept"]), _pct(v["acc1_kept"]), _px(v["median_epe"]), _ms(v["seconds"]),
            str(v["n_points"])]) + " |")
    if paper:
        for m, v in PAPER_KITTI.items():
            lines.append("| *" + m + "* | " + " | ".join(
                [_pct(v.get(f"acc{k}")) for k in FLOW_THRESHOLDS] + ["—"] * 5) + " |")
    return lines


def _per_pair_table(pairs: Dict[str, Dict[str, Dict]]) -> List[str]:
    methods = list(next(iter(pairs.values())).keys())
    lines = ["| pair | " + " | ".join(f"{m} 1 / 3 px" for m in methods) + " | points |",
             "|" + "---|" * (len(methods) + 2)]
    for name, sub in pairs.items():
        n = next(iter(sub.values()))["n_points"] if sub else 0
        lines.append(f"| {name} | " + " | ".join(
            f"{_pct(sub[m]['acc1'])} / {_pct(sub[m]['acc3'])}" if m in sub else "—" for m in methods)
            + f" | {n} |")
    return lines


def _mis_table(sub: Dict[str, Dict], paper: bool) -> List[str]:
    head = ["method", "back-proj. mean ± std px (kept)", "median px (all)", "inliers ≤ 3 px",
            "inliers ≤ 5 px", "kept", "ms/call", "points"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, v in sub.items():
        lines.append(f"| {m} | {_px(v['backproj_mean'])} ± {_px(v['backproj_std'])} | {_px(v['backproj_median'])} | "
                     f"{_pct(v['inlier3'])} | {_pct(v['inlier5'])} | {_pct(v['kept'])} | {_ms(v['seconds'])} | "
                     f"{v['n_points']} |")
    if paper:
        for m, v in PAPER_MIS.items():
            lines.append(f"| *{m}* | {v['backproj']} | — | {v['inliers']}* | — | — | — | — |")
    return lines


def _track_table(sub: Dict[str, Dict]) -> List[str]:
    head = ["method"] + [f"{k} px" for k in TRACK_THRESHOLDS] + ["survival", "ms/call", "tracks", "points"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, v in sub.items():
        lines.append("| " + " | ".join([m] + [_pct(v[f"track_acc{k}"]) for k in TRACK_THRESHOLDS] + [
            _pct(v["survival"]), _ms(v["seconds"]), str(v["n_tracks"]), str(v["n_points"])]) + " |")
    return lines


def _median_epi(v) -> str:
    """The median epipolar error: ``inf`` where at least half the points moved right or stayed (results.json holds
    null, as for no value)."""
    return "inf" if isinstance(v, float) and v == math.inf else _px(v)


def _stereo_table(sub: Dict[str, Dict]) -> List[str]:
    head = (["method"] + [f"{k} px" for k in FLOW_THRESHOLDS]
            + ["disparity > 0", "kept", "1 px (kept)", "median px", "ms/call", "points"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, v in sub.items():
        lines.append("| " + " | ".join([m] + [_pct(v[f"epi{k}"]) for k in FLOW_THRESHOLDS] + [
            _pct(v["disparity_positive"]), _pct(v["kept"]), _pct(v["epi1_kept"]), _median_epi(v["median_epi"]),
            _ms(v["seconds"]), str(v["n_points"])]) + " |")
    return lines


def markdown_tables(results: Sequence[DatasetResult], paper: bool = True) -> str:
    """All result tables as markdown (accuracies and shares in %, errors in px, time in ms per call).

    Parameters
    ----------
    results : sequence of DatasetResult
    paper : bool
        Add the paper's published rows under KITTI-layout and MIS sets.
    """
    out: List[str] = []
    for r in results:
        out.append(f"## {r.name}")
        out.append("")
        if not r.metrics or not any(r.metrics.values()):
            out += ["Nothing could be evaluated.", ""]
            continue
        per_pair = {}
        for subset, sub in r.metrics.items():
            if not sub:
                continue
            if r.kind == "mis":
                title = {"homography": "homography pairs: back-projection error",
                         "tracks": "annotated tracks, frame to frame: accuracy within k px"}[subset]
                out += [f"### {title}", ""]
                out += _mis_table(sub, paper) if subset == "homography" else _track_table(sub)
                if subset == "homography" and paper:
                    out += ["", "\\* inlier share at the paper's own threshold (da Vinci data, not this data)."]
                out.append("")
            elif r.kind == "stereo":
                out += ["### rectified stereo, left to right: on the epipolar line within k px, at a positive "
                        "disparity", ""] + _stereo_table(sub) + [""]
            elif subset == "all" or subset.startswith(("motion<=", "jump>")):
                n = next(iter(sub.values()))["n_points"]
                out += [f"### {subset} ({n} points)", ""]
                out += _flow_table(sub, paper and r.family == "kitti" and subset == "all")
                out.append("")
            else:
                per_pair[subset] = sub
        if per_pair:
            out += ["### per pair (accuracy %, 1 / 3 px)", ""] + _per_pair_table(per_pair) + [""]
    return "\n".join(out).rstrip() + "\n"


def _figure(w, h):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def plot_accuracy(result: DatasetResult, path: Path | str, max_px: float = 10.0) -> bool:
    """Accuracy against threshold, one curve per method (flow/homography: end-point error of all
    points; MIS: back-projection error), with the paper's points for KITTI-layout sets.
    Returns False (and writes nothing) when there are no errors to plot."""
    if not result.errors:
        return False
    fig = _figure(6.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    ks = np.linspace(0, max_px, 201)
    # klt and klt_fb share positions
    styles = {"deep": "-", "deep_fast": (0, (5, 1, 1, 1)), "klt": "--", "klt_fb": ":", "dis": "-."}
    for m, err in result.errors.items():
        ax.plot(ks, 100 * accuracy_curve(err, ks), linestyle=styles.get(m, "-"), lw=1.8, label=f"{m} ({len(err)} pts)")
    if result.family == "kitti":
        for (m, v), mk in zip(PAPER_KITTI.items(), ("o", "s")):
            ax.plot([1, 2, 3], [100 * v["acc1"], 100 * v["acc2"], 100 * v["acc3"]], mk, mfc="none",
                    color="k", label=m + ", real KITTI 2015")
    what = {"mis": "back-projection error", "stereo": "epipolar error"}.get(result.kind, "end-point error")
    ax.set_xlabel(f"threshold (px), {what}")
    ax.set_ylabel("points within threshold (%)")
    ax.set_title(f"{result.name}: accuracy against threshold")
    ax.set_xlim(0, max_px)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(str(path))
    return True


def plot_seconds(results: Sequence[DatasetResult], path: Path | str) -> bool:
    """Bar chart of milliseconds per call, grouped by dataset, one bar per method (log scale).
    Returns False when no timing is available."""
    data = {}
    for r in results:
        main = (r.metrics.get("all") or r.metrics.get("homography") or r.metrics.get("tracks")
                or r.metrics.get("epipolar") or {})
        for m, v in main.items():
            if v.get("seconds") is not None and math.isfinite(v["seconds"]):
                data.setdefault(m, {})[r.name] = 1000 * v["seconds"]
    if not data:
        return False
    names = [r.name for r in results if any(r.name in d for d in data.values())]
    methods = list(data)
    fig = _figure(max(5.0, 1.2 * len(names) + 2), 4.0)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(methods)
    x = np.arange(len(names))
    for i, m in enumerate(methods):
        vals = [data[m].get(n, np.nan) for n in names]
        bars = ax.bar(x + (i - (len(methods) - 1) / 2) * width, vals, width, label=m)
        for b, v in zip(bars, vals):
            if np.isfinite(v):
                ax.annotate(f"{v:.0f}" if v >= 10 else f"{v:.1f}", (b.get_x() + b.get_width() / 2, v),
                            ha="center", va="bottom", fontsize=7)
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=20, ha="right", fontsize=8)
    ax.set_yscale("log")
    from matplotlib.ticker import FuncFormatter

    plain = FuncFormatter(lambda v, _: f"{v:g}")
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    ax.tick_params(axis="y", which="minor", labelsize=7)
    ax.set_ylabel("milliseconds per call")
    ax.set_title("time per call (one image pair, all its points)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(str(path))
    return True


def draw_qualitative(q: Qualitative, path: Path | str, correct_px: float = CORRECT_PX) -> bool:
    """The paper's qualitative figure: one panel per method, a line from each point's old position
    to the position the method returned, green when within ``correct_px`` of the truth (or, where
    ``q.errors`` holds them, with an error of at most ``correct_px``), red when not. Returns False when
    there is nothing to draw."""
    if not q.pred:
        return False
    panels = []
    base = cv2.cvtColor(q.image, cv2.COLOR_GRAY2BGR)
    scale = max(1.0, 900.0 / q.image.shape[1])
    for m, pred in q.pred.items():
        img = cv2.resize(base, None, fx=scale, fy=scale, interpolation=cv2.INTER_LINEAR) if scale > 1 else base.copy()
        err = np.linalg.norm(pred.astype(np.float64) - q.gt, axis=1) if q.errors is None else q.errors[m]
        ok = np.isfinite(err) & (err <= correct_px)
        for a, b, good in zip(q.p0, pred, ok):
            if not np.isfinite(b).all():
                continue
            pa = tuple(int(round(v * scale)) for v in a)
            pb = tuple(int(round(float(np.clip(v, -1e4, 1e4)) * scale)) for v in b)
            cv2.line(img, pa, pb, (0, 200, 0) if good else (0, 0, 255), 1, cv2.LINE_AA)
            cv2.circle(img, pb, 1, (0, 200, 0) if good else (0, 0, 255), -1)
        label = f"{m}: {100 * ok.mean():.1f}% within {correct_px:g} px {q.what} ({len(ok)} pts) - {q.name}"
        cv2.rectangle(img, (0, 0), (min(img.shape[1], 9 * len(label) + 10), 22), (0, 0, 0), -1)
        cv2.putText(img, label, (5, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(img)
    cv2.imwrite(str(path), np.vstack(panels))
    return True


def plots_available() -> bool:
    """Whether matplotlib (the ``compare`` extra) is installed: the accuracy and time plots need it."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


#: what report.md says where the plots were left out
NO_PLOTS = 'no plots: matplotlib is not installed (`pip install "cvdeeppt[compare]"`)'


def write_outputs(results: Sequence[DatasetResult], run_info: Dict, out: Path | str) -> Dict[str, Path]:
    """Write ``results.json``, ``run.json``, ``report.md`` and the PNG plots into ``out`` (the accuracy and
    time plots only where :func:`plots_available`), removing an earlier run's plots there.

    Returns
    -------
    dict
        ``{what: path}`` of the files written.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("accuracy_*.png", "qualitative_*.png", "seconds.png"):  # an earlier run's, in the same folder
        for old in out.glob(name):
            old.unlink()
    files = {"results": out / "results.json", "run": out / "run.json", "report": out / "report.md"}
    write_json(results_dict(results), files["results"])
    write_json(run_info, files["run"])
    plots = plots_available()
    for r in results:
        p = out / f"accuracy_{r.name}.png"
        if plots and plot_accuracy(r, p):
            files[f"accuracy_{r.name}"] = p
        if r.qualitative is not None:
            p = out / f"qualitative_{r.name}.png"
            if draw_qualitative(r.qualitative, p):
                files[f"qualitative_{r.name}"] = p
    p = out / "seconds.png"
    if plots and plot_seconds(results, p):
        files["seconds"] = p
    md = ["# compare: Deep-PT against classical trackers", ""]
    md += [f"Command: `{run_info.get('command', 'python -m compare')}`", ""]
    md += [f"Methods: {', '.join(run_info.get('methods', []))}."]
    for m, why in {**run_info.get("unavailable", {}), **run_info.get("failed", {})}.items():
        md.append(f"Left out: **{m}** ({why}).")
    md += ["",
           "Protocol: points at Harris corners and SIFT keypoints of image 1, moved by a seeded uniform offset "
           f"of up to 2 px per axis, kept where the ground truth is valid, at most {run_info.get('points')} per pair "
           f"(seed {run_info.get('seed')}). Accuracy at k px = share of *all* points whose returned position is within "
           "k px of the truth (a point a method marks lost counts with the position it returned); *kept* = share with "
           "status 1; *1 px (kept)* = 1 px accuracy of the kept points; time = wall time of one call (all points of "
           "one pair). MIS: back-projection error = distance between a point and its tracked position mapped back "
           "through the ground-truth homography; mean ± std over the kept points, inliers over all points. MIS tracks: "
           "annotated tracks started at their first visible frame and tracked frame to frame; accuracy over the "
           "visible annotated frames, survival = share of tracks never marked lost. Rectified stereo pairs (real "
           "data without tracks): points of the left image tracked into the right one; a point is on the epipolar "
           "line within k px when its returned row is within k px of its own and it moved left (disparity > 0): a "
           "necessary condition only, blind to an error along the row; points nearer the left border than the "
           "pair's largest disparity (the 99th percentile of SIFT matches') are not drawn.",
           "",
           "Rows in *italics* are the paper's published numbers (Parchami & Sayed), measured on the real KITTI 2015 "
           "training set (about 30K points) and on da Vinci sequences - not on this run's data.",
           ""]
    if run_info.get("datasets"):
        md += ["| dataset | root | items |", "|---|---|---|"]
        md += [f"| {d['name']} | `{d['root']}` | {d['items']} |" for d in run_info["datasets"]]
        md.append("")
    md.append(markdown_tables(results))
    pngs = [p.name for k, p in files.items() if p.suffix == ".png"]
    if pngs or not plots:
        md += ["## Plots", ""] + [f"![{n}]({n})" for n in pngs] + [""]
        if not plots:  # (the qualitative images are OpenCV's own drawing, there all the same)
            md += ["No accuracy or time" + NO_PLOTS[2:] + ".", ""]
    files["report"].write_text("\n".join(md))
    return files
