"""HPatches sequences reader.

A sequence folder holds ``1.ppm ... 6.ppm`` and ``H_1_2 ... H_1_6`` (3x3 text, maps pixel
``(x, y, 1)`` of image 1 to image k). The root may be one sequence folder or a folder of them
(``hpatches-sequences-release/``).
"""
from __future__ import annotations

import functools
import logging
from pathlib import Path
from typing import Optional

import numpy as np

from .base import Dataset, HomographyPair, HomographySample
from .io import DatasetError, read_image

_log = logging.getLogger("compare")

__all__ = ["read_hpatches", "read_homography_file"]


def read_homography_file(path: Path | str) -> np.ndarray:
    """Read a whitespace-separated 3x3 homography (HPatches ``H_1_k``).

    Returns
    -------
    numpy.ndarray
        ``(3, 3)`` float64.

    Raises
    ------
    DatasetError
        When the file is missing or does not hold 9 finite numbers with a non-singular matrix.
    """
    path = Path(path)
    try:
        vals = np.array(path.read_text().split(), dtype=np.float64)
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: not a readable homography file ({e})") from None
    if vals.size != 9 or not np.isfinite(vals).all():
        raise DatasetError(f"{path}: expected 9 numbers for a 3x3 homography, got {vals.size}")
    H = vals.reshape(3, 3)
    if abs(np.linalg.det(H)) < 1e-12:
        raise DatasetError(f"{path}: singular homography")
    return H


def _load(img1: Path, imgk: Path, hfile: Path) -> HomographySample:
    return HomographySample(read_image(img1), read_image(imgk), read_homography_file(hfile))


def _is_sequence(folder: Path) -> bool:
    return (folder / "1.ppm").is_file() and any(folder.glob("H_1_*"))


def read_hpatches(root: Path | str, name: Optional[str] = None) -> Dataset:
    """List the HPatches pairs ``1 -> k`` under ``root``.

    Parameters
    ----------
    root : path-like
        One sequence folder (``v_graffiti/``) or a folder of sequence folders.
    name : str, optional
        Dataset name; default ``"hpatches"``.

    Returns
    -------
    Dataset
        ``kind="homography"``, ``family="hpatches"``; pair names ``"SEQUENCE 1-k"``.

    Raises
    ------
    DatasetError
        When the folder is missing or holds no sequence with ``1.ppm`` and ``H_1_k`` files.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: HPatches folder not found")
    seqs = [root] if _is_sequence(root) else sorted(d for d in root.iterdir() if d.is_dir() and _is_sequence(d))
    pairs = []
    for seq in seqs:
        for k in range(2, 100):
            hfile, imgk = seq / f"H_1_{k}", seq / f"{k}.ppm"
            if hfile.is_file() and imgk.is_file():
                pairs.append(HomographyPair(f"{seq.name} 1-{k}", functools.partial(_load, seq / "1.ppm", imgk, hfile)))
            elif hfile.is_file() or imgk.is_file():  # half a pair: said, as an unreadable H_1_k is
                _log.warning("%s: %s without %s; pair 1-%d skipped", seq, (hfile if hfile.is_file() else imgk).name,
                             imgk.name if hfile.is_file() else hfile.name, k)
    if not pairs:
        raise DatasetError(f"{root}: no HPatches sequences (folders with 1.ppm ... 6.ppm and H_1_k)")
    return Dataset(name or "hpatches", "homography", "hpatches", root, pairs)
