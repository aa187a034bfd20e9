"""The tracker's memory bounds give the same answers as the direct path: point chunks, image
blocks for pairs too large for the feature budget, strip-wise detection."""
import cv2
import numpy as np
import pytest
import torch

from cvdeeppt import DeepTracker
from tests.conftest import textured_image


@pytest.fixture(scope="module")
def pair():
    img = textured_image(240, 900)
    m = np.float32([[1.01, 0.0, 3.5], [0.0, 1.01, -2.0]])  # zoom and shift: motion up to ~12 px
    return img, cv2.warpAffine(img, m, (900, 240), borderMode=cv2.BORDER_REFLECT)


@pytest.fixture(scope="module")
def points():
    rng = np.random.default_rng(0)
    return rng.uniform((0, 0), (899, 239), (600, 2)).astype(np.float32)


def _track(tracker, pair, points, **kw):
    prev, nxt = pair
    return tracker.track(prev, nxt, points, max_level=1, **kw)


def test_point_chunks_equal_one_batch(pair, points):
    ref = _track(DeepTracker(), pair, points)
    out = _track(DeepTracker(point_chunk=97, chunk=33), pair, points)
    np.testing.assert_array_equal(out.points, ref.points)
    np.testing.assert_array_equal(out.found, ref.found)
    np.testing.assert_allclose(out.score, ref.score, atol=1e-6)


def test_blocks_on_crops_equal_whole_images(pair, points):
    """A budget far below this pair's features forces crops; every crop holds the search's reach."""
    whole = DeepTracker()
    blocks = DeepTracker(feature_budget_mb=1)
    h, w = pair[0].shape
    assert blocks._pair_bytes(h, w) > 2**20  # the block path really runs
    guess = points + np.float32([3.0, -2.0])
    for kw in ({}, {"guess": guess}):
        ref, out = _track(whole, pair, points, **kw), _track(blocks, pair, points, **kw)
        np.testing.assert_allclose(out.points, ref.points, atol=1e-4)
        np.testing.assert_array_equal(out.found, ref.found)
        np.testing.assert_allclose(out.score, ref.score, atol=1e-5)


def test_strip_wise_detection_equals_whole_image():
    img = textured_image(300, 200)
    ref = DeepTracker().trackability(img)
    out = DeepTracker(feature_budget_mb=0.01, tile_pixels=2000).trackability(img)
    np.testing.assert_allclose(out, ref, atol=1e-5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("precision", ["fp32", "auto"])
def test_cuda_matches_cpu(pair, points, precision):
    """The same code path on a GPU: positions within 0.05 px of the CPU's for 99 % of the points
    (fp32; 0.1 px with each device's own default precision), status equal for 98 %."""
    cpu = _track(DeepTracker(precision=precision), pair, points)
    gpu = _track(DeepTracker(device="cuda", precision=precision), pair, points)
    d = np.abs(gpu.points - cpu.points).max(1)
    assert np.quantile(d, 0.99) <= (0.05 if precision == "fp32" else 0.1)
    assert (gpu.found == cpu.found).mean() >= 0.98
