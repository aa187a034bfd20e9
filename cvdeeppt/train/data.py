"""Synthetic training pairs with exact ground truth (and optional real KITTI flow).

A pair is cut from a base image (scikit-image's bundled samples, which load offline, and
procedural textures): frame t+1 ``I(p) = base(A p)`` and frame t ``J(q) = base(A B(q))``, where
``A`` is a random similarity (crop scale, rotation, position) and ``B`` a homography plus a smooth
deformation. The true position in frame t+1 of a query pixel ``q`` of frame t is therefore exactly
``B(q)``; both frames are sampled straight from the base image, so neither is interpolated twice.
A moving layer (``layer_share``) composites a textured polygon with its own motion ``G`` over both
frames: a pixel ``q`` of frame t on it has the true position ``G(q)`` (with ``layer_warp``, ``G`` bends by a
smooth field: a deforming figure). A flow blur (``flow_blur_share``)
smears each pixel of both frames along its own true motion. With ``boundary_share``, that share of a
layered pair's query pixels is drawn near the layer's edge.
Occluders are pasted into either frame, specular highlights are painted at the same image position in
both frames (they do not move with the surface), and each frame gets its own photometric change,
blur, motion blur, plasma shading, noise and JPEG (kornia).
"""
from __future__ import annotations

import glob
import os
from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from ..model import RADIUS, RECEPTIVE_FIELD

__all__ = ["PairBatch", "SyntheticPairs", "base_images", "read_kitti_flow", "kitti_pairs"]

HALF_RF = RECEPTIVE_FIELD // 2  # 9

_SKIMAGE_SAMPLES = (
    "astronaut", "brick", "camera", "cat", "coffee", "coins", "grass", "gravel", "horse",
    "hubble_deep_field", "immunohistochemistry", "moon", "page", "rocket", "text", "retina", "cell",
    "clock", "colorwheel", "shepp_logan_phantom",
)


