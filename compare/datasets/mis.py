"""MIS (minimally invasive surgery) sequence reader: bring your own da Vinci or endoscope data.

One folder per sequence (the root may be one sequence or a folder of sequences)::

    SEQUENCE/
      frames/000000.png, 000001.png, ...   frames in name order (numbers sorted numerically);
                                           or instead one video file (*.mp4, *.avi, ...) in SEQUENCE/
      homographies.txt                     optional: "i j h00 h01 h02 h10 h11 h12 h20 h21 h22" per line;
                                           H maps pixel (x, y, 1) of frame i to frame j; '#' starts a comment
      tracks.csv                           optional: header "frame,track,x,y,visible", one row per
                                           annotated point; visible is 0/1 (column optional, default 1)

Frame indices ``i``, ``j`` and ``frame`` are 0-based positions in that frame order. A sequence needs
at least one of the two ground-truth files; one without is reported and skipped.
"""
from __future__ import annotations

import csv
import functools
import logging
import re
from pathlib import Path
from typing import List, Optional, Tuple

import cv2
import numpy as np

from .base import Dataset, MisSequence, Tracks
from .io import DatasetError, read_image

__all__ = ["read_mis", "read_homographies_txt", "read_tracks_csv", "write_homographies_txt",
           "write_tracks_csv", "IMAGE_SUFFIXES", "VIDEO_SUFFIXES"]

_log = logging.getLogger("compare")

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".mpg", ".mpeg", ".m4v", ".webm")


def _natural_key(p: Path):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def read_homographies_txt(path: Path | str) -> List[Tuple[int, int, np.ndarray]]:
    """Parse ``homographies.txt``.

    Returns
    -------
    list of (int, int, numpy.ndarray)
        ``(i, j, H)`` with ``H`` ``(3, 3)`` float64 mapping frame ``i`` pixels to frame ``j``.

    Raises
    ------
    DatasetError
        Naming the file and line of the first malformed entry.
    """
    path = Path(path)
    out = []
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read ({e})") from None
    for n, line in enumerate(lines, 1):
        fields = line.split("#", 1)[0].replace(",", " ").split()
        if not fields:
            continue
        try:
            if len(fields) != 11:
                raise ValueError(f"{len(fields)} fields, expected 11 (i j and 9 matrix entries)")
            i, j = int(fields[0]), int(fields[1])
            H = np.array(fields[2:], np.float64).reshape(3, 3)
            if i < 0 or j < 0 or not np.isfinite(H).all() or abs(np.linalg.det(H)) < 1e-12:
                raise ValueError("negative frame index, non-finite or singular matrix")
        except ValueError as e:
            raise DatasetError(f"{path}:{n}: {e}") from None
        out.append((i, j, H))
    return out


def write_homographies_txt(path: Path | str, entries, comment: str = "") -> None:
    """Write ``(i, j, H)`` entries in the ``homographies.txt`` format (see :func:`read_homographies_txt`)."""
    with open(path, "w") as f:
        f.write("# i j h00 h01 h02 h10 h11 h12 h20 h21 h22 ; H maps pixel (x, y, 1) of frame i to frame j\n")
        if comment:
            f.write(f"# {comment}\n")
        for i, j, H in entries:
            f.write(f"{int(i)} {int(j)} " + " ".join(f"{v:.12g}" for v in np.asarray(H, float).ravel()) + "\n")


def read_tracks_csv(path: Path | str, n_frames: Optional[int] = None) -> Tracks:
    """Parse ``tracks.csv`` (``frame,track,x,y,visible``; header required; ``#`` lines skipped).

    Parameters
    ----------
    path : path-like
    n_frames : int, optional
        Number of frames; default one past the largest frame index in the file.

    Returns
    -------
    Tracks
        ``positions`` ``(T, F, 2)`` float32 (NaN where no row), ``visible`` ``(T, F)`` bool.

    Raises
    ------
    DatasetError
        Naming the file and row of the first malformed entry, or a missing column.
    """
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].lstrip().startswith("#")]
    except (OSError, UnicodeDecodeError, csv.Error) as e:
        raise DatasetError(f"{path}: cannot read ({e})") from None
    if not rows:
        raise DatasetError(f"{path}: empty tracks file")
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in ("frame", "track", "x", "y") if c not in header]
    if missing:
        raise DatasetError(f"{path}: header {rows[0]} lacks column(s) {missing} (expected frame,track,x,y,visible)")
    col = {c: header.index(c) for c in header}
    recs = []
    for n, r in enumerate(rows[1:], 2):
        try:
            vis = int(float(r[col["visible"]])) != 0 if "visible" in col else True
            recs.append((int(r[col["frame"]]), int(r[col["track"]]), float(r[col["x"]]), float(r[col["y"]]), vis))
        except (ValueError, IndexError) as e:
            raise DatasetError(f"{path}: row {n}: {e}") from None
    if not recs:
        raise DatasetError(f"{path}: no track rows")
    frames = np.array([r[0] for r in recs])
    if frames.min() < 0:
        raise DatasetError(f"{path}: negative frame index")
    ids = np.unique([r[1] for r in recs])
    F = int(n_frames) if n_frames is not None else int(frames.max()) + 1
    T = len(ids)
    pos = np.full((T, F, 2), np.nan, np.float32)
    vis = np.zeros((T, F), bool)
    row_of = {t: k for k, t in enumerate(ids)}
    for fr, t, x, y, v in recs:
        if fr < F:
            pos[row_of[t], fr] = (x, y)
            vis[row_of[t], fr] = v and np.isfinite(x) and np.isfinite(y)
    return Tracks(ids.astype(np.int64), pos, vis)


