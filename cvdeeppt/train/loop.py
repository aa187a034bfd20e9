"""The three training stages of Deep-PT, seeded, bounded in time, checkpointed and resumable."""
from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import time
import warnings
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..model import RADIUS, DeepPT, normalize, subpixel_peak
from ..tracker import _native_bf16
from .data import HALF_RF, PairBatch, SyntheticPairs, kitti_pairs

__all__ = ["TrainConfig", "train", "point_logits"]


# smallest crop side: a query point needs its window (RADIUS) and the tower's context (HALF_RF) inside
MIN_SIZE = 2 * (HALF_RF + RADIUS) + 1


@dataclass
class TrainConfig:
    out: str = "runs/deeppt"          # checkpoints, log and the final weights go here
    seed: int = 0                     # seeds the data stream and the initial weights
    channels: int = 32                # hidden width of the feature tower
    out_channels: int = 64            # length of the feature vector
    batch_pairs: int = 12             # image pairs per step
    points: int = 128                 # query points per pair
    size: int = 128                   # side of each training crop, px
    steps: tuple = (1600, 300, 300)   # steps of stage 1 (tower), 2 (score head), 3 (detector head)
    minutes: tuple = (70.0, 8.0, 8.0)  # wall-clock bound of each stage; a stage stops at either limit
    lr: tuple = (2e-3, 1e-3, 1e-3)    # peak learning rate per stage (Adam, cosine decay)
    sigma: float = 1.0                # std (px) of the Gaussian target around the true position
    workers: int = 1                  # data worker processes
    threads: int = 0                  # torch threads for the training process (0: torch's default)
    device: str = "cpu"               # "cpu", "cuda" or "auto"
    kitti_root: str | None = None     # optional KITTI 2012/2015 training folder to mix in
    kitti_share: float = 0.5          # share of pairs drawn from KITTI when kitti_root is given
    checkpoint_minutes: float = 5.0   # how often to write the checkpoint
    amp: bool = False                 # bfloat16 autocast for the tower (fast on AMX / AVX512-BF16 CPUs, GPUs)
    init: str | None = None           # start from this weights file (fine-tuning) instead of random weights
    strong_share: float = 0.0         # share of synthetic pairs with strong geometry, often dark or blurred
    leaves: int = 0                   # dead-leaves base images added to the bundled ones
    blur_share: float = 0.0           # share of synthetic pairs blurred along their motion (see SyntheticPairs)
    layer_share: float = 0.0          # share of synthetic pairs with a foreground layer moving on its own
    flow_blur_share: float = 0.0      # share of synthetic pairs blurred pixel by pixel along their true motion
    boundary_share: float = 0.0       # share of a layered pair's query points drawn near the layer's edge
    layer_warp: float = 0.0           # a moving layer's motion also bends (smooth field, std drawn up to this px)
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        """Refuse values the training cannot use (a ``ValueError`` naming the field), before anything runs."""
        for name, lo in (("seed", 0), ("channels", 1), ("out_channels", 1), ("batch_pairs", 2), ("points", 1),
                         ("size", MIN_SIZE), ("workers", 0), ("threads", 0), ("leaves", 0)):
            _check(name, getattr(self, name), lo, None, integer=True)  # batch_pairs 2: stage 2's other pair
        _check("seed", self.seed, 0, 2 ** 64 - 1, integer=True)  # (torch.manual_seed's range)
        _check("sigma", self.sigma, 0.1, RADIUS)  # finer: the Gaussian target underflows to 0/0
        _check("checkpoint_minutes", self.checkpoint_minutes, 0, None, strict=True)
        for name in ("kitti_share", "strong_share", "blur_share", "layer_share", "flow_blur_share", "boundary_share"):
            _check(name, getattr(self, name), 0, 1)
        _check("layer_warp", self.layer_warp, 0, 1000)
        for name, integer in (("steps", True), ("minutes", False), ("lr", False)):  # (a zero lr: frozen)
            values = getattr(self, name)
            if not (isinstance(values, (tuple, list)) and len(values) == 3):
                raise ValueError(f"{name}: expected three values (stages 1, 2, 3), got {values!r}")
            for v in values:
                _check(name, v, 0, None, integer=integer)
        if self.device not in ("cpu", "cuda", "auto"):
            raise ValueError(f"device: expected 'cpu', 'cuda' or 'auto', got {self.device!r}")