def _gray(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype == bool:
        img = img.astype(np.uint8) * 255
    if img.ndim == 3:
        img = cv2.cvtColor(img[..., :3].astype(np.uint8), cv2.COLOR_RGB2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def _procedural(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """Multi-octave value noise with random strokes, rectangles and blobs (man-made and organic)."""
    img = np.zeros((size, size), np.float32)
    for octave in range(1, 7):
        n = 2 ** octave
        layer = cv2.resize(rng.standard_normal((n, n)).astype(np.float32), (size, size),
                           interpolation=cv2.INTER_CUBIC)
        img += layer * rng.uniform(0.2, 1.0) / octave ** rng.uniform(0.3, 1.2)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    for _ in range(rng.integers(0, 40)):
        kind = rng.integers(3)
        colour = float(rng.uniform(0, 255))
        p = rng.integers(0, size, 2)
        if kind == 0:
            q = rng.integers(0, size, 2)
            cv2.line(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), colour, int(rng.integers(1, 6)))
        elif kind == 1:
            q = p + rng.integers(5, 80, 2)
            cv2.rectangle(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), colour, -1)
        else:
            axes = (int(rng.integers(3, 40)), int(rng.integers(3, 40)))
            cv2.ellipse(img, (int(p[0]), int(p[1])), axes, float(rng.uniform(0, 180)), 0, 360, colour, -1)
    return np.clip(img, 0, 255).astype(np.uint8)


def _dead_leaves(rng: np.random.Generator, textures: list[np.ndarray], size: int = 512) -> np.ndarray:
    """A dead-leaves image: overlapping ellipses, boxes and polygons of a wide range of sizes, each
    filled with a shaded flat grey or a rotated, rescaled patch of one of ``textures``."""
    img = np.full((size, size), rng.uniform(0, 255), np.float32)
    for _ in range(int(rng.integers(200, 500))):
        r = float(np.exp(rng.uniform(np.log(3.0), np.log(size / 4))))
        c = rng.uniform(-r / 2, size + r / 2, 2)
        x0, y0 = max(int(c[0] - r) - 1, 0), max(int(c[1] - r) - 1, 0)
        x1, y1 = min(int(c[0] + r) + 2, size), min(int(c[1] + r) + 2, size)
        if x1 - x0 < 2 or y1 - y0 < 2:
            continue
        h, w = y1 - y0, x1 - x0
        cx, cy = c[0] - x0, c[1] - y0
        mask = np.zeros((h, w), np.uint8)
        kind, angle = int(rng.integers(3)), float(rng.uniform(0, 180))
        if kind == 0:
            axes = (max(int(r), 1), max(int(r * rng.uniform(0.3, 1.0)), 1))
            cv2.ellipse(mask, (int(cx), int(cy)), axes, angle, 0, 360, 255, -1, cv2.LINE_AA)
        else:
            if kind == 1:
                corners = cv2.boxPoints(((cx, cy), (2 * r, 2 * r * rng.uniform(0.2, 1.0)), angle))
            else:
                t = np.sort(rng.uniform(0, 2 * np.pi, int(rng.integers(3, 8))))
                rad = r * rng.uniform(0.4, 1.0, t.size)
                corners = np.stack([cx + rad * np.cos(t), cy + rad * np.sin(t)], 1)
            cv2.fillPoly(mask, [np.round(corners).astype(np.int32)], 255, cv2.LINE_AA)
        alpha = mask.astype(np.float32) / 255
        if rng.random() < 0.4 or not textures:
            ys, xs = np.mgrid[0:h, 0:w].astype(np.float32)
            g = rng.normal(0, 0.4, 2)
            fill = rng.uniform(0, 255) + g[0] * (xs - cx) + g[1] * (ys - cy)
        else:
            tex = textures[int(rng.integers(len(textures)))]
            s, a = float(np.exp(rng.uniform(np.log(0.4), np.log(2.5)))), rng.uniform(-np.pi, np.pi)
            tx, ty = rng.uniform(0, tex.shape[1]), rng.uniform(0, tex.shape[0])
            m = np.array([[s * np.cos(a), -s * np.sin(a), tx], [s * np.sin(a), s * np.cos(a), ty]])
            fill = cv2.warpAffine(tex, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                                  borderMode=cv2.BORDER_REFLECT_101).astype(np.float32)
            fill = (fill - fill.mean()) * rng.uniform(0.3, 1.5) + rng.uniform(30, 225)
        patch = img[y0:y1, x0:x1]
        patch += (fill - patch) * alpha
    return np.clip(img, 0, 255).astype(np.uint8)


def base_images(seed: int = 0, n_procedural: int = 12, n_leaves: int = 0) -> list[np.ndarray]:
    """Grey uint8 base images: scikit-image's offline samples, seeded procedural textures and
    ``n_leaves`` seeded dead-leaves images made of patches of the others."""
    import skimage.data

    images = []
    for name in _SKIMAGE_SAMPLES:
        try:
            images.append(_gray(getattr(skimage.data, name)()))
        except Exception:  # a sample that would need a download is skipped
            continue
    try:
        left, right, _ = skimage.data.stereo_motorcycle()
        images += [_gray(left), _gray(right)]
    except Exception:
        pass
    rng = np.random.default_rng(seed)
    images += [_procedural(rng) for _ in range(n_procedural)]
    textures = list(images)
    images += [_dead_leaves(rng, textures) for _ in range(n_leaves)]
    return images


def read_kitti_flow(path: str) -> tuple[np.ndarray, np.ndarray]:
    """KITTI flow PNG -> ``(flow (H, W, 2) float32, valid (H, W) bool)``; u = (R - 2^15) / 64."""
    raw = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 3 or raw.dtype != np.uint16:
        raise ValueError(f"{path}: expected a 16-bit 3-channel KITTI flow PNG")
    bgr = raw.astype(np.float32)
    flow = np.stack([(bgr[..., 2] - 2 ** 15) / 64.0, (bgr[..., 1] - 2 ** 15) / 64.0], -1)
    return flow, raw[..., 0] > 0


def kitti_pairs(root: str) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """All ``(frame_t, frame_t1, flow, valid)`` of a KITTI 2012/2015 training folder (grey uint8)."""
    training = os.path.join(root, "training") if os.path.isdir(os.path.join(root, "training")) else root
    flow_dir = next((os.path.join(training, d) for d in ("flow_occ", "flow_noc")
                     if os.path.isdir(os.path.join(training, d))), None)
    img_dir = next((os.path.join(training, d) for d in ("image_2", "colored_0", "image_0")
                    if os.path.isdir(os.path.join(training, d))), None)
    if flow_dir is None or img_dir is None:
        raise FileNotFoundError(f"--kitti-root {root!r}: expected training/flow_occ (or flow_noc) and "
                                "training/image_2 (or colored_0, image_0)")
    pairs = []
    for flow_path in sorted(glob.glob(os.path.join(flow_dir, "*_10.png"))):
        stem = os.path.basename(flow_path)[:-len("_10.png")]
        a = cv2.imread(os.path.join(img_dir, f"{stem}_10.png"), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(os.path.join(img_dir, f"{stem}_11.png"), cv2.IMREAD_GRAYSCALE)
        if a is None or b is None:
            continue
        flow, valid = read_kitti_flow(flow_path)
        pairs.append((a, b, flow, valid))
    if not pairs:
        raise FileNotFoundError(f"--kitti-root {root!r}: no readable NNNNNN_10.png flow files")
    return pairs


@dataclass
class PairBatch:
    """A batch of training pairs.

    frame_t, frame_t1 : (B, 1, S, S) float32 grey levels in [0, 255]
    query : (B, K, 2) int64 pixel (x, y) of frame t, inside the region whose whole search window fits
    truth : (B, K, 2) float32 true (x, y) in frame t+1
    visible : (B, K) bool, False where the point is occluded in frame t+1 or covered in frame t
    """

    frame_t: torch.Tensor
    frame_t1: torch.Tensor
    query: torch.Tensor
    truth: torch.Tensor
    visible: torch.Tensor


def _homography(rng: np.random.Generator, size: int, strong: bool = False) -> np.ndarray:
    """A random homography about the crop centre; ``strong`` widens scale, rotation, shear and
    perspective (a ground plane seen at a grazing angle, an object coming at the camera)."""
    c = size / 2.0
    if rng.random() < 0.4:
        shift = rng.uniform(-3, 3, 2)
    else:
        shift = rng.uniform(-16, 16, 2)
    k = 2.0 if strong else 1.0
    angle = np.deg2rad(rng.normal(0, 6 * k))
    scale = np.exp(rng.uniform(-0.22, 0.22) * k)
    aniso = np.exp(rng.normal(0, 0.05 * k))
    shear = rng.normal(0, 0.04 * k)
    ca, sa = np.cos(angle) * scale, np.sin(angle) * scale
    m = np.array([[ca * aniso, -sa + shear, 0], [sa, ca / aniso, 0], [0, 0, 1]])
    m[2, :2] = rng.normal(0, 4e-4 * k ** 2, 2)
    t0 = np.array([[1, 0, -c], [0, 1, -c], [0, 0, 1]])
    t1 = np.array([[1, 0, c + shift[0]], [0, 1, c + shift[1]], [0, 0, 1]])
    return t1 @ m @ t0


def _deformation(rng: np.random.Generator, size: int, amp: float | None = None, n: int | None = None) -> np.ndarray:
    """A smooth ``(size, size, 2)`` displacement field: ``n x n`` Gaussian control vectors of scale ``amp``
    px, interpolated (by default ``amp`` up to 2.5 px in 60 % of the draws, else 0, and ``n`` 2 to 5)."""
    if amp is None:
        amp = rng.uniform(0, 2.5) if rng.random() < 0.6 else 0.0
    if n is None:
        n = int(rng.integers(2, 6))
    field = rng.standard_normal((n, n, 2)).astype(np.float32) * amp
    return cv2.resize(field, (size, size), interpolation=cv2.INTER_CUBIC)


def _paste_occluder(rng: np.random.Generator, img: np.ndarray, texture: np.ndarray) -> np.ndarray:
    """Paste a textured random polygon; returns the boolean mask of covered pixels."""
    size = img.shape[0]
    centre = rng.uniform(0, size, 2)
    n = int(rng.integers(3, 8))
    radius = rng.uniform(8, size / 3)
    ang = np.sort(rng.uniform(0, 2 * np.pi, n))
    pts = centre + np.stack([np.cos(ang), np.sin(ang)], 1) * radius * rng.uniform(0.5, 1.0, (n, 1))
    mask = np.zeros_like(img, np.uint8)
    cv2.fillPoly(mask, [pts.astype(np.int32)], 1)
    y0, x0 = rng.integers(0, texture.shape[0] - size), rng.integers(0, texture.shape[1] - size)
    patch = texture[y0:y0 + size, x0:x0 + size].astype(np.float32) * rng.uniform(0.5, 1.5)
    img[mask > 0] = np.clip(patch, 0, 255)[mask > 0]
    return mask > 0


def _polygon_alpha(rng: np.random.Generator, size: int, lo: float, hi: float) -> np.ndarray:
    """Coverage in [0, 1] of a random polygon centred in ``[lo, hi]^2`` (drawn 4x finer, then averaged,
    so its edge is anti-aliased as a rendered object's is)."""
    centre = rng.uniform(lo, hi, 2)
    n = int(rng.integers(3, 9))
    radius = rng.uniform(12, 45)
    ang = (np.arange(n) + rng.uniform(-0.3, 0.3, n)) * (2 * np.pi / n) + rng.uniform(0, 2 * np.pi)  # star-shaped
    pts = centre + np.stack([np.cos(ang), np.sin(ang)], 1) * radius * rng.uniform(0.5, 1.0, (n, 1))
    fine = np.zeros((4 * size, 4 * size), np.uint8)
    cv2.fillPoly(fine, [np.round((pts + 0.5) * 4 - 0.5).astype(np.int32)], 255)
    return cv2.resize(fine, (size, size), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0


def _layer_motion(rng: np.random.Generator, centre: np.ndarray) -> np.ndarray:
    """A similarity about ``centre`` (3x3): frame t position -> the layer's frame t+1 position, moving
    independently of the background (rotation, scale change, a shift of up to 14 px per axis)."""
    angle = np.deg2rad(rng.normal(0, 8))
    scale = np.exp(rng.uniform(-0.15, 0.15))
    shift = rng.uniform(-14, 14, 2)
    ca, sa = np.cos(angle) * scale, np.sin(angle) * scale
    m = np.array([[ca, -sa, 0], [sa, ca, 0], [0, 0, 1]])
    t0 = np.array([[1, 0, -centre[0]], [0, 1, -centre[1]], [0, 0, 1]])
    t1 = np.array([[1, 0, centre[0] + shift[0]], [0, 1, centre[1] + shift[1]], [0, 0, 1]])
    return t1 @ m @ t0


def _moving_layer(rng: np.random.Generator, frame_t: np.ndarray, frame_t1: np.ndarray, bq: np.ndarray,
                  texture: np.ndarray, warp_amp: float = 0.0):
    """Composite a textured polygon that moves on its own (a foreground object) over both frames.

    The layer is a polygon in frame t+1, showing ``texture`` under a random similarity; in frame t it sits
    where its own motion ``G`` (:func:`_layer_motion`) maps back from, so a frame-t pixel ``q`` on it has the
    true position ``G(q)``. ``warp_amp`` > 0: ``G`` also bends, by a smooth field whose control vectors have
    a standard deviation drawn up to that many px (a figure that deforms as it moves: limbs, cloth).
    Returns the two frames, the truth map with the layer's pixels replaced, the frame-t pixels on the
    layer (coverage over one half) and the frame-t+1 coverage over one half (the background it hides).
    """
    size = bq.shape[0]
    lo, hi = HALF_RF + RADIUS, size - HALF_RF - RADIUS - 1
    alpha_t1 = _polygon_alpha(rng, size, lo, hi)
    rows, cols = np.nonzero(alpha_t1 > 0.5)
    if len(cols) == 0:
        return frame_t, frame_t1, bq, np.zeros((size, size), bool), np.zeros((size, size), bool)
    g = _layer_motion(rng, np.array([cols.mean(), rows.mean()]))
    scale = np.exp(rng.uniform(np.log(0.5), 0.0))  # (not minified: a minified texture aliases)
    angle = rng.uniform(-np.pi, np.pi)
    th, tw = texture.shape
    ca, sa = np.cos(angle) * scale, np.sin(angle) * scale
    a = np.array([[ca, -sa, rng.uniform(0.3, 0.7) * tw], [sa, ca, rng.uniform(0.3, 0.7) * th], [0, 0, 1]])
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    grid = np.stack([xs, ys, np.ones_like(xs)], -1)

    def warp(img, m):  # img sampled at m applied to each pixel
        mp = grid @ m.T
        return cv2.remap(img, mp[..., 0].astype(np.float32), mp[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REFLECT_101)

    gain, bias = rng.uniform(0.6, 1.4), rng.uniform(-30, 30)
    tex = np.clip(texture.astype(np.float32) * gain + bias, 0, 255)
    gq = grid @ g.T
    layer_t1 = warp(tex, a)
    if warp_amp > 0:  # (no draw at 0: older streams unchanged)
        gq[..., :2] += _deformation(rng, size, float(rng.uniform(0, warp_amp)), int(rng.integers(2, 5)))
        at = gq @ a.T  # the texture and the coverage sampled at the layer's own bent frame-t+1 positions
        layer_t = cv2.remap(tex, at[..., 0].astype(np.float32), at[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REFLECT_101)
        alpha_t = cv2.remap(alpha_t1, gq[..., 0].astype(np.float32), gq[..., 1].astype(np.float32),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    else:
        layer_t, alpha_t = warp(tex, a @ g), warp(alpha_t1, g)
    frame_t1 = frame_t1 * (1 - alpha_t1) + layer_t1 * alpha_t1
    frame_t = frame_t * (1 - alpha_t) + layer_t * alpha_t
    on_t = alpha_t > 0.5
    bq = np.where(on_t[..., None], gq[..., :2], bq)
    return frame_t, frame_t1, bq, on_t, alpha_t1 > 0.5


def _edge_band(mask: np.ndarray, radius: int) -> np.ndarray:
    """Pixels within ``radius`` px (larger coordinate) of the edge of ``mask``, on either side."""
    m = mask.astype(np.uint8)
    k = np.ones((2 * radius + 1, 2 * radius + 1), np.uint8)
    return (cv2.dilate(m, k) > 0) & ~(cv2.erode(m, k, borderType=cv2.BORDER_REPLICATE) > 0)


def _highlights(rng: np.random.Generator, size: int) -> np.ndarray:
    """Specular highlights: an additive map in [0, 1] fixed in image coordinates."""
    spec = np.zeros((size, size), np.float32)
    for _ in range(int(rng.integers(1, 5))):
        c = rng.uniform(0, size, 2)
        axes = (int(rng.integers(2, 12)), int(rng.integers(2, 8)))
        cv2.ellipse(spec, (int(c[0]), int(c[1])), axes, float(rng.uniform(0, 180)), 0, 360, 1.0, -1)
    return cv2.GaussianBlur(spec, (0, 0), rng.uniform(1, 3))


def _motion_blur(img: np.ndarray, length: float, angle_deg: float) -> np.ndarray:
    """Average along a centred line segment of ``length`` px at ``angle_deg`` (a linear motion blur)."""
    size = int(np.ceil(length)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    d = 0.5 * length * np.array([np.cos(np.deg2rad(angle_deg)), np.sin(np.deg2rad(angle_deg))])
    cv2.line(kernel, (int(round(c - d[0])), int(round(c - d[1]))), (int(round(c + d[0])), int(round(c + d[1]))),
             1.0, 1, cv2.LINE_AA)
    return cv2.filter2D(img, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT_101)


def _smear_pair(rng: np.random.Generator, frames, length: float, angle: float) -> list:
    """Each frame motion-blurred by about ``length`` px at about ``angle`` degrees (jittered per frame)."""
    return [_motion_blur(f, length * np.exp(rng.normal(0, 0.15)), angle + rng.normal(0, 8)) for f in frames]


def _motion_smear(rng: np.random.Generator, frame_t: np.ndarray, frame_t1: np.ndarray, bq: np.ndarray):
    """Both frames blurred along the pair's motion at the crop centre (``bq``: the truth map), by 30 to
    100 % of its length (2 to 16 px; a random direction where it barely moves), each frame's length and
    angle jittered; then, each with probability 0.3, the same defocus and a haze of jittered strength."""
    c = bq.shape[0] // 2
    flow = bq[c, c] - c
    speed = float(np.hypot(*flow))
    angle = np.degrees(np.arctan2(flow[1], flow[0])) if speed >= 2 else rng.uniform(0, 180)
    length = float(np.clip(speed * rng.uniform(0.3, 1.0), 2, 16)) if speed >= 2 else rng.uniform(2, 8)
    out = _smear_pair(rng, (frame_t, frame_t1), length, angle)
    if rng.random() < 0.3:
        sigma = rng.uniform(1.0, 2.5)
        out = [cv2.GaussianBlur(f, (0, 0), sigma) for f in out]
    if rng.random() < 0.3:
        level, strength = rng.uniform(90, 200), rng.uniform(0.2, 0.6)
        out = [f * (1 - s) + level * s for f, s in zip(out, strength * np.exp(rng.normal(0, 0.1, 2)))]
    return out[0], out[1]


def _flow_blur(rng: np.random.Generator, frame_t: np.ndarray, frame_t1: np.ndarray, bq: np.ndarray,
               taps: int = 9, max_length: float = 20.0):
    """Both frames motion-blurred pixel by pixel along their own true motion (``bq``: the truth map, frame
    t pixel -> frame t+1 position), as a renderer's shutter blurs each object by its own motion: a layer
    moving on its own by its motion, the background by its. Each pixel averages ``taps`` samples along a
    centred segment of its motion times a shutter fraction (0.3 to 1, jittered per frame), at most
    ``max_length`` px. Frame t+1's motion at a pixel is frame t's at the point that lands there (a fixed
    point of three steps; approximate next to motion boundaries)."""
    size = bq.shape[0]
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    grid = np.stack([xs, ys], -1)
    flow_t = (bq - grid).astype(np.float32)
    flow_t1 = flow_t.copy()
    for _ in range(3):
        at = grid - flow_t1
        flow_t1 = cv2.remap(flow_t, at[..., 0], at[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    shutter = rng.uniform(0.3, 1.0)
    out = []
    for frame, flow in ((frame_t, flow_t), (frame_t1, flow_t1)):
        seg = flow * np.float32(shutter * np.exp(rng.normal(0, 0.15)))
        length = np.linalg.norm(seg, axis=-1, keepdims=True)
        seg *= np.minimum(1.0, max_length / np.maximum(length, 1e-6)).astype(np.float32)
        frame = frame.astype(np.float32)
        acc = np.zeros_like(frame)
        for t in np.linspace(-0.5, 0.5, taps, dtype=np.float32):
            at = grid + t * seg
            acc += cv2.remap(frame, at[..., 0], at[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        out.append(acc / taps)
    return out[0], out[1]


def _photometric(rng: np.random.Generator, img: np.ndarray) -> np.ndarray:
    img = img.astype(np.float32)
    gamma = np.exp(rng.normal(0, 0.2))
    img = 255.0 * (np.clip(img, 0, 255) / 255.0) ** gamma
    img = img * rng.uniform(0.65, 1.4) + rng.uniform(-30, 30)
    if rng.random() < 0.35:
        img = cv2.GaussianBlur(img, (0, 0), rng.uniform(0.4, 1.5))
    return np.clip(img, 0, 255)


class SyntheticPairs(IterableDataset):
    """Endless, seeded, resumable stream of :class:`PairBatch` (generated in worker processes).

    Batch ``i`` depends only on ``(seed, i)``; iteration starts at ``start`` so a resumed run sees
    the batches it has not seen yet.
    """

    def __init__(self, batch_pairs: int = 12, points: int = 128, size: int = 128, seed: int = 0,
                 start: int = 0, kitti: list | None = None, kitti_share: float = 0.5,
                 clean: bool = False, strong_share: float = 0.0, leaves: int = 0, blur_share: float = 0.0,
                 layer_share: float = 0.0, flow_blur_share: float = 0.0, boundary_share: float = 0.0,
                 layer_warp: float = 0.0) -> None:
        super().__init__()
        # a moving layer's own motion also bends by a smooth field (control vectors' standard deviation drawn up
        # to this many px: a figure deforming as it moves, as Sintel's do where Deep-PT misses most)
        self.layer_warp = layer_warp
        # of a layered pair's query points, this share is drawn within HALF_RF px of the layer's edge in
        # frame t (the receptive field holds both motions), where the points of rendered scenes with
        # moving figures gather, and over half of Deep-PT's misses on Sintel final
        self.boundary_share = boundary_share
        # pairs blurred pixel by pixel along their own true motion (a moving layer by its own, the
        # background by its), as a rendered shutter blurs each object by its motion
        self.flow_blur_share = flow_blur_share
        # pairs with a foreground layer moving on its own over the background (motion boundaries, both
        # sides visible, the background it hides occluded)
        self.layer_share = layer_share
        # pairs smeared in both frames along their own motion (a fast camera or object, as in rendered
        # or real video with a long exposure), some also defocused or seen through haze
        self.blur_share = blur_share
        self.leaves = leaves  # dead-leaves base images added to the samples and textures
        self.strong_share = strong_share  # pairs with strong geometry, often dark or smeared by motion
        self.clean = clean  # geometry only: no occluders, highlights or photometric change (for tests)
        self.batch_pairs, self.points, self.size = batch_pairs, points, size
        self.seed, self.start = seed, start
        self.kitti, self.kitti_share = kitti or [], kitti_share
        self._bases: list[np.ndarray] | None = None
        self._aug = None

    # -- one pair -------------------------------------------------------------------------------
    def _synthetic(self, rng: np.random.Generator):
        size = self.size
        bases = self._bases
        base = bases[int(rng.integers(len(bases)))]
        scale = np.exp(rng.uniform(np.log(0.35), np.log(1.6)))
        angle = rng.uniform(-np.pi, np.pi)
        margin = size * scale * 1.6
        h, w = base.shape
        cx = rng.uniform(min(margin, w / 2), max(w - margin, w / 2))
        cy = rng.uniform(min(margin, h / 2), max(h - margin, h / 2))
        ca, sa = np.cos(angle) * scale, np.sin(angle) * scale
        a = np.array([[ca, -sa, cx - (ca - sa) * size / 2], [sa, ca, cy - (sa + ca) * size / 2], [0, 0, 1]])
        ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
        grid = np.stack([xs, ys, np.ones_like(xs)], -1)
        # frame t+1: I(p) = base(A p)
        ap = grid @ a.T
        frame_t1 = cv2.remap(base, ap[..., 0].astype(np.float32), ap[..., 1].astype(np.float32),
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101).astype(np.float32)
        # frame t: J(q) = base(A B(q)), B = homography + smooth deformation
        strong = self.strong_share > 0 and rng.random() < self.strong_share
        hmg = _homography(rng, size, strong)
        bq = grid @ hmg.T
        bq = bq[..., :2] / bq[..., 2:]
        bq = bq + _deformation(rng, size)
        abq = np.concatenate([bq, np.ones_like(bq[..., :1])], -1) @ a.T
        frame_t = cv2.remap(base, abq[..., 0].astype(np.float32), abq[..., 1].astype(np.float32),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101).astype(np.float32)
        occluded_t1 = np.zeros((size, size), bool)
        covered_t = np.zeros((size, size), bool)
        layer, background = None, bq  # (the background's truth: what a smear along the camera's motion follows)
        if self.layer_share > 0 and rng.random() < self.layer_share:  # (no draw at 0: older streams unchanged)
            frame_t, frame_t1, bq, on_layer, hidden = _moving_layer(rng, frame_t, frame_t1, bq,
                                                                    bases[int(rng.integers(len(bases)))],
                                                                    self.layer_warp)
            layer = on_layer, hidden
        if self.clean:
            return frame_t, frame_t1, *self._queries(rng, bq, occluded_t1, covered_t, layer)
        if rng.random() < 0.3:
            occluded_t1 = _paste_occluder(rng, frame_t1, bases[int(rng.integers(len(bases)))])
        if rng.random() < 0.15:
            covered_t = _paste_occluder(rng, frame_t, bases[int(rng.integers(len(bases)))])
        if rng.random() < 0.3:
            spec = _highlights(rng, size) * rng.uniform(0.5, 1.0)
            shift = rng.normal(0, 1.0, 2)
            spec_t1 = cv2.warpAffine(spec, np.array([[1, 0, shift[0]], [0, 1, shift[1]]]), (size, size))
            frame_t = frame_t + (255 - frame_t) * spec
            frame_t1 = frame_t1 + (255 - frame_t1) * spec_t1
        if strong and rng.random() < 0.5:  # a dark, low-contrast scene
            gain = rng.uniform(0.2, 0.6)
            frame_t, frame_t1 = frame_t * gain, frame_t1 * gain
        if strong and rng.random() < 0.4:  # a fast camera: both frames smeared along about one direction
            length, angle = rng.uniform(4, 16), rng.uniform(0, 180)
            frame_t, frame_t1 = _smear_pair(rng, (frame_t, frame_t1), length, angle)
        if self.blur_share > 0 and rng.random() < self.blur_share:  # (no draw at 0: older streams unchanged)
            frame_t, frame_t1 = _motion_smear(rng, frame_t, frame_t1, background)
        if self.flow_blur_share > 0 and rng.random() < self.flow_blur_share:  # (no draw at 0: streams unchanged)
            frame_t, frame_t1 = _flow_blur(rng, frame_t, frame_t1, bq)
        frame_t, frame_t1 = _photometric(rng, frame_t), _photometric(rng, frame_t1)
        return frame_t, frame_t1, *self._queries(rng, bq, occluded_t1, covered_t, layer)

    def _queries(self, rng, bq, occluded_t1, covered_t, layer=None):
        """Query pixels whose whole window fits frame t+1's feature map, their truth and visibility."""
        size = self.size
        lo, hi = HALF_RF + RADIUS, size - HALF_RF - RADIUS - 1
        q = rng.integers(lo, hi + 1, (self.points, 2))
        if layer is not None and self.boundary_share > 0:  # (no draw at 0: older streams unchanged)
            cand = np.argwhere(_edge_band(layer[0], HALF_RF)[lo:hi + 1, lo:hi + 1]) + lo
            if len(cand):
                k = int(rng.binomial(self.points, self.boundary_share))
                q[:k] = cand[rng.integers(len(cand), size=k)][:, ::-1]
        truth = bq[q[:, 1], q[:, 0]]
        ti = np.clip(np.round(truth).astype(int), 0, size - 1)
        def dilate(mask):
            return cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0

        # a point is occluded if the occluder covers its true position (dilated by 2 px)
        visible = ~dilate(occluded_t1)[ti[:, 1], ti[:, 0]] & ~covered_t[q[:, 1], q[:, 0]]
        if layer is not None:  # a background point whose truth the moving layer hides (dilated by 2 px)
            on_layer, hidden = layer
            visible &= on_layer[q[:, 1], q[:, 0]] | ~dilate(hidden)[ti[:, 1], ti[:, 0]]
        return q, truth.astype(np.float32), visible

    def _real(self, rng: np.random.Generator):
        size = self.size
        a, b, flow, valid = self.kitti[int(rng.integers(len(self.kitti)))]
        h, w = a.shape
        x0, y0 = int(rng.integers(0, w - size + 1)), int(rng.integers(0, h - size + 1))
        crop = np.s_[y0:y0 + size, x0:x0 + size]
        fl, va = flow[crop], valid[crop]
        lo, hi = HALF_RF + RADIUS, size - HALF_RF - RADIUS - 1
        cand = np.argwhere(va[lo:hi + 1, lo:hi + 1]) + lo
        if len(cand) == 0:
            cand = rng.integers(lo, hi + 1, (1, 2))
        pick = cand[rng.integers(len(cand), size=self.points)]
        q = pick[:, ::-1].copy()
        truth = q + fl[q[:, 1], q[:, 0]]
        visible = va[q[:, 1], q[:, 0]]
        return (_photometric(rng, a[crop]), _photometric(rng, b[crop]), q, truth.astype(np.float32), visible)

    def batch(self, index: int) -> PairBatch:
        """The deterministic batch number ``index``."""
        if self._bases is None:
            self._bases = base_images(self.seed, n_leaves=self.leaves)
        rng = np.random.default_rng([self.seed, index])
        pairs = [self._real(rng) if self.kitti and rng.random() < self.kitti_share else self._synthetic(rng)
                 for _ in range(self.batch_pairs)]
        ft, ft1, q, truth, vis = (np.stack(x) for x in zip(*pairs))
        ft, ft1 = ft.astype(np.float32), ft1.astype(np.float32)
        frame_t = torch.from_numpy(ft)[:, None]
        frame_t1 = torch.from_numpy(ft1)[:, None]
        if not self.clean:
            torch.manual_seed(int(rng.integers(2 ** 31)))
            frame_t, frame_t1 = self._augment(frame_t), self._augment(frame_t1)
        return PairBatch(frame_t, frame_t1, torch.from_numpy(q).long(), torch.from_numpy(truth),
                         torch.from_numpy(vis))

    def _augment(self, frames: torch.Tensor) -> torch.Tensor:
        if self._aug is None:
            import kornia.augmentation as K
            self._aug = torch.nn.Sequential(
                K.RandomMotionBlur(kernel_size=(3, 7), angle=180.0, direction=1.0, p=0.2),
                K.RandomPlasmaShadow(shade_intensity=(-0.35, 0.0), p=0.2),
                K.RandomPlasmaBrightness(roughness=(0.1, 0.5), intensity=(0.0, 0.3), p=0.1),
                K.RandomGaussianNoise(std=0.025, p=0.5),
            )
            self._jpeg = K.RandomJPEG(jpeg_quality=(35.0, 95.0), p=0.25)
        x = self._aug(frames / 255.0).clamp(0, 1)
        x = self._jpeg(x.expand(-1, 3, -1, -1)).mean(1, keepdim=True)
        return (x * 255.0).clamp(0, 255)

    def __iter__(self):
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info is not None else (0, 1)
        index = self.start + wid
        while True:
            yield self.batch(index)
            index += nw
