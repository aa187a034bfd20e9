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


def _points(name: str, pts) -> np.ndarray:
    """Check a cv2 point array: float32 (N, 2), (N, 1, 2) or (1, N, 2); return it as a plain float32
    array (native byte order) of that shape."""
    if not isinstance(pts, np.ndarray):
        raise InputError(f"{name}: expected a float32 array of shape (N, 2), (N, 1, 2) or (1, N, 2), "
                         f"got {_describe(pts)}")
    pts = np.asarray(pts)
    if pts.dtype.kind != "f" or pts.dtype.itemsize != 4:
        raise InputError(f"{name}: expected dtype float32 (as cv2.calcOpticalFlowPyrLK), got {_describe(pts)}")
    ok = (pts.ndim == 2 and pts.shape[1] == 2) or (pts.ndim == 3 and pts.shape[2] == 2
                                                   and (pts.shape[1] == 1 or pts.shape[0] == 1))
    if not ok:
        raise InputError(f"{name}: expected shape (N, 2), (N, 1, 2) or (1, N, 2), got {_describe(pts)}")
    return pts.astype(np.float32, copy=False)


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
        ``(N, 2)``, ``(N, 1, 2)`` or ``(1, N, 2)`` float32 (either byte order), (x, y) pixels, (0, 0)
        the centre of the top-left pixel. Not modified.
    nextPts : ndarray, optional
        With ``cv2.OPTFLOW_USE_INITIAL_FLOW`` in ``flags``: the initial guesses, the same size as
        ``prevPts`` (required then), in any of the three layouts. As in cv2 it is also the output
        buffer (written and returned) when it is a writable float32 array of prevPts' shape, of either
        ``(N, 1, 2)`` or ``(1, N, 2)`` where prevPts has one of those, or, holding the guesses, of any of
        the three layouts; else a new array of prevPts' shape is returned. Anything but None or an array
        is refused, as cv2 refuses it.
    status, err : ndarray, optional
        Output buffers, uint8 / float32 of shape ``(N,)``, ``(1, N)``, ``(N, 1)`` or ``(N, 1, 1)``:
        written and returned where they are writable and have such a shape and the dtype (as cv2); else
        new ``(N, 1)`` arrays are returned.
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
        float32, the shape of ``prevPts``. Points that are not finite or lie outside the image (huge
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
        # (nor a numpy buffer: cv2 does not write one beside UMat images, and neither does this)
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
    for name, buffer in (("nextPts", nextPts), ("status", status), ("err", err)):
        if buffer is not None and not isinstance(buffer, np.ndarray):  # (cv2 refuses these too)
            raise InputError(f"{name}: expected None or a numpy array (an output buffer), got {_describe(buffer)}")
    initial = bool(flags & cv2.OPTFLOW_USE_INITIAL_FLOW)
    _check_model_device(model, device)
    if len(pts) == 0:  # (cv2 neither reads nor needs the guesses then)
        return None, None, None
    guess = None
    if initial:
        if nextPts is None:
            raise InputError("nextPts: expected the initial guesses (flags has OPTFLOW_USE_INITIAL_FLOW), got None")
        guess = _points("nextPts", nextPts).reshape(-1, 2)
        if len(guess) != len(pts):
            raise InputError(f"nextPts: expected {len(pts)} points (as prevPts) with OPTFLOW_USE_INITIAL_FLOW, "
                             f"got {len(guess)}")
    tracker = get_tracker(model, device)
    prev, nxt = _to_gray(prev_img), _to_gray(next_img)
    colour = prev_img.ndim == 3 and prev_img.shape[2] > 1  # cv2's texture measure sums over the channels
    result = tracker.track(
        prev, nxt, pts, None if guess is None else guess.copy(), level, win, crit, min_eig,
        min_eigenvalues=bool(flags & cv2.OPTFLOW_LK_GET_MIN_EIGENVALS), prev_image=prev_img if colour else None)
    n = len(pts)
    out_pts = result.points.reshape(pts_in.shape)
    out_status = result.found.astype(np.uint8).reshape(n, 1)
    if flags & cv2.OPTFLOW_LK_GET_MIN_EIGENVALS:
        out_err = result.min_eig.reshape(n, 1)
    else:
        out_err = np.where(result.found | (result.score > 0), 1.0 - result.score, 0.0).astype(np.float32)
        out_err = out_err.reshape(n, 1)
    # the buffers cv2 writes in place (and returns): for the points, one of prevPts' shape, or of either
    # (N, 1, 2) / (1, N, 2) where prevPts has one of those, or, holding the guesses, any of the three
    # layouts; for status and err, (N,), (1, N), (N, 1) or (N, 1, 1)
    layouts = {(n, 2), (n, 1, 2), (1, n, 2)}
    if initial:
        pts_shapes = layouts
    elif pts_in.shape in ((n, 1, 2), (1, n, 2)):
        pts_shapes = {(n, 1, 2), (1, n, 2)}
    else:
        pts_shapes = {pts_in.shape}
    vector_shapes = {(n,), (1, n), (n, 1), (n, 1, 1)}
    return (_into(nextPts, out_pts, pts_shapes), _into(status, out_status, vector_shapes),
            _into(err, out_err, vector_shapes))


def _from_umat(a):
    """A ``cv2.UMat`` argument as the array it holds (anything else as it is)."""
    return a.get() if isinstance(a, cv2.UMat) else a


def _into(buffer, value: np.ndarray, shapes) -> np.ndarray:
    """Write ``value`` into a caller's output buffer where cv2 would (a writable array of one of ``shapes``
    and ``value``'s dtype) and return the buffer; else return ``value``."""
    if isinstance(buffer, np.ndarray) and buffer.shape in shapes and buffer.dtype == value.dtype \
            and buffer.flags.writeable:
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
