"""The trackers under comparison, each behind one signature.

Every method is ``method(prev, next, pts) -> (next_pts, status, seconds)``:

- ``prev``, ``next``: ``(H, W)`` gray or ``(H, W, 3)`` BGR uint8 images of the same size;
- ``pts``: ``(N, 1, 2)`` float32 ``(x, y)`` pixels in ``prev``, ``(0, 0)`` the centre of the
  top-left pixel;
- ``next_pts``: ``(N, 2)`` float32 positions in ``next``; ``status``: ``(N,)`` bool, True where the
  method says it tracked the point; ``seconds``: wall time of the tracking call alone
  (``time.perf_counter``; gray conversion is done before the clock starts).

Methods
-------
deep
    ``cvdeeppt.calcOpticalFlowDeep`` with the same ``winSize``/``maxLevel``/``criteria`` as ``klt``.
    Imported lazily: when it cannot be imported, :func:`get_method` raises :class:`MethodUnavailable`.
klt
    ``cv2.calcOpticalFlowPyrLK`` with :data:`LK_PARAMS`.
klt_fb
    ``klt`` plus the backward pass of OpenCV's ``samples/python/lk_track.py``:
    ``d = abs(p0 - p0r).reshape(-1, 2).max(-1)``, ``status = d < 1`` (as lk_track: the forward status
    is not asked); positions are the forward ones. This is the baseline the paper compared against.
deep_fast
    ``deep`` with the lighter packaged model (``model="deeppt_fast"``: a 16-channel tower with
    32-d features, trained by the same program on the same data); ``--weights`` does not change it.
deep_raw, deep_init, deep_own, deep_median, deep_noscale, deep_novote, deep_mixed
    Variants of ``deep`` with one part changed (through :class:`cvdeeppt.DeepTracker`, the same
    weights): ``deep_raw``
    without the final Lucas-Kanade refinement (the score map's quadratic peak fit only);
    ``deep_init`` with a second search window around the initial guess at every level below the top
    (``keep_initial=True``, off by default);
    ``deep_own`` without the fallback (status-0 points stay where their own match went);
    ``deep_median`` with the fallback's median motion only, not its affine fit (``fallback_affine=0``);
    ``deep_noscale`` without the search with resized features (``scales=()``);
    ``deep_novote`` with it but without the regions' votes for a factor (``scale_votes=0``);
    ``deep_mixed`` in ``precision="mixed"`` (the fp32 tower and matching, feature maps kept in fp16:
    what ``deep`` runs on CPUs without native bf16).
    Not run unless asked for with ``--methods``.
    Every Deep-PT method takes the ``DeepTracker`` options given to :func:`set_deep_options`
    (``--option`` on the command line); a variant's own change wins over them.
dis
    ``cv2.DISOpticalFlow`` (preset MEDIUM) dense flow on the gray images, sampled bilinearly at the
    points; status is True for finite points inside the image.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Dict, Optional, Sequence, Tuple

import cv2
import numpy as np

__all__ = ["DEFAULT_METHODS", "LK_PARAMS", "METHOD_NAMES", "PACKAGED_MODELS", "MethodUnavailable", "get_method",
           "options_json", "parse_deep_option", "parse_deep_options", "set_deep_options", "set_deep_weights", "to_gray",
           "track_klt", "track_klt_fb", "track_dis", "track_deep", "track_deep_fast"]

#: KLT parameters. OpenCV's ``lk_track.py`` uses ``winSize=(15, 15), maxLevel=2``; the project's
#: measured reference numbers (KLT 69.5 / 73.3 / 74.5 % at 1 / 2 / 3 px on the shared KITTI pair,
#: DESIGN.md) used 21x21 windows and 3 levels, which are also ``calcOpticalFlowDeep``'s defaults,
#: so every method gets these. The criteria are lk_track's. ``--criteria``, ``--win-size`` and
#: ``--max-level`` set others for a run.
LK_PARAMS = dict(
    winSize=(21, 21),
    maxLevel=3,
    criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03),
)

#: Method names in the order they are run and reported.
METHOD_NAMES = ("deep", "deep_fast", "deep_raw", "deep_init", "deep_own", "deep_median", "deep_noscale", "deep_novote",
                "deep_mixed", "klt", "klt_fb", "dis")
#: What runs when ``--methods`` is not given.
DEFAULT_METHODS = ("deep", "deep_fast", "klt", "klt_fb", "dis")

Result = Tuple[np.ndarray, np.ndarray, float]


class MethodUnavailable(RuntimeError):
    """A method that cannot run here (e.g. ``cvdeeppt`` does not import); the message says why."""


def to_gray(img: np.ndarray) -> np.ndarray:
    """``(H, W, 3)`` BGR or ``(H, W)`` uint8 -> ``(H, W)`` uint8 gray (gray input is returned as is)."""
    if img.ndim == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img


def _check_pts(pts: np.ndarray) -> np.ndarray:
    pts = np.ascontiguousarray(pts, np.float32)
    if pts.ndim != 3 or pts.shape[1:] != (1, 2):
        raise ValueError(f"pts: expected (N, 1, 2) float32, got {pts.shape}")
    return pts


def _inside(p: np.ndarray, shape) -> np.ndarray:
    h, w = shape[:2]
    ok = np.isfinite(p).all(-1)
    with np.errstate(invalid="ignore"):
        ok &= (p[:, 0] >= 0) & (p[:, 0] <= w - 1) & (p[:, 1] >= 0) & (p[:, 1] <= h - 1)
    return ok


def track_klt(prev: np.ndarray, next: np.ndarray, pts: np.ndarray) -> Result:
    """Pyramidal Lucas-Kanade (``cv2.calcOpticalFlowPyrLK``, :data:`LK_PARAMS`). See the module docstring."""
    pts = _check_pts(pts)
    g0, g1 = to_gray(prev), to_gray(next)
    t0 = time.perf_counter()
    p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, pts, None, **LK_PARAMS)
    dt = time.perf_counter() - t0
    return p1.reshape(-1, 2), st.reshape(-1).astype(bool), dt


def track_klt_fb(prev: np.ndarray, next: np.ndarray, pts: np.ndarray) -> Result:
    """KLT with lk_track's forward-backward check ``d < 1`` px. See the module docstring."""
    pts = _check_pts(pts)
    g0, g1 = to_gray(prev), to_gray(next)
    t0 = time.perf_counter()
    p1, st, _ = cv2.calcOpticalFlowPyrLK(g0, g1, pts, None, **LK_PARAMS)
    p0r, st_r, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, **LK_PARAMS)
    d = abs(pts - p0r).reshape(-1, 2).max(-1)
    dt = time.perf_counter() - t0
    status = d < 1  # lk_track's `good = d < 1`: the forward status is not asked (a NaN d fails it)
    return p1.reshape(-1, 2), status, dt



