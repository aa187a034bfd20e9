"""``python -m compare.diff BASE RUN [RUN ...]``: what changed between benchmark runs.

Each argument is an output folder of ``python -m compare`` (its ``results.json`` and ``run.json``).
For every run after the first, and every method and dataset the run shares with ``BASE``, prints the
change of the main accuracy figures in percentage points: within 1 / 2 / 3 px (``acc1`` to ``acc3``),
the share kept (status 1) and the kept points' share within 3 px (``acc3_kept``) on flow and homography
sets, the inliers within 3 / 5 px on MIS sets, on stereo pairs the points within 1 / 3 px of their row at a
positive disparity (``epi1``, ``epi3``).
``BASE``'s own figures head the table. A run is named by the ``--option`` values it has and ``BASE``
lacks (``run.json``'s ``deep_options``), else by its folder. This is how an option's alternatives are
compared: one ``python -m compare ... --option KEY=VALUE`` run per value against the run without it,
on the same data, points and seed.

Prints markdown; ``--out FILE`` also writes it there, ``--json FILE`` the numbers. Exit status 0, or
2 when a folder is not a benchmark's output (the message names it) or the runs share no figure.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

__all__ = ["main", "build_parser", "load_run", "run_label", "differences", "markdown"]

# main subset -> the figures compared there (label, key in results.json)
FIGURES = {"all": (("1 px", "acc1"), ("2 px", "acc2"), ("3 px", "acc3"), ("kept", "kept"),
                   ("kept 3 px", "acc3_kept")),
           "homography": (("inl. 3 px", "inlier3"), ("inl. 5 px", "inlier5"), ("kept", "kept")),
           "epipolar": (("row 1 px", "epi1"), ("row 3 px", "epi3"), ("kept", "kept"))}


class RunError(ValueError):
    """A folder that is not a benchmark's output; the message names it."""


def load_run(folder) -> Dict[str, object]:
    """``{"folder", "results", "options"}`` of one ``python -m compare`` output folder."""
    folder = Path(folder)
    try:
        results = json.loads((folder / "results.json").read_text())
        info = json.loads((folder / "run.json").read_text())
    except (OSError, ValueError) as e:
        raise RunError(f"{folder}: expected an output folder of python -m compare (results.json and run.json), "
                       f"got {type(e).__name__}: {e}") from None
    if not isinstance(results, dict) or not isinstance(info, dict):
        raise RunError(f"{folder}: expected JSON objects in results.json and run.json")
    # results.json: {dataset: {subset: {method: figures}}}; run.json's deep_options: {key: value}
    if not all(isinstance(sub, dict) and all(isinstance(m, dict) for m in sub.values()) for sub in results.values()):
        raise RunError(f"{folder}: expected results.json to map each dataset to subsets of methods' figures")
    options = info.get("deep_options") or {}
    if not isinstance(options, dict):
        raise RunError(f"{folder}: expected run.json's deep_options to be an object, got {type(options).__name__}")
    setting = {k: info.get(k) for k in SETTING}
    if isinstance(setting["datasets"], list):  # by name and size: a root typed otherwise is the same data
        setting["datasets"] = [{k: d.get(k) for k in ("name", "items")} if isinstance(d, dict) else d
                               for d in setting["datasets"]]
    return {"folder": str(folder), "results": results, "options": dict(options), "setting": setting}


#: run.json's entries that make two runs the same benchmark but for their options (diff warns where they differ)
SETTING = ("points", "seed", "max_motion", "kitti_gt", "lk_params", "datasets", "deep_weights", "deep_fast_weights")


def setting_differences(base: Dict[str, object], run: Dict[str, object]) -> List[str]:
    """The :data:`SETTING` entries in which ``run`` differs from ``base`` (runs of older versions may lack some)."""
    a, b = base.get("setting", {}), run.get("setting", {})
    return [k for k in SETTING if a.get(k) is not None and b.get(k) is not None and a[k] != b[k]]


def run_label(run: Dict[str, object], base: Dict[str, object]) -> str:
    """The ``--option`` values ``run`` has and ``base`` has not (``KEY=VALUE``, comma-joined lists), else its folder."""
    def text(v):
        return ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v) if isinstance(v, list) else (
            f"{v:g}" if isinstance(v, float) else str(v).lower() if isinstance(v, bool) else str(v))

    changed = [f"{k}={text(v)}" for k, v in run["options"].items() if base["options"].get(k, object()) != v]
    changed += [f"{k} default" for k in base["options"] if k not in run["options"]]
    return " ".join(changed) or Path(run["folder"]).name


def _figures(results: Dict, dataset: str, method: str) -> Optional[Tuple[str, Dict[str, Optional[float]]]]:
    for subset, figures in FIGURES.items():
        v = results.get(dataset, {}).get(subset, {}).get(method)
        if isinstance(v, dict):
            return subset, {key: v.get(key) for _, key in figures}
    return None


