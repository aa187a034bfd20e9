"""compare.metrics on hand-computed cases."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from compare import metrics as M

ERR = np.array([0.5, 1.0, 1.5, 3.0, np.inf])
STATUS = np.array([True, False, True, True, False])


def test_endpoint_error_hand_values():
    pred = np.array([[0, 0], [3, 4], [np.nan, 0], [1, 1]], np.float32)
    gt = np.array([[0, 0], [0, 0], [0, 0], [4, 5]], np.float64)
    np.testing.assert_allclose(M.endpoint_error(pred, gt), [0, 5, np.inf, 5])


def test_endpoint_error_shape_mismatch():
    with pytest.raises(ValueError, match="differ"):
        M.endpoint_error(np.zeros((3, 2)), np.zeros((2, 2)))


def test_accuracy_counts_all_points_and_inclusive_threshold():
    assert M.accuracy(ERR, 1) == pytest.approx(2 / 5)  # 0.5 and 1.0 (<= k)
    assert M.accuracy(ERR, 3) == pytest.approx(4 / 5)
    assert M.accuracy(ERR, 0.1) == 0.0
    assert math.isnan(M.accuracy(np.array([]), 1))


def test_kept_and_accuracy_kept():
    assert M.kept_share(STATUS) == pytest.approx(3 / 5)
    assert M.accuracy_kept(ERR, STATUS, 1) == pytest.approx(1 / 3)  # kept errors 0.5, 1.5, 3.0
    assert math.isnan(M.accuracy_kept(ERR, np.zeros(5, bool), 1))


def test_median_error_includes_lost_points():
    assert M.median_error(ERR) == pytest.approx(1.5)


def test_flow_summary():
    s = M.flow_summary(ERR, STATUS, [0.1, 0.3])
    assert s == pytest.approx({"acc1": 0.4, "acc2": 0.6, "acc3": 0.8, "acc5": 0.8, "kept": 0.6,
                               "acc1_kept": 1 / 3, "acc3_kept": 1.0, "median_epe": 1.5, "seconds": 0.2, "n_points": 5})
    assert isinstance(s["n_points"], int)


def test_apply_homography_projective():
    H = np.array([[2, 0, 1], [0, 1, 0], [0, 0.5, 1]])
    # (1, 2, 1) -> (3, 2, 2) -> (1.5, 1)
    np.testing.assert_allclose(M.apply_homography(H, np.array([[1.0, 2.0]])), [[1.5, 1.0]])
    np.testing.assert_allclose(M.apply_homography(np.eye(3), np.array([[[4.0, 5.0]]])), [[4, 5]])


def test_backprojection_error():
    H = np.array([[1, 0, 10], [0, 1, -5], [0, 0, 1]], float)  # translation (+10, -5)
    src = np.zeros((2, 2))
    tracked = np.array([[10, -5], [13, -1]], float)  # back to (0, 0) and (3, 4)
    np.testing.assert_allclose(M.backprojection_error(H, src, tracked), [0, 5])
    # scale 2: tracked (2, 0) in frame j is (1, 0) in frame i
    np.testing.assert_allclose(M.backprojection_error(np.diag([2.0, 2.0, 1.0]), [[0, 0]], [[2, 0]]), [1])


def test_mis_summary_mean_std_over_kept_inliers_over_all():
    err = np.array([1.0, 2.0, 4.0, 10.0])
    st_ = np.array([True, True, True, False])
    s = M.mis_summary(err, st_, [1.0, 2.0, 3.0])
    mean = 7 / 3
    std = math.sqrt(((1 - mean) ** 2 + (2 - mean) ** 2 + (4 - mean) ** 2) / 3)
    assert s["backproj_mean"] == pytest.approx(mean)
    assert s["backproj_std"] == pytest.approx(std)
    assert s["backproj_median"] == pytest.approx(3.0)
    assert s["inlier3"] == pytest.approx(0.5)
    assert s["inlier5"] == pytest.approx(0.75)
    assert s["kept"] == pytest.approx(0.75)
    assert s["seconds"] == pytest.approx(2.0)
    assert s["n_points"] == 4


def test_track_summary():
    gt = np.zeros((2, 3, 2))
    pred = np.zeros((2, 3, 2))
    pred[0, 1] = (0.5, 0)   # error 0.5
    pred[0, 2] = (3, 0)     # error 3
    pred[1, 1] = (0, 1.5)   # error 1.5
    pred[1, 2] = (9, 0)     # error 9, but not visible
    visible = np.array([[True, True, True], [True, True, False]])
    evaluated = np.array([[False, True, True], [False, True, True]])
    s = M.track_summary(pred, gt, visible, evaluated, np.array([True, False]), [0.5, 1.5])
    # evaluated & visible entries: errors 0.5, 3, 1.5
    assert s["track_acc1"] == pytest.approx(1 / 3)
    assert s["track_acc2"] == pytest.approx(2 / 3)
    assert s["track_acc4"] == pytest.approx(1.0)
    assert s["track_acc8"] == pytest.approx(1.0)
    assert s["survival"] == pytest.approx(0.5)
    assert s["seconds"] == pytest.approx(1.0)
    assert (s["n_tracks"], s["n_points"]) == (2, 3)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(0, 50, allow_nan=False), min_size=1, max_size=30),
       st.lists(st.floats(0, 20, allow_nan=False), min_size=1, max_size=8))
def test_accuracy_curve_matches_count_and_is_monotone(errs, ks):
    err = np.array(errs)
    ks = sorted(ks)
    curve = M.accuracy_curve(err, ks)
    assert np.all(np.diff(curve) >= 0)
    for k, c in zip(ks, curve):
        assert c == pytest.approx(sum(e <= k for e in errs) / len(errs))
