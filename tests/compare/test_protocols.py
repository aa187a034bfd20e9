"""compare.protocols on hand-built flow fields."""
import numpy as np

from compare.protocols import JUMP_RADIUS, MOTION_JUMP, flow_gt_at, flow_jump


def _step(h=40, w=60, at=30, left=(0.0, 0.0), right=(12.0, -3.0)):
    flow = np.zeros((h, w, 2), np.float32)
    flow[:, :at] = left
    flow[:, at:] = right
    return flow


def test_flow_jump_is_the_span_of_the_flow_around_the_point():
    flow = _step()
    valid = np.ones(flow.shape[:2], bool)
    xs = np.array([5.0, 30 - JUMP_RADIUS - 1, 30 - JUMP_RADIUS, 29.4, 30.0, 30 + JUMP_RADIUS - 1, 30 + JUMP_RADIUS,
                   55.0])
    jump = flow_jump(flow, valid, np.stack([xs, np.full_like(xs, 20.0)], 1))
    # the step (12 px in x, 3 in y: 12) within JUMP_RADIUS px (the square's columns x - 9 .. x + 9)
    assert jump.tolist() == [0.0, 0.0, 12.0, 12.0, 12.0, 12.0, 0.0, 0.0]
    assert jump.dtype == np.float64 and MOTION_JUMP < 12.0


def test_flow_jump_ignores_invalid_pixels_and_leaves_the_input_alone():
    flow = _step()
    flow[:, 30:] = np.nan  # invalid there, NaN as some readers give
    valid = np.ones(flow.shape[:2], bool)
    valid[:, 30:] = False
    before = flow.copy()
    pts = np.array([[29.0, 20.0], [45.0, 20.0], [59.0, 0.0]])
    assert flow_jump(flow, valid, pts).tolist() == [0.0, 0.0, 0.0]  # one side valid: no jump; none: 0
    np.testing.assert_array_equal(np.isnan(flow), np.isnan(before))
    np.testing.assert_array_equal(flow[:, :30], before[:, :30])
    valid[5, 45] = True  # one valid pixel of the right side, its flow (12, -3) is not NaN
    flow[5, 45] = (12.0, -3.0)
    # (40, 10) sees that pixel alone (columns 31 .. 49), (36, 10) it and the left side's (27 .. 29)
    assert flow_jump(flow, valid, np.array([[40.0, 10.0], [36.0, 10.0]])).tolist() == [0.0, 12.0]


def test_flow_gt_at_interpolates_smooth_flow_and_never_blends_a_boundary():
    flow = _step()
    valid = np.ones(flow.shape[:2], bool)
    uv, ok = flow_gt_at(flow, valid, np.array([[10.5, 10.5], [29.4, 10.0], [29.6, 10.0]]))
    assert ok.all()
    np.testing.assert_allclose(uv, [[0, 0], [0, 0], [12, -3]])  # the nearest pixel's flow at the step
    valid[10, 10] = False
    uv, ok = flow_gt_at(flow, valid, np.array([[10.0, 10.0], [10.4, 10.4]]))
    assert not ok.any() and (uv == 0).all()