def _check(name: str, value, lo: float, hi: float | None, integer: bool = False, strict: bool = False) -> None:
    """Raise a ``ValueError`` naming ``name`` unless ``value`` is a finite number (an integer with
    ``integer``) from ``lo`` (excluded with ``strict``) to ``hi`` (``None``: no upper bound)."""
    number = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if integer:
        number = number and float(value).is_integer()
    ok = number and math.isfinite(value) and (value > lo if strict else value >= lo) and (hi is None or value <= hi)
    if not ok:
        kind = "an integer" if integer else "a finite number"
        fmt = (lambda v: str(int(v))) if integer else (lambda v: f"{v:g}")
        bound = f"over {fmt(lo)}" if strict else f"at least {fmt(lo)}"
        span = bound if hi is None else f"from {fmt(lo)} to {fmt(hi)}"
        raise ValueError(f"{name}: expected {kind} {span}, got {value!r}")


def point_logits(model: DeepPT, batch: PairBatch, device: torch.device, shuffle_windows: bool = False,
                 amp: bool = False):
    """Score maps of every query point of a batch.

    Returns logits ``(N, 37, 37)``, the query feature vectors ``(N, C)``, the true offset from the
    window centre ``(N, 2)`` and ``visible`` ``(N,)``. With ``shuffle_windows`` each window comes from
    the next pair of the batch (a non-matching pair). With ``amp`` the tower runs in bfloat16
    (autocast, channels-last); the correlation is always float32.

    The logits equal ``correlate(query, gather_windows(...))`` (zero where the window leaves the
    map), computed as one dense product per pair and a gather of the logits: far cheaper to
    differentiate than gathering ``37 x 37 x C`` feature windows.
    """
    frames = torch.cat([batch.frame_t, batch.frame_t1]).to(device)
    b, k, _ = batch.query.shape
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
        if amp:
            frames = frames.contiguous(memory_format=torch.channels_last)
        feats = model.tower(normalize(frames))
    feats = feats.float()
    ft, ft1 = feats[:b], feats[b:]
    _, c, h, w = ft1.shape
    q = batch.query.to(device)  # (B, K, 2) pixel coordinates
    fq = q - HALF_RF  # pixel -> feature-map coordinates
    bidx = torch.arange(b, device=device).repeat_interleave(k)
    query = ft[bidx, :, fq[..., 1].reshape(-1), fq[..., 0].reshape(-1)]  # (N, C)
    target = ft1[(torch.arange(b, device=device) + 1) % b] if shuffle_windows else ft1
    dense = torch.bmm(query.view(b, k, c), target.flatten(2))  # (B, K, h * w)
    offsets = torch.arange(-RADIUS, RADIUS + 1, device=device)
    xs = fq[..., 0].reshape(-1, 1) + offsets[None]  # (N, 37)
    ys = fq[..., 1].reshape(-1, 1) + offsets[None]
    inside = ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]
    index = ys.clamp(0, h - 1)[:, :, None] * w + xs.clamp(0, w - 1)[:, None, :]  # (N, 37, 37)
    logits = dense.view(b * k, h * w).gather(1, index.flatten(1)).view_as(index) * inside
    offset = batch.truth.to(device).reshape(-1, 2) - q.reshape(-1, 2).float()
    return logits, query, offset, batch.visible.to(device).reshape(-1)


