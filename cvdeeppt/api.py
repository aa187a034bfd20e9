"""The OpenCV-shaped entry points: numpy in, numpy out, cv2's argument names and layouts."""
from __future__ import annotations

import threading
from collections import OrderedDict

import cv2
import numpy as np

from .tracker import DeepTracker

__all__ = ["InputError", "calcOpticalFlowDeep", "get_tracker", "goodFeaturesToTrackDeep"]

_DEFAULT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
_INT_MAX = 2 ** 31 - 1     # cv2 takes these arguments as C ints
_MAX_LEVEL_LIMIT = _INT_MAX  # any maxLevel cv2 can take; the levels built stop at 24 px anyway
_LEVELS_CAP = 31           # no image has more halvings than this: larger maxLevel values mean the same
_MAX_WIN = 1024            # winSize sides; cv2 allocates a border of this size around the whole image


class InputError(TypeError, ValueError):
    """A bad argument: names it, says what was expected and what came.

    Subclasses both ``TypeError`` and ``ValueError`` so either ``except`` clause catches it; every
    input check of cvdeeppt raises this one class.
    """


_trackers: OrderedDict[tuple, tuple] = OrderedDict()  # key -> (tracker, the instance's weights' digest)
_trackers_lock = threading.Lock()
_INSTANCE_TRACKERS = 4  # trackers kept for models passed as instances (a fresh one per call must not pile up)


def get_tracker(model="deeppt", device=None) -> DeepTracker:
    """The shared :class:`~cvdeeppt.tracker.DeepTracker` for ``(model, device)`` (built once; for models
    passed as instances, the last four are kept, each built again when the instance's weights have
    changed since); a ``DeepTracker`` given as ``model`` is itself.

    Raises
    ------
    InputError
        For an unknown ``model`` name, an unknown ``device``, or ``"cuda"`` where CUDA is not available.
    """
    _check_model_device(model, device)
    if isinstance(model, DeepTracker):
        return model
    key = (model if isinstance(model, str) else id(model), str(device))
    state = None if isinstance(model, str) else _weights_state(model)
    with _trackers_lock:
        kept = _trackers.get(key)
        if kept is None or kept[1] != state:  # new, or an instance whose weights changed since (a training
            # step, load_state_dict): the tracker holds a copy of the weights it was built with
            kept = _trackers[key] = (DeepTracker(model, device), state)
            instances = [k for k in _trackers if not isinstance(k[0], str)]
            for old in instances[:-_INSTANCE_TRACKERS]:
                del _trackers[old]
        _trackers.move_to_end(key)
    return kept[0]


def _weights_state(model) -> str:
    """A digest of a module's weights' values (its state dict's names, dtypes, shapes and bytes): it
    changes with any change of them, however made (an optimizer step, fused or not, a write through
    ``.data``, ``load_state_dict``): a hash of their bytes, little beside a call."""
    from .tracker import _fingerprint

    return _fingerprint(model)


