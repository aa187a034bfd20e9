"""The Deep-PT predictor: owns the model, the device, the pyramids, the feature cache, coordinates.

Coordinates are (x, y) pixels with (0, 0) the centre of the top-left pixel, as in OpenCV. Level ``L``
of the pyramid is ``cv2.pyrDown`` applied ``L`` times, so a level-0 position ``p`` sits at
``p / 2**L`` there.
"""
from __future__ import annotations

import contextlib
import functools
import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from . import _opencv
from .model import RADIUS, RECEPTIVE_FIELD, WINDOW, DeepPT, normalize, subpixel_peak
from .selector import FEATURES, DisSelector, load_selector, read_selector
from .weights import load_pretrained

__all__ = ["DEFAULTS", "MODEL_DEFAULTS", "DeepTracker", "TrackResult"]

HALF_RF = RECEPTIVE_FIELD // 2
# feature vectors per detector-head batch on the CPU: its activations stay in cache (4096: 2 to 4 times
# faster than batches of ``tile_pixels``, the same numbers); other devices take ``tile_pixels``
DETECT_BATCH = 1 << 12

DEFAULTS = {
    "score_threshold": 0.5,   # status 0 when the tracking score (sigmoid of the score head) is below (0.5:
                              # the head's decision boundary, trained on balanced true and false matches)
    "trust_threshold": 0.75,  # a match scoring at least this is trusted: a neighbour for the neighbour search
                              # and a voter for its region, neither searched again with resized features
                              # nor moved by the fallback (whose motion comes from found points)
    "fb_check": 1.0,          # > 0: status 0 unless tracking back from the result returns within this (px)
    "weak_check": 4.0,        # > 0: a found point scoring under trust_threshold keeps status 1 only where its
                              # motion is within this (px, larger coordinate) of the median motion of its
                              # `neighbours` nearest trusted points (it stays where it went; 0, neighbours 0
                              # or no other trusted point: off; resized matches are not checked)
    "level_step": 1,          # coarse-to-fine searches every this many levels from the top down to
    "coarse_floor": 2,        # this level (the top level at least), then level 0 (3, 2, 0 for maxLevel 3:
                              # level 1's map would cost a quarter of level 0's tower, level 2's a sixteenth;
                              # the defaults were level_step 2 and floor 1 before: 3, 1, 0)
    "keep_initial": False,    # also search around the initial guess at every level below the top
    "klt_hypothesis": False,  # also search, at level 0, around where pyramidal Lucas-Kanade went
    "neighbours": 8,          # > 0: also search, at level 0, around the median motion of this many nearest
                              # other points whose first match is trusted (0: off)
    "fallback": True,         # a point left not found (status 0) with a score under trust_threshold is placed
                              # by the motion of its `neighbours` nearest found points (refined by LK);
                              # not a region's resized match nor a point weak_check withdrew: those stay
    "fallback_spread": 4.0,   # ... their median motion where they agree: the median of their flows' distances
                              # (larger coordinate) from their median flow is at most this (px)
    "fallback_affine": 2.0,   # > 0: the fallback also fits an affine motion to those neighbours' flows (a surface
                              # turning or zooming), used where the median of its residuals (larger coordinate)
                              # is at most this (px) and under half the neighbours' spread (fallback_spread's
                              # measure), and at least 5 neighbours are found (never with `neighbours` under 5);
                              # where both guesses apply, each is refined (with `refine`) and the one
                              # with the higher matcher logit wins (0: the median motion only)
    "fallback_levels": 1,     # pyramid levels of the Lucas-Kanade step refining the fallback's guesses (cv2's
                              # maxLevel; the guess is near, more levels let the step wander off to another minimum)
    "neighbour_pool": 4096,   # at most this many points (evenly subsampled) serve as neighbours (trusted ones,
                              # or found ones for the fallback) and as a region's voters
    "scales": (0.8, 1.25),    # points still under trust_threshold are searched again with frame t resized by
                              # each of these factors (a surface shrinking or growing between the frames);
                              # the highest tracking score wins. (): off
    "scale_threshold": 0.9,   # ... and such a match stands only where the point is found and its score
                              # reaches this (the best of several searches needs a higher bar)
    "scale_votes": 32,        # ... except where a region votes for a factor: of this many nearest points
                              # (the point among them), more are matched reliably (score, texture, window)
                              # with frame t resized by it than without, by over `scale_margin`; there the
                              # resized match stands (status by the usual checks) and is kept, not the
                              # fallback's guess, where it is not found (scale is a surface's; 0: off)
    "scale_margin": 4.0,      # ... (votes; 0: any factor with more votes than no resizing wins; the regions
                              # are the scale_votes nearest among at most neighbour_pool points)
    "dis_check": 0.5,         # > 0: after the fallback, a point moves to where cv2's DIS dense flow (preset
                              # MEDIUM, computed both ways) takes it where DIS's backward flow returns within
                              # this (px, larger coordinate) and the win_size patch there correlates (NCC)
                              # with the point's by at least dis_margin more than at the tracker's result;
                              # its status stays (0: off)
    "dis_margin": 0.05,       # ... (NCC difference, in [-1, 1] units)
    "dis_agree": 1.0,         # > 0: ... or, whatever the NCC, where DIS's motion is nearer the median motion of
                              # the point's `neighbours` nearest found points than the tracker's is, by more
                              # than this (px, larger coordinate; 0: off)
    "dis_saturation": 250,    # ... and only where neither patch (the point's, DIS's) holds a pixel at or above
                              # this grey level: a specular highlight stays put while the surface under it
                              # moves, and draws both DIS and the correlation to it (256: no such check)
    "dis_select": 0.7,        # > 0: where the packaged model has a learned selector (cvdeeppt.selector), it
                              # decides instead of dis_check's backward test, dis_margin and dis_agree: a point
                              # inside both patches' saturation check moves to DIS's position where the
                              # selector's probability that DIS is nearer the truth exceeds this (0, or a model
                              # without one, packaged or given as DeepTracker's selectors: those rules;
                              # dis_check 0 still turns the DIS hypothesis off)
    "dis_fine": 0.7,          # > 0: with dis_select, also DIS at its finest scale 0 (preset MEDIUM otherwise, both
                              # ways), judged by the model's second selector (packaged, or given as DeepTracker's
                              # selectors); that position stands where its probability exceeds this and the first
                              # selector's (0: off; a model without one: off)
    "refine": True,           # final Lucas-Kanade step seeded by the deep estimate
    "refine_levels": 2,       # pyramid levels of that Lucas-Kanade step (cv2's maxLevel)
    "refine_norm": 1.0,       # > 0: it runs on images normalised to local mean 0 and contrast 1 (Gaussian
                              # weights of this sigma, px), so a change of gain or bias does not bias it
    "refine_max_shift": 24.0,  # the refinement is kept only where it moves the point at most this far (px)
    "refine_fb": 0.75,        # > 0: and only where Lucas-Kanade back from it returns within this (px)
    "refine_iterations": 10,  # that step iterates at most this many times and stops at the latest once it moves
    "refine_epsilon": 0.03,   # less than this (px), whatever `criteria` asks (cv2's count and epsilon, as
                              # lk_track's 10 and 0.03: a polish of the deep estimate, tuned at them; cv2's
                              # default 30 and 0.01 let it drift onto other minima)
    "refine_logit_drop": 6.0,  # and, where it moves the point over 1 px, only where the matcher's logit there
                               # is at most this under its logit at the deep estimate (1e9: no such check;
                               # not applied to the scale search's matches, refined on the resized frame)
    "dense_pixels": 1 << 15,  # where windows are gathered (not match_tile's tiles), levels up to this many
                              # pixels are correlated densely with all points
    "tile_dense_pixels": 1 << 12,  # ... and where they are matched by tiles, levels up to this many (above
                                   # it tiles are cheaper on the CPU)
    "precision": "auto",      # "fp32", "bf16", "mixed" (fp32 tower and matching, feature maps kept in fp16:
                              # half the memory), or "auto": bf16 where the device computes it natively,
                              # else mixed
    "point_chunk": 4096,      # points carried through the pyramid together (bounds memory)
    "feature_budget_mb": 2048.0,  # pairs whose feature pyramids exceed this are tracked in blocks on crops
    "chunk": 128,             # points per window gather (small enough to stay in cache: fastest)
    "match_tile": 64,         # > 0: where matching computes in fp32 on the CPU, the windows on the map of points
                              # whose search centres share a tile of this many px (per level) are correlated
                              # together, one matrix product with the map region they cover, not gathered one
                              # by one (0: always gathered; bf16 and CUDA always gather)
    "tile_pixels": 3 << 16,   # the tower runs over strips of about this many output pixels (bounds memory; strips
                              # that stay in cache run faster than 1 << 19 did on an AVX2 CPU, see the README)
    "lazy_tile": 32,          # > 0: a level's feature map is computed by tiles of this many px, only those the
                              # searches reach (few points on a large image: the same vectors, less tower),
                              # the others when something asks for them (0: always the whole map)
    "lazy_share": 0.9,        # ... and all its missing tiles at once where those asked for would cost this share
                              # of their tower (the tiles' margins included)
    "cache_size": 2,          # images whose feature pyramids are kept (keyed by content hash)
    "min_level_size": 24,     # a pyramid level is built only while both sides are at least this
}


# A packaged model's own values of options whose best value differs between the models (measured like
# DEFAULTS on the benchmark's pairs, compare/TUNING.md); they replace DEFAULTS' for that model, and a
# caller's options replace both. A model instance (not a packaged name) takes DEFAULTS.
MODEL_DEFAULTS: dict[str, dict] = {
    "deeppt": {},
    # 64 against 32: +0.4 to +0.7 point on Sintel clean for deeppt_fast, -0.6 to -1.2 there for deeppt
    "deeppt_fast": {"scale_votes": 64},
}


@dataclass
class TrackResult:
    """Per-point outputs of :meth:`DeepTracker.track` (``N`` points)."""

    points: np.ndarray  # (N, 2) float32 (x, y) in frame t+1
    found: np.ndarray   # (N,) bool
    score: np.ndarray   # (N,) float32 tracking score in [0, 1]
    min_eig: np.ndarray  # (N,) float32 cv2's minimum-eigenvalue measure of each point's patch (points just
    # outside the image too, where cv2 measures them; 0 where it does not: non-finite, window off the padded image)


@contextlib.contextmanager
def _no_autocast():
    """The caller's ``torch.autocast`` (CPU or CUDA) turned off, where it is on: the tracker's dtypes are
    those of its ``precision`` (under an enclosing autocast its index writes failed on mixed dtypes,
    float16 moved points by up to 0.6 px, and the fused tower's self-check failed)."""
    with contextlib.ExitStack() as stack:
        for kind in ("cpu", "cuda"):
            if _autocast_on(kind):
                stack.enter_context(torch.autocast(kind, enabled=False))
        yield


def _autocast_on(kind: str) -> bool:
    """``torch.is_autocast_enabled(kind)``, which takes a device type from torch 2.4 on; before, the CPU's
    and CUDA's own queries."""
    try:
        return torch.is_autocast_enabled(kind)
    except TypeError:
        return torch.is_autocast_cpu_enabled() if kind == "cpu" else torch.is_autocast_enabled()


def _inference(method):
    """``torch.inference_mode`` and :func:`_no_autocast` around a tracker method."""
    @functools.wraps(method)
    def run(*args, **kwargs):
        with torch.inference_mode(), _no_autocast():
            return method(*args, **kwargs)
    return run


def _own_copy(model: DeepPT) -> DeepPT:
    """A float32 CPU ``DeepPT`` of ``model``'s config holding a copy of its weights, and nothing else of
    it (its hooks, attributes, gradients, device and mode stay the caller's).

    Each of the network's tensors is read from the module by its name, so a layer under a
    parametrization (``weight_norm``) or pruning gives the weight it computes, and extra buffers of the
    caller's are left out. Raises :class:`~cvdeeppt.InputError` where a tensor is missing or misshapen.
    """
    from .api import InputError
    from .weights import _assembled

    with torch.device("meta"):
        want = DeepPT(**model.config).state_dict()
    state = {}
    for key, meta in want.items():
        try:
            value = functools.reduce(getattr, key.split("."), model)
        except AttributeError:
            value = None
        if not isinstance(value, torch.Tensor) or value.shape != meta.shape or value.is_meta:
            raise InputError(f"model: expected a DeepPT holding its {key} ({tuple(meta.shape)}, with values), got "
                             + ("none" if not isinstance(value, torch.Tensor) else
                                f"a {value.device.type} tensor of shape {tuple(value.shape)}"))
        state[key] = value.detach().to("cpu", copy=True)
    return _assembled(model.config, state)


def _resolve_device(device) -> torch.device:
    if device is None:
        return torch.device("cpu")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


def _local_norm(gray: np.ndarray, sigma: float) -> np.ndarray:
    """``gray`` with local mean 0 and contrast 1 (Gaussian window ``sigma``), as uint8 ``128 + 40 z``.

    Invariant to ``a * gray + b`` (a > 0) up to rounding; contrast is floored at 2 grey levels so flat
    regions are not blown up into noise.
    """
    g = gray.astype(np.float32)
    mean = cv2.GaussianBlur(g, (0, 0), sigma)
    var = cv2.GaussianBlur(g * g, (0, 0), sigma) - mean * mean
    z = (g - mean) / np.sqrt(np.maximum(var, 4.0))
    return np.clip(128 + 40 * z, 0, 255).astype(np.uint8)


def _unscaled(scale) -> bool:
    """True for the plain search (scale 1); a scale search passes a factor per point (an array)."""
    return not isinstance(scale, np.ndarray)


def _rows(scale, rows):
    """Per-point factors ``scale`` restricted to ``rows`` (a slice or indices); 1 stays 1."""
    return scale if _unscaled(scale) else scale[rows]


