"""KITTI Flow 2015 and 2012 reader.

Layout (either the dataset root or its ``training/`` folder may be given)::

    training/image_2/NNNNNN_10.png, NNNNNN_11.png     (2015; 2012: colored_0/ or image_0/)
    training/flow_occ/NNNNNN_10.png                  (all pixels with ground truth)
    training/flow_noc/NNNNNN_10.png                  (non-occluded pixels only)

Flow PNGs are 16-bit: ``u = (R - 2**15) / 64``, ``v = (G - 2**15) / 64``, ``valid = B > 0``.
"""
from __future__ import annotations

import functools
from pathlib import Path
from typing import Optional

from .base import Dataset, FlowPair, FlowSample
from .io import DatasetError, read_image, read_kitti_flow

__all__ = ["read_kitti", "IMAGE_FOLDERS"]

#: Image folders in the order they are tried, with the KITTI edition they belong to.
IMAGE_FOLDERS = (("image_2", "kitti2015"), ("colored_0", "kitti2012"), ("image_0", "kitti2012"))


def _load(img1: Path, img2: Path, flow_path: Path) -> FlowSample:
    i1, i2 = read_image(img1), read_image(img2)
    flow, valid = read_kitti_flow(flow_path)
    if i1.shape != i2.shape or flow.shape[:2] != i1.shape[:2]:
        raise DatasetError(f"{flow_path}: size {flow.shape[:2]} does not match images "
                           f"{img1} {i1.shape[:2]} / {img2} {i2.shape[:2]}")
    return FlowSample(i1, i2, flow, valid)


def read_kitti(root: Path | str, gt: str = "occ", name: Optional[str] = None) -> Dataset:
    """List the KITTI flow pairs under ``root``.

    Parameters
    ----------
    root : path-like
        KITTI root (holding ``training/``) or the ``training/`` folder itself.
    gt : {"occ", "noc"}
        Ground truth to use: ``flow_occ`` (all pixels with ground truth, occluded included) or
        ``flow_noc`` (non-occluded only).
    name : str, optional
        Dataset name for the results; default ``"kitti2015_occ"`` etc.

    Returns
    -------
    Dataset
        ``kind="flow"``, ``family="kitti"``, one :class:`FlowPair` per ``NNNNNN_10.png`` that has
        its ``_11.png`` and its flow file.

    Raises
    ------
    DatasetError
        When the folder is missing, has no KITTI image folder, no ``flow_<gt>/`` or no pairs.
    """
    if gt not in ("occ", "noc"):
        raise ValueError(f"gt: expected 'occ' or 'noc', got {gt!r}")
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: KITTI folder not found")
    base = root / "training" if (root / "training").is_dir() else root
    for folder, edition in IMAGE_FOLDERS:
        if (base / folder).is_dir():
            images = base / folder
            break
    else:
        raise DatasetError(f"{base}: no KITTI image folder (image_2/, colored_0/ or image_0/)")
    flow_dir = base / f"flow_{gt}"
    if not flow_dir.is_dir():
        raise DatasetError(f"{flow_dir}: KITTI ground-truth folder not found (--kitti-gt {gt})")
    pairs = []
    for img1 in sorted(images.glob("*_10.png")):
        stem = img1.name[: -len("_10.png")]
        img2 = images / f"{stem}_11.png"
        flow = flow_dir / img1.name
        if img2.is_file() and flow.is_file():
            pairs.append(FlowPair(stem, functools.partial(_load, img1, img2, flow)))
    if not pairs:
        raise DatasetError(f"{base}: no KITTI pairs (NNNNNN_10.png + _11.png in {images.name}/ "
                           f"with flow in {flow_dir.name}/)")
    return Dataset(name or f"{edition}_{gt}", "flow", "kitti", root, pairs)
