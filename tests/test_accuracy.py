"""Accuracy on synthetic known motion (the habit of OpenCV's test_lk_track): exact ground truth."""
import cv2
import numpy as np
import pytest

from cvdeeppt import calcOpticalFlowDeep
from tests.conftest import textured_image

LK = dict(winSize=(21, 21), maxLevel=3, criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 10, 0.03))


def _scene(affine, h=360, w=480, gain=1.0, bias=0.0, seed=0):
    """Frame t, frame t+1 = frame t under ``affine`` (2x3, t -> t+1), good points and their truth."""
    img = textured_image(h, w, seed)
    a = np.float32(affine)
    nxt = cv2.warpAffine(img, a, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    nxt = np.clip(nxt.astype(np.float32) * gain + bias, 0, 255).astype(np.uint8)
    pts = cv2.goodFeaturesToTrack(img, 300, 0.01, 8).reshape(-1, 2)
    truth = pts @ a[:, :2].T + a[:, 2]
    margin = 25
    keep = ((truth >= margin) & (truth < np.array([w, h]) - margin)).all(1)
    keep &= ((pts >= margin) & (pts < np.array([w, h]) - margin)).all(1)
    assert keep.sum() >= 40
    return img, nxt, pts[keep].reshape(-1, 1, 2).astype(np.float32), truth[keep]


def _rotation(deg, scale, shift, centre=(240, 180)):
    m = cv2.getRotationMatrix2D(centre, deg, scale)
    m[:, 2] += shift
    return m


CASES = {
    "shift": (np.float32([[1, 0, 3.4], [0, 1, -2.7]]), 1.0, 0.0),
    "rotation_scale": (_rotation(5.0, 1.05, (1.5, 2.0)), 1.0, 0.0),
    "shift_30px": (np.float32([[1, 0, 24.6], [0, 1, -17.3]]), 1.0, 0.0),
    "shift_100px": (np.float32([[1, 0, -88.3], [0, 1, 47.6]]), 1.0, 0.0),
    "brightness": (np.float32([[1, 0, 6.2], [0, 1, 4.1]]), 1.35, -30.0),
}
HARD = ("shift_100px", "brightness")


MODELS = ("deeppt", "deeppt_fast")


def _errors(case, model):
    affine, gain, bias = CASES[case]
    img, nxt, pts, truth = _scene(affine, gain=gain, bias=bias)
    deep, st, _ = calcOpticalFlowDeep(img, nxt, pts, None, **LK, model=model)
    klt, _, _ = cv2.calcOpticalFlowPyrLK(img, nxt, pts, None, **LK)
    e_deep = np.linalg.norm(deep.reshape(-1, 2) - truth, axis=1)
    e_klt = np.linalg.norm(klt.reshape(-1, 2) - truth, axis=1)
    return e_deep, e_klt, st.ravel().astype(bool)


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("case", CASES)
def test_median_error_under_0_3_px(case, model):
    e_deep, _, status = _errors(case, model)
    assert np.median(e_deep) < 0.3, f"{case}: median {np.median(e_deep):.3f} px"
    assert status.mean() > 0.8


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("case", HARD)
def test_beats_klt_on_hard_cases(case, model):
    e_deep, e_klt, _ = _errors(case, model)
    assert (e_deep <= 1).mean() > (e_klt <= 1).mean(), \
        f"{case}: deep {(e_deep <= 1).mean():.3f} vs klt {(e_klt <= 1).mean():.3f} within 1 px"
