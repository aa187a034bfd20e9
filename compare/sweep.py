"""``python -m compare.sweep``: one benchmark run per value of Deep-PT's options, then the difference.

::

    python -m compare.sweep --vary coarse_floor=1 --vary "fallback_spread=2 fallback_affine=4" \\
        [--vary-file FILE] [--out DIR] [python -m compare arguments: datasets, --methods, --option ...]

Runs ``python -m compare`` with the given arguments once as they are (the base, into ``DIR/base``) and
once per variant with the variant's ``KEY=VALUE`` options added (a variant's value wins over an
``--option`` of the base; into ``DIR/<the variant's options joined by +>``), then prints
:mod:`compare.diff`'s table of every variant against the base and writes it to ``DIR/diff.md`` and
``DIR/diff.json``. Every run gets the same data, points and seed. A run whose folder already holds the
results of the same benchmark (its ``run.json`` records a command that reads as the same arguments and
options, and the same weights files' sha256) is not run again, so an interrupted sweep picks up where it
stopped; after a change of the code, give another ``--out``. ``--vary-file`` reads one variant per line
(``#`` starts a comment). A progress bar runs over the runs; each run's printed tables go to its
folder's ``stdout.txt``.

Exit status: 0; 2 for a bad argument or option (the message names it) or a sweep without a Deep-PT
method among ``--methods``; otherwise the status of the first run that failed.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import shlex
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

from tqdm import tqdm

from .__main__ import build_parser as compare_parser
from .__main__ import main as compare_main
from .diff import differences, load_run, markdown
from .methods import options_json, parse_deep_options
from .report import make_out_folder

__all__ = ["main", "build_parser", "variant_folder", "read_variants"]

BASE = "base"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m compare.sweep",
        description="One python -m compare run per variant of Deep-PT's options (plus the base run without them) "
                    "and the table of their differences. Other arguments go to python -m compare.")
    p.add_argument("--vary", action="append", default=[], metavar="'KEY=VALUE [KEY=VALUE ...]'",
                   help="a variant: tracker options (as --option's) added to the base run; may be given several times")
    p.add_argument("--vary-file", metavar="FILE", default=None, help="variants, one per line (# comments)")
    p.add_argument("--out", metavar="DIR", default="compare_results/sweep",
                   help="one folder per run, and diff.md / diff.json (default compare_results/sweep/)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def read_variants(text: str) -> List[List[str]]:
    """Lines of ``KEY=VALUE`` words (``#`` comments, blank lines skipped) -> one list of words per variant."""
    out = []
    for line in text.splitlines():
        words = line.split("#", 1)[0].split()
        if words:
            out.append(words)
    return out


def variant_folder(words: Sequence[str]) -> str:
    """The folder name of a variant: its words joined by ``+`` (path separators replaced by ``_``)."""
    return "+".join(words).replace("/", "_").replace("\\", "_")


def _identity(argv: Sequence[str]) -> Optional[Dict[str, object]]:
    """What makes two ``python -m compare`` command lines the same benchmark (None if they do not parse):
    every argument but ``--out`` / ``--no-progress``, the methods as a set, the options as a dict."""
    try:
        with contextlib.redirect_stderr(io.StringIO()):  # argparse's own complaint is not ours to print
            ns = compare_parser().parse_args(list(argv))
        key = vars(ns)
        key.pop("out"), key.pop("no_progress")
        key["option"] = options_json(parse_deep_options(key["option"]))
        key["methods"] = sorted(set(key["methods"]))
        return key
    except (SystemExit, ValueError):
        return None


def _weights_now(info: Dict[str, object], weights: Optional[str]) -> bool:
    """The weights a recorded run used (``run.json``'s sha256s) are the ones the run would use now."""
    import hashlib

    from cvdeeppt.weights import WEIGHTS

    want = {"deep_weights": hashlib.sha256(Path(weights).read_bytes()).hexdigest() if weights else WEIGHTS["deeppt"][1],
            "deep_fast_weights": WEIGHTS["deeppt_fast"][1]}
    return all(not isinstance(info.get(k), dict) or info[k].get("sha256") == v for k, v in want.items())


def _done(folder: Path, argv: Sequence[str]) -> bool:
    """``folder`` holds the results of the benchmark that ``argv`` runs (the same arguments and options,
    the same weights files by their sha256)."""
    try:
        info = json.loads((folder / "run.json").read_text())
        results = json.loads((folder / "results.json").read_text())
        # a run that evaluated nothing (compare's exit 1) is not done: run again, it says why again
        if not any(isinstance(sub, dict) and any(sub.values()) for ds in results.values() for sub in ds.values()):
            return False
        words = shlex.split(info["command"])
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return False
    if words[:3] != ["python", "-m", "compare"]:
        return False
    mine = _identity(argv)
    if mine is None or _identity(words[3:]) != mine:
        return False
    try:
        return _weights_now(info, mine["weights"])
    except (ImportError, OSError, KeyError):  # weights that cannot be read now: run it again, which says why
        return False


def _check_values(options: Dict[str, object]) -> None:
    """Raise ``ValueError`` (cvdeeppt's ``InputError``) for option values the tracker refuses; nothing
    where cvdeeppt cannot be imported (the base run then says so)."""
    try:
        from cvdeeppt.tracker import _check_options
    except ImportError:
        return
    _check_options(dict(options))


def main(argv: Optional[List[str]] = None) -> int:
    """Run the sweep; returns the exit status (see the module docstring)."""
    args, rest = build_parser().parse_known_args(argv)
    cargs = compare_parser().parse_args(rest)  # a bad benchmark argument exits 2 here, as python -m compare
    variants = [v.split() for v in args.vary]
    where = ["--vary"] * len(variants)  # how the messages name each variant's source
    if args.vary_file is not None:
        try:
            from_file = read_variants(Path(args.vary_file).read_text())
        except (OSError, UnicodeDecodeError) as e:
            print(f"--vary-file {args.vary_file}: cannot be read ({e})", file=sys.stderr)
            return 2
        variants += from_file
        where += [f"--vary-file {args.vary_file}:"] * len(from_file)
    where = [w for w, v in zip(where, variants) if v]
    variants = [v for v in variants if v]
    if not variants:
        print("python -m compare.sweep: no variant (--vary KEY=VALUE or --vary-file FILE)", file=sys.stderr)
        return 2
    if not any(m.startswith("deep") for m in cargs.methods):
        print("python -m compare.sweep: no Deep-PT method among --methods, so no variant would change anything",
              file=sys.stderr)
        return 2
    runs: List[Tuple[str, List[str]]] = [(BASE, [])]
    try:
        base_options = parse_deep_options(cargs.option)
        _check_values(base_options)  # on its own first: a bad base value is not a variant's fault
    except ValueError as e:
        print(e if str(e).startswith("--option") else f"--option: {e}", file=sys.stderr)
        return 2
    for words, source in zip(variants, where):
        try:
            # the values too, as the tracker will check them: a bad one is found before the base run, not after
            _check_values({**base_options, **parse_deep_options(words)})
        except ValueError as e:
            print(f"{source} {' '.join(words)}: {e}", file=sys.stderr)
            return 2
        name = variant_folder(words)
        if name in (n for n, _ in runs):
            print(f"{source} {' '.join(words)}: given twice (or it names the base run's folder)", file=sys.stderr)
            return 2
        runs.append((name, words))
    why = make_out_folder(args.out)
    if why:
        print(f"--out {args.out}: {why}", file=sys.stderr)
        return 2
    out = Path(args.out)
    for name, words in tqdm(runs, unit="run", disable=args.no_progress, leave=False, file=sys.stderr):
        folder = out / name
        run_argv = list(rest) + [a for kv in words for a in ("--option", kv)] + ["--out", str(folder), "--no-progress"]
        if _done(folder, run_argv):
            tqdm.write(f"compare.sweep: {name}: {folder} holds this run already; not run again", file=sys.stderr)
            continue
        folder.mkdir(parents=True, exist_ok=True)
        with open(folder / "stdout.txt", "w") as f, contextlib.redirect_stdout(f):
            rc = compare_main(run_argv)
        if rc != 0:
            print(f"python -m compare.sweep: the run {name} failed (exit {rc}); the sweep stops", file=sys.stderr)
            return rc
    diff = differences(load_run(out / BASE), [load_run(out / name) for name, _ in runs[1:]])
    text = markdown(diff)
    (out / "diff.md").write_text(text)
    (out / "diff.json").write_text(json.dumps(diff, indent=2) + "\n")
    print(text, end="")
    print(f"\nwritten to {out}/: one folder per run, diff.md, diff.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
