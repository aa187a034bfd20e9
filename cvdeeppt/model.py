"""The Deep-PT network: feature tower, correlation, tracking-score head, detector head.

Tensors only; every pre- and post-processing step (grey conversion, pyramids, coordinates,
caching) lives in :mod:`cvdeeppt.tracker`.

Shapes: images ``(B, 1, H, W)`` float32 already normalised by :func:`normalize`; feature maps
``(B, C, H - 18, W - 18)`` (valid 3x3 convolutions, receptive field 19x19); score maps
``(N, 37, 37)`` over a search window of +-18 px.
"""
from __future__ import annotations

import copy

import torch
import torch.nn.functional as F
from torch import nn

__all__ = [
    "RADIUS",
    "RECEPTIVE_FIELD",
    "WINDOW",
    "DeepPT",
    "DetectorHead",
    "FeatureTower",
    "ScoreHead",
    "centre_on_peak",
    "correlate",
    "gather_windows",
    "normalize",
    "subpixel_peak",
]

RECEPTIVE_FIELD = 19  # 9 layers of 3x3 valid convolutions
RADIUS = 18  # the search window reaches +-RADIUS px
WINDOW = 2 * RADIUS + 1  # 37


def normalize(image: torch.Tensor) -> torch.Tensor:
    """Map grey levels in [0, 255] to roughly [-2, 2]: ``(x - 128) / 64``.

    A fixed pointwise scaling, so the dense map at inference and the training patches see the same
    input.
    """
    return (image - 128.0) / 64.0


class FeatureTower(nn.Module):
    """Nine 3x3 valid convolutions; batch norm and ReLU after all but the last.

    Parameters
    ----------
    channels : int
        Width of the eight hidden layers.
    out_channels : int
        Length of the feature vector.
    """

    def __init__(self, channels: int = 32, out_channels: int = 64, layers: int = 9) -> None:
        super().__init__()
        blocks: list[nn.Module] = []
        c_in = 1
        for _ in range(layers - 1):
            blocks += [nn.Conv2d(c_in, channels, 3, bias=False), nn.BatchNorm2d(channels), nn.ReLU(inplace=True)]
            c_in = channels
        blocks.append(nn.Conv2d(c_in, out_channels, 3))
        self.net = nn.Sequential(*blocks)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """``(B, 1, H, W)`` normalised image -> ``(B, C, H - 18, W - 18)`` features."""
        return self.net(image)

    def fused(self) -> nn.Sequential:
        """An equivalent conv/ReLU stack with every batch norm folded into its convolution (eval)."""
        layers: list[nn.Module] = []
        mods = list(self.net)
        i = 0
        while i < len(mods):
            conv = mods[i]
            if i + 1 < len(mods) and isinstance(mods[i + 1], nn.BatchNorm2d):
                bn = mods[i + 1]
                # made on the meta device, its tensors then given: no random initialisation (which would
                # draw from the caller's generator) for values that are replaced anyway
                fused = nn.Conv2d(conv.in_channels, conv.out_channels, 3, bias=True, device="meta")
                with torch.no_grad():
                    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
                    fused.weight = nn.Parameter(conv.weight * scale[:, None, None, None])
                    fused.bias = nn.Parameter(bn.bias - bn.running_mean * scale)
                layers += [fused, nn.ReLU(inplace=True)]
                i += 3
            else:
                layers.append(copy.deepcopy(conv))
                i += 1
        return nn.Sequential(*layers).eval()


