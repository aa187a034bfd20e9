"""The records the readers return: flow pairs, homography pairs and MIS sequences.

Pairs load lazily (``pair.load()``) so that listing a dataset is cheap and an unreadable file only
costs its own pair. Coordinates everywhere are ``(x, y)`` pixels with ``(0, 0)`` the centre of the
top-left pixel, as in OpenCV.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List, Optional, Tuple

import numpy as np

__all__ = [
    "FlowSample",
    "FlowPair",
    "HomographySample",
    "HomographyPair",
    "Tracks",
    "MisSequence",
    "Dataset",
]


@dataclass(frozen=True)
class FlowSample:
    """One image pair with dense or sparse flow ground truth.

    Attributes
    ----------
    image1, image2 : numpy.ndarray
        ``(H, W, 3)`` uint8 BGR.
    flow : numpy.ndarray
        ``(H, W, 2)`` float32 ``(u, v)``: pixel ``(x, y)`` of image 1 is at ``(x + u, y + v)`` in image 2.
    valid : numpy.ndarray
        ``(H, W)`` bool, True where the flow is ground truth (and not occluded where the set says so).
    """

    image1: np.ndarray
    image2: np.ndarray
    flow: np.ndarray
    valid: np.ndarray


@dataclass(frozen=True)
class FlowPair:
    """A named flow pair that loads on demand (``load() -> FlowSample``)."""

    name: str
    loader: Callable[[], FlowSample] = field(repr=False, compare=False)

    def load(self) -> FlowSample:
        """Read the files; raises :class:`~compare.datasets.io.DatasetError` naming a bad file."""
        return self.loader()


@dataclass(frozen=True)
class HomographySample:
    """An image pair related by a homography.

    Attributes
    ----------
    image1, image2 : numpy.ndarray
        ``(H, W, 3)`` uint8 BGR (the two may differ in size).
    homography : numpy.ndarray
        ``(3, 3)`` float64, maps pixel ``(x, y, 1)`` of image 1 to image 2 (up to scale).
    """

    image1: np.ndarray
    image2: np.ndarray
    homography: np.ndarray


@dataclass(frozen=True)
class HomographyPair:
    """A named homography pair that loads on demand (``load() -> HomographySample``)."""

    name: str
    loader: Callable[[], HomographySample] = field(repr=False, compare=False)

    def load(self) -> HomographySample:
        """Read the files; raises :class:`~compare.datasets.io.DatasetError` naming a bad file."""
        return self.loader()


@dataclass(frozen=True)
class Tracks:
    """Annotated point tracks of one sequence (from ``tracks.csv``).

    Attributes
    ----------
    ids : numpy.ndarray
        ``(T,)`` int64 track ids as written in the file.
    positions : numpy.ndarray
        ``(T, F, 2)`` float32 ``(x, y)`` per track and frame; NaN where the file has no row.
    visible : numpy.ndarray
        ``(T, F)`` bool, True where the file has a row with ``visible`` non-zero.
    """

    ids: np.ndarray
    positions: np.ndarray
    visible: np.ndarray


@dataclass(frozen=True)
class MisSequence:
    """A surgical (MIS) sequence with homography and/or track ground truth.

    Attributes
    ----------
    name : str
        Sequence folder name.
    frame_loader : callable
        ``() -> list of (H, W, 3) uint8 BGR frames``, in frame-index order (index 0 first).
    homographies : list of (int, int, numpy.ndarray)
        ``(i, j, H)``: ``H`` ``(3, 3)`` float64 maps pixel ``(x, y, 1)`` of frame ``i`` to frame ``j``.
    tracks : Tracks or None
        Annotated tracks, when the sequence has ``tracks.csv``.
    """

    name: str
    frame_loader: Callable[[], List[np.ndarray]] = field(repr=False, compare=False)
    homographies: List[Tuple[int, int, np.ndarray]] = field(default_factory=list, repr=False)
    tracks: Optional[Tracks] = field(default=None, repr=False)

    def load_frames(self) -> List[np.ndarray]:
        """Read all frames; raises :class:`~compare.datasets.io.DatasetError` naming a bad file."""
        return self.frame_loader()


@dataclass
class Dataset:
    """What a reader found under one root.

    Attributes
    ----------
    name : str
        Key in ``results.json`` (``"kitti2015_occ"``, ``"sintel_final"``, ...).
    kind : str
        ``"flow"`` (items are :class:`FlowPair`), ``"homography"`` (:class:`HomographyPair`) or
        ``"mis"`` (:class:`MisSequence`) or ``"stereo"`` (:class:`~compare.datasets.stereo.StereoPair`).
    family : str
        Which benchmark it follows (``"kitti"``, ``"sintel"``, ``"chairs"``, ``"hpatches"``,
        ``"mis"``, ``"stereo"``): selects the paper's numbers shown beside it.
    root : pathlib.Path
        The folder it was read from.
    items : list
        Pairs or sequences, sorted by name.
    """

    name: str
    kind: str
    family: str
    root: Path
    items: list
