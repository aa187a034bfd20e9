"""The OpenCV integration: the cv2 plug-in (install / uninstall / installed) and the class form.

``install()`` adds ``cv2.calcOpticalFlowDeep`` and ``cv2.goodFeaturesToTrackDeep``;
``install(replace=True)`` also points ``cv2.calcOpticalFlowPyrLK`` and ``cv2.goodFeaturesToTrack`` at
Deep-PT, so an existing pipeline (lk_track.py and the like) runs on Deep-PT without an edited line;
``uninstall()`` puts OpenCV's own functions back (the very same objects).

cvdeeppt itself (the Lucas-Kanade refinement step of the tracker, ``PointTracker(method="klt")``)
calls OpenCV's own functions, captured at import in :mod:`cvdeeppt._opencv`, replaced or not.
"""
from __future__ import annotations

import functools
import threading
from contextlib import contextmanager

import cv2

from . import _opencv, api
from .api import InputError, _check_model_device, _criteria, _int, _min_eig, _win_size

__all__ = ["SparseDeepOpticalFlow", "install", "installed", "opencv_function", "uninstall"]

_MISSING = object()
_ADDED = ("calcOpticalFlowDeep", "goodFeaturesToTrackDeep")
_REPLACED = ("calcOpticalFlowPyrLK", "goodFeaturesToTrack")
_NAMES = _ADDED + _REPLACED
# OpenCV's own functions, captured when cvdeeppt is imported (before anything can be installed)
_OPENCV = {name: getattr(cv2, name, _MISSING) for name in _ADDED}
_OPENCV.update(calcOpticalFlowPyrLK=_opencv.calcOpticalFlowPyrLK, goodFeaturesToTrack=_opencv.goodFeaturesToTrack)
_lock = threading.RLock()


def opencv_function(name: str):
    """OpenCV's own ``cv2.<name>`` (``"calcOpticalFlowPyrLK"`` or ``"goodFeaturesToTrack"``), even
    while :func:`install` has replaced it."""
    if name not in _REPLACED:
        raise InputError(f"name: expected one of {_REPLACED}, got {name!r}")
    return _OPENCV[name]


def _replacement_flow():
    @functools.wraps(api.calcOpticalFlowDeep)
    def calcOpticalFlowPyrLK(*args, **kwargs):
        return api.calcOpticalFlowDeep(*args, **kwargs)

    calcOpticalFlowPyrLK.__cvdeeppt__ = True
    return calcOpticalFlowPyrLK


def _replacement_features():
    @functools.wraps(api.goodFeaturesToTrackDeep)
    def goodFeaturesToTrack(*args, **kwargs):
        return api.goodFeaturesToTrackDeep(*args, **kwargs)

    goodFeaturesToTrack.__cvdeeppt__ = True
    return goodFeaturesToTrack


def _set(name: str, value) -> None:
    if value is _MISSING:
        if hasattr(cv2, name):
            delattr(cv2, name)
    else:
        setattr(cv2, name, value)


def install(replace: bool = False) -> None:
    """Make Deep-PT available through ``cv2``.

    Parameters
    ----------
    replace : bool
        ``False``: add ``cv2.calcOpticalFlowDeep`` and ``cv2.goodFeaturesToTrackDeep`` (OpenCV's
        functions stay as they are, and are put back if an earlier ``install(replace=True)`` had
        replaced them). ``True``: also make ``cv2.calcOpticalFlowPyrLK`` and
        ``cv2.goodFeaturesToTrack`` run Deep-PT (same arguments, same outputs, see the cv2 contract
        of :func:`~cvdeeppt.calcOpticalFlowDeep`). ``goodFeaturesToTrack``'s ``gradientSize`` keyword
        is accepted and ignored.

    Calling it again is harmless; :func:`uninstall` undoes it.

    Examples
    --------
    >>> import cv2, cvdeeppt
    >>> original = cv2.calcOpticalFlowPyrLK
    >>> cvdeeppt.install(replace=True)
    >>> cv2.calcOpticalFlowPyrLK.__name__   # a thin wrapper around calcOpticalFlowDeep
    'calcOpticalFlowDeep'
    >>> cvdeeppt.uninstall()
    >>> cv2.calcOpticalFlowPyrLK is original
    True
    """
    with _lock:
        _set("calcOpticalFlowDeep", api.calcOpticalFlowDeep)
        _set("goodFeaturesToTrackDeep", api.goodFeaturesToTrackDeep)
        if replace:
            if not getattr(cv2.calcOpticalFlowPyrLK, "__cvdeeppt__", False):
                _set("calcOpticalFlowPyrLK", _replacement_flow())
            if not getattr(cv2.goodFeaturesToTrack, "__cvdeeppt__", False):
                _set("goodFeaturesToTrack", _replacement_features())
        else:
            for name in _REPLACED:
                _set(name, _OPENCV[name])