def _boxes(centre: np.ndarray, radius: int, h: int, w: int) -> np.ndarray:
    """Inclusive boxes ``(n, 4)`` int ``(x0, y0, x1, y1)`` on an ``h x w`` map of the windows of ``radius``
    around the integer pixels nearest ``centre`` ``(n, 2)``, as :meth:`DeepTracker._search` clips them."""
    c = np.rint(centre)
    cx, cy = np.clip(c[:, 0], -RADIUS, w - 1 + RADIUS), np.clip(c[:, 1], -RADIUS, h - 1 + RADIUS)
    return np.stack([np.clip(cx - radius, 0, w - 1), np.clip(cy - radius, 0, h - 1),
                     np.clip(cx + radius, 0, w - 1), np.clip(cy + radius, 0, h - 1)], 1).astype(np.int64)


#: widths (in tiles) of the crops that :func:`_crops` cuts runs of tiles into: few distinct tower inputs, so
#: the allocator reuses their blocks (a new shape per call grows the heap by the activations' size)
_CROP_TILES = (4, 2, 1)


def _crops(grid: np.ndarray) -> list[tuple[int, int, int]]:
    """The marked tiles of the bool ``grid``, exactly, as ``(row, column, width)`` crops (in tiles) along
    its rows: each run cut into widths of :data:`_CROP_TILES`, widest first."""
    out = []
    for r in np.flatnonzero(grid.any(1)):
        row = np.concatenate([[False], grid[r], [False]])
        edges = np.flatnonzero(row[1:] != row[:-1])
        for a, b in zip(edges[::2], edges[1::2]):
            a = int(a)
            while a < b:
                k = next(k for k in _CROP_TILES if k <= b - a)
                out.append((int(r), a, k))
                a += k
    return out


def _crops_cost(grid: np.ndarray, t: int) -> int:
    """The tower's input pixels for the marked ``t``-px tiles of ``grid`` (:func:`_crops`, margins included)."""
    return sum((t + 2 * HALF_RF) * (k * t + 2 * HALF_RF) for _, _, k in _crops(grid))


def _capped(criteria, iterations: int, epsilon: float) -> tuple:
    """cv2 termination ``criteria`` with at most ``iterations`` iterations and an epsilon of at least
    ``epsilon`` (a count or epsilon the type leaves out is cv2's default for it, 30 and 0.01)."""
    kind, count, eps = criteria
    count = count if kind & cv2.TERM_CRITERIA_COUNT else 30
    eps = eps if kind & cv2.TERM_CRITERIA_EPS else 0.01
    return cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, min(int(count), iterations), max(float(eps), epsilon)


# the DIS hypothesis gets images with both sides at least this: smaller ones are padded (reflected) at the
# bottom and right (OpenCV 5.1's DIS rejects images under about 9 px and crashes on some under 16 px high)
_DIS_MIN_SIDE = 32
# rows per cv2.remap call (its maps must stay under SHRT_MAX rows and columns)
_REMAP_ROWS = 1 << 14


def _remap(img: np.ndarray, mx: np.ndarray, my: np.ndarray, border: int) -> np.ndarray:
    """``img`` bilinearly sampled at ``(mx, my)`` (n, m) float32, in row blocks cv2.remap accepts."""
    parts = [cv2.remap(img, mx[a:a + _REMAP_ROWS], my[a:a + _REMAP_ROWS], cv2.INTER_LINEAR, borderMode=border)
             for a in range(0, len(mx), _REMAP_ROWS)]
    return np.concatenate(parts).reshape(len(mx), mx.shape[1], *img.shape[2:])


def _sample(field: np.ndarray, at: np.ndarray) -> np.ndarray:
    """``field`` (H, W, C) float32 bilinearly sampled at ``at`` (n, 2) (x, y), the border replicated: (n, C)."""
    xy = at.astype(np.float32)
    return _remap(field, xy[:, :1].copy(), xy[:, 1:].copy(), cv2.BORDER_REPLICATE).reshape(len(at), -1)


def _patches(gray: np.ndarray, centres: np.ndarray, win_size) -> np.ndarray:
    """The ``win_size`` (w, h) patches of ``gray`` (float32) centred on ``centres`` (n, 2), bilinear, the
    border reflected: (n, h * w) float32."""
    w, h = win_size
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32) - (w - 1) / 2, np.arange(h, dtype=np.float32) - (h - 1) / 2)
    c = centres.astype(np.float32)
    mx, my = c[:, :1, None] + gx[None], c[:, 1:, None] + gy[None]  # (n, h, w): rows of w samples
    return _remap(gray, mx.reshape(-1, w), my.reshape(-1, w), cv2.BORDER_REFLECT_101).reshape(len(c), h * w)


def _holds(mask: np.ndarray, centres: np.ndarray, win_size) -> np.ndarray:
    """Whether the ``win_size`` (w, h) patch around each of ``centres`` (n, 2), with every pixel its
    bilinear samples touch (the border clamped), holds a True pixel of ``mask`` (H, W): (n,) bool."""
    h, w = mask.shape
    total = cv2.integral(mask.astype(np.uint8))  # (h + 1, w + 1) int32: sums of the pixels above and left
    half = (np.asarray(win_size, np.float64) - 1) / 2
    lo = np.floor(centres - half).astype(np.int64)
    hi = np.floor(centres + half).astype(np.int64) + 1  # (bilinear: the pixel after the last sample's floor)
    x0, y0 = np.clip(lo[:, 0], 0, w - 1), np.clip(lo[:, 1], 0, h - 1)
    x1, y1 = np.clip(hi[:, 0], 0, w - 1) + 1, np.clip(hi[:, 1], 0, h - 1) + 1
    return (total[y1, x1] - total[y0, x1] - total[y1, x0] + total[y0, x0]) > 0


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Normalised cross-correlation of the rows of ``a`` and ``b`` (n, m): (n,) in [-1, 1] (0 for a flat row)."""
    a = a - a.mean(1, keepdims=True)
    b = b - b.mean(1, keepdims=True)
    return (a * b).sum(1) / np.sqrt((a * a).sum(1) * (b * b).sum(1) + 1e-6)


def _check_gray(name: str, img) -> None:
    from .api import InputError, _describe

    if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 2 and img.size > 0):
        raise InputError(f"{name}: expected a non-empty (H, W) uint8 grey image, got {_describe(img)}")


_PRECISIONS = ("auto", "fp32", "bf16", "mixed")  # values of the precision option
_PRECISION_TEXT = "'auto', 'fp32', 'bf16' or 'mixed'"
# int options for which 0 is allowed
_ZERO_OK = ("dense_pixels", "tile_dense_pixels", "neighbours", "scale_votes", "refine_levels", "fallback_levels",
            "match_tile", "lazy_tile")
_MAXIMA = {"scale_votes": 256,  # options with an upper bound (memory: a row of indices per point;
           "match_tile": 1024,  # a tile's product: its points times its region;
           "lazy_tile": 4096,   # a tile's tower input;
           "lazy_share": 1.0,   # a share;
           "dis_saturation": 256,  # a grey level, 256: no pixel is saturated;
           "dis_select": 1.0,  # a probability;
           "dis_fine": 1.0}  # a probability)
# the fallback's affine fit: the ridge on its linear part (px^2; among 0.3 to 300 on the shared pairs, 1 to 3
# equal and best) and the largest gradient of the motion it believes (px per px; a steeper fit comes from
# nearly collinear neighbours, not from a surface; 0.5 cost 0.2 point on Sintel, 1 nothing)
_AFFINE_RIDGE = 1.0
_AFFINE_MAX_GRADIENT = 1.0
# ... and how much better than their median it must explain the neighbours' motions: its residual under this
# share of their spread (else, as under a plain shift, it only extrapolates their errors; among 0.25, 0.5, 1)
_AFFINE_GAIN = 0.5
# px added to a candidate neighbour's distance per unit of its point index: breaks exact ties (float64
# distances; 10 million points add at most 1e-5 px)
_TIE_BREAK = 1e-12


def _check_options(options: dict) -> None:
    """Names from :data:`DEFAULTS`; values of the default's kind (numbers finite and >= 0, counts >= 1,
    ``scales`` a tuple or list of factors in [0.25, 4] other than 1)."""
    from .api import InputError, _describe

    unknown = set(options) - set(DEFAULTS)
    if unknown:
        raise InputError(f"DeepTracker: unknown options {sorted(unknown)}; known: {sorted(DEFAULTS)}")
    for key, value in options.items():
        default = DEFAULTS[key]
        if isinstance(default, tuple):  # scales
            ok = isinstance(value, (tuple, list)) and all(
                isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
                and 0.25 <= v <= 4 and v != 1 for v in value)
            if not ok:
                raise InputError(f"DeepTracker: option {key}: expected a tuple of factors in [0.25, 4] other "
                                 f"than 1, got {_describe(value)}")
            continue
        if isinstance(default, bool):
            ok = isinstance(value, (bool, np.bool_))
        elif isinstance(default, str):
            ok = value in _PRECISIONS
        elif isinstance(default, int):
            ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_)) \
                and (0 if key in _ZERO_OK else 1) <= value <= _MAXIMA.get(key, value)
        else:
            ok = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_)) \
                and bool(np.isfinite(value)) and 0 <= value <= _MAXIMA.get(key, value)
        if not ok:
            kind = {bool: "a bool", str: _PRECISION_TEXT, int: "an int >= 1"}.get(type(default), "a finite float >= 0")
            if key in _ZERO_OK:
                kind = "an int >= 0"
            if key in _MAXIMA:
                kind += f" and <= {_MAXIMA[key]}"
            raise InputError(f"DeepTracker: option {key}: expected {kind}, got {_describe(value)}")


def _resolve_precision(precision: str, device: torch.device) -> tuple[torch.dtype, torch.dtype]:
    """``(compute, store)`` dtypes: the tower's and the matching's, and the kept feature maps'."""
    if precision == "fp32":
        return torch.float32, torch.float32
    if precision == "bf16":
        return torch.bfloat16, torch.bfloat16
    if precision == "mixed":
        return torch.float32, torch.float16
    if precision != "auto":
        raise ValueError(f"DeepTracker: precision must be {_PRECISION_TEXT}, got {precision!r}")
    return (torch.bfloat16, torch.bfloat16) if _native_bf16(device) else (torch.float32, torch.float16)


def _native_bf16(device: torch.device) -> bool:
    """Whether ``device`` computes bf16 in hardware: a CUDA GPU with bf16 units (not emulation), or a CPU
    with AVX512-BF16 or AMX under oneDNN (oneDNN's own bf16 check also accepts plain AVX512, emulated)."""
    if device.type == "cuda":
        with torch.cuda.device(device):
            try:
                return bool(torch.cuda.is_bf16_supported(including_emulation=False))
            except TypeError:  # a torch without the argument
                return bool(torch.cuda.is_bf16_supported())
    if device.type != "cpu" or not torch.backends.mkldnn.is_available():
        return False
    try:
        return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())
    except AttributeError:  # a torch without those queries: oneDNN's
        try:
            return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
        except (AttributeError, RuntimeError):
            return False


class _Tower:
    """The inference form of the feature tower: batch norm folded, channels last, ``dtype``.

    On CPUs with oneDNN each convolution and its ReLU run as one fused primitive (about 2x faster
    in bf16); it is used only after it reproduced the plain module on a test input.
    """

    def __init__(self, tower, device: torch.device, dtype: torch.dtype) -> None:
        self.seq = tower.fused().to(device, dtype, memory_format=torch.channels_last)
        self.dtype = dtype
        self.convs = [m for m in self.seq if isinstance(m, torch.nn.Conv2d)]
        self.fused = device.type == "cpu" and torch.backends.mkldnn.is_available()
        if self.fused:
            x = torch.randn(1, 1, 24, 40, generator=torch.Generator().manual_seed(0)).to(device)
            try:
                with torch.inference_mode():
                    ok = torch.allclose(self(x).float(), self._plain(x).float(), rtol=1e-2, atol=1e-2)
            except (RuntimeError, AttributeError, TypeError):
                ok = False
            self.fused = ok

    def _plain(self, x: torch.Tensor) -> torch.Tensor:
        return self.seq(x.to(self.dtype).contiguous(memory_format=torch.channels_last))

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """``(1, 1, H, W)`` normalised float32 image -> ``(1, C, H - 18, W - 18)`` features (``dtype``)."""
        if not self.fused:
            return self._plain(x)
        x = x.to(self.dtype).contiguous(memory_format=torch.channels_last)
        conv = torch.ops.mkldnn._convolution_pointwise
        for i, c in enumerate(self.convs):
            act = "relu" if i < len(self.convs) - 1 else "none"
            x = conv(x, c.weight, c.bias, [0, 0], [1, 1], [1, 1], 1, act, [], "")
        return x


class _Pyramid:
    """Grey pyramid of one image and its lazily computed per-level feature maps."""

    def __init__(self, gray: np.ndarray) -> None:
        self.levels = [gray]
        self.features: dict[int, torch.Tensor] = {}
        # levels whose map is computed by tiles: True where a tile is not computed yet (a level whose map is
        # complete has no entry)
        self.missing: dict[int, np.ndarray] = {}
        self.normalized: dict[float, np.ndarray] = {}
        self.resized: dict[float, _Pyramid] = {}  # by factor (see rescaled)
        self.factor = (1.0, 1.0)  # (x, y) size factor from the image this pyramid was resized from
        self.lock = threading.RLock()  # re-entrant: features() builds levels while holding it

    def rescaled(self, factor: float) -> _Pyramid:
        """The pyramid of level 0 resized by ``factor`` (made once per factor, kept with this one).

        Its ``factor`` holds the exact (x, y) ratio of the sizes: a position ``p`` in this pyramid is
        ``(p + 0.5) * factor - 0.5`` in the resized one.
        """
        with self.lock:
            pyr = self.resized.get(factor)
            if pyr is None:
                h, w = self.levels[0].shape
                size = (max(1, round(w * factor)), max(1, round(h * factor)))
                img = cv2.resize(self.levels[0], size, interpolation=cv2.INTER_AREA if factor < 1 else cv2.INTER_LINEAR)
                pyr = _Pyramid(img)
                pyr.factor = (size[0] / w, size[1] / h)
                self.resized[factor] = pyr
            return pyr

    def local_norm(self, sigma: float) -> np.ndarray:
        """Level 0 under :func:`_local_norm` (computed once per sigma)."""
        with self.lock:
            if sigma not in self.normalized:
                self.normalized[sigma] = _local_norm(self.levels[0], sigma)
            return self.normalized[sigma]

    def level(self, i: int) -> np.ndarray:
        with self.lock:  # threads share cached pyramids: each level is built once
            while len(self.levels) <= i:
                self.levels.append(cv2.pyrDown(self.levels[-1]))
            return self.levels[i]