#: DIS gets images of at least this many px a side: smaller ones are padded (reflected) at the bottom and
#: right (OpenCV 5.1's DIS rejects images under about 9 px and crashes on some under 16 px high)
DIS_MIN_SIDE = 32
_REMAP_ROWS = 1 << 14  # points per cv2.remap call (its maps must stay under SHRT_MAX rows)


def track_dis(prev: np.ndarray, next: np.ndarray, pts: np.ndarray) -> Result:
    """DIS dense flow (preset MEDIUM) sampled bilinearly at the points. See the module docstring."""
    pts = _check_pts(pts)
    g0, g1 = to_gray(prev), to_gray(next)
    t0 = time.perf_counter()
    # a fresh object per call: on an image too small for its scales, cv2's DIS lowers its own finest scale
    # for good, so a kept one would track every later pair otherwise
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    pad_y, pad_x = max(0, DIS_MIN_SIDE - g0.shape[0]), max(0, DIS_MIN_SIDE - g0.shape[1])
    if pad_y or pad_x:
        g0, g1 = (cv2.copyMakeBorder(g, 0, pad_y, 0, pad_x, cv2.BORDER_REFLECT_101) for g in (g0, g1))
    flow = dis.calc(g0, g1, None)
    p = pts.reshape(-1, 2)
    uv = np.concatenate([np.zeros((0, 2), np.float32)] + [
        cv2.remap(flow, q[:, :1], q[:, 1:], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).reshape(-1, 2)
        for q in np.array_split(p, max(1, -(-len(p) // _REMAP_ROWS))) if len(q)])
    dt = time.perf_counter() - t0
    return (p + uv).astype(np.float32), _inside(p, prev.shape[:2]), dt


def _import_deep():
    try:
        import cvdeeppt
        fn = cvdeeppt.calcOpticalFlowDeep
    except Exception as e:  # any failure to import means the method is not available
        raise MethodUnavailable(f"cvdeeppt.calcOpticalFlowDeep cannot be imported "
                                f"({type(e).__name__}: {e})") from None
    return fn


def track_deep(prev: np.ndarray, next: np.ndarray, pts: np.ndarray) -> Result:
    """Deep-PT through ``cvdeeppt.calcOpticalFlowDeep`` (cv2's contract) with :data:`LK_PARAMS`.

    cvdeeppt caches the features of ``next`` by image content, so a call whose ``prev`` was the
    previous call's ``next`` reuses them, as it would in a tracking loop; each benchmark pair is
    timed on its first call. With options set (:func:`set_deep_options`) it runs through a
    ``cvdeeppt.DeepTracker`` built with them (the same computation). Raises :class:`MethodUnavailable`
    when cvdeeppt does not import.
    """
    return _call_deep(prev, next, pts, _DEEP_MODEL["model"], "deep")


#: methods that always run packaged weights (``--weights`` does not change them): method -> model name
PACKAGED_MODELS = {"deep_fast": "deeppt_fast"}


def track_deep_fast(prev: np.ndarray, next: np.ndarray, pts: np.ndarray) -> Result:
    """:func:`track_deep` with the packaged lighter model ``"deeppt_fast"``."""
    return _call_deep(prev, next, pts, PACKAGED_MODELS["deep_fast"], "deep_fast")


def _call_deep(prev: np.ndarray, next: np.ndarray, pts: np.ndarray, model, name: str) -> Result:
    fn = _import_deep()
    if _DEEP_OPTIONS or (name == "deep" and _DEEP_MODEL["selectors"] is not None):
        # options (and a weights file's selectors) reach the tracker through DeepTracker, which
        # calcOpticalFlowDeep runs with defaults
        return _track_with(name, model, {}, prev, next, pts)
    pts = _check_pts(pts)
    g0, g1 = to_gray(prev), to_gray(next)
    t0 = time.perf_counter()
    p1, st, _ = fn(g0, g1, pts, None, **LK_PARAMS, model=model)
    dt = time.perf_counter() - t0
    if p1 is None:  # cv2's answer for empty input
        return np.zeros((0, 2), np.float32), np.zeros(0, bool), dt
    return np.asarray(p1, np.float32).reshape(-1, 2), np.asarray(st).reshape(-1).astype(bool), dt


_ABLATIONS = {"deep_raw": dict(refine=False), "deep_init": dict(keep_initial=True), "deep_own": dict(fallback=False),
              "deep_median": dict(fallback_affine=0.0), "deep_noscale": dict(scales=()),
              "deep_novote": dict(scale_votes=0), "deep_mixed": dict(precision="mixed")}
# the DeepTracker of each method run through one (the variants; deep and deep_fast while options are set)
_ABLATION_TRACKERS: Dict[str, object] = {}
# the weights of deep and its variants: the packaged ones, or a file given to set_deep_weights
_DEEP_MODEL: Dict[str, object] = {"model": "deeppt", "path": None, "sha256": None, "selectors": None}
# DeepTracker options (cvdeeppt.DEFAULTS overrides) of every Deep-PT method, see set_deep_options
_DEEP_OPTIONS: Dict[str, object] = {}


def set_deep_weights(path: Optional[str], selectors: Sequence[str] = ()) -> Dict[str, object]:
    """Use the weights file ``path`` (written by ``python -m cvdeeppt.train``) for ``deep`` and its
    variants, with the learned DIS selector files ``selectors`` (first, and optionally fine: see
    ``python -m cvdeeppt.train.selector --weights``; none: the DIS rules); ``None``: the packaged weights
    (and their own selectors). Returns ``{"path", "sha256", "selectors"}`` of what is used (``selectors``:
    ``[{"path", "sha256"}]`` per file; None where none is given: packaged weights, or a copy of them, use
    their own, other weights the DIS rules).

    Raises ``cvdeeppt.WeightsError`` for a file that is not a Deep-PT weights file or a selector fitted
    for other weights, ``ValueError`` for selectors without weights, and :class:`MethodUnavailable`
    when cvdeeppt does not import.
    """
    _import_deep()
    import hashlib

    from cvdeeppt.tracker import _own_selectors, _packaged_name
    from cvdeeppt.weights import WEIGHTS, load_pretrained

    selectors = [str(s) for s in selectors]
    if path is None:
        if selectors:
            raise ValueError("selector files are for weights of your own: give them with a weights file")
        _DEEP_MODEL.update(model="deeppt", path=None, sha256=WEIGHTS["deeppt"][1], selectors=None)
    else:
        digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        # checked against the digest just taken, so the file loaded is the file recorded
        model = load_pretrained(path=path, sha256=digest)
        # read and checked against these weights here, so a wrong file stops the run before it starts
        checked = _own_selectors(tuple(selectors), model, _packaged_name(model)) if selectors else None
        _DEEP_MODEL.update(model=model, path=str(path), sha256=digest, selectors=checked)
    _ABLATION_TRACKERS.clear()
    return {"path": _DEEP_MODEL["path"], "sha256": _DEEP_MODEL["sha256"],
            "selectors": [{"path": f, "sha256": hashlib.sha256(Path(f).read_bytes()).hexdigest()} for f in selectors]
            if selectors else None}


def set_deep_options(options: Optional[Dict[str, object]]) -> Dict[str, object]:
    """Run every Deep-PT method (``deep``, ``deep_fast`` and the variants) with these
    ``cvdeeppt.DEFAULTS`` overrides (a variant's own change wins over them); ``None`` or ``{}``: the
    defaults. Returns a copy of what is used.

    Raises ``cvdeeppt.InputError`` for an unknown option or a value the tracker refuses (its own
    check, which names the option), and :class:`MethodUnavailable` when cvdeeppt does not import.
    """
    _import_deep()
    from cvdeeppt.tracker import _check_options

    options = dict(options or {})
    _check_options(options)
    _DEEP_OPTIONS.clear()
    _DEEP_OPTIONS.update(options)
    _ABLATION_TRACKERS.clear()
    return dict(_DEEP_OPTIONS)


def parse_deep_option(text: str) -> tuple:
    """``KEY=VALUE`` (``--option``) -> ``(key, value)``, the value read as the kind of ``cvdeeppt.DEFAULTS[key]``
    (its range is the tracker's to check, see :func:`set_deep_options`); a ``ValueError`` says what is wrong,
    an ``ImportError`` that cvdeeppt does not import."""
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key:
        raise ValueError("expected KEY=VALUE")
    from cvdeeppt import DEFAULTS

    if key not in DEFAULTS:
        raise ValueError(f"unknown option {key!r}; known: {', '.join(sorted(DEFAULTS))}")
    default = DEFAULTS[key]
    if isinstance(default, bool):
        word = raw.lower()
        if word in ("true", "1", "yes", "on", "false", "0", "no", "off"):
            return key, word in ("true", "1", "yes", "on")
        raise ValueError(f"expected true or false, got {raw!r}")
    kinds = ((tuple, "comma-separated factors (nothing for none)", lambda v: tuple(float(f) for f in v.split(",")
                                                                                    if f.strip())),
             (str, "", str), (int, "an integer", int), (float, "a number", float))
    for kind, expected, read in kinds:
        if isinstance(default, kind):
            try:
                return key, read(raw)
            except ValueError:
                raise ValueError(f"expected {expected}, got {raw!r}") from None
    raise ValueError(f"option {key!r} cannot be set from the command line")


def parse_deep_options(texts: Sequence[str]) -> Dict[str, object]:
    """The ``--option`` texts of a command line -> ``{key: value}`` (a later one wins, as on a command line).

    Raises ``ValueError`` whose message starts with ``--option TEXT:`` and says what is wrong, also
    when cvdeeppt does not import (the options' kinds are read from ``cvdeeppt.DEFAULTS``).
    """
    options = {}
    for text in texts:
        try:
            key, value = parse_deep_option(text)
        except ImportError as e:
            raise ValueError(f"--option {text}: needs cvdeeppt, which does not import ({e})") from None
        except ValueError as e:
            raise ValueError(f"--option {text}: {e}") from None
        options[key] = value
    return options


def options_json(options: Dict[str, object]) -> Dict[str, object]:
    """``options`` as JSON holds them (``scales``' tuple as a list), for ``run.json`` and ``speed.json``."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in options.items()}


def _track_with(name: str, model, changes: Dict[str, object], prev: np.ndarray, next: np.ndarray,
                pts: np.ndarray) -> Result:
    """Method ``name`` through its ``DeepTracker`` (``model``, the options, then ``changes``), built once."""
    _import_deep()
    import cvdeeppt

    if name not in _ABLATION_TRACKERS:
        own = _DEEP_MODEL["selectors"] if model is _DEEP_MODEL["model"] else None  # deep and its variants
        _ABLATION_TRACKERS[name] = cvdeeppt.DeepTracker(model, selectors=own, **{**_DEEP_OPTIONS, **changes})
    tracker = _ABLATION_TRACKERS[name]
    pts = _check_pts(pts)
    g0, g1 = to_gray(prev), to_gray(next)
    t0 = time.perf_counter()
    r = tracker.track(g0, g1, pts.reshape(-1, 2), None, LK_PARAMS["maxLevel"], LK_PARAMS["winSize"],
                      LK_PARAMS["criteria"])
    return r.points, r.found, time.perf_counter() - t0


def _track_ablation(name: str) -> Callable[..., Result]:
    def track(prev: np.ndarray, next: np.ndarray, pts: np.ndarray) -> Result:
        return _track_with(name, _DEEP_MODEL["model"], _ABLATIONS[name], prev, next, pts)

    track.__doc__ = f"``{name}``: a variant of ``deep``, see the module docstring."
    return track


_METHODS: Dict[str, Callable[..., Result]] = {
    "deep": track_deep, "deep_fast": track_deep_fast, **{name: _track_ablation(name) for name in _ABLATIONS},
    "klt": track_klt, "klt_fb": track_klt_fb, "dis": track_dis}


def get_method(name: str, warmup: bool = True) -> Callable[..., Result]:
    """Return the tracking function called ``name`` (one of :data:`METHOD_NAMES`).

    Parameters
    ----------
    name : str
    warmup : bool
        Run it once on a small seeded random pair so that one-off costs (model loading, OpenCV's
        first-call set-up) do not land in the first measured call. The warm-up images share no
        content with any dataset, so no feature cache is primed.

    Raises
    ------
    KeyError
        For an unknown name.
    MethodUnavailable
        When the method cannot run here; the message says why.
    """
    if name not in _METHODS:
        raise KeyError(f"unknown method {name!r}; choose from {', '.join(METHOD_NAMES)}")
    fn = _METHODS[name]
    if name.startswith("deep"):
        _import_deep()
    if warmup:
        rng = np.random.default_rng(12345)
        a = cv2.GaussianBlur(rng.integers(0, 256, (96, 128), dtype=np.uint8), (5, 5), 1.5)
        b = np.roll(a, (1, 2), (0, 1))
        pts = rng.uniform(20, 76, (16, 1, 2)).astype(np.float32)
        try:
            fn(a, b, pts)
        except MethodUnavailable:
            raise
        except Exception as e:
            raise MethodUnavailable(f"{name}: warm-up call failed ({type(e).__name__}: {e})") from None
    return fn
