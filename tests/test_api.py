"""The cv2 contract: layouts, dtypes, empty input, flags, errors, buffers, detector parity."""
import warnings

import cv2
import numpy as np
import pytest

import cvdeeppt
from cvdeeppt import InputError, calcOpticalFlowDeep, goodFeaturesToTrackDeep
from tests.conftest import textured_image

LK = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03))
INIT, EIG = cv2.OPTFLOW_USE_INITIAL_FLOW, cv2.OPTFLOW_LK_GET_MIN_EIGENVALS


@pytest.fixture(scope="module")
def pair():
    img = textured_image(120, 160, seed=1)
    nxt = cv2.warpAffine(img, np.float32([[1, 0, 2.5], [0, 1, -1.5]]), (160, 120), borderMode=cv2.BORDER_REFLECT)
    return img, nxt


@pytest.mark.parametrize("shape", [(7, 2), (7, 1, 2), (1, 7, 2)])
def test_layouts_match_cv2(pair, shape):
    prev, nxt = pair
    pts = np.random.default_rng(0).uniform(30, 90, shape).astype(np.float32)
    ref = cv2.calcOpticalFlowPyrLK(prev, nxt, pts, None, **LK)
    out = calcOpticalFlowDeep(prev, nxt, pts, None, **LK)
    for r, o in zip(ref, out):
        assert o.shape == r.shape and o.dtype == r.dtype


def test_positional_order_and_bgr(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50]])
    a = calcOpticalFlowDeep(prev, nxt, pts, None, None, None, (21, 21), 3)
    b = calcOpticalFlowDeep(cv2.cvtColor(prev, cv2.COLOR_GRAY2BGR), cv2.cvtColor(nxt, cv2.COLOR_GRAY2BGR), pts)
    np.testing.assert_allclose(a[0], b[0], atol=1e-4)


def test_empty_input_returns_what_cv2_returns(pair):
    prev, nxt = pair
    empty = np.zeros((0, 1, 2), np.float32)
    assert cv2.calcOpticalFlowPyrLK(prev, nxt, empty, None) == (None, None, None)
    assert calcOpticalFlowDeep(prev, nxt, empty, None) == (None, None, None)


def test_status_and_err_ranges(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [np.nan, 3], [1e9, 4], [-40, 10], [159.4, 119.4]])
    before = pts.copy()
    nxt_pts, status, err = calcOpticalFlowDeep(prev, nxt, pts, None)
    np.testing.assert_array_equal(pts, before)  # input untouched
    assert status[2:5].ravel().tolist() == [0, 0, 0]
    np.testing.assert_array_equal(nxt_pts[2:5], pts[2:5])  # bad points come back as given
    assert ((err >= 0) & (err <= 1)).all()
    inside = (nxt_pts[:, 0] >= 0) & (nxt_pts[:, 0] <= 159) & (nxt_pts[:, 1] >= 0) & (nxt_pts[:, 1] <= 119)
    assert not (status.ravel().astype(bool) & ~inside).any()


def test_use_initial_flow(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50]])
    with pytest.raises(InputError, match="nextPts"):
        calcOpticalFlowDeep(prev, nxt, pts, None, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    with pytest.raises(InputError, match="nextPts: expected 2 points"):
        calcOpticalFlowDeep(prev, nxt, pts, pts[:1].copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    guess = pts + np.float32([2.5, -1.5])
    out, st, _ = calcOpticalFlowDeep(prev, nxt, pts, guess.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    np.testing.assert_allclose(out, guess, atol=0.5)


def test_output_buffers_are_written_like_cv2(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50]]).reshape(-1, 1, 2)
    buf_pts, buf_st, buf_err = np.zeros_like(pts), np.zeros((2, 1), np.uint8), np.zeros((2, 1), np.float32)
    out = calcOpticalFlowDeep(prev, nxt, pts, buf_pts, buf_st, buf_err)
    assert out[0] is buf_pts and out[1] is buf_st and out[2] is buf_err


LAYOUTS = [(3, 2), (3, 1, 2), (1, 3, 2), (3, 2, 1)]


def _outcome(flow, prev, nxt, pts, buffers, flags=0):
    """What a call gives: "raises", or per output its shape, dtype and whether it is the buffer passed."""
    try:
        out = flow(prev, nxt, pts, *buffers, flags=flags)
    except (cv2.error, InputError):
        return "raises"
    if all(o is None for o in out):
        return []
    return [(o.shape, o.dtype, o is b) for o, b in zip(out, buffers + (None,) * (3 - len(buffers)))]


@pytest.mark.parametrize("initial", [False, True])
@pytest.mark.parametrize("buffer_shape", LAYOUTS + [(6,), (2, 3), (2, 3, 1), (1, 3, 1, 2)])
@pytest.mark.parametrize("pts_shape", LAYOUTS)
def test_a_points_buffer_is_written_where_cv2_writes_it(pair, pts_shape, buffer_shape, initial):
    # (only a buffer of prevPts' exact shape was written; a guess laid out otherwise came back unrefined;
    # (N, 2, 1) points and buffers were refused, and cv2 writes those: an N x 2 Mat, or keeps a transposed
    # (2, N) one and then refuses it)
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]])
    flags = INIT if initial else 0
    results = []
    for flow in (cv2.calcOpticalFlowPyrLK, calcOpticalFlowDeep):
        buf = (pts + np.float32([2.5, -1.5])).reshape(buffer_shape)
        results.append(_outcome(flow, prev, nxt, pts.reshape(pts_shape), (buf,), flags))
        if results[-1] != "raises" and results[-1][0][2]:
            np.testing.assert_allclose(buf.reshape(-1, 2), pts + np.float32([2.5, -1.5]), atol=0.5)
    assert results[1] == results[0]