def write_tracks_csv(path: Path | str, tracks: Tracks) -> None:
    """Write :class:`Tracks` as ``tracks.csv`` (rows only where the position is finite)."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["frame", "track", "x", "y", "visible"])
        T, F = tracks.visible.shape
        for fr in range(F):
            for k in range(T):
                x, y = tracks.positions[k, fr]
                if np.isfinite(x) and np.isfinite(y):
                    w.writerow([fr, int(tracks.ids[k]), f"{x:.3f}", f"{y:.3f}", int(tracks.visible[k, fr])])


def _load_frame_files(files: List[Path]) -> List[np.ndarray]:
    frames = [read_image(p) for p in files]
    if any(f.shape != frames[0].shape for f in frames):
        raise DatasetError(f"{files[0].parent}: frames differ in size")
    return frames


def _load_video(path: Path) -> List[np.ndarray]:
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise DatasetError(f"{path}: OpenCV cannot open the video")
    frames = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(frame if frame.ndim == 3 else cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR))
    finally:
        cap.release()
    if not frames:
        raise DatasetError(f"{path}: no frames could be decoded")
    return frames


def _is_sequence(d: Path) -> bool:
    return (d / "homographies.txt").is_file() or (d / "tracks.csv").is_file() or (d / "frames").is_dir()


def _read_sequence(seq: Path) -> Optional[MisSequence]:
    """One sequence, or None (with a logged reason) when it cannot be used."""
    frames_dir = seq / "frames"
    if frames_dir.is_dir():
        files = sorted((p for p in frames_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES), key=_natural_key)
        if len(files) < 2:
            _log.warning("%s: fewer than 2 frames (%s); sequence skipped", frames_dir, "/".join(IMAGE_SUFFIXES))
            return None
        loader, n_frames = functools.partial(_load_frame_files, files), len(files)
    else:
        videos = sorted(p for p in seq.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES)
        if not videos:
            _log.warning("%s: no frames/ folder and no video file; sequence skipped", seq)
            return None
        if len(videos) > 1:
            _log.warning("%s: several videos, using %s", seq, videos[0].name)
        loader, n_frames = functools.partial(_load_video, videos[0]), None
    homs, tracks = [], None
    hfile, tfile = seq / "homographies.txt", seq / "tracks.csv"
    try:
        if hfile.is_file():
            homs = read_homographies_txt(hfile)
            if n_frames is not None:
                bad = [(i, j) for i, j, _ in homs if i >= n_frames or j >= n_frames]
                if bad:
                    _log.warning("%s: pairs %s refer to frames beyond the %d found; dropped", hfile, bad[:3], n_frames)
                    homs = [e for e in homs if e[0] < n_frames and e[1] < n_frames]
        if tfile.is_file():
            tracks = read_tracks_csv(tfile, n_frames)
    except DatasetError as e:
        _log.warning("%s; sequence skipped", e)
        return None
    if not homs and tracks is None:
        _log.warning("%s: no ground truth (homographies.txt or tracks.csv); sequence skipped", seq)
        return None
    return MisSequence(seq.name, loader, homs, tracks)


def read_mis(root: Path | str, name: Optional[str] = None) -> Dataset:
    """List the MIS sequences under ``root``.

    Parameters
    ----------
    root : path-like
        One sequence folder, or a folder whose sub-folders are sequences (see the module docstring).
    name : str, optional
        Dataset name; default ``"mis"``.

    Returns
    -------
    Dataset
        ``kind="mis"``, ``family="mis"``, one :class:`MisSequence` per usable sequence.

    Raises
    ------
    DatasetError
        When the folder is missing or holds no usable sequence (each skipped one is logged).
    """
    root = Path(root)
    if not root.is_dir():
        raise DatasetError(f"{root}: MIS folder not found")
    dirs = [root] if _is_sequence(root) else sorted(d for d in root.iterdir() if d.is_dir())
    seqs = [s for s in (_read_sequence(d) for d in dirs) if s is not None]
    if not seqs:
        raise DatasetError(f"{root}: no usable MIS sequence (a folder with frames/ or a video, and "
                           f"homographies.txt or tracks.csv)")
    return Dataset(name or "mis", "mis", "mis", root, seqs)