def differences(base: Dict[str, object], runs: Sequence[Dict[str, object]]) -> Dict[str, object]:
    """``{"datasets", "methods", "base": {method: {dataset: figures}}, "runs": [{"label", "folder",
    "changes": {method: {dataset: figures}}}]}``: base figures as shares, changes in percentage points
    (None where a figure is missing in either run)."""
    datasets = list(base["results"])
    methods: List[str] = []
    for ds in datasets:
        for sub in base["results"][ds].values():
            methods += [m for m in sub if m not in methods]
    out = {"datasets": datasets, "methods": [], "base": {}, "runs": []}
    for m in methods:
        got = {ds: f for ds in datasets if (f := _figures(base["results"], ds, m)) is not None}
        if got:
            out["methods"].append(m)
            out["base"][m] = {ds: f[1] for ds, f in got.items()}
    for run in runs:
        changes = {}
        for m in out["methods"]:
            row = {}
            for ds, fig in out["base"][m].items():
                other = _figures(run["results"], ds, m)
                if other is None:
                    continue
                row[ds] = {k: None if fig[k] is None or other[1].get(k) is None else 100 * (other[1][k] - fig[k])
                           for k in fig}
            if row:
                changes[m] = row
        out["runs"].append({"label": run_label(run, base), "folder": run["folder"], "changes": changes})
    return out


def _keys(diff: Dict[str, object], ds: str) -> Tuple[Tuple[str, str], ...]:
    for m in diff["methods"]:
        if ds in diff["base"][m]:
            figs = diff["base"][m][ds]
            return next(f for f in FIGURES.values() if all(k in figs for _, k in f))
    return ()


def markdown(diff: Dict[str, object]) -> str:
    """One table per method: a row for ``BASE`` (its figures, %) and one per run (the change, points)."""
    lines: List[str] = []
    datasets = [ds for ds in diff["datasets"] if _keys(diff, ds)]
    for m in diff["methods"]:
        lines += [f"### {m}", ""]
        head = ["run"] + [f"{ds} {' / '.join(label for label, _ in _keys(diff, ds))}" for ds in datasets]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

        def cells(figs, ds, signed):
            if figs is None or ds not in figs:
                return "—"
            return " / ".join("—" if figs[ds][k] is None else (f"{figs[ds][k]:+.1f}" if signed else
                                                                f"{100 * figs[ds][k]:.1f}") for _, k in _keys(diff, ds))

        lines.append("| base (%) | " + " | ".join(cells(diff["base"][m], ds, False) for ds in datasets) + " |")
        for run in diff["runs"]:
            lines.append(f"| {run['label']} | " + " | ".join(cells(run["changes"].get(m), ds, True)
                                                            for ds in datasets) + " |")
        lines.append("")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m compare.diff",
                                description="Change of the main accuracy figures (percentage points) of benchmark "
                                            "runs against a base run; each argument an output folder of "
                                            "python -m compare.")
    p.add_argument("base", metavar="BASE", help="the run the others are measured against")
    p.add_argument("runs", metavar="RUN", nargs="+", help="runs to compare with BASE")
    p.add_argument("--out", metavar="FILE", default=None, help="also write the markdown here")
    p.add_argument("--json", metavar="FILE", default=None, help="write the numbers here")
    return p


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    for flag, target in (("--out", args.out), ("--json", args.json)):  # checked before the tables are printed
        if target and (Path(target).is_dir() or not Path(target).parent.is_dir()):
            print(f"python -m compare.diff: {flag} {target}: expected a file in an existing folder", file=sys.stderr)
            return 2
    try:
        base = load_run(args.base)
        runs = [load_run(r) for r in args.runs]
    except RunError as e:
        print(f"python -m compare.diff: {e}", file=sys.stderr)
        return 2
    for run in runs:
        other = setting_differences(base, run)
        if other:
            print(f"python -m compare.diff: warning: {run['folder']} is not the same benchmark as {args.base} "
                  f"(run.json: its {', '.join(other)} {'differs' if len(other) == 1 else 'differ'}), so the "
                  "differences are not the options' alone", file=sys.stderr)
    diff = differences(base, runs)
    if not diff["methods"] or not any(r["changes"] for r in diff["runs"]):
        print(f"python -m compare.diff: the runs share no method and dataset with {args.base}", file=sys.stderr)
        return 2
    text = markdown(diff)
    print(text, end="")
    try:
        if args.out:
            Path(args.out).write_text(text)
        if args.json:
            Path(args.json).write_text(json.dumps(diff, indent=2) + "\n")
    except OSError as e:
        print(f"python -m compare.diff: cannot write {e.filename} ({e.strerror or e})", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
