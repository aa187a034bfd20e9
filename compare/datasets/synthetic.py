"""The embedded default: seeded KITTI-format and MIS-format sets generated on the fly.

They are written to a folder in the real formats and read back through the same readers as real
data, so the default run also exercises the readers. Textures are procedural (seeded noise,
facades, road markings, vessels): scikit-image's sample images are avoided on purpose because
``cvdeeppt.train`` synthesises its training pairs from them.

KITTI-like (``write_kitti_like``): a driving scene of three planar layers seen by a camera that
moves forward and yaws - a road plane (its induced homography gives the expansion about the focus
of expansion and displacements up to about 60 px near the bottom corners), building facades and
sky at a fixed depth, two or three cars that move on their own and static roadside trees with
ragged foliage, all occluding what lies behind them.
Flow is exact, written as 16-bit KITTI PNGs: ``flow_occ`` valid everywhere but the sky,
``flow_noc`` also without pixels hidden by a nearer object in frame 2 or leaving the image.

MIS-like (``write_mis_like``): a procedural tissue texture (pink parenchyma, vessels) viewed
through a camera drifting, rotating and zooming; frames get blur, a drifting smoke-like haze and
specular highlights fixed in the image (the light moves with the endoscope). One sequence is
homography-only (``homographies.txt``); the other adds a smooth breathing-like deformation, so its
ground truth is ``tracks.csv`` (points under a highlight are marked not visible).
"""
from __future__ import annotations

from pathlib import Path
from typing import Tuple

import cv2
import numpy as np

from .base import Tracks
from .io import write_kitti_flow
from .mis import write_homographies_txt, write_tracks_csv

__all__ = ["write_kitti_like", "write_mis_like", "write_default", "render_kitti_pair", "render_mis_sequence"]


# ----------------------------------------------------------------------------------------------
# helpers

def _noise(rng: np.random.Generator, h: int, w: int, cells=(2, 4, 8, 16, 32, 64), decay: float = 0.7) -> np.ndarray:
    """Fractal value noise ``(h, w)`` float32, zero mean, unit std; ``cells`` are feature sizes (px)."""
    out = np.zeros((h, w), np.float32)
    amp = 1.0
    for c in cells:
        gh, gw = h // c + 3, w // c + 3
        small = rng.standard_normal((gh, gw)).astype(np.float32)
        big = cv2.resize(small, (gw * c, gh * c), interpolation=cv2.INTER_CUBIC)
        oy, ox = rng.integers(0, c, 2)
        out += amp * big[oy:oy + h, ox:ox + w]
        amp *= 1.0 / decay if c < 8 else decay
    out -= out.mean()
    return out / (out.std() + 1e-6)