@pytest.mark.parametrize("name", ["nextPts", "status", "err"])
@pytest.mark.parametrize("channels", [0, 1, 2, 128, 129, 512, 513])
def test_buffers_of_no_or_too_many_channels_are_refused_where_cv2_refuses_them(pair, name, channels):
    # (a 3-D buffer's last axis of 0, or over OpenCV 5's 128 channels, was left alone: cv2 refuses it)
    prev, nxt = pair
    pts = np.float32([[60, 60]]).reshape(1, 1, 2)
    buffers = {"nextPts": None, "status": None, "err": None}
    buffers[name] = np.zeros((1, 1, channels), np.uint8 if name == "status" else np.float32)
    results = [_outcome(flow, prev, nxt, pts, tuple(buffers.values())) for flow in
               (cv2.calcOpticalFlowPyrLK, calcOpticalFlowDeep)]
    assert results[1] == results[0]


@pytest.mark.parametrize("initial", [False, True])
@pytest.mark.parametrize("buffer_shape", [None, (1, 2), (1, 1, 2), (1, 2, 1), (2, 1), (1, 1, 1, 2)])
@pytest.mark.parametrize("pts_shape", [(1, 2), (1, 1, 2), (1, 2, 1)])
def test_a_single_points_buffer_is_written_where_cv2_writes_it(pair, pts_shape, buffer_shape, initial):
    if buffer_shape is None and initial:
        pytest.skip("no guesses: an error, tested elsewhere")
    prev, nxt = pair
    pt = np.float32([[60, 60]])
    results = []
    for flow in (cv2.calcOpticalFlowPyrLK, calcOpticalFlowDeep):
        buf = None if buffer_shape is None else (pt + np.float32([2.5, -1.5])).reshape(buffer_shape)
        results.append(_outcome(flow, prev, nxt, pt.reshape(pts_shape), (buf,), INIT if initial else 0))
    assert results[1] == results[0]


@pytest.mark.parametrize("n", [1, 3])
def test_points_of_shape_n_2_1_are_taken_as_cv2_takes_them(pair, n):
    # (an (N, 2, 1) prevPts or guess was an InputError; cv2 reads it as an N x 2 Mat, returns (N, 2) points
    # for it, and writes an (N, 2, 1) guess in place)
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]])[:n]
    guess = pts + np.float32([2.5, -1.5])
    for p, g, flags in ((pts.reshape(n, 2, 1), None, 0), (pts.reshape(n, 2, 1), guess.reshape(n, 2, 1), INIT),
                        (pts, guess.reshape(n, 2, 1), INIT), (pts.reshape(n, 1, 2), guess.reshape(n, 2, 1), INIT)):
        outs = []
        for flow in (cv2.calcOpticalFlowPyrLK, calcOpticalFlowDeep):
            buf = None if g is None else g.copy()
            out = flow(prev, nxt, p, buf, flags=flags)
            outs.append([(o.shape, o.dtype, o is buf) for o in out])
            np.testing.assert_allclose(out[0].reshape(-1, 2), guess, atol=0.5)
        assert outs[1] == outs[0]
        assert outs[0][0][0] == ((n, 2) if g is None else (n, 2, 1))


