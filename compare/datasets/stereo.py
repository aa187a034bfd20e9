"""Stereo pairs reader: real data without point tracks, checked by their epipolar geometry.

Two layouts. Rectified image pairs::

    ROOT/left/NAME.png     (or .jpg, .jpeg, .ppm, .bmp, .tif, .tiff)
    ROOT/right/NAME.png    the same NAME (the file name without its extension): the right view of the
                           same instant

which must be rectified (horizontal epipolar lines: a point of the left image is seen in the right
image on the same row, at a disparity ``x_left - x_right > 0``, as ``cv2.stereoRectify`` makes them with
its default ``CALIB_ZERO_DISPARITY``); or a raw stereo video with its calibration::

    ROOT/VIDEO.mp4         (or .avi, .mov, ...) side by side: the left camera's image in the left half
    ROOT/calibration.yaml  (or .yml, .xml, .json) OpenCV FileStorage with M1, D1, M2, D2 (the cameras'
                           matrices and distortion), R, T (the right camera's pose in the left's)

whose frames are split and rectified here (``cv2.stereoRectify`` with ``CALIB_ZERO_DISPARITY`` and
alpha 0, then ``cv2.remap``): every frame is one pair. The SurgT sample in
``../shared/data/surgical/surgt_labelling_stereo_sample`` has both (rectified PNG pairs and another,
raw clip with its calibration): :func:`read_stereo_sets` reads each.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from .base import Dataset
from .io import DatasetError, read_image
from .mis import VIDEO_SUFFIXES

__all__ = ["read_stereo", "read_stereo_sets", "read_calibration", "IMAGE_SUFFIXES", "CALIBRATION_NAMES", "StereoPair",
           "StereoVideoFrame"]

#: Calibration file names of the video layout, tried in this order.
CALIBRATION_NAMES = ("calibration.yaml", "calibration.yml", "calibration.xml", "calibration.json")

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


class _StereoVideo:
    """A side-by-side stereo video and its calibration: frames decoded in order (one kept at a time, the
    capture released after the last) and rectified with maps made from the calibration by :meth:`count`."""

    def __init__(self, video: Path, calibration: dict) -> None:
        self.video, self.calibration = video, calibration
        self._cap, self._next, self._maps, self._frames, self._failed = None, 0, None, 0, None

    def count(self) -> int:
        """The frames OpenCV decodes up to the first it cannot (a header that counts more gets a warning);
        makes the rectification maps (raises :class:`~compare.datasets.io.DatasetError` where the
        calibration cannot rectify the frames)."""
        cap = cv2.VideoCapture(str(self.video))
        if not cap.isOpened():
            raise DatasetError(f"{self.video}: OpenCV cannot open the video")
        n = 0
        try:
            header = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            ok, first = cap.read()
            while ok:
                n += 1
                ok = cap.grab()
        finally:
            cap.release()
        if 0 < n < header:
            _log.warning("%s: %d frames decode, its header counts %d; the first %d are read", self.video, n, header, n)
        if n:  # the rectification, made now: a calibration it cannot use ends the set before any pair
            h, w2 = first.shape[:2]
            if w2 % 2:
                raise DatasetError(f"{self.video}: a side-by-side frame of odd width {w2}; expected two halves")
            self._maps = self._rectify_maps(h, w2 // 2)
        self._frames = n
        return n

    def _rectify_maps(self, h: int, w: int):
        c = self.calibration
        try:
            R1, R2, P1, P2, _, _, _ = cv2.stereoRectify(c["M1"], c["D1"], c["M2"], c["D2"], (w, h), c["R"],
                                                        c["T"].reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
        except cv2.error as e:
            raise DatasetError(f"{self.video}: cv2.stereoRectify refuses its calibration "
                               f"({str(e).strip().splitlines()[-1]})") from None
        if abs(P2[1, 3]) > abs(P2[0, 3]):
            raise DatasetError(f"{self.video}: the calibration's cameras lie one above the other; the protocol "
                               "takes a horizontal pair")
        if P2[0, 3] > 0:
            raise DatasetError(f"{self.video}: by the calibration's T the left half is the right camera's; "
                               "expected the left camera's image in the left half")
        return [cv2.initUndistortRectifyMap(c[m], c[d], r, p, (w, h), cv2.CV_32FC1)
                for m, d, r, p in (("M1", "D1", R1, P1), ("M2", "D2", R2, P2))]

    def _release(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap = None

    def frame(self, i: int):
        """Frame ``i`` rectified: ``(left, right)`` ``(H, W / 2, 3)`` uint8 BGR."""
        if self._failed is not None and i >= self._failed:
            raise DatasetError(f"{self.video}: frame {self._failed} could not be decoded, so neither can frame {i} "
                               "after it" if i > self._failed else f"{self.video}: frame {i} could not be decoded")
        if self._cap is None or i < self._next:
            self._release()
            self._cap, self._next = cv2.VideoCapture(str(self.video)), 0
            if not self._cap.isOpened():
                self._cap = None
                raise DatasetError(f"{self.video}: OpenCV cannot open the video")
        img = None
        while self._next <= i:
            ok, img = self._cap.read()
            if not ok:
                self._release()
                self._failed = self._next
                raise DatasetError(f"{self.video}: frame {self._next} could not be decoded")
            self._next += 1
        if self._next >= self._frames:  # the last frame: nothing more to decode
            self._release()
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        h, w2 = img.shape[:2]
        if self._maps is None or self._maps[0][0].shape != (h, w2 // 2) or w2 % 2:
            raise DatasetError(f"{self.video}: frame {i} is {w2}x{h}, unlike the first")
        halves = (img[:, :w2 // 2], img[:, w2 // 2:])
        return tuple(cv2.remap(x, mx, my, cv2.INTER_LINEAR) for x, (mx, my) in zip(halves, self._maps))


class StereoVideoFrame:
    """Frame ``index`` of a side-by-side stereo video, rectified on demand (``load() -> (left, right)``, as
    :class:`StereoPair`)."""

    def __init__(self, name: str, video: _StereoVideo, index: int) -> None:
        self.name, self._video, self.index = name, video, index

    def __repr__(self) -> str:
        return f"StereoVideoFrame({self.name!r})"

    def load(self):
        return self._video.frame(self.index)


def read_calibration(path: Path | str) -> dict:
    """``{"M1", "D1", "M2", "D2", "R", "T"}`` float64 arrays from an OpenCV FileStorage file (YAML, XML or
    JSON, as SurgT / SCARED ship them; ``K1``, ``K2`` are taken for ``M1``, ``M2``, as some tools name them;
    an empty distortion vector is no distortion, a 3-vector ``R`` a rotation vector); raises
    :class:`~compare.datasets.io.DatasetError` naming the file and what is wrong."""
    path = Path(path)
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # (OpenCV 5 raises a parse error as SystemError from cv2.error)
        cause = e.__cause__ if isinstance(e, SystemError) and e.__cause__ is not None else e
        raise DatasetError(f"{path}: not a readable OpenCV FileStorage file "
                           f"({str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__})") \
            from None
    if not fs.isOpened():
        raise DatasetError(f"{path}: not a readable OpenCV FileStorage file")
    wanted = {"M1": "3x3 matrix", "D1": "distortion vector", "M2": "3x3 matrix", "D2": "distortion vector",
              "R": "3x3 matrix", "T": "3-vector"}
    out = {}
    try:
        for key, what in wanted.items():
            names = (key, "K" + key[1]) if key.startswith("M") else (key,)
            node = next((fs.getNode(k) for k in names if not fs.getNode(k).empty()), None)
            if node is None:
                raise DatasetError(f"{path}: no matrix {key} (expected M1, D1, M2, D2, R, T, as OpenCV's "
                                   "stereoCalibrate names them)")
            try:
                m = node.mat()
            except cv2.error:
                m = None
            if m is None:
                raise DatasetError(f"{path}: {key} is not an OpenCV matrix (!!opencv-matrix, or its XML / JSON form)")
            m = np.asarray(m, np.float64)
            if key == "T" or key.startswith("D"):
                m = m.reshape(-1)
            if key.startswith("D") and m.size == 0:
                m = np.zeros(5)
            if key == "R" and m.size == 3 and np.isfinite(m).all():  # a rotation vector (Rodrigues)
                m = cv2.Rodrigues(m.reshape(3, 1))[0]
            ok = m.size in (4, 5, 8, 12, 14) if key.startswith("D") else m.shape == ((3,) if key == "T" else (3, 3))
            if not ok:
                raise DatasetError(f"{path}: {key} of shape {m.shape}; expected a {what}")
            if not np.isfinite(m).all():
                raise DatasetError(f"{path}: {key} holds a value that is not finite")
            out[key] = m
    finally:
        fs.release()
    return out


def _read_video(root: Path) -> Optional[list]:
    """The video layout's pairs under ``root``, or None where it has no calibration file."""
    calib = next((root / n for n in CALIBRATION_NAMES if (root / n).is_file()), None)
    if calib is None:
        return None
    videos = sorted(p for p in root.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
    if not videos:
        raise DatasetError(f"{root}: {calib.name} but no video ({', '.join(VIDEO_SUFFIXES)}) beside it")
    if len(videos) > 1:
        _log.warning("%s: several videos, using %s", root, videos[0].name)
    video = _StereoVideo(videos[0], read_calibration(calib))
    n = video.count()
    if n == 0:
        raise DatasetError(f"{videos[0]}: no frames could be decoded")
    return [StereoVideoFrame(f"{videos[0].name} {i:04d}", video, i) for i in range(n)]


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


def read_stereo(root: Path | str, name: Optional[str] = None, layout: Optional[str] = None) -> Dataset:
    """List the stereo pairs under ``root``: rectified ``left/NAME`` / ``right/NAME``, or the frames of a
    side-by-side video with its calibration (see the module docstring).

    Parameters
    ----------
    root : path-like
        A folder holding ``left/`` and ``right/``, or a video and ``calibration.yaml``.
    name : str, optional
        Dataset name; default ``"stereo"``.
    layout : {None, "pairs", "video"}
        Which layout to read; None: the image pairs where ``root`` has ``left/`` or ``right/``, else the video.

    Returns
    -------
    Dataset
        ``kind="stereo"``, ``family="stereo"``; pair names the file stems, sorted (a left image without a
        right one, or the reverse, is skipped with a warning), or ``"VIDEO FRAME"``.

    Raises
    ------
    DatasetError
        When ``left/`` or ``right/`` is missing or no name is in both; for a video, no calibration file, an
        unreadable one (naming what it lacks), no video, or one that decodes no frame.
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: stereo folder not found")
    if layout not in (None, "pairs", "video"):
        raise ValueError(f"layout: expected None, 'pairs' or 'video', got {layout!r}")
    folders = {side: root / side for side in ("left", "right")}
    if layout == "video" or (layout is None and not any(f.is_dir() for f in folders.values())):
        video = _read_video(root)
        if video is not None:
            return Dataset(name or "stereo", "stereo", "stereo", root, video)
        if layout == "video":
            raise DatasetError(f"{root}: no calibration file ({', '.join(CALIBRATION_NAMES)}) for a stereo video")
    for side, folder in folders.items():
        if not folder.is_dir():
            raise DatasetError(f"{root}: no {side}/ folder (rectified stereo pairs: left/NAME and right/NAME; or a "
                               f"side-by-side video and {CALIBRATION_NAMES[0]})")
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


def read_stereo_sets(root: Path | str) -> list:
    """What ``--stereo ROOT`` reads: :func:`read_stereo` of ``root``, and where it holds both layouts (as the
    SurgT sample does), each: ``[pairs "stereo", video "stereo_video"]``. Raises as :func:`read_stereo`."""
    root = Path(root)
    first = read_stereo(root)
    has_video = first.items and isinstance(first.items[0], StereoPair) and any(
        (root / n).is_file() for n in CALIBRATION_NAMES)
    if not has_video:
        return [first]
    try:
        return [first, read_stereo(root, "stereo_video", layout="video")]
    except DatasetError as e:
        _log.warning("%s; the image pairs are read alone", e)
        return [first]
