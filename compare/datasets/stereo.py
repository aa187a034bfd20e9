"""Rectified stereo pairs reader: real data without point tracks, checked by their epipolar geometry.

Layout::

    ROOT/left/NAME.png     (or .jpg, .jpeg, .ppm, .bmp, .tif, .tiff)
    ROOT/right/NAME.png    the same NAME (the file name without its extension): the right view of the
                           same instant

The pairs must be rectified (horizontal epipolar lines: a point of the left image is seen in the right
image on the same row, at a disparity ``x_left - x_right > 0``, as ``cv2.stereoRectify`` makes them with
its default ``CALIB_ZERO_DISPARITY``). The SurgT / SCARED-style sample in ``../shared/data/surgical/
surgt_labelling_stereo_sample`` has this layout.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

from .base import Dataset
from .io import DatasetError, read_image

__all__ = ["read_stereo", "IMAGE_SUFFIXES", "StereoPair"]

_log = logging.getLogger("compare")

#: Image files the reader lists (case-insensitive).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".ppm", ".bmp", ".tif", ".tiff")


class StereoPair:
    """A named rectified pair that loads on demand (``load() -> (left, right)``, ``(H, W, 3)`` uint8 BGR
    of one size; raises :class:`~compare.datasets.io.DatasetError` naming a bad file)."""

    def __init__(self, name: str, left: Path, right: Path) -> None:
        self.name, self.left, self.right = name, Path(left), Path(right)

    def __repr__(self) -> str:
        return f"StereoPair({self.name!r})"

    def load(self):
        a, b = read_image(self.left), read_image(self.right)
        if a.shape != b.shape:
            raise DatasetError(f"{self.right}: size {b.shape[1]}x{b.shape[0]} differs from {self.left}'s "
                               f"{a.shape[1]}x{a.shape[0]}; a rectified pair has one size")
        return a, b


def _images(folder: Path) -> dict:
    """``{stem: path}`` of the images in ``folder``; of two with one stem (``0000.png``, ``0000.jpg``) the first
    in name order, with a warning."""
    out = {}
    for p in sorted(folder.iterdir()):
        if not (p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES):
            continue
        if p.stem in out:
            _log.warning("%s: %s and %s have one name; %s is used", folder, out[p.stem].name, p.name, out[p.stem].name)
            continue
        out[p.stem] = p
    return out


def read_stereo(root: Path | str, name: Optional[str] = None) -> Dataset:
    """List the rectified stereo pairs ``left/NAME`` / ``right/NAME`` under ``root``.

    Parameters
    ----------
    root : path-like
        A folder holding ``left/`` and ``right/``.
    name : str, optional
        Dataset name; default ``"stereo"``.

    Returns
    -------
    Dataset
        ``kind="stereo"``, ``family="stereo"``; pair names the file stems, sorted. A left image without a
        right one (or the reverse) is skipped with a warning.

    Raises
    ------
    DatasetError
        When ``left/`` or ``right/`` is missing or no name is in both.
    """
    root = Path(root)
    folders = {side: root / side for side in ("left", "right")}
    for side, folder in folders.items():
        if not folder.is_dir():
            raise DatasetError(f"{root}: no {side}/ folder (rectified stereo pairs: left/NAME and right/NAME)")
    left, right = _images(folders["left"]), _images(folders["right"])
    alone = sorted(set(left) ^ set(right))
    if alone:
        _log.warning("%s: %d image(s) without the other view (%s%s); skipped", root, len(alone),
                     ", ".join(alone[:3]), ", ..." if len(alone) > 3 else "")
    pairs = [StereoPair(k, left[k], right[k]) for k in sorted(set(left) & set(right))]
    if not pairs:
        raise DatasetError(f"{root}: no image name in both left/ and right/ "
                           f"({', '.join(IMAGE_SUFFIXES)})")
    return Dataset(name or "stereo", "stereo", "stereo", root, pairs)
