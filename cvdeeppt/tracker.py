"""The Deep-PT predictor: owns the model, the device, the pyramids, the feature cache, coordinates.

Coordinates are (x, y) pixels with (0, 0) the centre of the top-left pixel, as in OpenCV. Level ``L``
of the pyramid is ``cv2.pyrDown`` applied ``L`` times, so a level-0 position ``p`` sits at
``p / 2**L`` there.
"""
from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
import torch

from . import _opencv
from .model import RADIUS, RECEPTIVE_FIELD, WINDOW, DeepPT, correlate, gather_windows, normalize, subpixel_peak
from .weights import load_pretrained

__all__ = ["DEFAULTS", "DeepTracker", "TrackResult"]

HALF_RF = RECEPTIVE_FIELD // 2

DEFAULTS = {
    "score_threshold": 0.5,   # status 0 when the tracking score (sigmoid of the score head) is below
    "keep_initial": True,     # also search around the initial guess at every level below the top
    "klt_hypothesis": False,  # also search, at level 0, around where pyramidal Lucas-Kanade went
    "refine": True,           # final Lucas-Kanade step seeded by the deep estimate
    "refine_levels": 2,       # pyramid levels of that Lucas-Kanade step (cv2's maxLevel)
    "refine_max_shift": 6.0,  # the refinement is kept only where it moves the point at most this far (px)
    "refine_fb": 1.0,         # > 0: and only where Lucas-Kanade back from it returns within this (px)
    "chunk": 512,             # points per batched window gather (bounds memory)
    "cache_size": 4,          # images whose feature pyramids are kept (keyed by content hash)
    "min_level_size": 24,     # a pyramid level is built only while both sides are at least this
}


@dataclass
class TrackResult:
    """Per-point outputs of :meth:`DeepTracker.track` (``N`` points)."""

    points: np.ndarray  # (N, 2) float32 (x, y) in frame t+1
    found: np.ndarray   # (N,) bool
    score: np.ndarray   # (N,) float32 tracking score in [0, 1]
    min_eig: np.ndarray  # (N,) float32 Lucas-Kanade minimum eigenvalue measure (when asked for)


def _resolve_device(device) -> torch.device:
    if device is None:
        return torch.device("cpu")
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(device)


class _Pyramid:
    """Grey pyramid of one image and its lazily computed per-level feature maps."""

    def __init__(self, gray: np.ndarray) -> None:
        self.levels = [gray]
        self.features: dict[int, torch.Tensor] = {}
        self.lock = threading.Lock()

    def level(self, i: int) -> np.ndarray:
        while len(self.levels) <= i:
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        return self.levels[i]


