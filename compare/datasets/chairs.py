"""FlyingChairs reader.

Both namings are found anywhere below the root::

    NNNNN_img1.ppm, NNNNN_img2.ppm, NNNNN_flow.flo      (the dataset release)
    NNNNNNN-img0.ppm, NNNNNNN-img1.ppm, NNNNNNN-gt.flo  (FlowNet 2 examples)

Flow is dense; every finite flow value is ground truth.
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

import numpy as np

from .base import Dataset, FlowPair, FlowSample
from .io import DatasetError, read_flo, read_image

__all__ = ["read_chairs", "NAMINGS"]

#: (first image suffix, second image suffix, flow suffix)
NAMINGS = (("_img1.ppm", "_img2.ppm", "_flow.flo"), ("-img0.ppm", "-img1.ppm", "-gt.flo"))


def _load(img1: Path, img2: Path, flo: Path) -> FlowSample:
    i1, i2 = read_image(img1), read_image(img2)
    flow = read_flo(flo)
    if i1.shape != i2.shape or flow.shape[:2] != i1.shape[:2]:
        raise DatasetError(f"{flo}: size {flow.shape[:2]} does not match images {img1} {i1.shape[:2]}")
    return FlowSample(i1, i2, flow, np.isfinite(flow).all(-1))


def read_chairs(root: Path | str, name: Optional[str] = None) -> Dataset:
    """List the FlyingChairs pairs found below ``root`` (recursively).

    Parameters
    ----------
    root : path-like
        Any folder holding FlyingChairs files (e.g. ``FlyingChairs_release/data``).
    name : str, optional
        Dataset name; default ``"chairs"``.

    Returns
    -------
    Dataset
        ``kind="flow"``, ``family="chairs"``; pair names are paths relative to ``root``.

    Raises
    ------
    DatasetError
        When the folder is missing or holds no complete pair.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: FlyingChairs folder not found")
    pairs = []
    for s1, s2, sf in NAMINGS:
        for img1 in sorted(root.rglob(f"*{s1}")):
            stem = img1.name[: -len(s1)]
            img2, flo = img1.with_name(stem + s2), img1.with_name(stem + sf)
            if img2.is_file() and flo.is_file():
                rel = img1.parent.relative_to(root) / stem
                pairs.append(FlowPair(rel.as_posix(), functools.partial(_load, img1, img2, flo)))
    if not pairs:
        raise DatasetError(f"{root}: no FlyingChairs pairs (*_img1.ppm/*_img2.ppm/*_flow.flo or "
                           f"*-img0.ppm/*-img1.ppm/*-gt.flo)")
    pairs.sort(key=lambda p: p.name)
    return Dataset(name or "chairs", "flow", "chairs", root, pairs)