def test_a_bare_pair_is_not_a_point_as_in_opencv_4(pair):
    # (kept on purpose: OpenCV 5 reads a (2,) array as one point, 4.14 refuses it; cvdeeppt refuses it under
    # both, as prevPts, as a guess and as a points buffer, so that it behaves alike under both)
    prev, nxt = pair
    pt = np.float32([[60, 60]])
    for p, buf, flags in ((pt.reshape(2), None, 0), (pt, pt.reshape(2).copy(), INIT), (pt, pt.reshape(2).copy(), 0)):
        cv2_takes = _outcome(cv2.calcOpticalFlowPyrLK, prev, nxt, p, (buf,), flags) != "raises"
        assert cv2_takes == (int(cv2.__version__.split(".")[0]) >= 5)
        with pytest.raises(InputError, match="^(prevPts|nextPts): expected"):
            calcOpticalFlowDeep(prev, nxt, p, None if buf is None else buf.copy(), flags=flags)


@pytest.mark.parametrize("shape", [(3,), (1, 3), (3, 1), (3, 1, 1), (1, 3, 1), (1, 1, 3), (3, 1, 1, 1), (4,)])
@pytest.mark.parametrize("dtype", [np.uint8, np.int32, np.float32, np.float64, np.float16, np.int8])
def test_status_and_err_buffers_are_written_where_cv2_writes_them(pair, shape, dtype):
    # (only (N, 1) ones were written: an (N,) status buffer stayed as it was; then (1, N, 1) ones were not)
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]])
    got = []
    for flow in (cv2.calcOpticalFlowPyrLK, calcOpticalFlowDeep):
        st, er = np.full(shape, 7, dtype), np.full(shape, 7, dtype)
        _, s, e = flow(prev, nxt, pts, None, st, er)
        got.append((s is st, s.shape, s.dtype, e is er, e.shape, e.dtype))
        if s is st:
            assert set(st.ravel().tolist()) <= {0, 1}
    assert got[1] == got[0]


def _read_only(a):
    a = a.copy()
    a.setflags(write=False)
    return a


def _rows_apart(a):  # the same shape, its rows 2 apart: a layout cv2 wraps, then finds non-contiguous
    big = np.zeros((2 * a.shape[0],) + a.shape[1:], a.dtype)
    big[::2] = a
    return big[::2]


def _last_axis_strided(a):  # the last axis 2 apart: a layout cv2's binding cannot wrap for an output
    big = np.zeros(a.shape[:-1] + (2 * a.shape[-1],), a.dtype)
    big[..., ::2] = a
    return big[..., ::2]


BAD_BUFFERS = {"read-only": _read_only, "rows apart": _rows_apart, "last axis strided": _last_axis_strided,
               "int64": lambda a: a.astype(np.int64)}


@pytest.mark.parametrize("initial", [False, True])
@pytest.mark.parametrize("kind", sorted(BAD_BUFFERS))
@pytest.mark.parametrize("name", ["nextPts", "status", "err"])
def test_buffers_cv2_cannot_write_are_refused_as_cv2_refuses_them(pair, name, kind, initial):
    # (a non-contiguous buffer was written and a read-only or int64 one replaced by a new array, where cv2
    # raises cv2.error: "marked as output argument, but provided NumPy array marked as readonly", "Layout of
    # the output array ... is incompatible with cv::Mat", or its isContinuous / checkVector assertions)
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]]).reshape(-1, 1, 2)
    good = {"nextPts": pts + np.float32([2.5, -1.5]), "status": np.full((3, 1), 7, np.uint8),
            "err": np.full((3, 1), 7, np.float32)}
    flags = INIT if initial else 0
    for flow, error in ((cv2.calcOpticalFlowPyrLK, cv2.error), (calcOpticalFlowDeep, InputError)):
        buffers = dict(good, **{name: BAD_BUFFERS[kind](good[name])})
        before = buffers[name].copy()
        if name != "nextPts" and not initial:
            buffers["nextPts"] = None
        with pytest.raises(error, match=None if error is cv2.error else f"^{name}: expected"):
            flow(prev, nxt, pts, buffers["nextPts"], buffers["status"], buffers["err"], flags=flags)
        np.testing.assert_array_equal(buffers[name], before)  # not written
    # with no points: the binding's refusals (read-only, int64, strides) come before anything runs, as cv2's
    empty = [_outcome(flow, prev, nxt, pts[:0], tuple(b if k == name else None for k, b in buffers.items()))
             for flow in (cv2.calcOpticalFlowPyrLK, calcOpticalFlowDeep)]
    assert empty[1] == empty[0]


