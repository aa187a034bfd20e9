"""File formats shared by the readers: images, Middlebury ``.flo``, KITTI 16-bit flow PNGs.

Every reader raises :class:`DatasetError` with the offending path in the message, so the benchmark
can report it and go on with the rest.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "DatasetError",
    "FLO_TAG",
    "read_image",
    "read_mask",
    "read_flo",
    "write_flo",
    "read_kitti_flow",
    "write_kitti_flow",
]

#: Magic number at the start of a Middlebury ``.flo`` file (float32).
FLO_TAG = 202021.25


class DatasetError(Exception):
    """A dataset folder or file that cannot be used; the message names the path."""


def read_image(path: Path | str) -> np.ndarray:
    """Read an 8-bit image as OpenCV does.

    Parameters
    ----------
    path : path-like
        PNG, PPM, JPEG, ... file.

    Returns
    -------
    numpy.ndarray
        ``(H, W, 3)`` uint8 BGR (gray files are expanded to three channels).

    Raises
    ------
    DatasetError
        When the file is missing or OpenCV cannot decode it.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"{path}: not a readable image")
    return img


def read_mask(path: Path | str) -> np.ndarray:
    """Read an 8-bit mask PNG (Sintel ``occlusions/``, ``invalid/``).

    Returns
    -------
    numpy.ndarray
        ``(H, W)`` bool, True where the stored value is above 127.

    Raises
    ------
    DatasetError
        When the file is missing or unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: mask file not found")
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if m is None:
        raise DatasetError(f"{path}: not a readable mask image")
    return m > 127


def read_flo(path: Path | str) -> np.ndarray:
    """Read a Middlebury ``.flo`` file.

    Layout: float32 tag 202021.25, int32 width, int32 height, then ``height * width`` row-major
    ``(u, v)`` float32 pairs (little endian).

    Returns
    -------
    numpy.ndarray
        ``(H, W, 2)`` float32 flow ``(u, v)`` in pixels, from the first image to the second.

    Raises
    ------
    DatasetError
        On a missing file, a wrong tag or a size that does not match the header.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: .flo file not found")
    raw = path.read_bytes()
    if len(raw) < 12:
        raise DatasetError(f"{path}: too short for a .flo file ({len(raw)} bytes)")
    tag = np.frombuffer(raw, "<f4", 1, 0)[0]
    if tag != np.float32(FLO_TAG):
        raise DatasetError(f"{path}: not a .flo file (tag {tag!r}, expected {FLO_TAG})")
    w, h = (int(v) for v in np.frombuffer(raw, "<i4", 2, 4))
    if w <= 0 or h <= 0 or len(raw) != 12 + 8 * w * h:
        raise DatasetError(f"{path}: header says {w}x{h} but the file holds {len(raw) - 12} data bytes")
    return np.frombuffer(raw, "<f4", 2 * w * h, 12).reshape(h, w, 2).copy()


def write_flo(path: Path | str, flow: np.ndarray) -> None:
    """Write ``flow`` ``(H, W, 2)`` (u, v) as a Middlebury ``.flo`` file (see :func:`read_flo`)."""
    flow = np.asarray(flow, np.float32)
    if flow.ndim != 3 or flow.shape[2] != 2:
        raise ValueError(f"flow: expected shape (H, W, 2), got {flow.shape}")
    h, w = flow.shape[:2]
    with open(path, "wb") as f:
        np.array([FLO_TAG], "<f4").tofile(f)
        np.array([w, h], "<i4").tofile(f)
        flow.astype("<f4").tofile(f)


def read_kitti_flow(path: Path | str) -> tuple[np.ndarray, np.ndarray]:
    """Read a KITTI 2012/2015 flow PNG.

    The file is 16-bit RGB: ``u = (R - 2**15) / 64``, ``v = (G - 2**15) / 64``, ``valid = B > 0``.
    OpenCV returns the channels as B, G, R.

    Returns
    -------
    flow : numpy.ndarray
        ``(H, W, 2)`` float32 ``(u, v)`` pixels.
    valid : numpy.ndarray
        ``(H, W)`` bool.

    Raises
    ------
    DatasetError
        When the file is missing or is not a 16-bit 3-channel PNG.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: KITTI flow file not found")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.ndim != 3 or raw.shape[2] != 3 or raw.dtype != np.uint16:
        got = "unreadable" if raw is None else f"{raw.dtype} {raw.shape}"
        raise DatasetError(f"{path}: expected a 16-bit 3-channel KITTI flow PNG, got {got}")
    f = raw.astype(np.float32)
    flow = np.stack([(f[..., 2] - 2.0**15) / 64.0, (f[..., 1] - 2.0**15) / 64.0], axis=-1)
    return flow, raw[..., 0] > 0


def write_kitti_flow(path: Path | str, flow: np.ndarray, valid: np.ndarray) -> None:
    """Write ``flow`` ``(H, W, 2)`` and ``valid`` ``(H, W)`` as a KITTI flow PNG (see :func:`read_kitti_flow`).

    Flow is rounded to 1/64 px and clipped to the representable range (about +-512 px); invalid
    pixels are written as zero flow with B = 0.
    """
    flow = np.asarray(flow, np.float64)
    valid = np.asarray(valid, bool)
    if flow.ndim != 3 or flow.shape[2] != 2 or valid.shape != flow.shape[:2]:
        raise ValueError(f"flow (H, W, 2) and valid (H, W) expected, got {flow.shape} and {valid.shape}")
    enc = np.clip(np.round(flow * 64.0 + 2.0**15), 0, 2**16 - 1)
    enc[~valid] = 2.0**15
    out = np.stack([valid.astype(np.float64), enc[..., 1], enc[..., 0]], axis=-1).astype(np.uint16)
    if not cv2.imwrite(str(path), out):
        raise DatasetError(f"{path}: could not write the KITTI flow PNG")
