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


def test_a_homography_pair_of_different_sizes_keeps_image_2_beyond_image_1():
    # (image 2 was cut to image 1's size: points whose truth lay beyond it were kept, on zeros)
    from compare.datasets.base import HomographySample
    from compare.protocols import run_homography_pair
    from tests.compare.helpers import textured

    big = textured(3, 120, 200)
    image1 = big[:, :160].copy()  # image 2 is 40 px wider and shows image 1 shifted 20 px to the right
    image2 = np.zeros_like(big)
    image2[:, 20:] = big[:, :180]
    seen = {}

    def look(g1, g2, pts):  # a method that reads what the trackers get: image 2 at the truth, image 1 at p0
        seen["g1"], seen["g2"] = g1, g2
        return pts.reshape(-1, 2), np.ones(len(pts), bool), 0.0

    h = np.array([[1.0, 0, 20], [0, 1, 0], [0, 0, 1]])
    run = run_homography_pair(HomographySample(image1, image2, h), {"look": look}, 400, np.random.default_rng(0))
    beyond = run.gt[:, 0] > 159.5
    assert beyond.sum() >= 10
    g1, g2 = seen["g1"].astype(int), seen["g2"].astype(int)
    assert g1.shape == g2.shape == (120, 200)
    x0, y0 = np.rint(run.p0[beyond]).astype(int).T
    x1, y1 = np.rint(run.gt[beyond]).astype(int).T
    np.testing.assert_array_equal(g2[y1, x1], g1[y0, x0])
    np.testing.assert_array_equal(g1[:, :160], image1[:, :, 0])  # image 1 itself is unchanged where it is


def test_klt_fb_keeps_what_lk_track_keeps(monkeypatch):
    # lk_track keeps `d < 1` alone; the forward status was asked for too (3 in 1000 on a FlyingChairs pair)
    from compare import methods

    pts = np.float32([[10, 10], [20, 20], [30, 30]]).reshape(-1, 1, 2)
    calls = []

    def fake(prev, next, p, nxt, **kw):
        calls.append(1)
        moved = p + np.float32([0.5, 0]) if len(calls) == 1 else p - np.float32([0.5, 0])
        if len(calls) == 2:
            moved[2] += 3  # the third does not come back
        return moved, np.uint8([[0], [1], [1]]), np.zeros((3, 1), np.float32)  # the first: forward status 0

    monkeypatch.setattr(methods.cv2, "calcOpticalFlowPyrLK", fake)
    img = np.zeros((40, 40), np.uint8)
    _, status, _ = methods.track_klt_fb(img, img, pts)
    assert status.tolist() == [True, True, False]