def uninstall() -> None:
    """Put OpenCV's own ``cv2.calcOpticalFlowPyrLK`` and ``cv2.goodFeaturesToTrack`` back (the
    objects cv2 had when cvdeeppt was imported) and remove ``cv2.calcOpticalFlowDeep`` and
    ``cv2.goodFeaturesToTrackDeep``. Harmless when nothing is installed."""
    with _lock:
        for name in _NAMES:
            _set(name, _OPENCV[name])


@contextmanager
def installed(replace: bool = False):
    """Context manager: :func:`install` on entry; on exit the four ``cv2`` names are restored to what
    they were on entry (so blocks nest, and the outermost exit leaves OpenCV's own functions).

    Examples
    --------
    >>> import cv2, cvdeeppt
    >>> with cvdeeppt.installed(replace=True):
    ...     hasattr(cv2, "calcOpticalFlowDeep")
    True
    >>> hasattr(cv2, "calcOpticalFlowDeep")
    False
    """
    with _lock:
        before = {name: getattr(cv2, name, _MISSING) for name in _NAMES}
        install(replace)
    try:
        yield
    finally:
        with _lock:
            for name, value in before.items():
                _set(name, value)


class SparseDeepOpticalFlow:
    """Deep-PT in the class form of ``cv2.SparsePyrLKOpticalFlow``.

    Create it with :meth:`create` (as ``cv2.SparsePyrLKOpticalFlow.create``) and call :meth:`calc`;
    the parameters mean what they mean for :func:`~cvdeeppt.calcOpticalFlowDeep`.

    Examples
    --------
    >>> import cvdeeppt
    >>> flow = cvdeeppt.SparseDeepOpticalFlow.create(winSize=(15, 15), maxLevel=2)
    >>> flow.getMaxLevel()
    2
    """

    def __init__(self, winSize=(21, 21), maxLevel=3, crit=api._DEFAULT_CRITERIA, flags=0,
                 minEigThreshold=1e-4, *, model="deeppt", device=None) -> None:
        self.setWinSize(winSize)
        self.setMaxLevel(maxLevel)
        self.setTermCriteria(crit)
        self.setFlags(flags)
        self.setMinEigThreshold(minEigThreshold)
        _check_model_device(model, device)
        self._model = model
        self._device = device

    @classmethod
    def create(cls, winSize=(21, 21), maxLevel=3, crit=api._DEFAULT_CRITERIA, flags=0, minEigThreshold=1e-4,
               *, model="deeppt", device=None) -> SparseDeepOpticalFlow:
        """A new instance; the arguments and their order are those of ``cv2.SparsePyrLKOpticalFlow.create``.

        Parameters
        ----------
        winSize : (int, int)
            Window of the final Lucas-Kanade refinement.
        maxLevel : int
            Pyramid levels above the image (0 = none).
        crit : (type, maxCount, epsilon)
            Termination criteria of the refinement (capped at ``refine_iterations`` and
            ``refine_epsilon``, as in :func:`~cvdeeppt.calcOpticalFlowDeep`).
        flags : int
            ``cv2.OPTFLOW_USE_INITIAL_FLOW`` and/or ``cv2.OPTFLOW_LK_GET_MIN_EIGENVALS``.
        minEigThreshold : float
            Below this KLT measure the refinement is skipped.
        model : str, DeepPT or DeepTracker
            Packaged weights (``"deeppt"`` or the lighter ``"deeppt_fast"``), a model instance, or a
            :class:`~cvdeeppt.DeepTracker` with its own options, as for
            :func:`~cvdeeppt.calcOpticalFlowDeep`.
        device : None, "cpu", "cuda" or "auto"
            Where the network runs (None with a ``DeepTracker``).

        Raises
        ------
        InputError
            For a bad argument, naming it.
        """
        return cls(winSize, maxLevel, crit, flags, minEigThreshold, model=model, device=device)

    def calc(self, prevImg, nextImg, prevPts, nextPts, status=None, err=None):
        """Track ``prevPts`` from ``prevImg`` to ``nextImg``; as ``cv2.SparsePyrLKOpticalFlow.calc``.

        Parameters
        ----------
        prevImg, nextImg : ndarray
            ``(H, W)`` grey or ``(H, W, 3)`` BGR uint8, the same shape.
        prevPts : ndarray
            ``(N, 2)``, ``(N, 1, 2)``, ``(1, N, 2)`` or ``(N, 2, 1)`` float32, (x, y) pixels.
        nextPts : ndarray or None
            Initial guesses with ``OPTFLOW_USE_INITIAL_FLOW``, and the output buffer when it fits.
        status, err : ndarray, optional
            Output buffers ``(N, 1)`` uint8 / float32.

        Returns
        -------
        nextPts, status, err
            As :func:`~cvdeeppt.calcOpticalFlowDeep`: ``nextPts`` float32 in ``prevPts``' shape,
            ``status`` ``(N, 1)`` uint8, ``err`` ``(N, 1)`` float32 ``1 - score``; ``(None, None,
            None)`` for empty ``prevPts``.
        """
        return api.calcOpticalFlowDeep(prevImg, nextImg, prevPts, nextPts, status, err, self._win,
                                       self._max_level, self._crit, self._flags, self._min_eig,
                                       model=self._model, device=self._device)

    # -- getters and setters, named as cv2's ---------------------------------------------------
    def getWinSize(self) -> tuple[int, int]:
        """``(width, height)`` of the refinement window."""
        return self._win

    def setWinSize(self, winSize) -> None:
        self._win = _win_size(winSize)

    def getMaxLevel(self) -> int:
        """Pyramid levels above the image."""
        return self._max_level

    def setMaxLevel(self, maxLevel) -> None:
        self._max_level = _int("maxLevel", maxLevel, 0, api._MAX_LEVEL_LIMIT)

    def getTermCriteria(self) -> tuple[int, int, float]:
        """``(type, maxCount, epsilon)``."""
        return self._crit

    def setTermCriteria(self, crit) -> None:
        self._crit = _criteria(crit, "crit")

    def getFlags(self) -> int:
        """Operation flags (``cv2.OPTFLOW_*``)."""
        return self._flags

    def setFlags(self, flags) -> None:
        self._flags = _int("flags", flags, 0, api._INT_MAX)

    def getMinEigThreshold(self) -> float:
        """Minimum KLT eigenvalue measure for the refinement step."""
        return self._min_eig

    def setMinEigThreshold(self, minEigThreshold) -> None:
        self._min_eig = _min_eig(minEigThreshold)

    def getDefaultName(self) -> str:
        """The algorithm's name, as ``cv2.Algorithm.getDefaultName``."""
        return "cvdeeppt.SparseDeepOpticalFlow"

    def empty(self) -> bool:
        """Always False (as ``cv2.Algorithm.empty`` for a usable instance)."""
        return False

    def __repr__(self) -> str:
        return (f"SparseDeepOpticalFlow(winSize={self._win}, maxLevel={self._max_level}, crit={self._crit}, "
                f"flags={self._flags}, minEigThreshold={self._min_eig}, model={self._model!r}, "
                f"device={self._device!r})")