def correlate(query: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """Inner product of each query vector with every position of its window.

    query ``(N, C)``, window ``(N, C, h, w)`` -> logits ``(N, h, w)``.
    """
    return torch.einsum("nc,nchw->nhw", query, window)


def centre_on_peak(prob: torch.Tensor) -> torch.Tensor:
    """Shift each ``(N, 37, 37)`` map so that its argmax sits at the centre (zero fill)."""
    n, h, w = prob.shape
    peak = prob.flatten(1).max(1).indices  # max, not argmax: the same first index, several times faster
    py, px = peak // w, peak % w
    padded = F.pad(prob, (RADIUS, RADIUS, RADIUS, RADIUS))
    pw = w + 2 * RADIUS
    grid = (torch.arange(h, device=prob.device)[:, None] * pw + torch.arange(w, device=prob.device)[None]).flatten()
    index = (py * pw + px)[:, None] + grid[None]  # (N, h * w) positions in the flattened padded maps
    return padded.flatten(1).gather(1, index).view(n, h, w)


class ScoreHead(nn.Module):
    """Fully connected network on the vectorised, peak-centred score map: is this a real match?

    Input: the softmax probabilities ``(N, 37, 37)`` and the peak logits ``(N,)``; output: one logit
    per point (sigmoid = tracking score).
    """

    def __init__(self, hidden: int = 128) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(WINDOW * WINDOW + 1, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden // 2), nn.ReLU(inplace=True),
            nn.Linear(hidden // 2, 1),
        )

    def forward(self, prob: torch.Tensor, peak_logit: torch.Tensor) -> torch.Tensor:
        centred = centre_on_peak(prob).flatten(1)
        scale = torch.sign(peak_logit) * torch.log1p(peak_logit.abs())
        return self.net(torch.cat([centred, scale[:, None]], 1)).squeeze(1)


class DetectorHead(nn.Module):
    """Fully connected network on the frame-t feature vector: will the tracker track this pixel?"""

    def __init__(self, in_channels: int = 64, hidden: int = 64) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Linear(in_channels, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, 1),
        )

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        """``(N, C)`` vectors -> ``(N,)`` logits."""
        return self.net(features).squeeze(-1)

    def dense(self, feature_map: torch.Tensor) -> torch.Tensor:
        """``(B, C, h, w)`` feature map -> ``(B, h, w)`` logits."""
        b, c, h, w = feature_map.shape
        return self(feature_map.permute(0, 2, 3, 1).reshape(-1, c)).reshape(b, h, w)


class DeepPT(nn.Module):
    """The three parts of Deep-PT behind one module, so one state dict holds them all."""

    def __init__(self, channels: int = 32, out_channels: int = 64) -> None:
        super().__init__()
        self.config = {"channels": channels, "out_channels": out_channels}
        self.tower = FeatureTower(channels, out_channels)
        self.score = ScoreHead()
        self.detector = DetectorHead(out_channels)


def gather_windows(feature_map: torch.Tensor, batch_index: torch.Tensor,
                   centre: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Cut the ``37x37`` search window around each centre out of a feature map.

    Parameters
    ----------
    feature_map : (B, C, h, w) float
    batch_index : (N,) int64, which map each point uses
    centre : (N, 2) int64, (x, y) window centres in feature-map coordinates

    Returns
    -------
    windows : (N, C, 37, 37), zero outside the map
    inside : (N, 37, 37) bool, True where the window position lies on the map
    """
    _, _, h, w = feature_map.shape
    offsets = torch.arange(-RADIUS, RADIUS + 1, device=feature_map.device)
    xs = centre[:, 0, None] + offsets[None]  # (N, 37)
    ys = centre[:, 1, None] + offsets[None]
    inside = ((ys >= 0) & (ys < h))[:, :, None] & ((xs >= 0) & (xs < w))[:, None, :]
    xs_c, ys_c = xs.clamp(0, w - 1), ys.clamp(0, h - 1)
    win = feature_map[batch_index[:, None, None], :, ys_c[:, :, None], xs_c[:, None, :]]  # (N,37,37,C)
    win = win.permute(0, 3, 1, 2) * inside[:, None]
    return win, inside


def subpixel_peak(logits: torch.Tensor, peak: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Argmax of each ``(N, 37, 37)`` map refined by a separable quadratic fit of the logits.

    Returns the peak's (x, y) offset from the window centre ``(N, 2)`` float and the integer
    argmax ``(N, 2)`` (x, y) in window coordinates. The fit is skipped (offset 0) on the window's
    border and where the logits are not concave; it is clamped to +-0.5 px. ``peak`` ``(N,)``: the
    flat index of each map's argmax, when the caller already has it.
    """
    n, h, w = logits.shape
    if peak is None:
        peak = logits.flatten(1).max(1).indices  # max, not argmax: the same first index, several times faster
    py, px = peak // w, peak % w
    idx = torch.arange(n, device=logits.device)

    def fit(c, lo_ok, hi_ok, get):
        left = get(torch.where(lo_ok, c - 1, c))
        mid = get(c)
        right = get(torch.where(hi_ok, c + 1, c))
        den = left - 2 * mid + right
        off = torch.where((den < 0) & lo_ok & hi_ok, 0.5 * (left - right) / den.clamp(max=-1e-12),
                          torch.zeros_like(den))
        return off.clamp(-0.5, 0.5)

    def at(y, x):  # -inf outside the map (and +inf) become finite for the fit
        return torch.nan_to_num(logits[idx, y, x], neginf=-1e4, posinf=1e4)

    dx = fit(px, px > 0, px < w - 1, lambda c: at(py, c))
    dy = fit(py, py > 0, py < h - 1, lambda c: at(c, px))
    offset = torch.stack([px.float() + dx - RADIUS, py.float() + dy - RADIUS], 1)
    return offset, torch.stack([px, py], 1)