def test_buffers_of_another_byte_order_are_refused(pair):
    # (OpenCV 5 refuses them ("Layout of the output array"); 4.14 writes native bytes into them, values that
    # read back wrong; cvdeeppt refuses them under both)
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]])
    for name, kwargs in (("nextPts", dict(nextPts=pts.astype(">f4"))), ("err", dict(err=np.zeros((3, 1), ">f4")))):
        for flags in (0, INIT) if name == "nextPts" else (0,):
            if int(cv2.__version__.split(".")[0]) >= 5:
                with pytest.raises(cv2.error):
                    cv2.calcOpticalFlowPyrLK(prev, nxt, pts, flags=flags, **kwargs)
            with pytest.raises(InputError, match=f"^{name}: expected .*native byte order"):
                calcOpticalFlowDeep(prev, nxt, pts, flags=flags, **kwargs)


def test_buffers_cv2_wraps_but_does_not_keep_are_left_alone(pair):
    # a contiguous buffer of another size or dtype, or a strided one of a layout cv2 replaces: a new array,
    # the buffer untouched, as cv2
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]]).reshape(-1, 1, 2)
    for buffers in ((np.zeros((3, 4), np.float32)[:, :2],), (None, np.zeros((6, 1), np.float64)[::2]),
                    (np.zeros((5, 1, 2), np.float32),), (None, None, np.zeros((1, 1, 3), np.float32))):
        results = []
        for flow in (cv2.calcOpticalFlowPyrLK, calcOpticalFlowDeep):
            copies = tuple(None if b is None else b.copy() for b in buffers)
            results.append(_outcome(flow, prev, nxt, pts, buffers))
            for b, c in zip(buffers, copies):
                assert b is None or np.array_equal(b, c)
        assert results[1] == results[0]


def test_output_arguments_that_are_not_arrays_are_refused_as_cv2_refuses_them(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50]])
    for name, kwargs in (("nextPts", dict(nextPts="abc")), ("status", dict(status=[0, 0])),
                         ("err", dict(err="x"))):
        with pytest.raises(cv2.error):
            cv2.calcOpticalFlowPyrLK(prev, nxt, pts, **kwargs)
        with pytest.raises(InputError, match=f"{name}: expected None or a numpy array"):
            calcOpticalFlowDeep(prev, nxt, pts, **kwargs)


def test_empty_points_with_initial_flow_and_no_guesses_return_nones_as_cv2(pair):
    # (an InputError asked for the guesses that cv2 never reads then: a loop whose tracks had all died raised)
    prev, nxt = pair
    empty = np.zeros((0, 1, 2), np.float32)
    flags = cv2.OPTFLOW_USE_INITIAL_FLOW
    assert cv2.calcOpticalFlowPyrLK(prev, nxt, empty, None, flags=flags) == (None, None, None)
    assert calcOpticalFlowDeep(prev, nxt, empty, None, flags=flags) == (None, None, None)


def test_a_min_eig_threshold_past_float32_warns_of_nothing(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # (an overflow in a float32 cast was a RuntimeWarning from the tracker)
        for threshold in (1e308, -1e308):
            st = calcOpticalFlowDeep(prev, nxt, pts, None, minEigThreshold=threshold)[1]
            ref = cv2.calcOpticalFlowPyrLK(prev, nxt, pts, None, minEigThreshold=threshold)[1]
            assert (st == 0).all() if threshold > 0 else True
            assert (st <= ref).all()


def test_on_colour_images_the_texture_measure_is_cv2s_on_every_channel(pair):
    # (it was measured on the grey conversion: a third of cv2's on a grey frame stored as BGR)
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70], [40, 30]])
    flags = cv2.OPTFLOW_LK_GET_MIN_EIGENVALS
    grey = calcOpticalFlowDeep(prev, nxt, pts, None, flags=flags)[2]
    for code in (cv2.COLOR_GRAY2BGR, cv2.COLOR_GRAY2BGRA):
        a, b = cv2.cvtColor(prev, code), cv2.cvtColor(nxt, code)
        ref = cv2.calcOpticalFlowPyrLK(a, b, pts, None, flags=flags)[2]
        err = calcOpticalFlowDeep(a, b, pts, None, flags=flags)[2]
        np.testing.assert_allclose(err, ref, rtol=1e-5)
        np.testing.assert_allclose(err, 3 * grey, rtol=1e-4)
        # a threshold between the grey measure and cv2's colour one keeps the points, as cv2 does
        threshold = float(np.median(2 * grey))
        st = calcOpticalFlowDeep(a, b, pts, None, minEigThreshold=threshold)[1]
        assert (st.ravel() == cv2.calcOpticalFlowPyrLK(a, b, pts, None, minEigThreshold=threshold)[1].ravel()).all()
        assert st.sum() > calcOpticalFlowDeep(prev, nxt, pts, None, minEigThreshold=threshold)[1].sum()