def _fingerprint(net: torch.nn.Module) -> str:
    """sha256 of a model's state: every tensor's name, dtype, shape and bytes, in order."""
    h = hashlib.sha256()
    for key, value in net.state_dict().items():
        v = value.detach().cpu().contiguous().reshape(-1)
        h.update(f"{key}:{v.dtype}:{tuple(value.shape)};".encode())
        h.update(v.view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


_PACKAGED_FINGERPRINTS: dict[str, tuple[dict, str]] = {}  # packaged name -> (config, fingerprint), as loaded
_PACKAGED_LOCK = threading.Lock()


def _packaged_name(net) -> str | None:
    """The packaged model (a key of :data:`cvdeeppt.weights.WEIGHTS`) whose weights the ``DeepPT``
    instance ``net`` holds exactly (the same config and tensors, wherever they are), or None: such an
    instance, as :func:`cvdeeppt.load_pretrained` gives, tracks as that name does."""
    from .weights import WEIGHTS

    if not isinstance(net, DeepPT):
        return None
    with _PACKAGED_LOCK:
        for name in WEIGHTS:
            if name not in _PACKAGED_FINGERPRINTS:
                packaged = load_pretrained(name)
                _PACKAGED_FINGERPRINTS[name] = (packaged.config, _fingerprint(packaged))
    mine = None
    for name, (config, fingerprint) in _PACKAGED_FINGERPRINTS.items():
        if net.config == config:
            mine = _fingerprint(net) if mine is None else mine
            if mine == fingerprint:
                return name
    return None


def _own_selectors(selectors, net: DeepPT, name: str | None) -> tuple:
    """``DeepTracker``'s ``selectors`` argument as ``(first, fine)`` :class:`DisSelector` (``fine`` may be
    None), each file read and checked: fitted for DIS's preset MEDIUM (the first) and its finest scale 0
    (the second) and for the weights of ``net`` (the ``weights_fingerprint`` that ``python -m
    cvdeeppt.train.selector`` records; a packaged model's selector by the ``model_sha256`` of packaged
    model ``name``); a file must hold one of the two. A ``DisSelector`` built in code, without either
    record, is taken as it is."""
    from .api import InputError, _describe  # here: api imports this module
    from .weights import WEIGHTS, WeightsError

    expected = "a selector file, a DisSelector, or a (first, fine) pair of them (fine may be None)"
    items = [selectors] if isinstance(selectors, (str, bytes, DisSelector)) or hasattr(selectors, "__fspath__") \
        else selectors
    if not isinstance(items, (list, tuple)) or not 1 <= len(items) <= 2 or items[0] is None:
        raise InputError(f"selectors: expected {expected}, got {_describe(selectors)}")
    out, fingerprint = [], None
    for k, item in enumerate(list(items) + [None] * (2 - len(items))):
        from_file = isinstance(item, str) or hasattr(item, "__fspath__")
        if item is None or isinstance(item, DisSelector):
            sel, source = item, "the DisSelector given"
        elif from_file:
            sel, source = read_selector(item), repr(str(item))
        else:
            raise InputError(f"selectors[{k}]: expected a selector file (str or path) or a DisSelector, "
                             f"got {_describe(item)}")
        if sel is not None:
            prov, want = sel.provenance, (None, 0)[k]
            if not isinstance(prov, dict) or not isinstance(prov.get("weights_fingerprint", ""), str):
                raise WeightsError(f"selectors[{k}]: {source} has no readable provenance (a dict with the "
                                   "weights_fingerprint string python -m cvdeeppt.train.selector records)")
            if from_file and "weights_fingerprint" not in prov and "model_sha256" not in prov:
                raise WeightsError(f"selectors[{k}]: {source} does not record the weights it was fitted for "
                                   "(python -m cvdeeppt.train.selector --weights writes that)")
            if "finest_scale" in prov and prov["finest_scale"] != want:
                role = ("the first (fitted without --finest-scale: DIS at preset MEDIUM)",
                        "the second (fitted with --finest-scale 0)")[k]
                raise WeightsError(f"selectors[{k}]: {source} was fitted for DIS at finest scale "
                                   f"{prov['finest_scale']}; it is given as {role}")
            if "weights_fingerprint" in prov:
                fingerprint = _fingerprint(net) if fingerprint is None else fingerprint
                if prov["weights_fingerprint"] != fingerprint:
                    raise WeightsError(f"selectors[{k}]: {source} was fitted for other weights (fingerprint "
                                       f"{prov['weights_fingerprint'][:16]}...), not this model's "
                                       f"({fingerprint[:16]}...)")
            elif "model_sha256" in prov and (name is None or WEIGHTS[name][1] != prov["model_sha256"]):
                raise WeightsError(f"selectors[{k}]: {source} was fitted for packaged model "
                                   f"{prov.get('model')!r}, not for this model ({name or 'other weights'})")
        out.append(sel)
    return tuple(out)


class DeepTracker:
    """Dense Deep-PT features per image and pyramid level, batched sparse tracking, detection.

    Parameters
    ----------
    model : str or DeepPT
        Name of packaged weights (``"deeppt"``, or the lighter ``"deeppt_fast"``) or a model instance
        (one holding exactly a packaged model's weights tracks as that name: its :data:`MODEL_DEFAULTS`
        and learned DIS selectors; others take :data:`DEFAULTS` and the DIS rules). An instance is
        copied, as float32 on ``device``: the tracker tracks with its weights as they are now, and the
        caller's module is left as it was (mode, device, dtype).
    device : None, "cpu", "cuda", "auto" or torch.device
        ``None`` is the CPU; ``"auto"`` takes CUDA when available.
    selectors : None, path, DisSelector, or a (first, fine) pair of them
        The learned DIS selectors (``dis_select``, and ``dis_fine``'s where a second is given): None, a
        packaged model's own (none for other weights, which then take the DIS rules); or selector files
        that ``python -m cvdeeppt.train.selector --weights ...`` fitted for these weights (checked:
        :class:`~cvdeeppt.WeightsError` where a file was fitted for other weights or the other DIS
        candidate).
    **options
        Overrides of :data:`DEFAULTS` (and of a packaged model's :data:`MODEL_DEFAULTS`).
    """

    def __init__(self, model="deeppt", device=None, *, selectors=None, **options) -> None:
        from .api import _check_model_device  # here: api imports this module

        _check_model_device(model, device, trackers=False)
        _check_options(options)
        # the packaged model it is: by name, or an instance holding exactly its weights (load_pretrained's)
        self.name: str | None = model if isinstance(model, str) else _packaged_name(model)
        own = MODEL_DEFAULTS.get(self.name, {})
        self.options = {**DEFAULTS, **own, **options}
        self.options["scales"] = tuple(float(f) for f in self.options["scales"])  # the caller's list stays theirs
        self.device = _resolve_device(device)
        # a model instance is copied: the caller's module keeps its mode, device, dtype and weights' future
        # (the tracker holds these weights as they are now; the functions' model= builds a new tracker when
        # the instance's weights change), and a float64 or bf16 one tracks as float32
        net = load_pretrained(model) if isinstance(model, str) else _own_copy(model)
        # the learned deep-vs-DIS choice (dis_select): the caller's, else the packaged model's (None for other
        # weights); and the choice of DIS at finest scale 0 (dis_fine)
        self.selector: DisSelector | None = None
        self.fine_selector: DisSelector | None = None
        if selectors is not None:
            self.selector, self.fine_selector = _own_selectors(selectors, net, self.name)
        elif self.name:
            self.selector, self.fine_selector = load_selector(self.name), load_selector(self.name, fine=True)
        net = net.eval()
        self.net: DeepPT = net.to(self.device)
        # the tower's and the matching's dtype, and the kept feature maps' (half the memory in "mixed")
        self.dtype, self.store_dtype = _resolve_precision(self.options["precision"], self.device)
        self.tower = self._built_tower()
        self._cache: OrderedDict[str, _Pyramid] = OrderedDict()
        self._cache_lock = threading.Lock()
        self._scratch = threading.local()  # per-thread reusable buffers (see _window_buffer)
        self._own_selectors_given = selectors is not None

    def _built_tower(self) -> _Tower:
        """The inference form of the tower, built and self-checked with the caller's torch state kept out
        (an enclosing autocast failed the fused kernels' check, a device context misplaced its test input)."""
        with torch.device("cpu"), _no_autocast():
            return _Tower(self.net.tower, self.device, self.dtype)

    def __getstate__(self) -> dict:
        """For pickle and copy.deepcopy (a spawned DataLoader worker, say): everything but the locks, the
        threads' buffers, the cache of feature pyramids, which a copy starts without, and the tower's
        inference form, which a copy builds (and checks) again where it is unpickled."""
        state = dict(self.__dict__)
        for name in ("_cache", "_cache_lock", "_scratch", "tower"):
            state.pop(name)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._cache = OrderedDict()
        self._cache_lock = threading.Lock()
        self._scratch = threading.local()
        self.tower = self._built_tower()

    def __repr__(self) -> str:
        """The model, the device, the precision it resolved to and the options that differ from the
        model's defaults, e.g. ``DeepTracker('deeppt_fast', device='cpu', precision='auto' (float32,
        maps float16), dis_fine=0)``."""
        model = repr(self.name) if self.name else "DeepPT({}) (own weights)".format(
            ", ".join(f"{k}={v}" for k, v in self.net.config.items()))
        base = {**DEFAULTS, **MODEL_DEFAULTS.get(self.name, {})}
        base["scales"] = tuple(float(f) for f in base["scales"])
        changed = [f"{k}={v!r}" for k, v in self.options.items() if k != "precision" and v != base[k]]
        kept = str(self.store_dtype).replace("torch.", "")
        dtype = str(self.dtype).replace("torch.", "") + (f", maps {kept}" if self.store_dtype != self.dtype else "")
        parts = [model, f"device={str(self.device)!r}", f"precision={self.options['precision']!r} ({dtype})"]
        if self._own_selectors_given:
            parts.append("selectors=(given)")
        return "DeepTracker(" + ", ".join(parts + changed) + ")"

    # -- features --------------------------------------------------------------------------------
    def pyramid(self, gray: np.ndarray) -> _Pyramid:
        """The cached pyramid of ``gray`` (H, W) uint8, keyed by a hash of its content.

        A cached pyramid's own level-0 copy (``pyramid(x).levels[0]``, read-only) is recognised by
        identity, without hashing it again.
        """
        with self._cache_lock:
            for key, pyr in self._cache.items():
                if pyr.levels[0] is gray:
                    self._cache.move_to_end(key)
                    return pyr
        own = np.array(gray, copy=True, order="C")  # hashed and kept: another thread may refill ``gray``
        own.setflags(write=False)  # the identity lookup above relies on nobody writing to it
        key = hashlib.blake2b(own.data, digest_size=16, person=b"%dx%d" % own.shape[:2]).hexdigest()
        with self._cache_lock:
            pyr = self._cache.get(key)
            if pyr is None:
                pyr = _Pyramid(own)
                self._cache[key] = pyr
                while len(self._cache) > self.options["cache_size"]:
                    self._cache.popitem(last=False)
            else:
                self._cache.move_to_end(key)
        return pyr

    def clear_cache(self) -> None:
        """Forget every cached pyramid and feature map (the next call computes them again) and the
        threads' scratch buffers."""
        with self._cache_lock:
            self._cache.clear()
            self._scratch = threading.local()

    @_inference
    def features(self, pyr: _Pyramid, level: int, boxes: np.ndarray | None = None) -> torch.Tensor:
        """Feature map ``(h, w, C)`` (channels last) of pyramid level ``level``, one vector per pixel.

        ``boxes`` ``(n, 4)`` int ``(x0, y0, x1, y1)``, inclusive, on the map: the map need hold the tower's
        output only there (elsewhere it may be zeros until a later call asks for it). With ``lazy_tile``,
        such a level is computed by tiles, those the boxes touch, where they cost under ``lazy_share`` of
        the tower's work for all tiles still missing (valid convolutions: each tile's vectors are those of
        the whole map). ``None``: all of it.
        """
        with pyr.lock:
            fmap = pyr.features.get(level)
            missing = pyr.missing.get(level)
            if fmap is not None and missing is None:
                return fmap
            img = pyr.level(level)
            t = self.options["lazy_tile"]
            if fmap is None:  # nothing computed yet
                missing = np.ones((-(-img.shape[0] // t), -(-img.shape[1] // t)) if t > 0 else (1, 1), bool)
            need = missing
            if boxes is not None and missing.size > 1:
                need = missing & self._touched(boxes, missing.shape, t)
                # tiles cost their margins, a whole map none: where the tiles asked for cost nearly as much
                # as all those missing, all of them
                rest = (img.shape[0] + 2 * HALF_RF) * (img.shape[1] + 2 * HALF_RF) if fmap is None else \
                    _crops_cost(missing, t)
                if _crops_cost(need, t) >= self.options["lazy_share"] * rest:
                    need = missing
            if fmap is None and need is missing:
                fmap = pyr.features[level] = self._dense(img)
                return fmap
            if fmap is None:
                fmap = pyr.features[level] = torch.zeros(
                    img.shape + (self.net.config["out_channels"],), device=self.device, dtype=self.store_dtype)
                pyr.missing[level] = missing
            if need.any():
                self._fill(img, fmap, need, t)
                if need is missing:
                    pyr.missing.pop(level, None)
                else:
                    pyr.missing[level] = missing & ~need
        return fmap

    @staticmethod
    def _touched(boxes: np.ndarray, grid: tuple[int, int], t: int) -> np.ndarray:
        """Bool ``grid`` of the ``t``-px tiles that the inclusive boxes ``(n, 4)`` overlap."""
        b = np.asarray(boxes, np.int64) // t
        gh, gw = grid
        x0, y0 = np.clip(b[:, 0], 0, gw - 1), np.clip(b[:, 1], 0, gh - 1)
        x1, y1 = np.clip(b[:, 2], 0, gw - 1) + 1, np.clip(b[:, 3], 0, gh - 1) + 1
        marks = np.zeros((gh + 1, gw + 1), np.int64)  # 2-d differences, summed up below
        np.add.at(marks, (y0, x0), 1)
        np.add.at(marks, (y0, x1), -1)
        np.add.at(marks, (y1, x0), -1)
        np.add.at(marks, (y1, x1), 1)
        return marks.cumsum(0).cumsum(1)[:gh, :gw] > 0

    def _fill(self, img: np.ndarray, fmap: torch.Tensor, need: np.ndarray, t: int) -> None:
        """The tower over the ``t``-px tiles of ``img`` marked in ``need``, written into ``fmap``: crops of the
        reflect-padded image (:func:`_crops`; padded further past the last row and column of tiles, so
        every crop of a width has one shape), batched by width in powers of two up to about
        ``tile_pixels`` input pixels per tower call (few distinct shapes)."""
        h, w = img.shape
        gh, gw = need.shape
        padded = cv2.copyMakeBorder(img, HALF_RF, HALF_RF, HALF_RF, HALF_RF, cv2.BORDER_REFLECT_101)
        padded = np.pad(padded, ((0, gh * t - h), (0, gw * t - w)))  # (only outputs off the image see it)
        by_width: dict[int, list[tuple[int, int]]] = {}
        for r, c, k in _crops(need):
            by_width.setdefault(k, []).append((r * t, c * t))
        for k, corners in by_width.items():
            ch, cw = t + 2 * HALF_RF, k * t + 2 * HALF_RF
            most = 1 << max(0, (self.options["tile_pixels"] // (ch * cw)).bit_length() - 1)
            a = 0
            while a < len(corners):
                n = min(most, 1 << ((len(corners) - a).bit_length() - 1))  # the largest power of two left
                part = corners[a:a + n]
                a += n
                batch = torch.from_numpy(np.stack([padded[y:y + ch, x:x + cw] for y, x in part]))
                out = self.tower(normalize(batch.to(self.device, torch.float32))[:, None]).permute(0, 2, 3, 1)
                for (y, x), o in zip(part, out):
                    fmap[y:y + t, x:x + k * t] = o[:h - y, :w - x]

    def _dense(self, img: np.ndarray) -> torch.Tensor:
        """The tower over a reflect-padded image, in strips of rows (valid convolutions: exact)."""
        h, w = img.shape
        padded = torch.from_numpy(
            cv2.copyMakeBorder(img, HALF_RF, HALF_RF, HALF_RF, HALF_RF, cv2.BORDER_REFLECT_101))
        rows = max(8, self.options["tile_pixels"] // w)
        if rows >= h:  # one strip: the tower's channels-last output already is the (h, w, C) map
            fmap = self.tower(normalize(padded.to(self.device, torch.float32))[None, None])[0]
            return fmap.permute(1, 2, 0).to(self.store_dtype).contiguous()
        out = torch.empty((h, w, self.net.config["out_channels"]), device=self.device, dtype=self.store_dtype)
        for r in range(0, h, rows):
            strip = padded[r:r + rows + 2 * HALF_RF].to(self.device, torch.float32)
            out[r:r + rows] = self.tower(normalize(strip)[None, None])[0].permute(1, 2, 0)
        return out

    @_inference
    def _patch_features(self, img: np.ndarray, q: np.ndarray, *more) -> torch.Tensor:
        """The feature vectors ``(n, C)`` of integer pixels ``q`` (n, 2) of ``img``: the tower on each
        pixel's 19x19 patch of the reflect-padded image (what :meth:`_dense` gives there). ``more``:
        further ``img, q`` pairs, whose vectors follow (one batch: a tower call costs the same for a
        few patches as for a thousand)."""
        patches = []
        for im, pix in zip((img,) + more[::2], (q,) + more[1::2]):
            padded = cv2.copyMakeBorder(im, HALF_RF, HALF_RF, HALF_RF, HALF_RF, cv2.BORDER_REFLECT_101)
            windows = np.lib.stride_tricks.sliding_window_view(padded, (RECEPTIVE_FIELD, RECEPTIVE_FIELD))
            qi = pix.astype(np.int64)
            patches.append(windows[qi[:, 1], qi[:, 0]])
        patches = np.concatenate(patches)
        out = torch.empty((len(patches), self.net.config["out_channels"]), device=self.device, dtype=self.store_dtype)
        step = 1024  # patches per tower call (bounds the activations' memory)
        for a in range(0, len(patches), step):
            batch = torch.from_numpy(patches[a:a + step]).to(self.device, torch.float32)
            out[a:a + step] = self.tower(normalize(batch)[:, None]).flatten(1)
        return out

    def max_level(self, shape: tuple[int, int], requested: int) -> int:
        """The deepest usable level: each level keeps both sides >= ``min_level_size``."""
        h, w = shape
        level = 0
        while level < requested and min(h, w) // 2 >= self.options["min_level_size"]:
            h, w = (h + 1) // 2, (w + 1) // 2
            level += 1
        return level

    # -- tracking --------------------------------------------------------------------------------
    @_inference
    def _match(self, prev_map, next_map, query, centre, border: bool, dense: bool):
        """Logits ``(n, 37 * 37)`` (the compute dtype) of integer query pixels against windows around
        integer centres. ``border``: some window reaches off the map; its positions there hold the
        value at the nearest pixel on it (:meth:`_search` masks them). Without it, every window must
        lie on the map.

        Windows are not materialised as ``(n, C, 37, 37)``: with ``dense`` (small maps) the map is
        correlated with every query (it comes in the compute dtype: :meth:`_search` converts it once),
        otherwise windows are gathered row-major from the channels-last map and, where the maps are kept
        in another dtype, converted after the gather.
        """
        h, w, c = next_map.shape
        q = torch.from_numpy(query).to(self.device)
        ctr = torch.from_numpy(centre).to(self.device)
        vec = prev_map[q[:, 1], q[:, 0]].to(self.dtype)  # (n, C)
        offsets = torch.arange(-RADIUS, RADIUS + 1, device=self.device)
        flat = next_map.view(h * w, c)
        if border:  # row-major pixel index of every window position, clamped to the map
            xs, ys = ctr[:, 0, None] + offsets, ctr[:, 1, None] + offsets  # (n, 37)
            idx = ((ys.clamp(0, h - 1) * w)[:, :, None] + xs.clamp(0, w - 1)[:, None, :]).flatten(1)
        elif dense:  # every window on the map: the centre's index plus fixed offsets
            idx = (ctr[:, 1] * w + ctr[:, 0])[:, None] + (offsets[:, None] * w + offsets[None, :]).flatten()
        if dense:
            return (vec @ flat.T).gather(1, idx)
        windows = self._window_buffer(len(q), c, next_map.dtype)  # (n * 37, 37 * C)
        if border:
            torch.index_select(flat, 0, idx.flatten(), out=windows.view(-1, c))
        else:  # each window row is 37 consecutive pixels of the map: copied as one run
            runs = flat.as_strided((h * w - 2 * RADIUS, WINDOW * c), (c, 1))
            torch.index_select(runs, 0, ((ctr[:, 1, None] + offsets) * w + ctr[:, 0, None] - RADIUS).flatten(),
                               out=windows)
        if windows.dtype != self.dtype:  # maps kept in fp16 ("mixed"): matched in the compute dtype
            windows = self._window_buffer(len(q), c, self.dtype, "converted").copy_(windows)
        return torch.bmm(windows.view(len(q), WINDOW * WINDOW, c), vec[:, :, None])[:, :, 0]

    @_inference
    def _match_tiles(self, prev_map, next_map, query, centre, out) -> None:
        """:meth:`_match` by tiles, into ``out`` ``(n, 37 * 37)`` float32: the points whose integer centres
        share a ``match_tile`` tile are correlated with the map region their windows cover in one matrix
        product, and each window's logits are read out of it, so no window is copied out of the map (on
        the CPU in fp32, 2x to 4x faster than the gathers on the shared KITTI pair's levels 0 and 1, whose
        points crowd, in a one-off timing on a 2-core AVX2 CPU). Positions off the map hold the value at the
        nearest pixel on it (as ``border``)."""
        if len(query) == 0:
            return
        h, w, c = next_map.shape
        t = self.options["match_tile"]
        q = torch.from_numpy(query).to(self.device)
        vec = prev_map[q[:, 1], q[:, 0]].to(self.dtype)  # (n, C)
        key = (np.clip(centre[:, 1], 0, h - 1) // t) * (w // t + 1) + np.clip(centre[:, 0], 0, w - 1) // t
        order = np.argsort(key, kind="stable")
        offsets = np.arange(-RADIUS, RADIUS + 1)
        cols = np.clip(centre[:, 0, None] + offsets, 0, w - 1)  # (n, 37) window columns, clamped to the map
        rows = np.clip(centre[:, 1, None] + offsets, 0, h - 1)
        for sel in np.split(order, np.flatnonzero(np.diff(key[order])) + 1):
            xs, ys = cols[sel], rows[sel]
            x0, y0 = int(xs[:, 0].min()), int(ys[:, 0].min())  # (columns and rows ascend along each window)
            rw = int(xs[:, -1].max()) + 1 - x0
            region = next_map[y0:int(ys[:, -1].max()) + 1, x0:x0 + rw].to(self.dtype).reshape(-1, c)  # (rh * rw, C)
            m = len(sel)
            # rows padded (repeating the last point) to a multiple of 16: the matrix product then rounds each
            # point's row the same whatever else shares its tile (with one to three rows it takes other
            # kernels), so a point's logits do not depend on the other points of the call
            take = torch.from_numpy(sel[np.minimum(np.arange(-(-m // 16) * 16), m - 1)]).to(self.device)
            prod = vec[take] @ region.T  # (m', rh * rw)
            idx = ((ys - y0)[:, :, None] * rw + (xs - x0)[:, None, :]).reshape(m, -1)
            out[take[:m]] = prod[:m].gather(1, torch.from_numpy(idx).to(self.device))

    def _window_buffer(self, n: int, c: int, dtype: torch.dtype, name: str = "windows") -> torch.Tensor:
        """This thread's scratch block ``name`` for ``n`` gathered windows ``(n * 37, 37 * c)``, reused
        between chunks and calls (a fresh block per chunk costs page faults)."""
        buf = getattr(self._scratch, name, None)
        if buf is None or buf.dtype != dtype or buf.device != self.device or buf.numel() < n * WINDOW * WINDOW * c:
            buf = torch.empty(max(n, self.options["chunk"]) * WINDOW * WINDOW * c, dtype=dtype, device=self.device)
            setattr(self._scratch, name, buf)
        return buf[:n * WINDOW * WINDOW * c].view(n * WINDOW, WINDOW * c)

    @_inference
    def _search(self, prev_map, next_map, q, centre):
        """Match integer query pixels ``q`` (n, 2) in windows around ``centre`` (n, 2), one level.

        Returns the sub-pixel positions found (n, 2) float64, the logits (n, 37, 37) float32 (those of
        :func:`~cvdeeppt.model.gather_windows` + :func:`~cvdeeppt.model.correlate` up to rounding, -inf
        off the map), and each map's peak logit (n,) and its flat index in the window (n,).
        """
        lh, lw, _ = next_map.shape
        c = np.rint(centre)
        c[:, 0] = np.clip(c[:, 0], -RADIUS, lw - 1 + RADIUS)
        c[:, 1] = np.clip(c[:, 1], -RADIUS, lh - 1 + RADIUS)
        chunk = self.options["chunk"]
        by_tiles = self.options["match_tile"] > 0 and self.device.type == "cpu" and self.dtype == torch.float32
        dense = lh * lw <= self.options["tile_dense_pixels" if by_tiles else "dense_pixels"]
        if dense:  # correlated densely: converted once, not per chunk
            next_map = next_map.to(self.dtype)
        qi, ci = q.astype(np.int64), c.astype(np.int64)
        n = len(q)
        logits = torch.empty((n, WINDOW, WINDOW), dtype=torch.float32, device=self.device)
        cx, cy = ci[:, 0], ci[:, 1]
        off_map = (cx < RADIUS) | (cx >= lw - RADIUS) | (cy < RADIUS) | (cy >= lh - RADIUS)
        if by_tiles and not dense:  # by tiles; windows reaching off the map masked after
            self._match_tiles(prev_map, next_map, qi, ci, logits.view(n, WINDOW * WINDOW))
            rows = np.flatnonzero(off_map)
            if len(rows):
                rows_t = torch.from_numpy(rows).to(self.device)
                logits[rows_t] = self._off_map_masked(logits[rows_t], cx[rows], cy[rows], lh, lw)
        else:
            # windows on the map and windows reaching off it in separate chunks: the first kind is gathered
            # row by row (see _match), the second is masked
            for group, masked in ((np.flatnonzero(~off_map), False), (np.flatnonzero(off_map), True)):
                for a in range(0, len(group), chunk):
                    rows = group[a:a + chunk]
                    m = len(rows)
                    # padded (repeating the last point) to a multiple of 16, at most ``chunk``: few distinct
                    # shapes, so oneDNN reuses its compiled kernels instead of building new ones for every size
                    take = rows[np.minimum(np.arange(min(chunk, -(-m // 16) * 16)), m - 1)]
                    raw = self._match(prev_map, next_map, qi[take], ci[take], masked, dense)[:m].view(m, WINDOW, WINDOW)
                    if masked:
                        raw = self._off_map_masked(raw.float(), cx[rows], cy[rows], lh, lw)
                    if m == rows[-1] - rows[0] + 1:  # consecutive rows: copied (to float32) in place
                        logits[rows[0]:rows[0] + m].copy_(raw)
                    else:
                        logits.index_copy_(0, torch.from_numpy(rows).to(self.device), raw.float())
        peak, at = logits.flatten(1).max(1)
        offset, _ = subpixel_peak(logits, at)
        return c + offset.cpu().double().numpy(), logits, peak, at

    def _off_map_masked(self, raw: torch.Tensor, cx: np.ndarray, cy: np.ndarray, lh: int, lw: int) -> torch.Tensor:
        """``raw`` ``(m, 37, 37)`` float32 logits with the window positions off the ``lh x lw`` map set to -inf
        (windows around integer centres ``cx``, ``cy``; in place)."""
        offsets = torch.arange(-RADIUS, RADIUS + 1, device=self.device)
        xs = torch.from_numpy(cx).to(self.device)[:, None] + offsets
        ys = torch.from_numpy(cy).to(self.device)[:, None] + offsets
        inside = ((ys >= 0) & (ys < lh))[:, :, None] & ((xs >= 0) & (xs < lw))[:, None, :]
        return raw.masked_fill_(~inside, float("-inf"))

    @_inference
    def track(self, prev_gray: np.ndarray, next_gray: np.ndarray, points: np.ndarray,
              guess: np.ndarray | None = None, max_level: int = 3, win_size=(21, 21),
              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
              min_eig_threshold: float = 1e-4, min_eigenvalues: bool = False,
              prev_image: np.ndarray | None = None) -> TrackResult:
        """Track ``points`` (N, 2) float (x, y) from ``prev_gray`` to ``next_gray`` (H, W) uint8.

        ``guess`` (N, 2) seeds the search (default: no motion). Points that are not finite or lie
        outside the image are returned unchanged with ``found`` False. ``found`` is True where the
        result lies in the image, the score map's peak is not on the window's border, the score
        reaches ``score_threshold``, the point's ``win_size`` patch has texture (cv2's
        minimum-eigenvalue measure, returned in ``min_eig``, at least ``min_eig_threshold``),
        (``fb_check``) tracking back from the result returns within ``fb_check`` px of the point and
        (``weak_check``), for a score under ``trust_threshold``, its motion agrees with its trusted
        neighbours'.
        ``win_size``, ``criteria`` and ``min_eig_threshold`` also drive the final Lucas-Kanade
        refinement (seeded by the deep estimate, see :data:`DEFAULTS`; ``criteria`` capped at
        ``refine_iterations`` and ``refine_epsilon``). With ``scales``, points under
        ``trust_threshold`` are searched again with frame t resized; such a match stands only where the
        point is then found and its score reaches ``scale_threshold``, or where its region votes for
        the factor (``scale_votes``; its peak off the window border); elsewhere the point goes back to
        its own match, not found whatever its score. With ``fallback`` (and ``neighbours`` > 0), points
        not found whose score is under ``trust_threshold`` get the median motion of their
        ``neighbours`` nearest found points where those agree within ``fallback_spread``, or their
        affine motion where it fits them within ``fallback_affine``, clearly better than their median
        (where both do, the guess the matcher's logit prefers; each refined by Lucas-Kanade where it
        agrees) and keep ``found``
        False (a region's resized match and a point ``weak_check`` withdrew stay where they went).
        With ``dis_check``, a point then moves to where OpenCV's DIS dense flow takes it where the
        packaged model's learned selector prefers it (``dis_select``; or DIS's at its finest scale 0,
        where the second selector prefers that one, ``dis_fine``; without selectors: where that flow is
        consistent both ways and the point's ``win_size`` patch fits better there by ``dis_margin``
        (NCC), or its motion is nearer its found neighbours', ``dis_agree``), unless either patch holds
        saturated pixels (``dis_saturation``); its ``found`` and score stay.
        ``min_eigenvalues`` is accepted for callers that ask for ``min_eig``; it is always computed.
        ``prev_image``: frame t as the caller has it, ``(H, W)`` or ``(H, W, C)`` uint8 (C 1, 3 or 4) of
        ``prev_gray``'s size, on which the minimum-eigenvalue measure is taken instead (cv2 sums it over
        the channels of a colour image; ``prev_gray`` is still what is tracked).
        Bad arguments raise :class:`~cvdeeppt.InputError`.
        """
        max_level, win_size, criteria, min_eig_threshold = self._check_track(
            prev_gray, next_gray, points, guess, max_level, win_size, criteria, min_eig_threshold)
        if prev_image is not None:
            from .api import InputError, _describe

            if not (isinstance(prev_image, np.ndarray) and prev_image.dtype == np.uint8
                    and prev_image.shape[:2] == prev_gray.shape
                    and (prev_image.ndim == 2 or (prev_image.ndim == 3 and prev_image.shape[2] in (1, 3, 4)))):
                raise InputError(f"prev_image: expected None or a uint8 image of prev_gray's size {prev_gray.shape} "
                                 f"with 1, 3 or 4 channels, got {_describe(prev_image)}")
            prev_image = np.ascontiguousarray(prev_image)
        return self._track(prev_gray, next_gray, points, guess, max_level, win_size, criteria, min_eig_threshold,
                           fb=True, prev_image=prev_image)

    def _check_track(self, prev_gray, next_gray, points, guess, max_level, win_size, criteria, min_eig_threshold):
        from .api import InputError, _criteria, _describe, _int, _min_eig, _win_size

        _check_gray("prev_gray", prev_gray)
        _check_gray("next_gray", next_gray)
        if next_gray.shape != prev_gray.shape:
            raise InputError(f"next_gray: expected the shape of prev_gray {prev_gray.shape}, got {next_gray.shape}")
        if not (isinstance(points, np.ndarray) and points.ndim == 2 and points.shape[1] == 2
                and points.dtype.kind == "f"):
            raise InputError(f"points: expected an (N, 2) float array of (x, y), got {_describe(points)}")
        if guess is not None and not (isinstance(guess, np.ndarray) and guess.shape == points.shape
                                      and guess.dtype.kind == "f"):
            raise InputError(f"guess: expected None or a float array of the points' shape {points.shape}, "
                             f"got {_describe(guess)}")
        return (_int("max_level", max_level, 0, 2**31 - 1), _win_size(win_size), _criteria(criteria),
                _min_eig(min_eig_threshold))

    def _track(self, prev_gray, next_gray, points, guess, max_level, win_size, criteria, min_eig_threshold,
               fb: bool, prev_image: np.ndarray | None = None) -> TrackResult:
        h, w = prev_gray.shape
        n = len(points)
        pts = points.astype(np.float64)
        out = pts.astype(np.float32).copy()
        found = np.zeros(n, bool)
        score = np.zeros(n, np.float32)
        ok = np.isfinite(pts).all(1)
        ok &= (pts[:, 0] >= -0.5) & (pts[:, 0] <= w - 0.5) & (pts[:, 1] >= -0.5) & (pts[:, 1] <= h - 0.5)
        if guess is not None:
            ok &= np.isfinite(guess).all(1) & (np.abs(guess) < 1e7).all(1)
        idx = np.flatnonzero(ok)
        # cv2's texture measure is returned for every point whose window overlaps the image as cv2 pads it,
        # the points just outside included (frame t alone, whatever the guesses; 0 for the others, as cv2)
        min_eig = np.zeros(n, np.float32)
        near = np.flatnonzero(self._in_cv2_window(points, (h, w), win_size))
        if len(near):
            img = prev_gray if prev_image is None else prev_image  # (cv2 wants it of frame t's type)
            min_eig[near] = self._min_eig(img, img, pts[near], win_size, min_eig_threshold)
        if len(idx) == 0:
            return TrackResult(out, found, score, min_eig)
        # the cached pyramids' own copies: every later lookup finds them without hashing the images again
        prev_gray, next_gray = self.pyramid(prev_gray).levels[0], self.pyramid(next_gray).levels[0]
        p = pts[idx]
        initial = np.zeros_like(p) if guess is None else guess[idx].astype(np.float64) - p
        top = self.max_level((h, w), max_level)
        # the backward pass of the check (fb False) needs no window around its zero initial guess
        # (with keep_initial on, measured: it keeps the same points, as often right, as with one)
        est, sc, on_border = self._deep_any(prev_gray, next_gray, p, initial, top, win_size, criteria,
                                            keep_initial=fb)
        eig = min_eig[idx]  # (every point tracked is inside the image, so among those measured)
        if self.options["neighbours"] > 0:
            trusted = self._reliable(sc, on_border, eig, min_eig_threshold)
            est, sc, on_border = self._neighbour_search(prev_gray, next_gray, p, est, sc, on_border, trusted,
                                                        win_size, criteria)
        factor, voted = np.ones(len(p)), np.zeros(len(p), bool)
        unscaled = est, sc
        if self.options["scales"]:
            est, sc, on_border, factor, voted = self._scale_search(prev_gray, next_gray, p, est, sc, on_border, eig,
                                                                   top, win_size, criteria, min_eig_threshold)
        if self.options["refine"]:
            for f in np.unique(factor):
                sel = np.flatnonzero(factor == f)
                est[sel] = self._refine(prev_gray, next_gray, p[sel], est[sel], win_size, criteria,
                                        min_eig_threshold, scale=float(f))
        inside = (est[:, 0] >= 0) & (est[:, 0] <= w - 1) & (est[:, 1] >= 0) & (est[:, 1] <= h - 1)
        out[idx] = est.astype(np.float32)
        score[idx] = sc
        # as cv2: a patch without texture (minimum-eigenvalue measure under the threshold) is not found
        found[idx] = inside & self._reliable(sc, on_border, eig, min_eig_threshold, self.options["score_threshold"])
        doubted = np.zeros(len(p), bool)
        if fb:
            found[idx] = self._checked_back(prev_gray, next_gray, p, out[idx], found[idx], max_level, win_size,
                                            criteria, min_eig_threshold)
            # (a resized match's status is decided below)
            doubted = self._doubted(p, est, sc, on_border, eig, found[idx], min_eig_threshold) & (factor == 1)
            found[idx[doubted]] = False
            # a resized match stands only where it is found (score, texture, bounds, backward check) and
            # scores scale_threshold (the best of several searches needs a higher bar), or where its region
            # voted for its factor: elsewhere the point goes back to its own unscaled match (then to the
            # fallback). The backward pass takes its resized matches on score or its region's vote alone:
            # it only checks.
            back_to = np.flatnonzero((factor != 1) & ~voted & (~found[idx] | (sc < self.options["scale_threshold"])))
            if len(back_to):
                e1 = unscaled[0][back_to]
                if self.options["refine"]:
                    e1 = self._refine(prev_gray, next_gray, p[back_to], e1, win_size, criteria, min_eig_threshold)
                out[idx[back_to]], score[idx[back_to]] = e1.astype(np.float32), unscaled[1][back_to]
                # and not found, whatever its score: its own match was not trusted and the resized one
                # failed (as their own status, such points are wrong more often; the fallback places them
                # better, measured on the shared pairs)
                found[idx[back_to]] = False
        if fb and self.options["fallback"]:
            # a region's resized match, found or not, is a better guess than the neighbours' motion (their
            # motion at scale 1 refined at scale 1, measured on the shared pairs): left alone; so is a weak
            # match its neighbours doubt (it passed the backward check)
            out[idx] = self._fallback(prev_gray, next_gray, p, out[idx], found[idx], score[idx], win_size,
                                      criteria, min_eig_threshold, keep=(voted & inside) | doubted)
        if fb and self.options["dis_check"] > 0:
            out[idx] = self._dis_hypothesis(prev_gray, next_gray, p, out[idx], win_size, found[idx], score[idx])
        return TrackResult(out, found, score, min_eig)

    def _dis_hypothesis(self, prev_gray, next_gray, p, est, win_size, found=None, score=None) -> np.ndarray:
        """``est`` (n, 2), with each point moved to DIS's dense-flow position where neither patch (the
        point's, DIS's) holds a pixel at ``dis_saturation`` or above and, with the model's learned selector
        (``dis_select``; ``found`` and ``score`` per point given), its probability that DIS is nearer the
        truth exceeds ``dis_select`` (with ``dis_fine`` and the model's second selector, DIS at finest scale
        0 stands instead where that selector's probability exceeds ``dis_fine`` and the first's); else
        where that flow is consistent both ways (``dis_check``) and the
        point's ``win_size`` patch correlates better there (by ``dis_margin``) than at ``est``, or DIS's
        motion is nearer the median motion of the point's nearest ``found`` points (bool per point; None:
        no such test) by more than ``dis_agree``. Status is the caller's: it is not changed. Images with a
        side under :data:`_DIS_MIN_SIDE` are padded for DIS; ``est`` as it was on images cv2.remap cannot
        take (a side of SHRT_MAX or more)."""
        cand = self._dis_candidates(prev_gray, next_gray, p, est, win_size)
        if cand is None:
            return est
        q, back, sel = cand
        if self.selector is not None and self.options["dis_select"] > 0 and found is not None and score is not None:
            fine = self.fine_selector is not None and self.options["dis_fine"] > 0
            # the second candidate (DIS at finest scale 0), judged against the tracker's own result too
            q2, back2, sel2 = (self._dis_candidates(prev_gray, next_gray, p, est, win_size, finest=0) if fine
                               else (None, None, sel[:0]))
            # the tracker's side of the features, computed once for both candidates
            own = self._own_terms(prev_gray, next_gray, p, est, found, win_size, np.union1d(sel, sel2))
            out = est.copy()
            prob = np.zeros(len(p))
            prob[sel] = self.selector.probability(
                self._dis_features(prev_gray, next_gray, p, est, q, back, found, score, win_size, sel, own))
            moved = sel[prob[sel] > self.options["dis_select"]]
            out[moved] = q[moved].astype(out.dtype)
            if fine:  # the likelier candidate stands
                prob2 = self.fine_selector.probability(
                    self._dis_features(prev_gray, next_gray, p, est, q2, back2, found, score, win_size, sel2, own))
                moved2 = sel2[(prob2 > self.options["dis_fine"]) & (prob2 > prob[sel2])]
                out[moved2] = q2[moved2].astype(out.dtype)
            return out
        est = est.copy()
        sel = sel[back[sel] < self.options["dis_check"]]
        agree = np.zeros(len(sel), bool)
        if found is not None and self.options["dis_agree"] > 0 and self.options["neighbours"] > 0 and len(sel):
            # the neighbours' motion: where DIS is nearer it, the surface's smoothness backs DIS
            nbr = self._neighbour_flow(p, est - p, found, at=sel)
            off_est, off_dis = np.abs(est[sel] - p[sel] - nbr).max(1), np.abs(q[sel] - p[sel] - nbr).max(1)
            agree = off_est - off_dis > self.options["dis_agree"]
        gain = self._ncc_gain(prev_gray, next_gray, p, est, q, sel, win_size)
        moved = sel[(gain >= self.options["dis_margin"]) | agree]
        est[moved] = q[moved].astype(est.dtype)
        return est

    def _dis_candidates(self, prev_gray, next_gray, p, est, win_size, finest: int | None = None):
        """DIS's (preset MEDIUM, both ways; ``finest``: at that finest scale) position ``q`` (n, 2) of each
        point, its backward error ``(n,)`` (px, larger coordinate) and the indices of the points it may
        move: ``q`` in the image, ``est`` finite, neither patch saturated (``dis_saturation``). None on
        images cv2.remap cannot take."""
        h, w = prev_gray.shape
        if max(h, w) >= np.iinfo(np.int16).max:
            return None
        pad_y, pad_x = max(0, _DIS_MIN_SIDE - h), max(0, _DIS_MIN_SIDE - w)
        img0, img1 = (cv2.copyMakeBorder(g, 0, pad_y, 0, pad_x, cv2.BORDER_REFLECT_101) if pad_y or pad_x else g
                      for g in (prev_gray, next_gray))
        # (a fresh object per call: on an image too small for its scales, cv2's DIS lowers its own finest
        # scale for good)
        dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
        if finest is not None:
            dis.setFinestScale(finest)
        forward, backward = dis.calc(img0, img1, None), dis.calc(img1, img0, None)
        f = _sample(forward, p)
        q = p + f
        back = np.abs(f + _sample(backward, q)).max(1)
        ok = (q[:, 0] >= 0) & (q[:, 0] <= w - 1) & (q[:, 1] >= 0) & (q[:, 1] <= h - 1) & np.isfinite(est).all(1)
        sel = np.flatnonzero(ok)
        lit = self.options["dis_saturation"]
        if lit <= 255:
            sel = sel[~_holds(prev_gray >= lit, p[sel], win_size) & ~_holds(next_gray >= lit, q[sel], win_size)]
        return q, back, sel

    @staticmethod
    def _ncc_at(prev_gray, next_gray, p, x, sel, win_size) -> np.ndarray:
        """For the points ``sel``: the NCC of each one's ``win_size`` patch around ``p`` with the next
        frame's patch at ``x`` ``(len(sel),)``."""
        img0, img1 = prev_gray.astype(np.float32), next_gray.astype(np.float32)
        out = np.zeros(len(sel))
        step = max(1, (1 << 22) // (win_size[0] * win_size[1]))  # points per block: 16 MB per patch array
        for a in range(0, len(sel), step):
            s = sel[a:a + step]
            out[a:a + step] = _ncc(_patches(img0, p[s], win_size), _patches(img1, x[s], win_size))
        return out

    def _ncc_gain(self, prev_gray, next_gray, p, est, q, sel, win_size) -> np.ndarray:
        """For the points ``sel``: the NCC of each one's ``win_size`` patch at ``q`` minus at ``est``
        ``(len(sel),)``."""
        return self._ncc_at(prev_gray, next_gray, p, q, sel, win_size) - self._ncc_at(prev_gray, next_gray, p, est,
                                                                                         sel, win_size)

    def _own_terms(self, prev_gray, next_gray, p, est, found, win_size, at):
        """The tracker's side of the selector's features, for the points ``at``: the NCC of each one's
        ``win_size`` patch at ``est``, the matcher's logit there and its neighbours' median motion, as
        arrays over all points ``(n,)``, ``(n,)``, ``(n, 2)`` (NaN outside ``at``)."""
        ncc, logit, nbr = np.full(len(p), np.nan), np.full(len(p), np.nan), np.full((len(p), 2), np.nan)
        if len(at) == 0:
            return ncc, logit, nbr
        ncc[at] = self._ncc_at(prev_gray, next_gray, p, est, at, win_size)
        logit[at] = self._logits(prev_gray, next_gray, p, est, at)
        if self.options["neighbours"] > 0:
            nbr[at] = self._neighbour_flow(p, est - p, found, at=at)
        else:  # (no neighbours: their motion is taken as the tracker's own)
            nbr[at] = est[at] - p[at]
        return ncc, logit, nbr

    def _logits(self, prev_gray, next_gray, p, pos, sel) -> np.ndarray:
        """:meth:`_logit_at` of the points ``sel`` at ``pos``, in ``point_chunk`` blocks (which bound the
        gathered feature vectors' memory): ``(len(sel),)``."""
        pp, pn = self.pyramid(prev_gray), self.pyramid(next_gray)
        out = np.empty(len(sel))
        step = self.options["point_chunk"]
        for a in range(0, len(sel), step):
            s = sel[a:a + step]
            out[a:a + step] = self._logit_at(pp, pn, p[s], pos[s])
        return out

    def _dis_features(self, prev_gray, next_gray, p, est, q, back, found, score, win_size, sel,
                      own=None) -> np.ndarray:
        """The learned selector's features (:data:`cvdeeppt.selector.FEATURES`) of the points ``sel``:
        ``(len(sel), len(FEATURES))`` float64. ``est`` the tracker's result, ``q`` and ``back`` from
        :meth:`_dis_candidates`, ``found`` and ``score`` per point; ``own``: :meth:`_own_terms` for
        points including ``sel``, if known."""
        if len(sel) == 0:
            return np.zeros((0, len(FEATURES)))
        ncc_est, logit_est, nbr = self._own_terms(prev_gray, next_gray, p, est, found, win_size, sel) if own is None \
            else own
        at_q = self._ncc_at(prev_gray, next_gray, p, q, sel, win_size)
        gain = at_q - ncc_est[sel]
        logit = self._logits(prev_gray, next_gray, p, q, sel) - logit_est[sel]
        nbr = nbr[sel]
        off_est, off_dis = np.abs(est[sel] - p[sel] - nbr).max(1), np.abs(q[sel] - p[sel] - nbr).max(1)
        apart = np.abs(est[sel] - q[sel]).max(1)
        return np.stack([gain, at_q, logit, np.log1p(back[sel]), np.log1p(off_est), np.log1p(off_dis),
                         off_est - off_dis, found[sel].astype(np.float64), score[sel].astype(np.float64),
                         np.log1p(apart)], 1)

    def _doubted(self, p, est, sc, on_border, eig, found, min_eig_threshold) -> np.ndarray:
        """Found points (bool per point) scoring under ``trust_threshold`` whose motion is more than
        ``weak_check`` px (larger coordinate) from the median motion of their ``neighbours`` nearest
        trusted points (none where either option is 0 or no trusted point is its neighbour)."""
        doubted = np.zeros(len(p), bool)
        weak = np.flatnonzero(found & (sc < self.options["trust_threshold"]))
        if self.options["weak_check"] <= 0 or self.options["neighbours"] < 1 or len(weak) == 0:
            return doubted
        flow = est - p
        nbr = self._neighbour_flow(p, flow, self._reliable(sc, on_border, eig, min_eig_threshold), at=weak)
        doubted[weak] = np.abs(nbr - flow[weak]).max(1) > self.options["weak_check"]
        return doubted

    def _checked_back(self, prev_gray, next_gray, p, est, found, max_level, win_size, criteria, min_eig_threshold):
        """``found`` (bool per point) and, with ``fb_check``, tracking back from ``est`` to ``prev_gray``
        (from scratch: the backward pass searches resized features too, for its own low-score points)
        returns within ``fb_check`` px of ``p``."""
        found = found.copy()
        if self.options["fb_check"] > 0 and found.any():
            sel = np.flatnonzero(found)
            back = self._track(next_gray, prev_gray, np.asarray(est, np.float32)[sel], None, max_level, win_size,
                               criteria, min_eig_threshold, fb=False)
            found[sel] = np.abs(back.points - p[sel]).max(1) < self.options["fb_check"]
        return found

    def _fallback(self, prev_gray, next_gray, p, est, found, sc, win_size, criteria, min_eig_threshold, keep=None):
        """Points not found whose own match scored under ``trust_threshold`` moved by the motion of their
        ``neighbours`` nearest found points: their median motion where they agree (``fallback_spread``)
        and their affine motion where it fits them (``fallback_affine``) clearly better than their median
        (:data:`_AFFINE_GAIN`), each refined by Lucas-Kanade (``fallback_levels``) where it agrees;
        where both apply, the guess with the higher matcher logit.
        ``keep`` (bool per point): points left where they are."""
        low = np.flatnonzero((sc < self.options["trust_threshold"]) & ~found & (True if keep is None else ~keep))
        if len(low) == 0 or self.options["neighbours"] < 1 or found.sum() < 2:
            return est
        flow = est.astype(np.float64) - p
        nn = self._others(p, np.flatnonzero(found), low, self.options["neighbours"])  # both guesses' neighbours
        median, spread = self._neighbour_flow(p, flow, found, with_spread=True, at=low, nn=nn)
        guesses = [(median, spread <= self.options["fallback_spread"])]
        if self.options["fallback_affine"] > 0:
            affine, residual = self._neighbour_affine(p, flow, found, low, nn)
            fits = (residual <= self.options["fallback_affine"]) & (residual < _AFFINE_GAIN * spread)
            guesses.append((affine, fits))
        refined = []
        for g, ok in guesses:
            g = p[low] + g
            if self.options["refine"] and ok.any():
                g[ok] = self._refine(prev_gray, next_gray, p[low[ok]], g[ok], win_size, criteria, min_eig_threshold,
                                     levels=self.options["fallback_levels"])
            refined.append(g)
        est = est.copy()
        use = guesses[0][1]
        est[low[use]] = refined[0][use].astype(np.float32)
        if len(guesses) > 1:
            ok = guesses[1][1]
            both = np.flatnonzero(ok & use)
            if len(both):  # the matcher decides (ties: the median motion)
                prev_pyr, next_pyr = self.pyramid(prev_gray), self.pyramid(next_gray)
                at_median = self._logit_at(prev_pyr, next_pyr, p[low[both]], refined[0][both])
                at_affine = self._logit_at(prev_pyr, next_pyr, p[low[both]], refined[1][both])
                ok[both] = at_affine > at_median
            est[low[ok]] = refined[1][ok].astype(np.float32)
        return est

    def _pair_bytes(self, h: int, w: int) -> int:
        """Bytes of the feature pyramids of two ``h x w`` images (the coarser levels add a third)."""
        return int(2 * h * w * 4 / 3 * self.net.config["out_channels"] * self.store_dtype.itemsize)

    def _reliable(self, sc, on_border, eig, min_eig_threshold, threshold=None) -> np.ndarray:
        """Peak off the window border, texture at its threshold and the score at ``threshold`` (default
        ``trust_threshold``: a trusted match; ``score_threshold``: the status, before the image bounds
        and the backward check)."""
        threshold = self.options["trust_threshold"] if threshold is None else threshold
        # (in float64: a threshold past float32's range, which cv2 takes, is not cast to it)
        return ~on_border & (sc >= threshold) & (eig >= np.float64(min_eig_threshold))

    def _neighbour_search(self, prev_gray, next_gray, p, est, sc, on_border, trusted, win_size, criteria):
        """A second level-0 search where the neighbours' motion points 2 px or more elsewhere.

        Searches the estimate's window and the neighbours' window (the higher peak logit wins) and
        replaces a point's estimate, score and border flag only where the neighbours' window won.
        """
        nbr = self._neighbour_flow(p, est - p, trusted)
        sub = np.flatnonzero(np.abs(nbr - (est - p)).max(1) >= 2.0)
        if len(sub) == 0:
            return est, sc, on_border
        e2, s2, b2 = self._deep_any(prev_gray, next_gray, p[sub], est[sub] - p[sub], 0, win_size, criteria,
                                    extra=nbr[sub])
        won = np.abs(e2 - est[sub]).max(1) > 0.5
        sub = sub[won]
        est, sc, on_border = est.copy(), sc.copy(), on_border.copy()
        est[sub], sc[sub], on_border[sub] = e2[won], s2[won], b2[won]
        return est, sc, on_border

    def _scale_search(self, prev_gray, next_gray, p, est, sc, on_border, eig, top, win_size, criteria,
                      min_eig_threshold):
        """Points under ``trust_threshold`` searched again, on the plain search's last two levels from
        their own estimate and then around their trusted neighbours' motion, with the query features of
        ``prev_gray`` resized by each factor of ``scales`` (all factors in the same batched searches);
        the best factor's result replaces the point's where its tracking score is higher, or, where the
        point's region votes for a factor (``scale_votes``), that factor's. Returns the estimates,
        scores, border flags, each point's winning factor (1: none) and whether its region chose it."""
        factor, voted = np.ones(len(p)), np.zeros(len(p), bool)
        low = np.flatnonzero(sc < self.options["trust_threshold"])
        if len(low) == 0:
            return est, sc, on_border, factor, voted
        fs = [float(f) for f in self.options["scales"]]
        m = len(low)
        rows, rf = np.tile(low, len(fs)), np.repeat(fs, m)  # row i * m + j: point low[j] at factor fs[i]
        # from the point's own estimate, on the last two levels the plain search visited (1 and 0 for
        # maxLevel 3: a window of +-36 px around it): its coarser levels placed it about as well as
        # resized ones do (measured on the shared pairs), for less
        start = self._levels(top)[-2] if top > 0 else 0
        e2, s2, b2 = self._deep_any(prev_gray, next_gray, p[rows], est[rows] - p[rows], start, win_size, criteria,
                                    keep_initial=False, scale=rf)
        trusted = self._reliable(sc, on_border, eig, min_eig_threshold)
        if self.options["neighbours"] > 0:
            # per factor, the neighbours are the points trusted at scale 1 and those trusted at that factor
            rel = self._reliable(s2, b2, eig[rows], min_eig_threshold)
            subs, nbrs = [], []
            for i in range(len(fs)):
                flow, pool = est - p, trusted.copy()
                flow[low], pool[low] = e2[i * m:(i + 1) * m] - p[low], rel[i * m:(i + 1) * m]
                nbr = self._neighbour_flow(p, flow, pool, at=low)
                differs = np.flatnonzero(np.abs(nbr - flow[low]).max(1) >= 2.0)
                subs.append(i * m + differs)
                nbrs.append(nbr[differs])
            sub = np.concatenate(subs)
            if len(sub):
                e3, s3, b3 = self._deep_any(prev_gray, next_gray, p[rows[sub]], e2[sub] - p[rows[sub]], 0, win_size,
                                            criteria, extra=np.concatenate(nbrs), scale=rf[sub])
                won = np.abs(e3 - e2[sub]).max(1) > 0.5  # the neighbours' window won
                e2[sub[won]], s2[sub[won]], b2[sub[won]] = e3[won], s3[won], b3[won]
        pick = s2.reshape(len(fs), m).argmax(0) * m + np.arange(m)  # each point's best factor
        won = s2[pick] > sc[low]
        if self.options["scale_votes"] > 0:
            # reliable matches per factor (row 0: unscaled, every point; then each factor, its low points)
            reliable = np.zeros((len(fs) + 1, len(p)), bool)
            reliable[0] = trusted
            reliable[1:, low] = self._reliable(s2, b2, eig[rows], min_eig_threshold).reshape(len(fs), m)
            near = self._nearest(p, low, self.options["scale_votes"])
            votes = np.stack([r[near].sum(1) for r in reliable]).astype(np.float64)  # (1 + factors, m)
            votes[0] += self.options["scale_margin"]
            region = votes.argmax(0)  # 0: unscaled (ties too)
            at = (np.maximum(region, 1) - 1) * m + np.arange(m)
            chosen = (region > 0) & ~b2[at]  # a peak on its window's border places nothing
            pick[chosen] = at[chosen]
            won |= chosen
            voted[low[chosen]] = True
        sel, pick = low[won], pick[won]
        est, sc, on_border = est.copy(), sc.copy(), on_border.copy()
        est[sel], sc[sel], on_border[sel], factor[sel] = e2[pick], s2[pick], b2[pick], rf[pick]
        return est, sc, on_border, factor, voted

    def _nearest(self, p: np.ndarray, at: np.ndarray, k: int) -> np.ndarray:
        """Indices ``(len(at), k')`` of each point of index ``at`` (first) and its ``k' - 1`` nearest other
        points, ``k' = 1 + min(k - 1, candidates - 1)``, among at most ``neighbour_pool`` candidates
        (evenly subsampled)."""
        return np.concatenate([np.asarray(at)[:, None], self._others(p, np.arange(len(p)), at, k - 1)], 1)

    def _others(self, p: np.ndarray, pool: np.ndarray, at: np.ndarray, k: int) -> np.ndarray:
        """Indices ``(len(at), k')`` into ``p`` of the ``k'`` points of ``pool`` nearest each point of index
        ``at``, itself excluded, nearest first (``k' = min(k, candidates)``, one fewer where some point of
        ``at`` is itself a candidate); at most ``neighbour_pool`` candidates (``pool`` evenly subsampled),
        distances in blocks, so memory stays linear in the number of points."""
        cap = self.options["neighbour_pool"]
        if len(pool) > cap:
            pool = pool[np.linspace(0, len(pool) - 1, cap).round().astype(np.int64)]
        at = np.asarray(at)
        own = bool(np.isin(at, pool).any())  # a point among the candidates is not its own neighbour: one fewer
        k = max(min(k, len(pool) - own), 0)
        out = np.empty((len(at), k), np.int64)
        if k == 0:
            return out
        cand = torch.from_numpy(p[pool])
        # equal distances (corners on the pixel grid) go to the lower point index, whatever else is a
        # candidate: a point's neighbours do not change with other points' status
        tie = torch.from_numpy(pool * _TIE_BREAK)
        rows = max(1, (1 << 22) // len(pool))
        for a in range(0, len(at), rows):
            block = at[a:a + rows]
            d = torch.cdist(torch.from_numpy(p[block]), cand)
            d += tie
            d.masked_fill_(torch.from_numpy(block[:, None] == pool[None, :]), float("inf"))  # not its own neighbour
            out[a:a + rows] = pool[d.topk(k, largest=False).indices.numpy()]
        return out

    def _neighbour_flow(self, p: np.ndarray, flow: np.ndarray, trusted: np.ndarray, with_spread: bool = False,
                        at: np.ndarray | None = None, nn: np.ndarray | None = None):
        """Per point, the median ``flow`` of its ``neighbours`` nearest other trusted points ``(n, 2)``.

        Points with no other trusted point keep their own flow. At most ``neighbour_pool`` trusted
        points (evenly subsampled) are candidates, and distances are computed in blocks, so the cost
        stays linear in the number of points. ``with_spread``: also return how far those neighbours'
        flows are from that median ``(n,)`` (the median over them of the larger coordinate's
        difference, px; infinite where fewer than 3 neighbours can agree). ``at``: only for the
        points of these indices (the outputs have their length). ``nn``: those neighbours, if known
        (:meth:`_others` of the trusted points at ``at``).
        """
        at = np.arange(len(p)) if at is None else np.asarray(at)
        out, spread = flow[at].copy(), np.full(len(at), np.inf)
        nn = self._others(p, np.flatnonzero(trusted), at, self.options["neighbours"]) if nn is None else nn
        if nn.shape[1] < 1:
            return (out, spread) if with_spread else out
        near = flow[nn]  # (n, k, 2)
        out = np.median(near, axis=1)
        if nn.shape[1] >= 3:
            spread = np.median(np.abs(near - out[:, None]).max(2), axis=1)
        return (out, spread) if with_spread else out

    def _neighbour_affine(self, p: np.ndarray, flow: np.ndarray, found: np.ndarray, at: np.ndarray,
                          nn: np.ndarray | None = None):
        """Per point of index ``at``, the flow ``(n, 2)`` at the point of an affine motion fitted to the
        ``flow`` of its ``neighbours`` nearest other ``found`` points, and the median over them of its
        residual (larger coordinate, px; infinite where fewer than 5 neighbours are found, or where
        the fit's gradient exceeds :data:`_AFFINE_MAX_GRADIENT`, as a nearly degenerate set of
        neighbours gives).

        Least squares in the offsets from the point, with a ridge of :data:`_AFFINE_RIDGE` px^2 on the
        linear part, so neighbours in a line give no gradient across it. ``nn``: those neighbours, if
        known (:meth:`_others` of the found points at ``at``).
        """
        out, residual = np.zeros((len(at), 2)), np.full(len(at), np.inf)
        nn = self._others(p, np.flatnonzero(found), at, self.options["neighbours"]) if nn is None else nn
        if nn.shape[1] < 5:
            return out, residual
        x = np.concatenate([p[nn] - p[at][:, None], np.ones(nn.shape + (1,))], 2)  # (n, k, 3)
        y = flow[nn]  # (n, k, 2)
        gram = np.einsum("nki,nkj->nij", x, x) + np.diag([_AFFINE_RIDGE, _AFFINE_RIDGE, 0.0])
        coef = np.linalg.solve(gram, np.einsum("nki,nkj->nij", x, y))  # (n, 3, 2): linear part, then the flow
        residual = np.median(np.abs(np.einsum("nki,nij->nkj", x, coef) - y).max(2), axis=1)
        residual[np.abs(coef[:, :2]).max((1, 2)) > _AFFINE_MAX_GRADIENT] = np.inf
        return coef[:, 2], residual

    def _deep_any(self, prev_gray, next_gray, p, initial, top, win_size, criteria, extra=None, keep_initial=True,
                  scale=1.0):
        """:meth:`_deep`, or :meth:`_deep_blocks` for pairs whose feature pyramids exceed the budget."""
        h, w = prev_gray.shape
        deep = self._deep_blocks if self._pair_bytes(h, w) > self.options["feature_budget_mb"] * 2**20 else self._deep
        return deep(prev_gray, next_gray, p, initial, top, win_size, criteria, extra, keep_initial, scale)

    def _deep(self, prev_gray, next_gray, p, initial, top, win_size, criteria, extra=None, keep_initial=True,
              scale=1.0, query=None):
        """Deep-PT on whole images: estimates ``(n, 2)``, scores ``(n,)``, peak on the window border ``(n,)``.

        ``extra`` ``(n, 2)``: another flow hypothesis searched at level 0. ``keep_initial`` False: no
        window around the initial guess below the top level, whatever the ``keep_initial`` option says.
        ``scale``, ``query``: see :meth:`_deep_chunk`.
        """
        extras = [] if extra is None else [extra]
        if self.options["klt_hypothesis"]:
            extras.append(self._klt_flow(prev_gray, next_gray, p, initial, top, win_size, criteria))
        prev_pyr, next_pyr = self.pyramid(prev_gray), self.pyramid(next_gray)
        est, sc, border = np.empty_like(p), np.empty(len(p), np.float32), np.empty(len(p), bool)
        step = self.options["point_chunk"]
        for a in range(0, len(p), step):
            b = slice(a, a + step)
            est[b], sc[b], border[b] = self._deep_chunk(prev_pyr, next_pyr, p[b], initial[b], [e[b] for e in extras],
                                                        top, keep_initial, _rows(scale, b), query)
        return est, sc, border

    def _deep_blocks(self, prev_gray, next_gray, p, initial, top, win_size, criteria, extra=None,
                     keep_initial=True, scale=1.0):
        """:meth:`_deep` on crops around blocks of points, for pairs whose features would not fit.

        Both images are cut to the same rectangle: the block's points and their initial guesses plus
        the farthest the search reaches (every level's window, the receptive field, the Lucas-Kanade
        window), its corner aligned to the top level so that the crop's pyramid is the pyramid's crop.
        """
        h, w = prev_gray.shape
        reach = (RADIUS * (2 ** (top + 1) - 1) + HALF_RF * 2 ** top
                 + max(win_size) * 2 ** self.options["refine_levels"])
        align = 2 ** top
        side = int(np.sqrt(self.options["feature_budget_mb"] * 2**20 / self._pair_bytes(1, 1)))
        # at least ``reach`` wide, so a crop covers at most 9 blocks (a small budget is then exceeded)
        block = max(reach, side - 2 * reach)
        est, sc, border = np.empty_like(p), np.empty(len(p), np.float32), np.empty(len(p), bool)
        # resized query vectors come from the whole image (they are patches, not maps): as without crops
        query = None if _unscaled(scale) else {f: self.pyramid(prev_gray).rescaled(f) for f in np.unique(scale)}
        cell = np.floor(p / block).astype(np.int64)
        _, inverse = np.unique(cell[:, 1] * (w // block + 1) + cell[:, 0], return_inverse=True)
        inverse = inverse.ravel()
        for k in range(inverse.max() + 1):
            sel = np.flatnonzero(inverse == k)
            ends = np.concatenate([p[sel], p[sel] + initial[sel]] + ([] if extra is None else [p[sel] + extra[sel]]))
            lo = np.floor(ends.min(0) - reach).astype(np.int64) // align * align
            hi = np.ceil(ends.max(0) + reach).astype(np.int64)
            x0, y0 = max(int(lo[0]), 0), max(int(lo[1]), 0)
            x1, y1 = min(int(hi[0]), w), min(int(hi[1]), h)
            off = np.array([x0, y0], np.float64)
            crop_top = self.max_level((y1 - y0, x1 - x0), top)
            e, s, b = self._deep(prev_gray[y0:y1, x0:x1], next_gray[y0:y1, x0:x1], p[sel] - off, initial[sel],
                                 crop_top, win_size, criteria, None if extra is None else extra[sel], keep_initial,
                                 _rows(scale, sel), None if query is None else (query, off))
            est[sel], sc[sel], border[sel] = e + off, s, b
        return est, sc, border

    def _levels(self, top: int) -> list[int]:
        """The levels coarse-to-fine visits: every ``level_step``-th from ``top`` down to ``coarse_floor``
        (``top`` itself at least), then level 0."""
        levels = [lv for lv in range(top, 0, -self.options["level_step"]) if lv >= self.options["coarse_floor"]]
        return (levels or [top] * (top > 0)) + [0]

    @_inference
    def _deep_chunk(self, prev_pyr, next_pyr, p, initial, extras, top, keep_initial=True, scale=1.0, query=None):
        """Coarse-to-fine search of one chunk of points, and its tracking scores.

        ``extras``: further flow hypotheses ``(n, 2)`` searched at level 0. ``keep_initial`` False: no
        window around ``initial`` below the top level (whatever the option says). ``scale``: 1, or a factor
        per point ``(n,)``: the point's query vectors come from the pyramid of ``prev`` resized by it (a
        surface that shrinks or grows by about it between the frames looks the same in both); a point's
        offset from its query pixel carries over to the match unchanged, as it does at scale 1.
        ``query``: ``({factor: pyramid}, offset)``, the resized pyramids of a larger image of which
        ``prev`` is the crop at ``offset`` (x, y).
        """
        flow = initial.copy()
        resized = not _unscaled(scale)
        if resized:  # (the resized pyramids visit the same levels, however small they get: they give patches)
            groups = {f: np.flatnonzero(scale == f) for f in np.unique(scale)}
            pyrs, offset = query or ({f: prev_pyr.rescaled(f) for f in groups}, 0.0)
            pf = np.empty_like(p)
            for f, rows in groups.items():
                pf[rows] = (p[rows] + offset + 0.5) * np.asarray(pyrs[f].factor) - 0.5
        for level in self._levels(top):
            s = 2.0 ** level
            lh, lw = next_pyr.level(level).shape
            if not resized:
                pl = p / s
                q = np.stack([np.clip(np.rint(pl[:, 0]), 0, lw - 1), np.clip(np.rint(pl[:, 1]), 0, lh - 1)], 1)
                qm = shift = q  # the search centres: the query pixel moved by the point's flow
                # the query pixels, and with the backward check the windows around them, which it searches:
                # both at once, so a cold call decides tiles or whole map once for them
                reach = RADIUS if self.options["fb_check"] > 0 else 0
                prev_map = self.features(prev_pyr, level, _boxes(q, reach, lh, lw))
            else:  # the query vectors only, from the resized images' patches (no feature map is kept)
                pl, q, pairs = pf / s, np.empty_like(pf), []
                for f, rows in groups.items():
                    img = pyrs[f].level(level)
                    q[rows] = np.stack([np.clip(np.rint(pl[rows, 0]), 0, img.shape[1] - 1),
                                        np.clip(np.rint(pl[rows, 1]), 0, img.shape[0] - 1)], 1)
                    pairs += [img, q[rows]]
                order = torch.from_numpy(np.concatenate(list(groups.values()))).to(self.device)
                prev_map = torch.empty((len(p), 1, self.net.config["out_channels"]), device=self.device,
                                       dtype=self.store_dtype)
                prev_map[order, 0] = self._patch_features(*pairs)  # all factors in one batch
                qm = np.stack([np.zeros(len(q)), np.arange(len(q))], 1)
                shift = q + p / s - pl
            # hypotheses: the estimate handed down by the coarser level, and the initial guess (so a
            # wrong coarse match cannot pull a slow point away); the higher peak logit wins
            hyps = [flow] if level == top or not (keep_initial and self.options["keep_initial"]) else [flow, initial]
            if level == 0:
                hyps += extras
            windows = np.concatenate([_boxes(shift + hyp / s, RADIUS, lh, lw) for hyp in hyps])
            next_map = self.features(next_pyr, level, windows)
            new, logits, peak, at = self._search(prev_map, next_map, qm, shift + hyps[0] / s)
            for hyp in hyps[1:]:
                # only where this window differs from the first one's (same centre: same result)
                sub = np.flatnonzero((np.rint(shift + hyp / s) != np.rint(shift + hyps[0] / s)).any(1))
                if len(sub) == 0:
                    continue
                new_h, logits_h, peak_h, at_h = self._search(prev_map, next_map, qm[sub], shift[sub] + hyp[sub] / s)
                better = (peak_h > peak[sub]).cpu().numpy()
                win = torch.from_numpy(sub[better]).to(peak.device)
                new[sub[better]] = new_h[better]
                better_t = torch.from_numpy(better).to(peak.device)
                logits[win], peak[win], at[win] = logits_h[better_t], peak_h[better_t], at_h[better_t]
            # flow of the point itself: the query pixel's motion applied to the sub-pixel position
            flow = (new - shift) * s if resized else (new - q) * s
        prob = torch.softmax(logits.flatten(1), 1).view_as(logits)
        # (the score head centres on the probabilities' argmax, as in training: where two logits round to
        # the same probability it can differ from ``at``)
        sc = torch.sigmoid(self.net.score(prob, peak)).cpu().numpy().astype(np.float32)
        est = p + flow
        at = at.cpu().numpy()
        peak_x, peak_y = at % WINDOW, at // WINDOW
        on_border = (peak_x == 0) | (peak_x == WINDOW - 1) | (peak_y == 0) | (peak_y == WINDOW - 1)
        return est, sc, on_border

    def _klt_flow(self, prev_gray, next_gray, p, initial, max_level, win_size, criteria):
        """Pyramidal Lucas-Kanade flow from the initial guess (the initial guess where it fails)."""
        p32 = p.astype(np.float32).reshape(-1, 1, 2)
        lk, st, _ = _opencv.calcOpticalFlowPyrLK(
            prev_gray, next_gray, p32, (p + initial).astype(np.float32).reshape(-1, 1, 2),
            winSize=tuple(win_size), maxLevel=max_level, criteria=criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        flow = lk.reshape(-1, 2).astype(np.float64) - p
        bad = (st.ravel() == 0) | ~np.isfinite(flow).all(1)
        flow[bad] = initial[bad]
        return flow

    @staticmethod
    def _in_cv2_window(points, shape, win_size) -> np.ndarray:
        """Where cv2 measures a point's texture: its window's top-left pixel ``floor(p - (win - 1) / 2)``
        (float32, as cv2 computes it) in ``[-win, size)`` on both axes, so that the window overlaps the
        image padded by ``win`` (lkpyramid.cpp's range check; outside it cv2 returns 0)."""
        p = np.asarray(points, np.float64)
        with np.errstate(invalid="ignore", over="ignore"):
            p = np.where(np.isfinite(p) & (np.abs(p) < 1e7), p, np.inf).astype(np.float32)
            corner = np.floor(p - np.float32([(win_size[0] - 1) * 0.5, (win_size[1] - 1) * 0.5]))
        return ((corner >= -np.float32(win_size)) & (corner < np.float32([shape[1], shape[0]]))).all(1)

    @staticmethod
    def _min_eig(prev_gray, next_gray, p, win_size, min_eig_threshold) -> np.ndarray:
        """cv2's minimum-eigenvalue measure of each point's ``win_size`` patch in ``prev_gray``."""
        p32 = p.astype(np.float32).reshape(-1, 1, 2)
        _, _, err = _opencv.calcOpticalFlowPyrLK(
            prev_gray, next_gray, p32, p32.copy(), winSize=tuple(win_size), maxLevel=0,
            criteria=(cv2.TERM_CRITERIA_COUNT, 1, 0), minEigThreshold=min_eig_threshold,
            flags=cv2.OPTFLOW_USE_INITIAL_FLOW | cv2.OPTFLOW_LK_GET_MIN_EIGENVALS)
        return np.nan_to_num(err.ravel().astype(np.float32), nan=0.0)

    def _refine(self, prev_gray, next_gray, p, est, win_size, criteria, min_eig_threshold, scale=1.0, levels=None):
        """Lucas-Kanade seeded by the deep estimate, kept only where it agrees with it (and, at scale 1,
        with the matcher, see ``refine_logit_drop``).

        ``scale`` other than 1: from ``prev_gray`` resized by this factor (cut or padded to the size of
        ``next_gray``), where the point sits at its position there. ``levels``: cv2's ``maxLevel``
        (default ``refine_levels``).
        """
        o = self.options
        levels = o["refine_levels"] if levels is None else levels
        criteria = _capped(criteria, o["refine_iterations"], o["refine_epsilon"])
        prev_pyr, next_pyr = self.pyramid(prev_gray), self.pyramid(next_gray)
        if scale != 1:
            prev_pyr = prev_pyr.rescaled(scale)
            p = (p + 0.5) * np.asarray(prev_pyr.factor) - 0.5
        p32 = p.astype(np.float32).reshape(-1, 1, 2)
        sigma = o["refine_norm"]
        prev_img = prev_pyr.local_norm(sigma) if sigma > 0 else prev_pyr.levels[0]
        next_img = next_pyr.local_norm(sigma) if sigma > 0 else next_pyr.levels[0]
        if prev_img.shape != next_img.shape:  # cv2 needs equal sizes: cut, or pad by replication
            h, w = next_img.shape
            prev_img = prev_img[:h, :w]
            prev_img = cv2.copyMakeBorder(prev_img, 0, h - prev_img.shape[0], 0, w - prev_img.shape[1],
                                          cv2.BORDER_REPLICATE)
        lk, st, _ = _opencv.calcOpticalFlowPyrLK(
            prev_img, next_img, p32, est.astype(np.float32).reshape(-1, 1, 2), winSize=tuple(win_size),
            maxLevel=levels, criteria=criteria, flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=min_eig_threshold)
        lk = lk.reshape(-1, 2).astype(np.float64)
        keep = (st.ravel() > 0) & np.isfinite(lk).all(1)
        keep &= np.linalg.norm(lk - est, axis=1) <= o["refine_max_shift"]
        if o["refine_fb"] > 0:
            back, st_b, _ = _opencv.calcOpticalFlowPyrLK(
                next_img, prev_img, lk.astype(np.float32).reshape(-1, 1, 2), p32.copy(),
                winSize=tuple(win_size), maxLevel=levels, criteria=criteria,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=min_eig_threshold)
            keep &= (st_b.ravel() > 0) & (np.abs(back.reshape(-1, 2) - p).max(1) < o["refine_fb"])
        if scale == 1:
            # and, where it moves the point more than 1 px, only where the matcher agrees: its logit there
            # is at most refine_logit_drop under the one at the deep estimate (a zoom can pull the
            # translation-only step onto a wrong minimum that it confirms both ways)
            moved = np.flatnonzero(keep & (np.linalg.norm(lk - est, axis=1) > 1.0))
            if len(moved):
                at_lk = self._logit_at(prev_pyr, next_pyr, p[moved], lk[moved])
                at_deep = self._logit_at(prev_pyr, next_pyr, p[moved], est[moved])
                keep[moved] = at_lk >= at_deep - o["refine_logit_drop"]
        out = est.copy()
        out[keep] = lk[keep]
        return out

    @_inference
    def _logit_at(self, prev_pyr, next_pyr, p, pos) -> np.ndarray:
        """The matcher's level-0 logit ``(n,)`` of each point's query pixel (the pixel nearest ``p``)
        at ``pos`` plus the pixel's offset from ``p``: its vector against the next frame's vectors,
        bilinear."""
        h, w = prev_pyr.levels[0].shape
        q = np.stack([np.clip(np.rint(p[:, 0]), 0, w - 1), np.clip(np.rint(p[:, 1]), 0, h - 1)], 1)
        x = pos + (q - p)
        x0 = np.floor(x)
        f = x - x0
        corners = ((0, 0), (1, 0), (0, 1), (1, 1))
        pix = np.concatenate([np.stack([np.clip(x0[:, 0] + dx, 0, w - 1), np.clip(x0[:, 1] + dy, 0, h - 1)], 1)
                              for dx, dy in corners])
        vec = self._vectors(prev_pyr, q).float()
        dots = (self._vectors(next_pyr, pix).float().view(4, len(p), -1) * vec).sum(2).cpu().numpy()
        weights = np.stack([(f[:, 0] if dx else 1 - f[:, 0]) * (f[:, 1] if dy else 1 - f[:, 1]) for dx, dy in corners])
        return (weights * dots).sum(0)

    def _vectors(self, pyr, pix: np.ndarray) -> torch.Tensor:
        """Level-0 feature vectors ``(n, C)`` at integer pixels ``pix`` (n, 2): from the cached map, or
        from their patches where it is not cached (pairs tracked on crops)."""
        if pyr.features.get(0) is None:
            return self._patch_features(pyr.levels[0], pix)
        h, w = pyr.levels[0].shape
        fmap = self.features(pyr, 0, _boxes(pix, 0, h, w))
        t = torch.from_numpy(pix.astype(np.int64)).to(self.device)
        return fmap[t[:, 1], t[:, 0]]

    # -- detection -------------------------------------------------------------------------------
    @_inference
    def trackability(self, gray: np.ndarray) -> np.ndarray:
        """Detector-head probability that each pixel is tracked within 1 px: ``(H, W)`` float32.

        The features are cached for the tracking call that usually follows, unless the image is too
        large for the feature budget: then the tower and the head run strip by strip.
        """
        _check_gray("gray", gray)
        h, w = gray.shape
        if self._pair_bytes(h, w) / 2 <= self.options["feature_budget_mb"] * 2**20:
            return self._detect(self.features(self.pyramid(gray), 0))
        out = np.empty((h, w), np.float32)
        rows = max(8, self.options["tile_pixels"] // w)
        for r in range(0, h, rows):
            r0, r1 = max(r - HALF_RF, 0), min(r + rows + HALF_RF, h)
            # HALF_RF rows of context on either side: the rows kept never see the strip's own padding
            fmap = self._dense(gray[r0:r1])
            out[r:r + rows] = self._detect(fmap)[r - r0:r - r0 + rows]
        return out

    def _detect(self, fmap: torch.Tensor) -> np.ndarray:
        h, w, c = fmap.shape
        flat = fmap.view(h * w, c)
        step = DETECT_BATCH if self.device.type == "cpu" else self.options["tile_pixels"]
        logits = torch.cat([self.net.detector(flat[a:a + step].float()) for a in range(0, h * w, step)])
        return torch.sigmoid(logits).view(h, w).cpu().numpy().astype(np.float32)
