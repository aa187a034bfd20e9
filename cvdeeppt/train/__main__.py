"""``python -m cvdeeppt.train``: train (or resume) the three Deep-PT stages."""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from .loop import SetupError, TrainConfig, train


def _triple(kind):
    def parse(text: str):
        parts = [kind(p) for p in text.split(",")]
        if len(parts) != 3:
            raise argparse.ArgumentTypeError(f"expected three comma-separated values, got {text!r}")
        return tuple(parts)
    return parse


def _bounded(lo: float, hi: float):
    """An argparse type: a finite float in [lo, hi]."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not lo <= value <= hi:  # (NaN fails too)
            raise argparse.ArgumentTypeError(f"expected a number from {lo:g} to {hi:g}, got {text!r}")
        return value
    return parse


_share = _bounded(0.0, 1.0)


def main(argv=None) -> None:
    d = TrainConfig()
    p = argparse.ArgumentParser(prog="python -m cvdeeppt.train", description=__doc__)
    p.add_argument("--out", default=d.out, help="run folder: checkpoint.pt, train.log, deeppt.pt")
    p.add_argument("--seed", type=int, default=d.seed, help=f"seeds the weights and the data, 0 to 2**64 - 1 "
                                                               f"(default {d.seed})")
    p.add_argument("--channels", type=int, default=d.channels,
                   help=f"width of the tower's hidden layers (default {d.channels}; deeppt_fast: 16)")
    p.add_argument("--out-channels", type=int, default=d.out_channels,
                   help=f"feature vector length (default {d.out_channels}; deeppt_fast: 32)")
    p.add_argument("--batch-pairs", type=int, default=d.batch_pairs,
                   help=f"synthetic pairs per step, at least 2 (default {d.batch_pairs})")
    p.add_argument("--points", type=int, default=d.points, help=f"query points per pair (default {d.points})")
    p.add_argument("--size", type=int, default=d.size, help=f"side of the crops, px (default {d.size})")
    p.add_argument("--steps", type=_triple(int), default=d.steps, help="steps of stages 1,2,3")
    p.add_argument("--minutes", type=_triple(float), default=d.minutes, help="time bound of stages 1,2,3")
    p.add_argument("--lr", type=_triple(float), default=d.lr,
                   help="peak learning rates of stages 1,2,3 (Adam, cosine decay; default "
                        + ",".join(f"{v:g}" for v in d.lr) + ")")
    p.add_argument("--sigma", type=float, default=d.sigma,
                   help=f"std of stage 1's Gaussian target around the true position, px (default {d.sigma:g})")
    p.add_argument("--workers", type=int, default=d.workers,
                   help=f"data worker processes, 0: in the training process (default {d.workers})")
    p.add_argument("--threads", type=int, default=d.threads,
                   help="torch threads of the training process (default 0: torch's own choice)")
    p.add_argument("--device", default=d.device, choices=["cpu", "cuda", "auto"],
                   help=f"where to train; auto: CUDA when available (default {d.device})")
    p.add_argument("--kitti-root", default=None, help="KITTI 2012/2015 folder with training/ to mix in")
    p.add_argument("--kitti-share", type=_share, default=d.kitti_share,
                   help=f"with --kitti-root: share of the pairs drawn from KITTI (default {d.kitti_share:g})")
    p.add_argument("--amp", action="store_true",
                   help="bfloat16 autocast for the tower (AMX / AVX512-BF16 CPUs, GPUs; emulated elsewhere, "
                        "several times slower than float32: warns)")
    p.add_argument("--init", default=None, help="weights file to fine-tune from (same architecture)")
    p.add_argument("--strong-share", type=_share, default=d.strong_share,
                   help="share of synthetic pairs with strong geometry, often dark or motion-blurred")
    p.add_argument("--leaves", type=int, default=d.leaves,
                   help="dead-leaves base images (shapes filled with patches of the others) to add")
    p.add_argument("--blur-share", type=_share, default=d.blur_share,
                   help="share of synthetic pairs smeared along their motion, often defocused or hazy")
    p.add_argument("--layer-share", type=_share, default=d.layer_share,
                   help="share of synthetic pairs with a textured foreground layer moving on its own")
    p.add_argument("--flow-blur-share", type=_share, default=d.flow_blur_share,
                   help="share of synthetic pairs blurred pixel by pixel along their own true motion")
    p.add_argument("--boundary-share", type=_share, default=d.boundary_share,
                   help="share of a layered pair's query points drawn within 9 px of the moving layer's edge")
    p.add_argument("--layer-warp", type=_bounded(0.0, 1e3), default=d.layer_warp,
                   help="with --layer-share: a moving layer's own motion also bends by a smooth field whose "
                        "control vectors' standard deviation is drawn up to this many px (0 to 1000; a deforming "
                        "figure)")
    args = p.parse_args(argv)
    try:
        cfg = TrainConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(TrainConfig)
                             if hasattr(args, f.name)})
    except ValueError as e:  # "field: expected ..., got ...": named as the option
        name, _, reason = str(e).partition(": ")
        p.error(f"argument --{name.replace('_', '-')}: {reason}")
    try:
        path = train(cfg)
    except SetupError as e:  # "option: ...": named as the flag
        name, _, reason = str(e).partition(": ")
        p.error(f"argument --{name.replace('_', '-')}: {reason}")
    except KeyboardInterrupt:
        ckpt = os.path.join(cfg.out, "checkpoint.pt")
        print("interrupted" + (f": {ckpt} holds the steps done; the same command resumes from them"
                               if os.path.exists(ckpt) else " before the first checkpoint"), file=sys.stderr)
        raise SystemExit(130) from None
    print(f"weights written to {path}")


if __name__ == "__main__":
    main()