@pytest.mark.parametrize("kwargs", [dict(corners="x"), dict(corners=[1, 2]), dict(blockSize="3"), dict(blockSize=1.5),
                                    dict(blockSize=0), dict(blockSize=-1), dict(useHarrisDetector="x"), dict(k="x"),
                                    dict(gradientSize="x"), dict(gradientSize=1.5)])
def test_the_detectors_unused_arguments_are_checked_as_cv2_checks_them(pair, kwargs):
    img = pair[0]
    name = next(iter(kwargs))
    with pytest.raises(cv2.error):
        cv2.goodFeaturesToTrack(img, 10, 0.01, 5, **({"mask": None, "blockSize": 3} if name == "gradientSize" else {}),
                                **kwargs)
    with pytest.raises(InputError, match=f"^{name}: expected"):
        goodFeaturesToTrackDeep(img, 10, 0.01, 5, **kwargs)


def test_the_detectors_unused_arguments_take_what_cv2_takes(pair):
    img = pair[0]
    for kwargs in (dict(useHarrisDetector=2), dict(useHarrisDetector=None), dict(k=float("nan")), dict(k=-1.0),
                   dict(corners=np.zeros((5, 1, 2), np.float32)), dict(blockSize=np.int64(7)), dict(blockSize=None),
                   dict(k=None), dict(mask=None, blockSize=3, gradientSize=None)):
        assert cv2.goodFeaturesToTrack(img, 10, 0.01, 5, **kwargs) is not None
        assert goodFeaturesToTrackDeep(img, 10, 0.01, 5, **kwargs) is not None


def test_min_eigenvalue_flag_returns_klt_measure(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50]])
    _, _, err = calcOpticalFlowDeep(prev, nxt, pts, None, flags=cv2.OPTFLOW_LK_GET_MIN_EIGENVALS)
    _, _, ref = cv2.calcOpticalFlowPyrLK(prev, nxt, pts, None, flags=cv2.OPTFLOW_LK_GET_MIN_EIGENVALS)
    assert err.shape == (2, 1) and (err > 0).all()
    np.testing.assert_allclose(err, ref, rtol=0.5)


def test_min_eigenvalues_of_points_just_outside_the_image_are_cv2s(pair):
    # (they were 0: cv2 measures every point whose window overlaps the image as it pads it (derivatives 0
    # beyond the border), whatever its guess; cvdeeppt still gives those points status 0)
    prev, nxt = pair
    pts = np.float32([[-0.6, 50], [-3, 50], [-10, 50], [-12, 50], [159.6, 60], [165, 60], [169.6, 60], [60, -8],
                      [60, 128], [60, 130], [np.nan, 5], [1e30, 5], [60, 60]])
    for win, flags, guess in (((21, 21), EIG, None), ((15, 9), EIG, None), ((21, 21), EIG | INIT, pts * np.nan)):
        kw = dict(winSize=win, maxLevel=2, flags=flags)
        ref = cv2.calcOpticalFlowPyrLK(prev, nxt, pts, None if guess is None else guess.copy(), **kw)[2]
        out, st, err = calcOpticalFlowDeep(prev, nxt, pts, None if guess is None else guess.copy(), **kw)
        np.testing.assert_allclose(err, ref, rtol=1e-5, atol=1e-9)
        outside = (pts[:, 0] < 0) | (pts[:, 0] > 159) | (pts[:, 1] < 0) | (pts[:, 1] > 119) | np.isnan(pts[:, 0])
        assert (ref.ravel()[outside] > 0).sum() >= 2 and ref[-1, 0] > 0  # (cv2 measures some outside points)
        assert not st.ravel()[outside].any()