def _hom_apply(H: np.ndarray, x: np.ndarray, y: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    d = H[2, 0] * x + H[2, 1] * y + H[2, 2]
    return (H[0, 0] * x + H[0, 1] * y + H[0, 2]) / d, (H[1, 0] * x + H[1, 1] * y + H[1, 2]) / d


def _translate(tx: float, ty: float) -> np.ndarray:
    return np.array([[1, 0, tx], [0, 1, ty], [0, 0, 1]], np.float64)


def _to_u8(img: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# KITTI-like driving pairs

def _facades(rng, h, w, horizon):
    """Sky and building facades, BGR float, and the sky mask ``(h, w)`` bool."""
    yy = np.arange(h, dtype=np.float32)[:, None]
    sky = np.stack([235 - 0.3 * yy, 215 - 0.2 * yy, 190 - 0.1 * yy], -1) * np.ones((1, w, 1), np.float32)
    sky += 4 * _noise(rng, h, w, cells=(16, 32, 64))[..., None]
    img = sky.copy()
    skymask = np.ones((h, w), bool)
    tex = _noise(rng, h, w, cells=(2, 4, 8, 16))
    x = 0
    while x < w:
        bw = int(rng.integers(40, 130))
        top = int(rng.integers(4, max(6, horizon - 18)))
        base = rng.uniform(70, 190, 3).astype(np.float32)
        x1 = min(w, x + bw)
        img[top:, x:x1] = base + 14 * tex[top:, x:x1, None]
        skymask[top:, x:x1] = False
        wx, wy = int(rng.integers(6, 11)), int(rng.integers(7, 12))
        sx, sy = wx + int(rng.integers(5, 10)), wy + int(rng.integers(5, 9))
        shade = rng.uniform(0.25, 0.6)
        for yy0 in range(top + 4, horizon - wy - 2, sy):
            for xx0 in range(x + 4, x1 - wx - 2, sx):
                img[yy0:yy0 + wy, xx0:xx0 + wx] *= shade + 0.1 * rng.standard_normal()
        img[top:, x:min(w, x + 2)] *= 0.6  # building edge
        x = x1
    return img, skymask


def _road(rng, h, w, cx, cy, f, cam_h):
    """Road texture BGR float: asphalt noise, perspective-correct lane markings and pavements."""
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    below = yy > cy + 0.5
    z = np.where(below, f * cam_h / np.maximum(yy - cy, 0.5), 1e6)
    lat = (xx - cx) * z / f
    n = _noise(rng, h, w, cells=(2, 4, 8, 16, 32))
    grey = 95 + 16 * n
    offset = rng.uniform(-1.0, 1.0)
    for lane_x, dashed in ((-1.8 + offset, True), (1.8 + offset, False), (-5.4 + offset, False)):
        width = 0.12 + 0.03 * np.abs(yy - cy) / h  # keep far markings a pixel wide
        on = (np.abs(lat - lane_x) < width) & below
        if dashed:
            on &= (np.floor(z / 3.0) % 2) == 0
        grey = np.where(on, 215 + 10 * n, grey)
    side = (np.abs(lat - offset) > 6.5) & below
    grey = np.where(side, 150 + 20 * n, grey)
    return np.repeat(grey[..., None], 3, -1) * np.array([1.0, 1.0, 0.98], np.float32)


def _car(rng, h, w, x0, y0, cw, ch):
    """A car texture BGR float and alpha mask (h, w) float in [0, 1] with its box at (x0, y0, cw, ch)."""
    img = np.zeros((h, w, 3), np.float32)
    mask = np.zeros((h, w), np.float32)
    colour = rng.uniform(30, 220, 3).astype(np.float32)
    x0, y0, cw, ch = int(x0), int(y0), max(int(cw), 8), max(int(ch), 8)
    sub = _noise(rng, ch, cw, cells=(2, 4, 8))
    body = colour + 10 * sub[..., None]
    wy = int(0.45 * ch)
    body[: wy] = 40 + 25 * (sub[: wy, :, None] + 1) * np.array([1.1, 1.0, 0.9])  # rear window / roof
    body[int(0.55 * ch):int(0.68 * ch), int(0.08 * cw):int(0.22 * cw)] = (30, 30, 200)  # tail lights
    body[int(0.55 * ch):int(0.68 * ch), int(0.78 * cw):int(0.92 * cw)] = (30, 30, 200)
    body[int(0.72 * ch):int(0.84 * ch), int(0.35 * cw):int(0.65 * cw)] = (220, 220, 220)  # plate
    body[int(0.88 * ch):] *= 0.3  # bumper shadow / wheels
    m = np.ones((ch, cw), np.float32)
    r = max(2, int(0.15 * cw))
    for cxr in (r, cw - r - 1):  # rounded roof corners
        yy, xx = np.mgrid[0:r, 0:cw]
        m[:r][((xx - cxr) ** 2 + (yy - r) ** 2 > r * r) & ((xx < r) if cxr == r else (xx > cw - r - 1))] = 0
    ys, xs = slice(max(0, y0), min(h, y0 + ch)), slice(max(0, x0), min(w, x0 + cw))
    sy, sx = slice(ys.start - y0, ys.stop - y0), slice(xs.start - x0, xs.stop - x0)
    img[ys, xs] = body[sy, sx]
    mask[ys, xs] = m[sy, sx]
    return img, cv2.GaussianBlur(mask, (3, 3), 0.6)


def _tree(rng, h, w, xb, yb, px_per_m):
    """A roadside tree (trunk and foliage crown) standing at image point (xb, yb): BGR float, alpha."""
    img = np.zeros((h, w, 3), np.float32)
    mask = np.zeros((h, w), np.float32)
    th, tw = 2.2 * px_per_m, max(2.0, 0.35 * px_per_m)
    cr = max(4.0, rng.uniform(1.2, 2.0) * px_per_m)
    trunk = np.array([40, 60, 90], np.float32)
    x0, x1 = int(round(xb - tw / 2)), int(round(xb + tw / 2))
    y0, y1 = int(round(yb - th)), int(round(yb))
    cv2.rectangle(img, (x0, y0), (x1, y1), trunk.tolist(), -1)
    cv2.rectangle(mask, (x0, y0), (x1, y1), 1.0, -1)
    cyc = int(round(yb - th - 0.7 * cr))
    crown = np.zeros((h, w), np.float32)
    cv2.ellipse(crown, (int(round(xb)), cyc), (int(cr), int(1.2 * cr)), 0, 0, 360, 1.0, -1)
    leaves = _noise(rng, h, w, cells=(1, 2, 4, 8))
    crown *= (leaves > -0.9).astype(np.float32)  # ragged outline, holes to the background
    green = np.array([40, 110, 60], np.float32)[None, None] * (1 + 0.35 * leaves[..., None])
    img = np.where(crown[..., None] > 0, green, img)
    mask = np.maximum(mask, crown)
    return img, cv2.GaussianBlur(mask, (3, 3), 0.5)


def render_kitti_pair(rng: np.random.Generator, size=(640, 192)):
    """Render one driving-like pair with exact flow.

    Parameters
    ----------
    rng : numpy.random.Generator
    size : (int, int)
        ``(width, height)``.

    Returns
    -------
    img1, img2 : numpy.ndarray
        ``(H, W, 3)`` uint8 BGR.
    flow : numpy.ndarray
        ``(H, W, 2)`` float32 (u, v).
    valid_occ, valid_noc : numpy.ndarray
        ``(H, W)`` bool.
    """
    w, h = size
    f, cam_h = 0.56 * w, 1.65
    cx, cy = w / 2 + rng.uniform(-20, 20), 0.37 * h + rng.uniform(-5, 5)
    fh = f * cam_h
    tz = rng.uniform(0.5, 1.05)  # forward motion (m per frame)
    yaw = rng.uniform(-0.015, 0.015)
    C, Ci = _translate(cx, cy), _translate(-cx, -cy)
    K = np.array([[f, 0, cx], [0, f, cy], [0, 0, 1]])
    R = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    rot = K @ R @ np.linalg.inv(K)
    M_ground = rot @ C @ np.array([[fh, 0, 0], [0, fh, 0], [0, -tz, fh]]) @ Ci
    zb = rng.uniform(25, 45)
    sb = zb / (zb - tz)
    M_back = rot @ C @ np.diag([sb, sb, 1.0]) @ Ci

    bg, skymask = _facades(rng, h, w, int(cy))
    road = _road(rng, h, w, cx, cy, f, cam_h)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    ground1 = yy > cy
    base1 = np.where(ground1[..., None], road, bg)
    bg2 = cv2.warpPerspective(bg, M_back, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    road2 = cv2.warpPerspective(road, M_ground, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    base2 = np.where((yy > cy)[..., None], road2, bg2)

    fx, fy = _hom_apply(M_ground, xx, yy)
    bx, by = _hom_apply(M_back, xx, yy)
    X2, Y2 = np.where(ground1, fx, bx), np.where(ground1, fy, by)
    layer = np.where(ground1, 0, 1)  # 0 road, 1 facades, 2+k car k
    valid = ~(skymask & ~ground1)

    objects = []  # (depth, texture, alpha, M): cars moving on their own, static roadside trees
    for _ in range(int(rng.integers(2, 4))):
        zc = rng.uniform(6, 22)
        xc = rng.uniform(-4.5, 4.5)
        cw, ch = f * 1.8 / zc, f * 1.5 / zc
        tex, alpha = _car(rng, h, w, cx + f * xc / zc - cw / 2, cy + fh / zc - ch, cw, ch)
        tz_rel = tz - rng.uniform(-0.4, 1.2)  # the car's own forward motion differs from ours
        dx = rng.uniform(-0.4, 0.4)
        s = zc / (zc - tz_rel)
        M = rot @ C @ np.array([[s, 0, f * dx / (zc - tz_rel)], [0, s, 0], [0, 0, 1]]) @ Ci
        objects.append((zc, tex, alpha, M))
    for _ in range(int(rng.integers(2, 5))):
        zt = rng.uniform(7, 28)
        xt = rng.choice([-1, 1]) * rng.uniform(4.5, 9.0)
        tex, alpha = _tree(rng, h, w, cx + f * xt / zt, cy + fh / zt, f / zt)
        s = zt / (zt - tz)  # static: moves with the world
        objects.append((zt, tex, alpha, rot @ C @ np.diag([s, s, 1.0]) @ Ci))
    objects.sort(key=lambda c: -c[0])  # far first, near objects drawn over them
    img1, img2 = base1.copy(), base2.copy()
    alphas2 = []
    for k, (zc, tex, alpha, M) in enumerate(objects):
        img1 = alpha[..., None] * tex + (1 - alpha[..., None]) * img1
        tex2 = cv2.warpPerspective(tex, M, (w, h), flags=cv2.INTER_LINEAR)
        a2 = cv2.warpPerspective(alpha, M, (w, h), flags=cv2.INTER_LINEAR)
        img2 = a2[..., None] * tex2 + (1 - a2[..., None]) * img2
        alphas2.append(a2)
        on = alpha > 0.5
        mx, my = _hom_apply(M, xx, yy)
        X2, Y2 = np.where(on, mx, X2), np.where(on, my, Y2)
        layer = np.where(on, 2 + k, layer)
        valid |= on
    flow = np.stack([X2 - xx, Y2 - yy], -1).astype(np.float32)

    inside = (X2 >= 0) & (X2 <= w - 1) & (Y2 >= 0) & (Y2 <= h - 1)
    xi = np.clip(np.rint(X2), 0, w - 1).astype(int)
    yi = np.clip(np.rint(Y2), 0, h - 1).astype(int)
    occluded = np.zeros((h, w), bool)
    for k, a2 in enumerate(alphas2):  # hidden by object k in frame 2 when the pixel lies behind it
        behind = layer < 2 + k
        occluded |= behind & (a2[yi, xi] > 0.5)
    valid_occ = valid
    valid_noc = valid & inside & ~occluded

    vignette = 1 - 0.25 * (((xx - w / 2) / w) ** 2 + ((yy - h / 2) / h) ** 2)  # fixed in the image
    gain, bias = rng.uniform(0.92, 1.08), rng.uniform(-6, 6)
    img1 = img1 * vignette[..., None] + rng.normal(0, 2.0, img1.shape)
    img2 = (img2 * gain + bias) * vignette[..., None] + rng.normal(0, 2.0, img2.shape)
    return _to_u8(img1), _to_u8(img2), flow, valid_occ, valid_noc


def write_kitti_like(root: Path | str, n_pairs: int = 4, seed: int = 0, size=(640, 192)) -> Path:
    """Write ``n_pairs`` driving-like pairs in the KITTI 2015 layout under ``root``.

    Writes ``training/image_2/NNNNNN_10.png``, ``_11.png`` and ``training/flow_occ/``,
    ``training/flow_noc/`` 16-bit flow PNGs. Returns ``root``.
    """
    root = Path(root)
    base = root / "training"
    for d in ("image_2", "flow_occ", "flow_noc"):
        (base / d).mkdir(parents=True, exist_ok=True)
    for i in range(n_pairs):
        rng = np.random.default_rng([seed, 2015, i])
        img1, img2, flow, v_occ, v_noc = render_kitti_pair(rng, size)
        cv2.imwrite(str(base / "image_2" / f"{i:06d}_10.png"), img1)
        cv2.imwrite(str(base / "image_2" / f"{i:06d}_11.png"), img2)
        write_kitti_flow(base / "flow_occ" / f"{i:06d}_10.png", flow, v_occ)
        write_kitti_flow(base / "flow_noc" / f"{i:06d}_10.png", flow, v_noc)
    return root


# ----------------------------------------------------------------------------------------------
# MIS-like surgical sequences

def _tissue(rng, h, w):
    """Procedural tissue texture ``(h, w, 3)`` float BGR: parenchyma, vessels, fat specks."""
    n = _noise(rng, h, w, cells=(2, 4, 8, 16, 32, 64))
    n2 = _noise(rng, h, w, cells=(16, 32, 64))
    base = np.array([110, 115, 195], np.float32) + np.array([12, 14, 28], np.float32) * n[..., None]
    base += np.array([15, 5, -10], np.float32) * n2[..., None]
    vessels = np.zeros((h, w), np.float32)
    for _ in range(int(rng.integers(10, 18))):
        p = rng.uniform((0, 0), (w, h))
        ang = rng.uniform(0, 2 * np.pi)
        width = int(rng.integers(1, 5))
        pts = [p.copy()]
        for _ in range(int(rng.integers(40, 120))):
            ang += rng.normal(0, 0.25)
            p = p + 3.0 * np.array([np.cos(ang), np.sin(ang)])
            pts.append(p.copy())
        cv2.polylines(vessels, [np.round(np.array(pts)).astype(np.int32)], False, 1.0, width, cv2.LINE_AA)
        width = max(1, width - 1)
    vessels = cv2.GaussianBlur(vessels, (0, 0), 0.8)
    img = base * (1 - 0.55 * vessels[..., None]) + np.array([40, 30, 120], np.float32) * 0.55 * vessels[..., None]
    for _ in range(int(rng.integers(8, 16))):  # fat specks
        c = tuple(int(v) for v in rng.uniform((0, 0), (w, h)))
        ax = (int(rng.integers(3, 10)), int(rng.integers(3, 10)))
        cv2.ellipse(img, c, ax, float(rng.uniform(0, 180)), 0, 360, (130, 185, 220), -1, cv2.LINE_AA)
    return cv2.GaussianBlur(img, (0, 0), 0.7)


def _camera_path(rng, n_frames, w, h, margin):
    """Image -> texture homographies ``B_k`` (3, 3) of a drifting, rotating, zooming endoscope."""
    a = rng.uniform(0, 2 * np.pi)
    v = rng.uniform(3, 7) * np.array([np.cos(a), np.sin(a)])
    om, sc = np.deg2rad(rng.uniform(-0.8, 0.8)), rng.uniform(-0.012, 0.012)
    pa, pb = rng.uniform(-4e-5, 4e-5, 2)
    ci, ct = _translate(-w / 2, -h / 2), (w / 2 + margin, h / 2 + margin)
    out = []
    for k in range(n_frames):
        t = k * v + rng.normal(0, 0.7, 2)
        th, s = k * om, 1 + k * sc
        RS = np.array([[s * np.cos(th), -s * np.sin(th), 0], [s * np.sin(th), s * np.cos(th), 0], [0, 0, 1]])
        P = np.array([[1, 0, 0], [0, 1, 0], [k * pa, k * pb, 1]])
        out.append(_translate(ct[0] + t[0], ct[1] + t[1]) @ RS @ P @ ci)
    return out


def _highlights(rng, h, w):
    """Specular highlight weight ``(h, w)`` float in [0, 1], fixed in the image."""
    g = np.zeros((h, w), np.float32)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    for _ in range(int(rng.integers(5, 10))):
        c = rng.uniform((0.1 * w, 0.1 * h), (0.9 * w, 0.9 * h))
        sx, sy = rng.uniform(1.5, 6, 2)
        blob = np.exp(-0.5 * (((xx - c[0]) / sx) ** 2 + ((yy - c[1]) / sy) ** 2))
        g = np.maximum(g, np.clip(1.6 * blob, 0, 1))
    return g


def _effects(rng, img, k, n_frames, spec, haze_field):
    """Blur, smoke-like haze, fixed specular highlights, noise -> uint8."""
    sigma = rng.choice([0.0, 0.5, 1.0, 1.5])
    if sigma > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma)
    if rng.uniform() < 0.3:  # motion blur along a random direction
        L = int(rng.integers(3, 7))
        kern = np.zeros((L, L), np.float32)
        ang = rng.uniform(0, np.pi)
        c = (L - 1) / 2
        for t in np.linspace(-c, c, 4 * L):
            kern[int(round(c + t * np.sin(ang))), int(round(c + t * np.cos(ang)))] = 1
        img = cv2.filter2D(img, -1, kern / kern.sum())
    h, w = img.shape[:2]
    alpha = 0.4 * np.sin(np.pi * (k + 0.5) / n_frames) * haze_field[2 * k:2 * k + h, k:k + w]
    img = img * (1 - alpha[..., None]) + alpha[..., None] * np.array([205, 205, 210], np.float32)
    img = img + (255 - img) * spec[..., None]
    return _to_u8(img + rng.normal(0, 2.0, img.shape))


def _deform(p, centers, amps, sigmas):
    """Smooth displacement ``d(p)``: a sum of Gaussian bumps; p (..., 2) -> (..., 2)."""
    d = np.zeros_like(p)
    for c, a, s in zip(centers, amps, sigmas):
        wgt = np.exp(-0.5 * (((p - c) ** 2).sum(-1, keepdims=True)) / s ** 2)
        d += wgt * a
    return d


def render_mis_sequence(rng: np.random.Generator, size=(320, 256), n_frames: int = 6, deform: bool = False):
    """Render one MIS-like sequence.

    Parameters
    ----------
    rng : numpy.random.Generator
    size : (int, int)
        ``(width, height)``.
    n_frames : int
    deform : bool
        Add the breathing-like deformation (then only tracks are exact ground truth).

    Returns
    -------
    frames : list of numpy.ndarray
        ``(H, W, 3)`` uint8 BGR.
    homographies : list of (int, int, numpy.ndarray)
        ``(i, j, H_ij)`` for consecutive frames and 0 -> k (exact only when ``deform`` is False).
    tracks : Tracks
        Up to 300 tracks started at Harris corners of frame 0.
    """
    w, h = size
    margin = 90
    tex = _tissue(rng, h + 2 * margin, w + 2 * margin)
    B = _camera_path(rng, n_frames, w, h, margin)
    spec = _highlights(rng, h, w)
    haze = np.clip(_noise(rng, h + 2 * n_frames + 2, w + n_frames + 2, cells=(24, 48, 96)) * 0.5 + 0.5, 0, 1)
    nb = 6
    centers = rng.uniform((margin, margin), (w + margin, h + margin), (nb, 2))
    base_amp = rng.uniform(-4, 4, (nb, 2))
    phases = rng.uniform(0, 2 * np.pi, nb)
    sigmas = rng.uniform(30, 60, nb)

    def amps(k):
        return base_amp * np.sin(2 * np.pi * k / 5.0 + phases)[:, None] if deform else base_amp * 0

    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    frames = []
    for k in range(n_frames):
        qx, qy = _hom_apply(B[k], xx, yy)
        q = np.stack([qx, qy], -1)
        p = q.copy()
        for _ in range(12):  # solve p + d(p) = q: the texture point seen at each pixel
            p = q - _deform(p, centers, amps(k), sigmas)
        img = cv2.remap(tex, p[..., 0].astype(np.float32), p[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REFLECT)
        frames.append(_effects(rng, img, k, n_frames, spec, haze))

    homs = [(k, k + 1, np.linalg.inv(B[k + 1]) @ B[k]) for k in range(n_frames - 1)]
    homs += [(0, k, np.linalg.inv(B[k]) @ B[0]) for k in range(2, n_frames)]
    homs = [(i, j, H / H[2, 2]) for i, j, H in homs]

    g0 = cv2.cvtColor(frames[0], cv2.COLOR_BGR2GRAY)
    away = (spec < 0.05).astype(np.uint8)  # start tracks on tissue, not on a highlight
    c = cv2.goodFeaturesToTrack(g0, 300, 0.001, 7, mask=away, useHarrisDetector=True)
    y0 = np.zeros((0, 2)) if c is None else c.reshape(-1, 2).astype(np.float64)
    qx, qy = _hom_apply(B[0], y0[:, 0], y0[:, 1])
    q = np.stack([qx, qy], -1)
    p = q.copy()
    for _ in range(12):
        p = q - _deform(p, centers, amps(0), sigmas)
    pos = np.zeros((len(y0), n_frames, 2), np.float32)
    vis = np.zeros((len(y0), n_frames), bool)
    for k in range(n_frames):
        s = p + _deform(p, centers, amps(k), sigmas)
        x, y = _hom_apply(np.linalg.inv(B[k]), s[:, 0], s[:, 1])
        pos[:, k] = np.stack([x, y], -1)
        inside = (x >= 0) & (x <= w - 1) & (y >= 0) & (y <= h - 1)
        xi, yi = np.clip(np.rint(x), 0, w - 1).astype(int), np.clip(np.rint(y), 0, h - 1).astype(int)
        vis[:, k] = inside & (spec[yi, xi] < 0.3)
    tracks = Tracks(np.arange(len(y0), dtype=np.int64), pos, vis)
    return frames, homs, tracks


def write_mis_like(root: Path | str, seed: int = 0, size=(320, 256), n_frames: int = 6) -> Path:
    """Write two MIS-format sequences under ``root``.

    ``homography/`` (``frames/*.png`` + ``homographies.txt``) and ``deformation/``
    (``frames/*.png`` + ``tracks.csv``). Returns ``root``.
    """
    root = Path(root)
    for name, deform in (("homography", False), ("deformation", True)):
        rng = np.random.default_rng([seed, 7, int(deform)])
        frames, homs, tracks = render_mis_sequence(rng, size, n_frames, deform)
        seq = root / name
        (seq / "frames").mkdir(parents=True, exist_ok=True)
        for k, fr in enumerate(frames):
            cv2.imwrite(str(seq / "frames" / f"{k:06d}.png"), fr)
        if deform:
            write_tracks_csv(seq / "tracks.csv", tracks)
        else:
            write_homographies_txt(seq / "homographies.txt", homs, "generated by compare.datasets.synthetic")
    return root


def write_default(root: Path | str, seed: int = 0) -> Tuple[Path, Path]:
    """Write the embedded default (4 KITTI-like pairs, 2 MIS-like sequences of 6 frames) under ``root``.

    Returns
    -------
    kitti_root, mis_root : pathlib.Path
    """
    root = Path(root)
    return write_kitti_like(root / "kitti", 4, seed), write_mis_like(root / "mis", seed)
