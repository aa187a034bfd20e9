"""``python -m cvdeeppt.train.average A.pt B.pt [...] --out C.pt``: the weight average of Deep-PT runs.

Averaging the weights of fine-tunes that start from the same weights (a "model soup", Wortsman et
al., 2022) keeps much of what each learnt: the shipped ``deeppt.pt`` is the average of the previous
weights and a fine-tune of them (see its MODEL_CARD). Every floating-point tensor is the mean of the
inputs' (batch-norm statistics included); integer tensors (batch-norm step counts) are the last
input's. The inputs must share one architecture (their ``config``).
"""
from __future__ import annotations

import argparse
import hashlib
import os

import torch

from ..weights import WeightsError, load_pretrained

__all__ = ["average_weights", "main"]


def average_weights(paths, out: str) -> str:
    """Write the average of the weights files ``paths`` (two or more) to ``out``; return its sha256.

    Raises
    ------
    ValueError
        For fewer than two files.
    WeightsError
        For a file that is not a Deep-PT weights file, or files of different architectures.
    """
    paths = [str(p) for p in paths]
    if len(paths) < 2:
        raise ValueError(f"paths: expected at least two weights files, got {len(paths)}")
    models = [load_pretrained(path=p) for p in paths]
    for p, m in zip(paths[1:], models[1:]):
        if m.config != models[0].config:
            raise WeightsError(f"weights: {p} has config {m.config}, {paths[0]} has {models[0].config}; "
                               "only the same architecture can be averaged")
    states = [m.state_dict() for m in models]
    avg = {}
    for k, v in states[-1].items():
        if v.is_floating_point():
            avg[k] = (sum(s[k].double() for s in states) / len(states)).to(v.dtype)
        else:
            avg[k] = v.clone()
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    torch.save({"config": models[0].config, "state_dict": avg}, out)
    with open(out, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python -m cvdeeppt.train.average", description=__doc__.splitlines()[0])
    p.add_argument("weights", nargs="+", help="weights files written by python -m cvdeeppt.train (two or more)")
    p.add_argument("--out", required=True, help="file to write the average to")
    args = p.parse_args(argv)
    if len(args.weights) < 2:  # (the function's own message names its parameter, paths)
        p.error(f"argument weights: expected at least two weights files, got {len(args.weights)}")
    if os.path.isdir(args.out) or not args.out:  # (checked before the files are read)
        p.error(f"argument --out: expected a file name, got {args.out!r}")
    try:
        digest = average_weights(args.weights, args.out)
    except (ValueError, WeightsError) as exc:
        p.error(str(exc))
    print(f"average of {len(args.weights)} files written to {args.out} (sha256 {digest})")


if __name__ == "__main__":
    main()