@pytest.mark.parametrize("kwargs, match", [
    (dict(prevPts=np.zeros((3, 2), np.float64)), "prevPts: expected dtype float32"),
    (dict(prevPts=np.zeros((3, 2), np.int32)), "prevPts: expected dtype float32"),
    (dict(prevPts=np.zeros((3, 3), np.float32)), r"prevPts: expected shape \(N, 2\)"),
    (dict(prevPts=np.zeros((2, 3, 2), np.float32)), r"prevPts: expected shape"),
    (dict(prevPts=[[1.0, 2.0]]), "prevPts: expected a float32 array"),
    (dict(prevImg=np.zeros((120, 160), np.float32)), "prevImg: expected dtype uint8"),
    (dict(prevImg=np.zeros((120, 160), np.uint16)), "prevImg: expected dtype uint8"),
    (dict(prevImg=np.zeros((120, 160, 2), np.uint8)), r"prevImg: expected shape \(H, W\)"),
    (dict(prevImg=np.zeros((0, 0), np.uint8)), "prevImg: expected a non-empty image"),
    (dict(nextImg=np.zeros((100, 160), np.uint8)), "nextImg: expected the shape of prevImg"),
    (dict(nextImg=np.zeros((120, 160, 3), np.uint8)), "nextImg: expected the shape of prevImg"),
    (dict(maxLevel=-1), r"maxLevel: expected an int in \[0"),
    (dict(maxLevel=1.5), "maxLevel: expected an int"),
    (dict(winSize=(2, 2)), r"winSize: expected both sides in \[3, 1024\]"),
    (dict(winSize=5), "winSize: expected a pair of ints"),
    (dict(criteria=3), "criteria: expected a tuple"),
])
def test_bad_input_names_the_argument(pair, kwargs, match):
    prev, nxt = pair
    args = dict(prevImg=prev, nextImg=nxt, prevPts=np.float32([[50, 50]]))
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        calcOpticalFlowDeep(**args)
    assert issubclass(InputError, ValueError) and issubclass(InputError, TypeError)


def test_huge_max_level_is_reduced_like_cv2(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60]])
    out, st, _ = calcOpticalFlowDeep(prev, nxt, pts, None, maxLevel=16)
    np.testing.assert_allclose(out, pts + np.float32([2.5, -1.5]), atol=0.5)


# -- goodFeaturesToTrackDeep ---------------------------------------------------------------------

def test_features_layout_order_and_min_distance():
    img = textured_image(120, 160, seed=2)
    ref = cv2.goodFeaturesToTrack(img, 50, 0.01, 7)
    out = goodFeaturesToTrackDeep(img, 50, 0.01, 7)
    assert out.dtype == ref.dtype == np.float32 and out.ndim == 3 and out.shape[1:] == (1, 2)
    assert 0 < len(out) <= 50
    pts = out.reshape(-1, 2)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=2) + np.eye(len(pts)) * 1e9
    assert d.min() >= 7
    prob = cvdeeppt.api.get_tracker().trackability(img)
    strength = prob[pts[:, 1].astype(int), pts[:, 0].astype(int)]
    assert (np.diff(strength) <= 1e-7).all()  # strongest first
    # the Harris-style arguments of both cv2 overloads (gradientSize: the second's) are taken and change nothing
    same = goodFeaturesToTrackDeep(img, 50, 0.01, 7, blockSize=5, useHarrisDetector=True, k=0.1, gradientSize=5)
    np.testing.assert_array_equal(same, out)


def test_features_mask_limit_and_blank_image():
    img = textured_image(120, 160, seed=3)
    mask = np.zeros_like(img)
    mask[20:60, 30:90] = 255
    out = goodFeaturesToTrackDeep(img, 0, 0.01, 3, mask=mask).reshape(-1, 2)
    assert ((out[:, 0] >= 30) & (out[:, 0] < 90) & (out[:, 1] >= 20) & (out[:, 1] < 60)).all()
    unlimited = goodFeaturesToTrackDeep(img, 0, 0.01, 3)
    assert len(goodFeaturesToTrackDeep(img, 5, 0.01, 3)) == 5 < len(unlimited)
    blank = np.zeros((60, 80), np.uint8)
    assert cv2.goodFeaturesToTrack(blank, 10, 0.01, 5) is None
    assert goodFeaturesToTrackDeep(blank, 10, 0.5, 5) is None


@pytest.mark.parametrize("kwargs, match", [
    (dict(qualityLevel=0.0), r"qualityLevel: expected a float in \(0, 1\]"),
    (dict(qualityLevel=-1), "qualityLevel"),
    (dict(mask=np.ones((10, 10), np.uint8)), "mask: expected uint8 or bool of shape"),
    (dict(mask=np.ones((120, 160), np.float32)), "mask: expected uint8 or bool"),
    (dict(image=np.zeros((120, 160), np.float32)), "image: expected dtype uint8"),
    (dict(maxCorners=2.5), "maxCorners: expected an int"),
])
def test_features_bad_input(kwargs, match):
    args = dict(image=textured_image(120, 160), maxCorners=10, qualityLevel=0.01, minDistance=3)
    args.update(kwargs)
    with pytest.raises(InputError, match=match):
        goodFeaturesToTrackDeep(**args)


