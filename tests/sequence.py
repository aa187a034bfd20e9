"""A generated video with exact ground truth: a textured surface under a smooth chain of homographies
plus a smooth non-rigid deformation, so every surface point's true position is known in every frame.

Independent of cvdeeppt (numpy and cv2 only), so the tests that use it measure cvdeeppt against a
reference that cvdeeppt cannot influence.

Model
-----
A surface point ``u`` (texture pixels) appears in frame ``t`` at

    x = y + d_t(y),   y = H_t(u)

where ``H_t`` is a homography that moves smoothly with ``t`` (drift, rotation, zoom, a little
perspective) and ``d_t`` is a smooth displacement field in frame coordinates (a few sinusoids whose
phase drifts with ``t``; amplitude ``deform`` px, gradient well below 1). Frames are rendered by
inverting that map per pixel (fixed-point iteration ``y <- x - d_t(y)``, then ``u = H_t^-1(y)``) and
sampling the texture. Photometric change (slow gain/bias drift, sensor noise) and, optionally,
specular highlights that stay put in the image instead of moving with the surface (as on wet tissue)
are added on top; points on a highlight are *not* where the surface is, so a tracker that follows a
highlight is wrong by the ground truth.

Coordinates are (x, y) pixels, (0, 0) the centre of the top-left pixel, as in OpenCV.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

__all__ = ["Sequence", "make_sequence", "surface_texture"]


def surface_texture(h: int, w: int, seed: int = 0) -> np.ndarray:
    """A tissue-like grey uint8 ``(h, w)`` texture: multi-scale noise, blobs, vessel-like curves,
    some smooth (hard to track) areas and a periodic patch (ambiguous to track)."""
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for octave in range(2, 10):
        n = 2 ** octave
        img += cv2.resize(rng.standard_normal((n, n)).astype(np.float32), (w, h),
                          interpolation=cv2.INTER_CUBIC) / octave ** 0.7
    img = cv2.normalize(img, None, 40, 215, cv2.NORM_MINMAX)
    for _ in range(h * w // 2500):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(img, c, int(rng.integers(2, 10)), float(rng.uniform(30, 230)), -1, cv2.LINE_AA)
    for _ in range(h * w // 12000):  # vessels: smooth random curves
        p = rng.uniform((0, 0), (w, h), (1, 2))
        steps = rng.normal(0, 1, (40, 2)).cumsum(0) * 0.3 + rng.normal(0, 1, 2)
        steps /= np.maximum(np.linalg.norm(steps, axis=1, keepdims=True), 1e-6)
        curve = (p + 6 * steps.cumsum(0)).astype(np.int32)
        cv2.polylines(img, [curve], False, float(rng.uniform(20, 90)), int(rng.integers(1, 4)), cv2.LINE_AA)
    # smooth patches (little texture: a detector should avoid them)
    blur = cv2.GaussianBlur(img, (0, 0), 9)
    smooth = np.zeros((h, w), np.float32)
    for _ in range(4):
        c = (int(rng.integers(0, w)), int(rng.integers(0, h)))
        cv2.circle(smooth, c, int(rng.integers(h // 12, h // 6)), 1.0, -1)
    smooth = cv2.GaussianBlur(smooth, (0, 0), 6)
    img = img * (1 - smooth) + blur * smooth
    # a periodic patch (a grid: locally ambiguous under motion of one period)
    y0, x0 = int(rng.integers(0, h - h // 5)), int(rng.integers(0, w - w // 5))
    yy, xx = np.mgrid[0:h // 5, 0:w // 5]
    grid = 128 + 60 * np.sign(np.sin(2 * np.pi * xx / 8) * np.sin(2 * np.pi * yy / 8))
    img[y0:y0 + h // 5, x0:x0 + w // 5] = 0.3 * img[y0:y0 + h // 5, x0:x0 + w // 5] + 0.7 * grid
    return np.clip(img, 0, 255).astype(np.uint8)


@dataclass
class Sequence:
    """Frames and the exact surface <-> frame maps of a generated sequence.

    Attributes
    ----------
    frames : list of ndarray
        ``T`` frames, ``(h, w)`` uint8 grey.
    homographies : ndarray
        ``(T, 3, 3)`` float64, ``H_t``: texture pixels -> undeformed frame pixels.
    deform : float
        Amplitude of the displacement field, px.
    """

    frames: list
    homographies: np.ndarray
    deform: float
    texture: np.ndarray = field(repr=False)
    highlight_mask: list = field(repr=False, default_factory=list)
    _phase: np.ndarray = field(repr=False, default=None)
    _waves: np.ndarray = field(repr=False, default=None)

    @property
    def shape(self) -> tuple[int, int]:
        return self.frames[0].shape[:2]

    def __len__(self) -> int:
        return len(self.frames)

    def displacement(self, t: int, y: np.ndarray) -> np.ndarray:
        """``d_t(y)`` for ``y`` ``(..., 2)`` float64 frame pixels -> ``(..., 2)`` px."""
        out = np.zeros_like(y, dtype=np.float64)
        for (kx, ky, amp_x, amp_y), ph in zip(self._waves, self._phase[t]):
            arg = kx * y[..., 0] + ky * y[..., 1] + ph
            out[..., 0] += amp_x * np.sin(arg)
            out[..., 1] += amp_y * np.cos(arg)
        return out * self.deform

    def to_frame(self, t: int, u: np.ndarray) -> np.ndarray:
        """Surface points ``u`` ``(N, 2)`` -> their true positions in frame ``t`` ``(N, 2)`` float64."""
        y = cv2.perspectiveTransform(np.asarray(u, np.float64).reshape(-1, 1, 2), self.homographies[t])
        y = y.reshape(-1, 2)
        return y + self.displacement(t, y)

    def to_surface(self, t: int, x: np.ndarray, iterations: int = 12) -> np.ndarray:
        """Frame-``t`` pixels ``x`` ``(N, 2)`` -> surface points ``(N, 2)`` float64 (exact inverse)."""
        x = np.asarray(x, np.float64).reshape(-1, 2)
        y = x.copy()
        for _ in range(iterations):
            y = x - self.displacement(t, y)
        u = cv2.perspectiveTransform(y.reshape(-1, 1, 2), np.linalg.inv(self.homographies[t]))
        return u.reshape(-1, 2)

    def transfer(self, t0: int, x: np.ndarray, t1: int) -> np.ndarray:
        """True positions in frame ``t1`` of the points ``x`` ``(N, 2)`` seen in frame ``t0``."""
        return self.to_frame(t1, self.to_surface(t0, x))

    def inside(self, x: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """``(N,)`` bool: ``x`` ``(N, 2)`` lies at least ``margin`` px inside the frame."""
        h, w = self.shape
        x = np.asarray(x).reshape(-1, 2)
        return ((x[:, 0] >= margin) & (x[:, 0] <= w - 1 - margin)
                & (x[:, 1] >= margin) & (x[:, 1] <= h - 1 - margin))

    def on_highlight(self, t: int, x: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: ``x`` lies on a specular highlight in frame ``t`` (never when there are none)."""
        x = np.asarray(x).reshape(-1, 2)
        if not self.highlight_mask:
            return np.zeros(len(x), bool)
        h, w = self.shape
        xi = np.clip(np.rint(x[:, 0]), 0, w - 1).astype(int)
        yi = np.clip(np.rint(x[:, 1]), 0, h - 1).astype(int)
        return self.highlight_mask[t][yi, xi] > 0