def _soft_target(offset: torch.Tensor, sigma: float) -> torch.Tensor:
    grid = torch.arange(-RADIUS, RADIUS + 1, device=offset.device, dtype=torch.float32)
    gx = torch.exp(-0.5 * ((grid[None] - offset[:, 0, None]) / sigma) ** 2)
    gy = torch.exp(-0.5 * ((grid[None] - offset[:, 1, None]) / sigma) ** 2)
    t = gy[:, :, None] * gx[:, None, :]
    return t / t.sum((1, 2), keepdim=True)


class _Log:
    def __init__(self, path: str) -> None:
        self.path = path

    def __call__(self, **rec) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(rec) + "\n")


def _resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class SetupError(ValueError):
    """A run that cannot start, found before any step: ``"option: reason"`` (the command names the flag)."""


# what may change between a run and its resumption: the budgets and where it runs, not what it learns from
_RESUMABLE = ("steps", "minutes", "workers", "threads", "device", "out", "checkpoint_minutes")


def _resumed_config_differs(old: dict, cfg: TrainConfig) -> list[str]:
    new = asdict(cfg)
    return [f"--{k.replace('_', '-')} {old[k]!r} there, {new[k]!r} now" for k in new
            if k not in _RESUMABLE and k in old and _plain(old[k]) != _plain(new[k])]


def _plain(value):
    return list(value) if isinstance(value, tuple) else value