# -- state: cache, threads, determinism, inputs left alone ---------------------------------------

def test_cache_follows_content_not_the_buffer(pair):
    """A buffer refilled in place (as cap.read(frame) does) must not hit a stale cache entry."""
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]])
    frame = nxt.copy()
    first, _, _ = calcOpticalFlowDeep(prev, frame, pts)
    frame[...] = np.roll(nxt, 4, axis=1)  # same object, new content: the scene moved 4 px further
    second, _, _ = calcOpticalFlowDeep(prev, frame, pts)
    fresh, _, _ = calcOpticalFlowDeep(prev, frame.copy(), pts)
    np.testing.assert_array_equal(second, fresh)
    assert np.abs(second[:, 0] - first[:, 0] - 4).max() < 1.0


def test_threads_and_repeated_calls_agree(pair):
    import threading

    prev, nxt = pair
    rng = np.random.default_rng(4)
    jobs = [(prev, nxt, rng.uniform(25, 95, (40, 1, 2)).astype(np.float32)) for _ in range(2)]
    jobs.append((nxt, prev, rng.uniform(25, 95, (40, 1, 2)).astype(np.float32)))
    sequential = [calcOpticalFlowDeep(*j) for j in jobs]
    cvdeeppt.api.get_tracker()._cache.clear()
    out = [None] * len(jobs)

    def run(i):
        out[i] = calcOpticalFlowDeep(*jobs[i])

    threads = [threading.Thread(target=run, args=(i,)) for i in range(len(jobs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for a, b in zip(sequential, out):
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)


def test_read_only_and_non_contiguous_inputs(pair):
    prev, nxt = pair
    big = np.repeat(np.repeat(prev, 2, 0), 2, 1)[::2, ::2]  # a strided view equal to prev
    assert not big.flags.c_contiguous
    ro = nxt.copy()
    ro.setflags(write=False)
    pts = np.float32([[60, 60]])
    pts.setflags(write=False)
    a = calcOpticalFlowDeep(big, ro, pts)
    b = calcOpticalFlowDeep(prev, nxt, pts.copy())
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)


def test_a_deep_tracker_as_model_brings_its_options(pair):
    """model= a DeepTracker: every entry point tracks (and detects) with that tracker, options and all."""
    prev, nxt = pair
    pts = np.random.default_rng(4).uniform((10, 10), (150, 110), (60, 1, 2)).astype(np.float32)
    tracker = cvdeeppt.DeepTracker("deeppt_fast", dis_check=0.0)  # an option the defaults do not have
    got, st, err = calcOpticalFlowDeep(prev, nxt, pts, None, winSize=(15, 15), maxLevel=2, model=tracker)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)  # cv2's default, as calcOpticalFlowDeep's
    r = tracker.track(prev, nxt, pts.reshape(-1, 2), None, 2, (15, 15), crit)
    np.testing.assert_array_equal(got.reshape(-1, 2), r.points)
    np.testing.assert_array_equal(st.ravel(), r.found.astype(np.uint8))
    assert got.shape == pts.shape and err.dtype == np.float32
    assert cvdeeppt.api.get_tracker(tracker) is tracker
    flow = cvdeeppt.SparseDeepOpticalFlow.create((15, 15), 2, model=tracker)
    np.testing.assert_array_equal(flow.calc(prev, nxt, pts, None)[0], got)
    fast = goodFeaturesToTrackDeep(prev, 50, 0.01, 3, model=cvdeeppt.DeepTracker("deeppt_fast"))
    np.testing.assert_array_equal(fast, goodFeaturesToTrackDeep(prev, 50, 0.01, 3, model="deeppt_fast"))
    assert not np.array_equal(fast, goodFeaturesToTrackDeep(prev, 50, 0.01, 3))  # not the default model's
    seq = cvdeeppt.PointTracker(model=tracker)
    seq.update(prev)
    assert len(seq.update(nxt)) > 0
    # a tracker has its own device; and a tracker is not a model for another tracker
    with pytest.raises(InputError, match=r"device: expected None with a DeepTracker as model .* got str 'cpu'"):
        calcOpticalFlowDeep(prev, nxt, pts, model=tracker, device="cpu")
    with pytest.raises(InputError, match=r"model: expected one of .* or a DeepPT instance, got DeepTracker"):
        cvdeeppt.DeepTracker(tracker)


