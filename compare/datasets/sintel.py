"""MPI-Sintel reader (training split).

Layout (the dataset root or its ``training/`` folder)::

    training/{clean,final}/SCENE/frame_NNNN.png
    training/flow/SCENE/frame_NNNN.flo          (frame_NNNN -> frame_NNNN+1)
    training/occlusions/SCENE/frame_NNNN.png    (255 = occluded; optional)
    training/invalid/SCENE/frame_NNNN.png       (255 = invalid; optional)

Ground truth is valid where a pixel is neither occluded nor invalid.
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import List, Optional

import numpy as np

from .base import Dataset, FlowPair, FlowSample
from .io import DatasetError, read_flo, read_image, read_mask

__all__ = ["read_sintel", "PASSES"]

#: Render passes, each read as its own dataset.
PASSES = ("clean", "final")


def _load(img1: Path, img2: Path, flo: Path, occ: Optional[Path], inv: Optional[Path]) -> FlowSample:
    i1, i2 = read_image(img1), read_image(img2)
    flow = read_flo(flo)
    if i1.shape != i2.shape or flow.shape[:2] != i1.shape[:2]:
        raise DatasetError(f"{flo}: size {flow.shape[:2]} does not match images {img1} {i1.shape[:2]}")
    valid = np.isfinite(flow).all(-1)
    for mask_path in (occ, inv):
        if mask_path is not None:
            m = read_mask(mask_path)
            if m.shape != valid.shape:
                raise DatasetError(f"{mask_path}: mask size {m.shape} does not match {valid.shape}")
            valid &= ~m
    return FlowSample(i1, i2, flow, valid)


def read_sintel(root: Path | str, passes=PASSES, prefix: str = "sintel") -> List[Dataset]:
    """List the Sintel pairs under ``root``, one dataset per render pass found.

    Parameters
    ----------
    root : path-like
        Sintel root (holding ``training/``) or the ``training/`` folder.
    passes : sequence of str
        Passes to read (``"clean"``, ``"final"``); missing ones are skipped.
    prefix : str
        Dataset names are ``f"{prefix}_{pass}"``.

    Returns
    -------
    list of Dataset
        ``kind="flow"``, ``family="sintel"``.

    Raises
    ------
    DatasetError
        When the folder, ``flow/`` or every pass is missing, or no pair is complete.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: Sintel folder not found")
    base = root / "training" if (root / "training").is_dir() else root
    flow_dir = base / "flow"
    if not flow_dir.is_dir():
        raise DatasetError(f"{flow_dir}: Sintel flow folder not found")
    out = []
    for p in passes:
        pass_dir = base / p
        if not pass_dir.is_dir():
            continue
        pairs = []
        for flo in sorted(flow_dir.glob("*/frame_*.flo")):
            scene, stem = flo.parent.name, flo.stem
            try:
                idx = int(stem.split("_")[1])
            except (IndexError, ValueError):
                continue
            img1 = pass_dir / scene / f"{stem}.png"
            img2 = pass_dir / scene / f"frame_{idx + 1:04d}.png"
            if not (img1.is_file() and img2.is_file()):
                continue
            occ = base / "occlusions" / scene / f"{stem}.png"
            inv = base / "invalid" / scene / f"{stem}.png"
            pairs.append(FlowPair(f"{scene}/{stem}", functools.partial(
                _load, img1, img2, flo, occ if occ.is_file() else None, inv if inv.is_file() else None)))
        if pairs:
            out.append(Dataset(f"{prefix}_{p}", "flow", "sintel", root, pairs))
    if not out:
        raise DatasetError(f"{base}: no Sintel pairs ({'/'.join(passes)}/SCENE/frame_NNNN.png with "
                           f"flow/SCENE/frame_NNNN.flo)")
    return out