def _homography(t: float, h: int, w: int, th: int, tw: int, motion: float) -> np.ndarray:
    """Smooth camera path: texture centre -> frame centre, then drift, rotation, zoom, perspective."""
    s = 2 * np.pi * t
    drift = motion * np.array([22 * np.sin(s / 50) + 10 * np.sin(s / 23), 14 * np.sin(s / 41 + 1.0)])
    angle = motion * np.deg2rad(6 * np.sin(s / 60 + 0.3))
    zoom = 1 + motion * 0.12 * np.sin(s / 70 + 0.5)
    persp = motion * 1.5e-4 * np.array([np.sin(s / 45), np.cos(s / 55)])
    to_origin = np.array([[1, 0, -tw / 2], [0, 1, -th / 2], [0, 0, 1]], np.float64)
    c, sn = np.cos(angle) * zoom, np.sin(angle) * zoom
    rot = np.array([[c, -sn, 0], [sn, c, 0], [0, 0, 1]])
    proj = np.array([[1, 0, 0], [0, 1, 0], [persp[0], persp[1], 1]])
    shift = np.array([[1, 0, w / 2 + drift[0]], [0, 1, h / 2 + drift[1]], [0, 0, 1]])
    return shift @ proj @ rot @ to_origin


def make_sequence(n_frames: int = 60, h: int = 240, w: int = 320, seed: int = 0, motion: float = 1.0,
                  deform: float = 2.5, noise: float = 1.5, highlights: int = 3) -> Sequence:
    """Render a seeded sequence.

    Parameters
    ----------
    n_frames, h, w : int
        Length and frame size.
    motion : float
        Scale of the camera path (1.0: about 2-4 px per frame, up to ~35 px drift over 60 frames).
    deform : float
        Amplitude of the non-rigid displacement, px (its change between frames is well under 1 px).
    noise : float
        Std of the per-frame Gaussian sensor noise, grey levels.
    highlights : int
        Specular highlights fixed in the image (they slowly wander, not with the surface).

    Returns
    -------
    Sequence
    """
    rng = np.random.default_rng(seed)
    th, tw = int(h * 1.8), int(w * 1.8)
    texture = surface_texture(th, tw, seed)
    homs = np.stack([_homography(t, h, w, th, tw, motion) for t in range(n_frames)])
    n_waves = 4
    wavelength = rng.uniform(0.6, 1.2, n_waves) * max(h, w)
    direction = rng.uniform(0, 2 * np.pi, n_waves)
    waves = np.stack([2 * np.pi / wavelength * np.cos(direction), 2 * np.pi / wavelength * np.sin(direction),
                      rng.uniform(0.5, 1.0, n_waves) / n_waves * 2, rng.uniform(0.5, 1.0, n_waves) / n_waves * 2], 1)
    speed = rng.uniform(0.03, 0.08, n_waves) * rng.choice([-1, 1], n_waves)
    phase = rng.uniform(0, 2 * np.pi, n_waves)[None] + np.arange(n_frames)[:, None] * speed[None]
    seq = Sequence([], homs, deform, texture, [], phase, waves)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    grid = np.stack([xx, yy], -1).reshape(-1, 2)
    spots = rng.uniform((0.15 * w, 0.15 * h), (0.85 * w, 0.85 * h), (highlights, 2))
    radii = rng.uniform(4, 9, highlights)
    for t in range(n_frames):
        u = seq.to_surface(t, grid).reshape(h, w, 2).astype(np.float32)
        frame = cv2.remap(texture, u[..., 0], u[..., 1], cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT_101)
        gain = 1 + 0.08 * np.sin(2 * np.pi * t / 37)
        bias = 6 * np.sin(2 * np.pi * t / 29 + 1)
        img = frame.astype(np.float32) * gain + bias + rng.normal(0, noise, (h, w)).astype(np.float32)
        mask = np.zeros((h, w), np.uint8)
        if highlights:
            spec = np.zeros((h, w), np.float32)
            for (cx, cy), r in zip(spots + 3 * np.sin(t / 9 + np.arange(highlights)[:, None]), radii):
                cv2.ellipse(spec, (int(cx), int(cy)), (int(r * 1.6), int(r)), 30, 0, 360, 1.0, -1)
            spec = cv2.GaussianBlur(spec, (0, 0), 1.5)
            img = img * (1 - spec) + 250 * spec
            mask = (spec > 0.2).astype(np.uint8)
        seq.frames.append(np.clip(img, 0, 255).astype(np.uint8))
        seq.highlight_mask.append(mask)
    return seq