def test_umat_arguments_give_umat_results_as_cv2(pair):
    # (a UMat was an InputError: a T-API pipeline broke under install(replace=True))
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]]).reshape(-1, 1, 2)
    want = calcOpticalFlowDeep(prev, nxt, pts, None)
    for args in ((cv2.UMat(prev), cv2.UMat(nxt), cv2.UMat(pts)), (cv2.UMat(prev), cv2.UMat(nxt), pts),
                 (prev, nxt, cv2.UMat(pts))):
        ref = cv2.calcOpticalFlowPyrLK(*args, None)
        got = calcOpticalFlowDeep(*args, None)
        assert [type(o) for o in got] == [type(r) for r in ref] == [cv2.UMat] * 3
        for g, r, w in zip(got, ref, want):
            assert g.get().shape == r.get().shape
            np.testing.assert_array_equal(g.get(), w)
    corners = goodFeaturesToTrackDeep(cv2.UMat(prev), 10, 0.01, 5, mask=cv2.UMat(np.full_like(prev, 255)))
    assert isinstance(corners, cv2.UMat) and isinstance(cv2.goodFeaturesToTrack(cv2.UMat(prev), 10, 0.01, 5), cv2.UMat)
    np.testing.assert_array_equal(corners.get(), goodFeaturesToTrackDeep(prev, 10, 0.01, 5))
    assert isinstance(goodFeaturesToTrackDeep(prev, 10, 0.01, 5, cv2.UMat(np.zeros((10, 1, 2), np.float32))),
                      cv2.UMat)  # a UMat corners buffer alone makes it a UMat call, as for cv2
    blank = cv2.UMat(np.zeros_like(prev))  # nothing found: an empty UMat, as cv2's
    assert cv2.goodFeaturesToTrack(blank, 10, 0.01, 5).get() is None
    assert goodFeaturesToTrackDeep(blank, 10, 0.01, 5).get() is None


def test_bad_buffers_beside_umat_images_are_refused(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50]])
    for name, kwargs in (("nextPts", dict(nextPts="x")), ("status", dict(status=[1, 2])), ("err", dict(err=5))):
        with pytest.raises(InputError, match=f"{name}: expected None or a numpy array"):
            calcOpticalFlowDeep(cv2.UMat(prev), cv2.UMat(nxt), pts, **kwargs)


def test_numpy_buffers_beside_umat_images_are_not_written_as_cv2(pair):
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]]).reshape(-1, 1, 2)
    guess = pts + np.float32([2.5, -1.5])
    for flow in (cv2.calcOpticalFlowPyrLK, calcOpticalFlowDeep):
        buf, st, g = np.zeros_like(pts), np.zeros((3, 1), np.uint8), guess.copy()
        out = flow(cv2.UMat(prev), cv2.UMat(nxt), pts, buf, st, None)
        assert isinstance(out[0], cv2.UMat) and not buf.any() and not st.any()
        out = flow(cv2.UMat(prev), cv2.UMat(nxt), pts, g, flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
        np.testing.assert_array_equal(g, guess)  # read as the guesses, not written
        np.testing.assert_allclose(out[0].get(), guess, atol=0.5)


@pytest.mark.parametrize("name, kind", [(name, kind) for name in ("nextPts", "status", "err")
                                        for kind in ("read-only", "int64")] + [("nextPts", "last axis strided")])
def test_numpy_buffers_cv2_cannot_wrap_are_refused_beside_umat_images_too(pair, name, kind):
    # (they were ignored: cv2's binding refuses them beside UMat images as well)
    prev, nxt = pair
    pts = np.float32([[60, 60], [80, 50], [100, 70]]).reshape(-1, 1, 2)
    good = {"nextPts": pts + np.float32([2.5, -1.5]), "status": np.zeros((3, 1), np.uint8),
            "err": np.zeros((3, 1), np.float32)}
    for flow, error in ((cv2.calcOpticalFlowPyrLK, cv2.error), (calcOpticalFlowDeep, InputError)):
        buffers = {k: BAD_BUFFERS[kind](v) if k == name else None for k, v in good.items()}
        with pytest.raises(error, match=None if error is cv2.error else f"^{name}: expected"):
            flow(cv2.UMat(prev), cv2.UMat(nxt), pts, buffers["nextPts"], buffers["status"], buffers["err"])