def _check_model_device(model, device, trackers: bool = True) -> None:
    """``model``: a packaged weights name, a DeepPT or (``trackers``) a DeepTracker; ``device``: None,
    "auto", or a usable device (None with a DeepTracker, which has its own)."""
    import torch

    from .model import DeepPT
    from .weights import WEIGHTS

    kinds = "a DeepPT or DeepTracker instance" if trackers else "a DeepPT instance"
    if isinstance(model, str):
        if model not in WEIGHTS:
            raise InputError(f"model: expected one of {sorted(WEIGHTS)} or {kinds}, got {model!r}")
    elif trackers and isinstance(model, DeepTracker):
        if device is not None:
            raise InputError(f"device: expected None with a DeepTracker as model (it runs on its own device, "
                             f"{model.device}), got {_describe(device)}")
        return
    elif not isinstance(model, DeepPT):
        raise InputError(f"model: expected one of {sorted(WEIGHTS)} or {kinds}, got {_describe(model)}")
    elif any(t.is_meta for t in model.parameters()):
        raise InputError("model: expected a DeepPT holding its weights, got one on the meta device (no values)")
    if device is None or (isinstance(device, str) and device == "auto"):
        return
    if not isinstance(device, (str, torch.device)):
        raise InputError(f"device: expected None, 'auto', 'cpu' or 'cuda', got {_describe(device)}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise InputError(f"device: expected None, 'auto', 'cpu' or 'cuda', got {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device: expected a device that is available here (CUDA is not), got {device!r}")
    if dev.type not in ("cpu", "cuda"):
        raise InputError(f"device: expected None, 'auto', 'cpu' or 'cuda', got {device!r}")


def _describe(x) -> str:
    if isinstance(x, np.ndarray):
        return f"array of shape {x.shape} and dtype {x.dtype}"
    return f"{type(x).__name__} {x!r}"[:120]


_IMAGE_LAYOUTS = "(H, W) grey, (H, W, 1), (H, W, 3) BGR or (H, W, 4) BGRA"


def _image(name: str, img) -> np.ndarray:
    """Check a cv2 image argument (uint8, one of the layouts); return it as a plain ndarray."""
    if not isinstance(img, np.ndarray):
        raise InputError(f"{name}: expected a numpy uint8 image of shape {_IMAGE_LAYOUTS}, got {_describe(img)}")
    img = np.asarray(img)  # a subclass (np.matrix, a masked array) as a plain array
    if img.dtype != np.uint8:
        raise InputError(f"{name}: expected dtype uint8 (an 8-bit image), got {_describe(img)}")
    if not (img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (1, 3, 4))):
        raise InputError(f"{name}: expected shape {_IMAGE_LAYOUTS}, got {_describe(img)}")
    if img.shape[0] < 1 or img.shape[1] < 1:
        raise InputError(f"{name}: expected a non-empty image, got {_describe(img)}")
    return img


def _to_gray(img: np.ndarray) -> np.ndarray:
    """A checked image as a contiguous (H, W) uint8 grey copy or view (never written to)."""
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim == 3:
        code = cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    return np.ascontiguousarray(img)


def _gray(name: str, img) -> np.ndarray:
    """Check a cv2 image argument; return a contiguous (H, W) uint8 grey copy or view."""
    return _to_gray(_image(name, img))


def _cv_type(img: np.ndarray) -> tuple:
    """(H, W, channels): what cv2 compares for "the same size and type" (uint8 is checked already)."""
    return img.shape[:2] + ((img.shape[2] if img.ndim == 3 else 1),)


_PTS_LAYOUTS = "(N, 2), (N, 1, 2), (1, N, 2) or (N, 2, 1)"


def _points(name: str, pts) -> np.ndarray:
    """Check a cv2 point array: float32 (N, 2), (N, 1, 2), (1, N, 2) or (N, 2, 1) (the layouts cv2's
    ``checkVector(2, CV_32F)`` takes; a bare (2,) pair is not one of them, as OpenCV 4 has it); return it as
    a plain float32 array (native byte order) of that shape."""
    if not isinstance(pts, np.ndarray):
        raise InputError(f"{name}: expected a float32 array of shape {_PTS_LAYOUTS}, got {_describe(pts)}")
    pts = np.asarray(pts)
    if pts.dtype.kind != "f" or pts.dtype.itemsize != 4:
        raise InputError(f"{name}: expected dtype float32 (as cv2.calcOpticalFlowPyrLK), got {_describe(pts)}")
    ok = (pts.ndim == 2 and pts.shape[1] == 2) or (pts.ndim == 3 and pts.shape[2] == 2
                                                   and (pts.shape[1] == 1 or pts.shape[0] == 1)) \
        or (pts.ndim == 3 and pts.shape[1:] == (2, 1))
    if not ok:
        raise InputError(f"{name}: expected shape {_PTS_LAYOUTS}, got {_describe(pts)}")
    return pts.astype(np.float32, copy=False)


def _points_mat(pts: np.ndarray) -> tuple[int, int, int]:
    """(rows, cols, channels) of the cv::Mat cv2 makes of a checked point array: a last axis of 2 of a 3-D
    array is its channels ((N, 1, 2) is N x 1 of 2 channels); (N, 2) and (N, 2, 1) are N x 2 of one."""
    if pts.ndim == 3 and pts.shape[2] == 2:
        return pts.shape[0], pts.shape[1], 2
    return pts.shape[0], 2, 1


# the numpy dtypes cv2's binding wraps as a cv::Mat (OpenCV 5 adds bool, uint32 and uint64); int64 (and
# uint64 before 5) it would have to cast, which it refuses for an output buffer
_CV5 = int(cv2.__version__.split(".")[0]) >= 5
_CV_DEPTHS = {"u1", "i1", "u2", "i2", "i4", "f2", "f4", "f8"} | ({"b1", "u4", "u8"} if _CV5 else set())
_CV_CN_MAX = 128 if _CV5 else 512  # the most channels a Mat takes (CV_CN_MAX): a longer last axis of a 3-D
# array is no Mat's channels, which OpenCV 5's binding refuses and OpenCV 4's wraps as a 3-D Mat (never kept)


def _buffer_mat(name: str, buf: np.ndarray) -> tuple | None:
    """What cv2's binding makes of a numpy output buffer (``nextPts``, ``status``, ``err``): ``(rows, cols,
    channels, continuous)`` of the 2-D cv::Mat that shares its memory, or None for a Mat of other dims
    (0-D or 4-D and up: never kept by the call); raise ``InputError`` where the binding refuses the array,
    as it does before the call runs: read-only, a dtype it does not wrap or would cast (int64), another
    byte order (OpenCV 5; 4.14 writes native bytes into it), or strides it cannot describe (the last axis
    not packed, axes out of order, or of a 3-D array a row whose channels are not packed). A 1-D array is
    an N x 1 column, as OpenCV 4 makes it (OpenCV 5's 1-D Mat differs only for a (2,) points buffer)."""
    got = f"got {'a read-only ' if not buf.flags.writeable else ''}{_describe(buf)}"
    if not buf.flags.writeable:
        raise InputError(f"{name}: expected a writable array (cv2 refuses a read-only output buffer), {got}")
    dt = buf.dtype
    code = f"{dt.kind}{dt.itemsize}"
    cast = code == "i8" or (code == "u8" and not _CV5)
    if not cast and code not in _CV_DEPTHS:
        names = ", ".join(np.dtype(c).name for c in sorted(_CV_DEPTHS))
        raise InputError(f"{name}: expected an output buffer of a dtype cv2 wraps ({names}), {got}")
    sizes, strides, elem = buf.shape, buf.strides, dt.itemsize
    nd = len(sizes)
    # pyopencv_to's test of whether the array must be copied (which an output buffer must not be)
    bad = cast or not dt.isnative or any(
        (i == nd - 1 and sizes[i] > 1 and strides[i] != elem) or (i < nd - 1 and sizes[i] > 1
                                                                   and strides[i] < strides[i + 1])
        for i in range(nd))
    if nd == 3 and (sizes[2] == 0 or (_CV5 and sizes[2] > _CV_CN_MAX)):
        raise InputError(f"{name}: expected an output buffer cv2 can wrap (a 3-D array's last axis is its channels, "
                         f"1 to {_CV_CN_MAX}), {got}")
    channels = 1
    if nd == 3 and 1 <= sizes[2] <= _CV_CN_MAX:  # the last axis of a 3-D array is the channels
        channels = sizes[2]
        bad |= strides[1] != elem * channels
        sizes, strides, elem, nd = sizes[:2], strides[:2], elem * channels, 2
    if bad:
        why = "another byte order" if not dt.isnative else "int64, which it would have to cast" if cast else \
            "strides it cannot describe" if buf.size else "an empty array of these strides (numpy gives 0 ones)"
        raise InputError(f"{name}: expected an output buffer cv2 can write in place (native byte order, the "
                         f"last axis and each row's channels packed, axes in C order); cv2 refuses {why}, {got}")
    if nd == 1:
        return sizes[0], 1, 1, True
    if nd != 2:
        return None
    step = [0, 0]  # the Mat's steps: a length-1 axis gets the packed one (as the binding normalises them)
    default = elem
    for i in (1, 0):
        step[i] = strides[i] if sizes[i] > 1 else default
        default = step[i] * sizes[i]
    continuous = sizes[0] <= 1 or step[1] * sizes[1] >= step[0]  # (cv::updateContinuityFlag)
    return sizes[0], sizes[1], channels, continuous


def _check_vector(mat) -> int:
    """cv::Mat::checkVector(2, CV_32F, requireContinuous=true) of a float32 buffer's ``_buffer_mat``: the
    number of points it holds, or -1."""
    if mat is None or not mat[3]:
        return -1
    rows, cols, channels, _ = mat
    if (rows == 1 or cols == 1) and channels == 2:
        return rows * cols
    return rows if cols == 2 and channels == 1 else -1


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _int(name: str, value, low: int, high: int | None = None) -> int:
    if not _is_int(value):
        raise InputError(f"{name}: expected an int, got {_describe(value)}")
    if value < low or (high is not None and value > high):
        rng = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise InputError(f"{name}: expected an int {rng}, got {value}")
    return int(value)


def _real(name: str, value, what: str = "a float") -> float:
    """A Python or numpy int or float (not a bool, not a string) as a float."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise InputError(f"{name}: expected {what}, got {_describe(value)}")
    return float(value)


def _win_size(win) -> tuple[int, int]:
    try:
        w, h = win
    except (TypeError, ValueError):
        raise InputError(f"winSize: expected a pair of ints (width, height), got {_describe(win)}") from None
    if not (_is_int(w) and _is_int(h)):
        raise InputError(f"winSize: expected a pair of ints (width, height), got {_describe(win)}")
    w, h = int(w), int(h)
    if not (3 <= w <= _MAX_WIN and 3 <= h <= _MAX_WIN):
        raise InputError(f"winSize: expected both sides in [3, {_MAX_WIN}] (cv2 needs > 2), got {(w, h)}")
    return w, h


def _criteria(crit, name: str = "criteria") -> tuple:
    try:
        kind, count, eps = crit
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a tuple (type, maxCount, epsilon), got {_describe(crit)}") from None
    if not (_is_int(kind) and _is_int(count)) or isinstance(eps, (bool, np.bool_)) \
            or not isinstance(eps, (int, float, np.integer, np.floating)):
        raise InputError(f"{name}: expected a tuple (type, maxCount, epsilon) of (int, int, float), "
                         f"got {_describe(crit)}")
    if not (-_INT_MAX - 1 <= kind <= _INT_MAX and -_INT_MAX - 1 <= count <= _INT_MAX):
        raise InputError(f"{name}: expected type and maxCount within a C int, got {_describe(crit)}")
    if not np.isfinite(eps):
        raise InputError(f"{name}: expected a finite epsilon, got {_describe(crit)}")
    return int(kind), int(count), float(eps)


def _min_eig(value) -> float:
    out = _real("minEigThreshold", value)
    if not np.isfinite(out):
        raise InputError(f"minEigThreshold: expected a finite float, got {out}")
    return out


def calcOpticalFlowDeep(prevImg, nextImg, prevPts, nextPts=None, status=None, err=None, winSize=(21, 21),
                        maxLevel=3, criteria=_DEFAULT_CRITERIA, flags=0, minEigThreshold=1e-4, *,
                        model="deeppt", device=None):
    """Track sparse points with Deep-PT; a drop-in for ``cv2.calcOpticalFlowPyrLK``.

    Parameters
    ----------
    prevImg, nextImg : ndarray
        ``(H, W)`` grey, ``(H, W, 1)``, ``(H, W, 3)`` BGR or ``(H, W, 4)`` BGRA uint8 (colour is
        converted to grey), the same size and number of channels, at least 1x1. Any strides; read-only
        arrays are fine. Not modified.
    prevPts : ndarray
        ``(N, 2)``, ``(N, 1, 2)``, ``(1, N, 2)`` or ``(N, 2, 1)`` float32 (either byte order, any strides),
        (x, y) pixels, (0, 0) the centre of the top-left pixel. Not modified. A bare ``(2,)`` pair is
        refused (OpenCV 5 reads it as one point, 4.14 refuses it).
    nextPts : ndarray, optional
        With ``cv2.OPTFLOW_USE_INITIAL_FLOW`` in ``flags``: the initial guesses, the same number as
        ``prevPts`` (required then), in any of prevPts' layouts, C-contiguous; as in cv2 they are then
        overwritten with the results and returned. Without the flag, as cv2's ``create``: a float32
        buffer that cv2 wraps as the result's Mat, or its transpose, is written and returned: ``(N, 2)``
        or ``(N, 2, 1)`` (both N x 2) for ``(N, 2)`` or ``(N, 2, 1)`` points; ``(N, 1, 2)`` or
        ``(1, N, 2)`` (N x 1 or 1 x N of two channels) for either of those. Any other array is left
        alone and a new one returned (of prevPts' shape; ``(N, 2)`` for ``(N, 2, 1)`` points, as cv2);
        a kept buffer that cannot hold the points (a transposed ``(2, N)``, one with gaps between its
        rows) is an error, as cv2 raises.
    status, err : ndarray, optional
        Output buffers, uint8 / float32, contiguous, of N x 1 or 1 x N as cv2 wraps them: ``(N,)``,
        ``(N, 1)``, ``(1, N)``, ``(N, 1, 1)`` or ``(1, N, 1)``: written and returned; another shape or
        dtype gets a new ``(N, 1)`` array, the buffer left alone; a non-contiguous buffer of such a shape
        and dtype is an error (cv2 asserts it).
        Any of the three that cv2's binding refuses is an ``InputError`` before anything runs (also with
        empty ``prevPts``), as cv2 raises ``cv2.error``: read-only, a dtype it does not wrap (int64,
        complex, object; bool, uint32 and uint64 too under OpenCV 4), another byte order (OpenCV 5
        refuses it; 4.14 writes native bytes into it), strides it cannot describe (the last axis not
        packed, axes out of C order, or channels not packed), or a 3-D shape whose last axis, the channels,
        is 0 or over a Mat's most (128 under OpenCV 5); anything but None or an array too.
    winSize : (int, int)
        Both sides in [3, 1024]. Window of the final Lucas-Kanade refinement (seeded by the deep
        estimate, kept only where it moves the point at most 24 px and tracks back to within 0.75 px
        of where it started: the tracker's ``refine_max_shift`` and ``refine_fb``), and of the patch
        correlation of the DIS hypothesis (below). The deep search window is fixed: +-18 px per
        pyramid level.
    maxLevel : int
        Pyramid levels above the image, as in cv2 (0 = none; any int up to ``2**31 - 1``); level L
        searches +-18 px at scale ``2**-L``, so 3 levels reach about +-144 px. Reduced while a level
        would be under 24 px.
    criteria : (int type, int maxCount, float epsilon)
        Termination of the Lucas-Kanade refinement; ``epsilon`` finite. Capped at the refinement's
        tuned budget (at most ``refine_iterations`` iterations, an epsilon of at least
        ``refine_epsilon``: lk_track's 10 and 0.03), so cv2's default tracks as lk_track's does (with
        the default options: the ``klt_hypothesis`` search takes it as given).
    flags : int
        ``cv2.OPTFLOW_USE_INITIAL_FLOW`` seeds the search from ``nextPts``;
        ``cv2.OPTFLOW_LK_GET_MIN_EIGENVALS`` makes ``err`` KLT's minimum-eigenvalue measure of each
        point's ``winSize`` neighbourhood (as cv2 returns it) instead of ``1 - score``: also for points
        just outside the image, whose window cv2 still measures (derivatives 0 beyond the border), and
        0 where cv2 gives 0 (a point that is not finite, or whose window misses the image padded by it).
    minEigThreshold : float
        Finite. As cv2: a point whose ``winSize`` patch has a minimum-eigenvalue measure below it gets
        status 0. Also passed to the Lucas-Kanade refinement.
    model : str, DeepPT or DeepTracker
        Packaged weights to use: ``"deeppt"`` (default) or the lighter, faster ``"deeppt_fast"``
        (see :data:`cvdeeppt.weights.WEIGHTS`), or a model instance; or a
        :class:`~cvdeeppt.DeepTracker`, which tracks with its own options (``DeepTracker("deeppt",
        dis_fine=0)``) and selectors (``DeepTracker(mine, selectors=...)``). What is said below of the
        options is what the defaults do.
    device : None, "cpu", "cuda" or "auto"
        Where the network runs; ``None`` is the CPU (and must be None with a ``DeepTracker``, which
        runs on its own device).

    Returns
    -------
    nextPts : ndarray
        float32, the shape of ``prevPts`` (``(N, 2)`` for ``(N, 2, 1)``, as cv2), or the buffer it was
        written into. Points that are not finite or lie outside the image (huge
        coordinates included) come back as given with status 0; so do points whose initial guess is
        not finite. A point not found whose own match scored under 0.75 (the tracker's
        ``trust_threshold``) is placed by the median motion of its 8 nearest found points where those
        agree within 4 px, refined by Lucas-Kanade where that agrees (the tracker's ``fallback``): a
        best guess, still with status 0. (A region's match with frame t resized, and a point the
        ``weak_check`` withdrew, stay where they went.) Last, a point moves to where OpenCV's DIS dense
        flow takes it where the model's learned selector puts the probability that DIS is the nearer
        over 0.7 (a logistic regression on the patch correlations there and at the tracker's result,
        the matcher's logit, DIS's consistency both ways, both answers' distances from the median
        motion of the point's 8 nearest found points, status and score; fitted on generated pairs), or
        to DIS's position at its finest scale 0 where a second such selector puts that one's
        probability over 0.7 and over the first's, unless either patch holds a pixel of 250 or more
        (the tracker's ``dis_check``, ``dis_select``, ``dis_fine``, ``dis_saturation``); its status
        and err stay.
    status : ndarray
        ``(N, 1)`` uint8: 1 where the point was found (inside the image, its peak inside the search
        window, its tracking score at least 0.5 (the tracker's ``score_threshold``), its patch textured
        as cv2's ``minEigThreshold`` rule asks, and tracked back from its new position it returns within
        1 px: the tracker's ``fb_check``; scoring under 0.75, it must also have moved within 4 px of its
        trusted neighbours: ``weak_check``), else 0. A point scoring under 0.75 is searched again with
        frame t resized; where that match is turned down, the point has status 0 whatever its score.
    err : ndarray
        ``(N, 1)`` float32: ``1 - score`` in [0, 1] (0 for points that were not tracked at all); with
        ``OPTFLOW_LK_GET_MIN_EIGENVALS``, cv2's minimum-eigenvalue measure (see ``flags``).
    Empty ``prevPts`` returns ``(None, None, None)``, as cv2. Where any argument is a ``cv2.UMat``, the
    results are ``cv2.UMat`` too, as cv2's (a UMat buffer is read, not written).

    Raises
    ------
    InputError
        For a bad argument (a ``TypeError`` and ``ValueError``), naming it, saying what was expected
        and what came. The images and parameters are checked even when ``prevPts`` is empty.
    """
    if any(isinstance(a, cv2.UMat) for a in (prevImg, nextImg, prevPts, nextPts, status, err)):
        # as cv2: UMat arguments give UMat results (the network runs on the arrays they hold; a UMat
        # buffer is not written, its result comes back as a new UMat)
        # (nor a numpy buffer: cv2 does not write one beside UMat images, and neither does this; but what its
        # binding cannot wrap, read-only, int64, strides, it refuses there too, and so does this)
        for name, a in (("nextPts", nextPts), ("status", status), ("err", err)):
            if isinstance(a, np.ndarray):
                _buffer_mat(name, a)
        buffers = [_from_umat(a) if isinstance(a, cv2.UMat) else None if isinstance(a, np.ndarray) else a
                   for a in (nextPts, status, err)]  # (anything else is checked, and refused, as without UMat)
        if _is_int(flags) and flags & cv2.OPTFLOW_USE_INITIAL_FLOW:  # the guesses, read whatever holds them
            buffers[0] = nextPts.copy() if isinstance(nextPts, np.ndarray) else _from_umat(nextPts)
        out = calcOpticalFlowDeep(_from_umat(prevImg), _from_umat(nextImg), _from_umat(prevPts), *buffers,
                                  winSize, maxLevel, criteria, flags, minEigThreshold, model=model, device=device)
        return tuple(None if o is None else cv2.UMat(o) for o in out)
    prev_img, next_img = _image("prevImg", prevImg), _image("nextImg", nextImg)
    if _cv_type(prev_img) != _cv_type(next_img):
        raise InputError(f"nextImg: expected the shape of prevImg {prev_img.shape} (same size and type), "
                         f"got {next_img.shape}")
    pts_in = _points("prevPts", prevPts)
    pts = pts_in.reshape(-1, 2)
    flags = _int("flags", flags, 0, _INT_MAX)
    level = min(_int("maxLevel", maxLevel, 0, _MAX_LEVEL_LIMIT), _LEVELS_CAP)
    win = _win_size(winSize)
    crit = _criteria(criteria)
    min_eig = _min_eig(minEigThreshold)
    mats = {}
    for name, buffer in (("nextPts", nextPts), ("status", status), ("err", err)):
        if buffer is not None and not isinstance(buffer, np.ndarray):  # (cv2 refuses these too)
            raise InputError(f"{name}: expected None or a numpy array (an output buffer), got {_describe(buffer)}")
        # as cv2's binding, before anything runs (empty prevPts too): a buffer it cannot wrap is an error
        mats[name] = None if buffer is None else _buffer_mat(name, buffer)
    initial = bool(flags & cv2.OPTFLOW_USE_INITIAL_FLOW)
    _check_model_device(model, device)
    n = len(pts)
    if n == 0:  # (cv2 neither reads nor needs the guesses then)
        return None, None, None
    guess = None
    if initial:
        if nextPts is None:
            raise InputError("nextPts: expected the initial guesses (flags has OPTFLOW_USE_INITIAL_FLOW), got None")
        guess = _points("nextPts", nextPts).reshape(-1, 2)
        if len(guess) != n:
            raise InputError(f"nextPts: expected {n} points (as prevPts) with OPTFLOW_USE_INITIAL_FLOW, "
                             f"got {len(guess)}")
        if _check_vector(mats["nextPts"]) != n:  # (a row-strided view: cv2 reads and writes it in place)
            raise InputError(f"nextPts: expected the initial guesses in a C-contiguous array (cv2 writes the "
                             f"results over them), got a non-contiguous {_describe(nextPts)}")
    # the buffers cv2 writes in place, decided as its Mat::create does: the result's layout, or the transposed
    # one (a contiguous buffer); then a points buffer must hold the points, status and err be contiguous
    rows, cols, channels = _points_mat(pts_in)
    out_shape = (rows, cols) if channels == 1 else (rows, cols, channels)  # what cv2 returns for new points
    keep_pts = initial or _kept(mats["nextPts"], nextPts, np.float32, (rows, cols), channels)
    if keep_pts and not initial and _check_vector(mats["nextPts"]) != n:
        raise InputError(f"nextPts: expected an output buffer that holds the {n} points, as {out_shape} float32 "
                         f"(cv2 keeps this one, of the transposed layout or with gaps between its rows, then refuses "
                         f"it), got {_describe(nextPts)}")
    keep = {"status": _kept(mats["status"], status, np.uint8, (n, 1), 1),
            "err": _kept(mats["err"], err, np.float32, (n, 1), 1)}
    for name, buffer in (("status", status), ("err", err)):
        if keep[name] and not mats[name][3]:
            raise InputError(f"{name}: expected a C-contiguous output buffer (cv2 asserts it), got a "
                             f"non-contiguous {_describe(buffer)}")
    tracker = get_tracker(model, device)
    prev, nxt = _to_gray(prev_img), _to_gray(next_img)
    colour = prev_img.ndim == 3 and prev_img.shape[2] > 1  # cv2's texture measure sums over the channels
    result = tracker.track(
        prev, nxt, pts, None if guess is None else guess.copy(), level, win, crit, min_eig,
        min_eigenvalues=bool(flags & cv2.OPTFLOW_LK_GET_MIN_EIGENVALS), prev_image=prev_img if colour else None)
    out_pts = result.points.reshape(out_shape)
    out_status = result.found.astype(np.uint8).reshape(n, 1)
    if flags & cv2.OPTFLOW_LK_GET_MIN_EIGENVALS:
        out_err = result.min_eig.reshape(n, 1)
    else:
        out_err = np.where(result.found | (result.score > 0), 1.0 - result.score, 0.0).astype(np.float32)
        out_err = out_err.reshape(n, 1)
    return (_into(nextPts, out_pts, keep_pts), _into(status, out_status, keep["status"]),
            _into(err, out_err, keep["err"]))


def _from_umat(a):
    """A ``cv2.UMat`` argument as the array it holds (anything else as it is)."""
    return a.get() if isinstance(a, cv2.UMat) else a


def _kept(mat, buffer, dtype, size: tuple[int, int], channels: int) -> bool:
    """Whether cv2's ``create(size, type, allowTransposed=true)`` keeps this buffer (its ``_buffer_mat``):
    of the type, and of the size, or of the transposed size where it is contiguous."""
    return mat is not None and buffer.dtype == dtype and mat[2] == channels and (
        mat[:2] == size or (mat[3] and mat[:2] == size[::-1]))


def _into(buffer, value: np.ndarray, keep: bool) -> np.ndarray:
    """Write ``value`` into a caller's output buffer where cv2 would (``keep``) and return the buffer;
    else return ``value``."""
    if keep:
        buffer[...] = value.reshape(buffer.shape)
        return buffer
    return value


def goodFeaturesToTrackDeep(image, maxCorners, qualityLevel, minDistance, corners=None, mask=None,
                            blockSize=3, useHarrisDetector=False, k=0.04, *, gradientSize=3, model="deeppt",
                            device=None):
    """Points that Deep-PT will track well; a drop-in for ``cv2.goodFeaturesToTrack``.

    The detector head is swept over the image (one trackability value per pixel), local maxima are
    kept by 3x3 non-maximum suppression, those below ``qualityLevel`` times the best are dropped,
    then the strongest are taken greedily at least ``minDistance`` apart.

    Parameters
    ----------
    image : ndarray
        ``(H, W)`` grey, ``(H, W, 1)``, ``(H, W, 3)`` BGR or ``(H, W, 4)`` BGRA uint8, at least 1x1 (cv2
        takes one channel only; colour is converted). Not modified.
    maxCorners : int
        At most this many points; ``<= 0`` means no limit.
    qualityLevel : float
        In (0, 1]: relative to the best trackability of the image.
    minDistance : float
        Finite, ``>= 0``: minimum Euclidean distance between returned points, px.
    corners : None or ndarray, ignored
        Kept for cv2's positional order; the result is always a new array.
    mask : ndarray, optional
        ``(H, W)`` or ``(H, W, 1)`` uint8 or bool, the image's size; points only where it is non-zero.
    blockSize, useHarrisDetector, k, gradientSize : checked as cv2 checks them, then ignored
        The learned detector replaces the structure tensor (``gradientSize``, keyword only here, is the
        keyword of cv2's second overload). ``blockSize`` an int >= 1, ``useHarrisDetector`` a bool (or
        an int), ``k`` a float, ``gradientSize`` an int, each or None.
    model, device
        As for :func:`calcOpticalFlowDeep`.

    Returns
    -------
    corners : ndarray or None
        ``(N, 1, 2)`` float32 (x, y), strongest first; ``None`` when nothing is found. For a
        ``cv2.UMat`` image or mask, a ``cv2.UMat`` (an empty one when nothing is found), as cv2.

    Raises
    ------
    InputError
        For a bad argument, naming it, saying what was expected and what came.
    """
    if any(isinstance(a, cv2.UMat) for a in (image, mask, corners)):  # as cv2: a UMat result (empty for none)
        found = goodFeaturesToTrackDeep(_from_umat(image), maxCorners, qualityLevel, minDistance, _from_umat(corners),
                                        _from_umat(mask), blockSize, useHarrisDetector, k, gradientSize=gradientSize,
                                        model=model, device=device)
        return cv2.UMat() if found is None else cv2.UMat(found)
    gray = _gray("image", image)
    max_corners = _int("maxCorners", maxCorners, -_INT_MAX - 1, _INT_MAX)
    quality = _real("qualityLevel", qualityLevel)
    if not (0 < quality <= 1):
        raise InputError(f"qualityLevel: expected a float in (0, 1], got {quality}")
    min_dist = _real("minDistance", minDistance)
    if not (min_dist >= 0) or not np.isfinite(min_dist):
        raise InputError(f"minDistance: expected a finite float >= 0, got {min_dist}")
    if mask is not None:
        mask = _mask(mask, gray.shape)
    # the arguments the learned detector does not use are still checked as cv2 checks them: a typo such as
    # blockSize="3" is an error, not a silent no-op
    if corners is not None and not isinstance(corners, np.ndarray):
        raise InputError(f"corners: expected None or a numpy array (an output buffer), got {_describe(corners)}")
    if blockSize is not None:  # (None, as cv2 takes it: the default)
        _int("blockSize", blockSize, 1, _INT_MAX)
    if useHarrisDetector is not None and not (_is_int(useHarrisDetector)
                                              or isinstance(useHarrisDetector, (bool, np.bool_))):
        raise InputError(f"useHarrisDetector: expected a bool, got {_describe(useHarrisDetector)}")
    if k is not None:
        _real("k", k)
    if gradientSize is not None:
        _int("gradientSize", gradientSize, -_INT_MAX - 1, _INT_MAX)
    _check_model_device(model, device)
    prob = get_tracker(model, device).trackability(gray)
    return _select(prob, max_corners, quality, min_dist, mask)


def _mask(mask, shape: tuple[int, int]) -> np.ndarray:
    """A detection mask: uint8 or bool, ``(H, W)`` or ``(H, W, 1)`` of the image's size; as (H, W)."""
    want = f"uint8 or bool of shape {shape} (the image's size)"
    if not isinstance(mask, np.ndarray):
        raise InputError(f"mask: expected {want}, got {_describe(mask)}")
    mask = np.asarray(mask)
    if mask.dtype not in (np.uint8, np.bool_):
        raise InputError(f"mask: expected {want}, got {_describe(mask)}")
    if mask.ndim == 3 and mask.shape[2] == 1:
        mask = mask[:, :, 0]
    if mask.shape != shape:
        raise InputError(f"mask: expected {want}, got {_describe(mask)}")
    return mask


def _select(prob: np.ndarray, max_corners: int, quality: float, min_dist: float, mask) -> np.ndarray | None:
    """3x3 NMS, quality threshold, mask and greedy minimum distance on an (H, W) response map."""
    import torch
    from kornia.geometry.subpix import nms2d

    resp = torch.from_numpy(prob)[None, None]
    peaks = nms2d(resp, (3, 3), mask_only=True)[0, 0].numpy()
    valid = peaks & (prob > 0)
    if mask is not None:
        valid &= mask > 0
    if not valid.any():
        return None
    best = prob[valid].max()
    valid &= prob >= quality * best
    ys, xs = np.nonzero(valid)
    order = np.argsort(-prob[ys, xs], kind="stable")
    ys, xs = ys[order], xs[order]
    limit = max_corners if max_corners > 0 else len(xs)
    if min_dist <= 1:  # distinct pixels are 1 px apart or more (cv2's rule too; a tiny cell would overflow)
        keep = np.arange(min(limit, len(xs)))
    else:
        keep = _spread(xs, ys, min_dist, limit)
    if len(keep) == 0:
        return None
    return np.stack([xs[keep], ys[keep]], 1).astype(np.float32)[:, None, :]


def _spread(xs: np.ndarray, ys: np.ndarray, min_dist: float, limit: int) -> np.ndarray:
    """Greedy selection (in the given order) of points at least ``min_dist`` apart, via a grid."""
    cell = min_dist
    grid: dict[tuple[int, int], list[int]] = {}
    keep: list[int] = []
    d2 = min_dist * min_dist
    for i in range(len(xs)):
        gx, gy = int(xs[i] // cell), int(ys[i] // cell)
        close = False
        for ox in (-1, 0, 1):
            for oy in (-1, 0, 1):
                for j in grid.get((gx + ox, gy + oy), ()):
                    if (xs[j] - xs[i]) ** 2 + (ys[j] - ys[i]) ** 2 < d2:
                        close = True
                        break
                if close:
                    break
            if close:
                break
        if close:
            continue
        grid.setdefault((gx, gy), []).append(i)
        keep.append(i)
        if len(keep) >= limit:
            break
    return np.asarray(keep, dtype=np.int64)