def train(cfg: TrainConfig) -> str:
    """Run (or resume) all three stages; returns the path of the final weights file.

    Raises :class:`SetupError` before any step where the run cannot start (``out`` a file, CUDA asked for
    and absent, an ``init`` file that is no weights file of this architecture, a ``kitti_root`` without
    KITTI's layout, a checkpoint in ``out`` from a run with other options). A ``KeyboardInterrupt``
    (Ctrl-C) during a stage writes the checkpoint first, so the same command resumes from that step."""
    from ..weights import WeightsError, load_pretrained

    if not cfg.out:
        raise SetupError("out: expected a run folder, got ''")
    if os.path.exists(cfg.out) and not os.path.isdir(cfg.out):
        raise SetupError(f"out: {cfg.out!r} is a file, expected a run folder")
    device = _resolve_device(cfg.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise SetupError("device: 'cuda', but torch.cuda.is_available() is False here (a CPU-only torch or no GPU)")
    torch.manual_seed(cfg.seed)  # (before the model: its initial weights come from the seed)
    model = DeepPT(cfg.channels, cfg.out_channels)
    ckpt_path = os.path.join(cfg.out, "checkpoint.pt")
    state = {"stage": 1, "step": 0, "seconds": [0.0, 0.0, 0.0]}
    opt_state = None
    if os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        differs = _resumed_config_differs(ck.get("config") or {}, cfg)
        if differs:
            raise SetupError(f"out: {cfg.out!r} holds the checkpoint of a run with other options ("
                             + "; ".join(differs) + "): resume with that run's options, or give another --out")
        try:
            model.load_state_dict(ck["model"], strict=True)
        except RuntimeError:  # a checkpoint without its config (older versions), of another architecture
            raise SetupError(f"out: {cfg.out!r} holds the checkpoint of another architecture than --channels "
                             f"{cfg.channels} --out-channels {cfg.out_channels}: give another --out") from None
        state, opt_state = ck["state"], ck["optimizer"]
    elif cfg.init:
        try:
            init = load_pretrained(path=cfg.init)
        except WeightsError as exc:
            raise SetupError(f"init: {exc}") from None
        if init.config != model.config:
            raise SetupError(f"init: {cfg.init}: its config {init.config} differs from "
                             f"--channels/--out-channels {model.config}")
        model.load_state_dict(init.state_dict(), strict=True)
    try:
        kitti = kitti_pairs(cfg.kitti_root) if cfg.kitti_root else None
    except (FileNotFoundError, ValueError) as exc:
        reason = str(exc)
        named = f"--kitti-root {cfg.kitti_root!r}: "  # (kitti_pairs' own messages name the flag)
        reason = reason[len(named):] if reason.startswith(named) else reason
        raise SetupError(f"kitti_root: {cfg.kitti_root!r}: {reason}") from None
    try:
        os.makedirs(cfg.out, exist_ok=True)
    except OSError as exc:
        raise SetupError(f"out: cannot make {cfg.out!r} ({exc.strerror or exc})") from None
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    model = model.to(device)
    log = _Log(os.path.join(cfg.out, "train.log"))
    if cfg.amp and not _native_bf16(device):
        # emulated bf16 is much slower than float32 (a deeppt_fast stage-1 step took 7.7 s against 1.2 s
        # on a 2-core AVX2 CPU): said once, in the log too, and run as asked
        note = (f"--amp on {device.type} without native bfloat16 (no AVX512-BF16/AMX, or a GPU without bf16 "
                "units): emulated, several times slower than float32; leave --amp out here")
        warnings.warn(note, RuntimeWarning, stacklevel=2)
        log(warning=note)

    for stage in (1, 2, 3):
        if state["stage"] > stage:
            continue
        params = {1: model.tower.parameters(), 2: model.score.parameters(), 3: model.detector.parameters()}[stage]
        opt = torch.optim.Adam(params, lr=cfg.lr[stage - 1])
        # (at a stage's step 0 a checkpoint holds no moments of this stage: older versions wrote the finished
        # stage's there, which do not fit this stage's parameters)
        if opt_state is not None and state["stage"] == stage and state["step"] > 0:
            opt.load_state_dict(opt_state)
        opt_state = None
        data = SyntheticPairs(cfg.batch_pairs, cfg.points, cfg.size, seed=cfg.seed * 1000 + stage,
                              start=state["step"], kitti=kitti, kitti_share=cfg.kitti_share,
                              strong_share=cfg.strong_share, leaves=cfg.leaves, blur_share=cfg.blur_share,
                              layer_share=cfg.layer_share, flow_blur_share=cfg.flow_blur_share,
                              boundary_share=cfg.boundary_share, layer_warp=cfg.layer_warp)
        loader = DataLoader(data, batch_size=None, num_workers=cfg.workers,
                            persistent_workers=False, prefetch_factor=4 if cfg.workers else None)
        total, budget = cfg.steps[stage - 1], cfg.minutes[stage - 1] * 60
        start_time = time.time() - state["seconds"][stage - 1]
        last_ckpt = time.time()
        bar = tqdm(total=total, initial=state["step"], desc=f"stage {stage}", dynamic_ncols=True)
        model.train(stage == 1)
        stats: dict[str, float] = {}
        try:
            for batch in loader:
                step = state["step"]
                elapsed = time.time() - start_time
                if step >= total or elapsed >= budget:
                    break
                frac = max(step / total, elapsed / budget)
                for g in opt.param_groups:
                    g["lr"] = cfg.lr[stage - 1] * 0.5 * (1 + math.cos(math.pi * min(frac, 1.0)))
                loss, stats = _stage_step(stage, model, batch, device, cfg)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                state["step"] = step + 1
                state["seconds"][stage - 1] = time.time() - start_time
                bar.update(1)
                bar.set_postfix({k: f"{v:.3f}" for k, v in stats.items()})
                if step % 20 == 0:
                    log(stage=stage, step=step, seconds=round(state["seconds"][stage - 1], 1),
                        lr=opt.param_groups[0]["lr"], **{k: round(v, 4) for k, v in stats.items()})
                if time.time() - last_ckpt > cfg.checkpoint_minutes * 60:
                    _save_checkpoint(ckpt_path, model, opt, state, cfg)
                    last_ckpt = time.time()
        except KeyboardInterrupt:  # Ctrl-C: keep the steps done (a step cut short is done again on resume)
            _save_checkpoint(ckpt_path, model, opt if state["step"] > 0 else None, state, cfg)
            log(stage=stage, interrupted=True, step=state["step"], seconds=round(state["seconds"][stage - 1], 1))
            bar.close()
            raise
        bar.close()
        log(stage=stage, done=True, steps=state["step"], seconds=round(state["seconds"][stage - 1], 1),
            **{k: round(v, 4) for k, v in stats.items()})
        state["stage"], state["step"] = stage + 1, 0
        # no optimizer state: the next stage trains other parameters with a fresh optimizer (a resume there
        # loading this stage's moments into it failed on their shapes)
        _save_checkpoint(ckpt_path, model, None, state, cfg)

    weights = os.path.join(cfg.out, "deeppt.pt")
    model.eval()
    torch.save({"config": model.config, "state_dict": {k: v.cpu() for k, v in model.state_dict().items()}},
               weights)
    with open(weights, "rb") as f:
        digest = hashlib.sha256(f.read()).hexdigest()
    with open(os.path.join(cfg.out, "summary.json"), "w") as f:
        json.dump({"config": asdict(cfg), "seconds": state["seconds"], "sha256": digest}, f, indent=1)
    return weights


def _save_checkpoint(path: str, model, opt, state, cfg: TrainConfig) -> None:
    """Model, optimizer (``None`` between stages), progress and the run's options, written atomically."""
    tmp = path + ".tmp"
    torch.save({"model": model.state_dict(), "optimizer": None if opt is None else opt.state_dict(), "state": state,
                "config": asdict(cfg)}, tmp)
    os.replace(tmp, path)


def _stage_step(stage: int, model: DeepPT, batch: PairBatch, device, cfg: TrainConfig):
    if stage == 1:
        logits, _, offset, visible = point_logits(model, batch, device, amp=cfg.amp)
        keep = visible & (offset.abs().max(1).values <= RADIUS - 0.5)
        logits, offset = logits[keep], offset[keep]
        target = _soft_target(offset, cfg.sigma)
        loss = -(target * F.log_softmax(logits.flatten(1), 1).view_as(target)).sum((1, 2)).mean()
        with torch.no_grad():
            est, _ = subpixel_peak(logits)
            err = (est - offset).norm(dim=1)
        return loss, {"loss": loss.item(), "acc1": (err <= 1).float().mean().item(),
                      "median": err.median().item()}

    with torch.no_grad():
        model.tower.eval()
        shuffle = stage == 2
        logits, query, offset, visible = point_logits(model, batch, device, amp=cfg.amp)
        est, _ = subpixel_peak(logits)
        err = (est - offset).norm(dim=1)
        in_window = offset.abs().max(1).values <= RADIUS
        if stage == 2:
            # a third of the points are matched against another pair's window: true non-matches
            mis_logits, _, _, _ = point_logits(model, batch, device, shuffle_windows=shuffle, amp=cfg.amp)
            n = logits.shape[0]
            swap = torch.rand(n, device=device) < 1 / 3
            logits = torch.where(swap[:, None, None], mis_logits, logits)
            label = (visible & in_window & (err <= 2.0) & ~swap).float()
        else:
            label = (visible & in_window & (err <= 1.0)).float()
    if stage == 2:
        prob = torch.softmax(logits.flatten(1), 1).view_as(logits)
        out = model.score(prob, logits.flatten(1).max(1).values)
    else:
        out = model.detector(query)
    pos = label.mean().clamp(0.05, 0.95)
    weight = torch.where(label > 0, 0.5 / pos, 0.5 / (1 - pos))
    loss = F.binary_cross_entropy_with_logits(out, label, weight=weight)
    with torch.no_grad():
        pred = out > 0
        bal = 0.5 * ((pred & (label > 0)).float().sum() / label.sum().clamp(min=1)
                     + (~pred & (label == 0)).float().sum() / (label == 0).float().sum().clamp(min=1))
    return loss, {"loss": loss.item(), "bal_acc": bal.item(), "pos": label.mean().item()}