class DeepTracker:
    """Dense Deep-PT features per image and pyramid level, batched sparse tracking, detection.

    Parameters
    ----------
    model : str or DeepPT
        Name of packaged weights (``"deeppt"``) or a model instance.
    device : None, "cpu", "cuda", "auto" or torch.device
        ``None`` is the CPU; ``"auto"`` takes CUDA when available.
    **options
        Overrides of :data:`DEFAULTS`.
    """

    def __init__(self, model="deeppt", device=None, **options) -> None:
        unknown = set(options) - set(DEFAULTS)
        if unknown:
            raise TypeError(f"DeepTracker: unknown options {sorted(unknown)}; known: {sorted(DEFAULTS)}")
        self.options = {**DEFAULTS, **options}
        self.device = _resolve_device(device)
        net = load_pretrained(model) if isinstance(model, str) else model
        net = net.eval()
        self.net: DeepPT = net.to(self.device)
        self.tower = net.tower.fused().to(self.device)
        self._cache: OrderedDict[str, _Pyramid] = OrderedDict()
        self._cache_lock = threading.Lock()

    # -- features --------------------------------------------------------------------------------
    def pyramid(self, gray: np.ndarray) -> _Pyramid:
        """The cached pyramid of ``gray`` (H, W) uint8, keyed by a hash of its content."""
        key = hashlib.blake2b(gray.tobytes(), digest_size=16,
                              person=b"%dx%d" % gray.shape[:2]).hexdigest()
        with self._cache_lock:
            pyr = self._cache.get(key)
            if pyr is None:
                pyr = _Pyramid(gray.copy())
                self._cache[key] = pyr
                while len(self._cache) > self.options["cache_size"]:
                    self._cache.popitem(last=False)
            else:
                self._cache.move_to_end(key)
        return pyr

    @torch.inference_mode()
    def features(self, pyr: _Pyramid, level: int) -> torch.Tensor:
        """Feature map ``(C, h, w)`` of pyramid level ``level``, one vector per pixel of that level."""
        with pyr.lock:
            fmap = pyr.features.get(level)
            if fmap is None:
                img = pyr.level(level)
                padded = cv2.copyMakeBorder(img, HALF_RF, HALF_RF, HALF_RF, HALF_RF, cv2.BORDER_REFLECT_101)
                x = torch.from_numpy(padded).to(self.device, torch.float32)[None, None]
                fmap = self.tower(normalize(x))[0]
                pyr.features[level] = fmap
        return fmap

    def max_level(self, shape: tuple[int, int], requested: int) -> int:
        """The deepest usable level: each level keeps both sides >= ``min_level_size``."""
        h, w = shape
        level = 0
        while level < requested and min(h, w) // 2 >= self.options["min_level_size"]:
            h, w = (h + 1) // 2, (w + 1) // 2
            level += 1
        return level

    # -- tracking --------------------------------------------------------------------------------
    @torch.inference_mode()
    def _match(self, prev_map, next_map, query, centre):
        """Score maps of integer query pixels against windows around integer centres (level coords)."""
        _, h, w = next_map.shape
        q = torch.from_numpy(query).to(self.device)
        c = torch.from_numpy(centre).to(self.device)
        vec = prev_map[:, q[:, 1], q[:, 0]].T  # (n, C)
        zeros = torch.zeros(len(q), dtype=torch.long, device=self.device)
        windows, inside = gather_windows(next_map[None], zeros, c)
        logits = correlate(vec, windows).masked_fill(~inside, float("-inf"))
        return logits

    def _search(self, prev_map, next_map, q, centre):
        """Match integer query pixels ``q`` (n, 2) in windows around ``centre`` (n, 2), one level.

        Returns the sub-pixel positions found (n, 2) float64 and the logits (n, 37, 37).
        """
        _, lh, lw = next_map.shape
        c = np.rint(centre)
        c[:, 0] = np.clip(c[:, 0], -RADIUS, lw - 1 + RADIUS)
        c[:, 1] = np.clip(c[:, 1], -RADIUS, lh - 1 + RADIUS)
        chunk = self.options["chunk"]
        new = np.empty_like(c)
        logits = []
        for a in range(0, len(q), chunk):
            lg = self._match(prev_map, next_map, q[a:a + chunk].astype(np.int64), c[a:a + chunk].astype(np.int64))
            offset, _ = subpixel_peak(lg)
            new[a:a + chunk] = c[a:a + chunk] + offset.cpu().double().numpy()
            logits.append(lg)
        return new, torch.cat(logits)

    @torch.inference_mode()
    def track(self, prev_gray: np.ndarray, next_gray: np.ndarray, points: np.ndarray,
              guess: np.ndarray | None = None, max_level: int = 3, win_size=(21, 21),
              criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
              min_eig_threshold: float = 1e-4, min_eigenvalues: bool = False) -> TrackResult:
        """Track ``points`` (N, 2) float (x, y) from ``prev_gray`` to ``next_gray`` (H, W) uint8.

        ``guess`` (N, 2) seeds the search (default: no motion). Points that are not finite or lie
        outside the image are returned unchanged with ``found`` False. ``win_size``, ``criteria`` and
        ``min_eig_threshold`` drive the final Lucas-Kanade refinement (seeded by the deep estimate,
        see :data:`DEFAULTS`); with ``min_eigenvalues`` the result's ``min_eig`` holds its minimum
        eigenvalue measure as cv2 computes it.
        """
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
        if len(idx) == 0:
            return TrackResult(out, found, score, np.zeros(n, np.float32))
        p = pts[idx]
        flow = np.zeros_like(p) if guess is None else guess[idx].astype(np.float64) - p
        initial = flow.copy()
        klt = self._klt_flow(prev_gray, next_gray, p, initial, max_level, win_size, criteria) \
            if self.options["klt_hypothesis"] else None
        prev_pyr, next_pyr = self.pyramid(prev_gray), self.pyramid(next_gray)
        top = self.max_level((h, w), max_level)
        for level in range(top, -1, -1):
            s = 2.0 ** level
            prev_map, next_map = self.features(prev_pyr, level), self.features(next_pyr, level)
            _, lh, lw = prev_map.shape
            pl = p / s
            q = np.stack([np.clip(np.rint(pl[:, 0]), 0, lw - 1), np.clip(np.rint(pl[:, 1]), 0, lh - 1)], 1)
            # hypotheses: the estimate handed down by the coarser level, and the initial guess (so a
            # wrong coarse match cannot pull a slow point away); the higher peak logit wins
            hyps = [flow] if level == top or not self.options["keep_initial"] else [flow, initial]
            if level == 0 and klt is not None:
                hyps.append(klt)
            best = None
            for hyp in hyps:
                new, logits = self._search(prev_map, next_map, q, q + hyp / s)
                peak = logits.flatten(1).max(1).values
                if best is None:
                    best = (new, logits, peak)
                else:
                    better = (peak > best[2]).cpu().numpy()
                    t = torch.from_numpy(better).to(peak.device)
                    best = (np.where(better[:, None], new, best[0]),
                            torch.where(t[:, None, None], logits, best[1]), torch.maximum(peak, best[2]))
            new, logits, _ = best
            # flow of the point itself: the query pixel's motion applied to the sub-pixel position
            flow = (new - q) * s
        prob = torch.softmax(logits.flatten(1), 1).view_as(logits)
        peak = logits.flatten(1).max(1).values
        sc = torch.sigmoid(self.net.score(prob, peak)).cpu().numpy().astype(np.float32)
        est = p + flow
        _, peak_xy = subpixel_peak(logits)
        peak_xy = peak_xy.cpu().numpy()
        on_border = (peak_xy == 0).any(1) | (peak_xy == WINDOW - 1).any(1)
        min_eig = np.zeros(n, np.float32)
        if self.options["refine"] or min_eigenvalues:
            est, eig = self._refine(prev_gray, next_gray, p, est, win_size, criteria, min_eig_threshold,
                                    min_eigenvalues)
            min_eig[idx] = eig
        inside = (est[:, 0] >= 0) & (est[:, 0] <= w - 1) & (est[:, 1] >= 0) & (est[:, 1] <= h - 1)
        out[idx] = est.astype(np.float32)
        score[idx] = sc
        found[idx] = inside & ~on_border & (sc >= self.options["score_threshold"])
        return TrackResult(out, found, score, min_eig)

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

    def _refine(self, prev_gray, next_gray, p, est, win_size, criteria, min_eig_threshold, min_eigenvalues):
        """Lucas-Kanade seeded by the deep estimate, kept only where it agrees with it."""
        o = self.options
        flags = cv2.OPTFLOW_USE_INITIAL_FLOW | (cv2.OPTFLOW_LK_GET_MIN_EIGENVALS if min_eigenvalues else 0)
        p32 = p.astype(np.float32).reshape(-1, 1, 2)
        lk, st, err = _opencv.calcOpticalFlowPyrLK(
            prev_gray, next_gray, p32, est.astype(np.float32).reshape(-1, 1, 2), winSize=tuple(win_size),
            maxLevel=o["refine_levels"], criteria=criteria, flags=flags, minEigThreshold=min_eig_threshold)
        eig = err.ravel().astype(np.float32) if min_eigenvalues else np.zeros(len(p), np.float32)
        if not o["refine"]:
            return est, eig
        lk = lk.reshape(-1, 2).astype(np.float64)
        keep = (st.ravel() > 0) & np.isfinite(lk).all(1)
        keep &= np.linalg.norm(lk - est, axis=1) <= o["refine_max_shift"]
        if o["refine_fb"] > 0:
            back, st_b, _ = _opencv.calcOpticalFlowPyrLK(
                next_gray, prev_gray, lk.astype(np.float32).reshape(-1, 1, 2), p32.copy(),
                winSize=tuple(win_size), maxLevel=o["refine_levels"], criteria=criteria,
                flags=cv2.OPTFLOW_USE_INITIAL_FLOW, minEigThreshold=min_eig_threshold)
            keep &= (st_b.ravel() > 0) & (np.abs(back.reshape(-1, 2) - p).max(1) < o["refine_fb"])
        out = est.copy()
        out[keep] = lk[keep]
        return out, eig

    # -- detection -------------------------------------------------------------------------------
    @torch.inference_mode()
    def trackability(self, gray: np.ndarray) -> np.ndarray:
        """Detector-head probability that each pixel is tracked within 1 px: ``(H, W)`` float32."""
        fmap = self.features(self.pyramid(gray), 0)
        logits = self.net.detector.dense(fmap[None])[0]
        return torch.sigmoid(logits).cpu().numpy().astype(np.float32)
