"""The network: shapes, batch-norm folding, and that dense inference equals the training patches."""
import numpy as np
import pytest
import torch

from cvdeeppt.model import (RADIUS, WINDOW, DeepPT, centre_on_peak, correlate, gather_windows, normalize,
                            subpixel_peak)
from cvdeeppt.tracker import DeepTracker
from tests.conftest import textured_image


def _model():
    torch.manual_seed(0)
    m = DeepPT()
    # non-trivial batch-norm statistics, as after training
    for mod in m.modules():
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.uniform_(-0.2, 0.2)
            mod.running_var.uniform_(0.5, 2.0)
            mod.weight.data.uniform_(0.5, 1.5)
    return m.eval()


def test_tower_receptive_field_and_shape():
    m = _model()
    out = m.tower(torch.zeros(2, 1, 55, 55))
    assert out.shape == (2, 64, WINDOW, WINDOW)
    assert m.tower(torch.zeros(1, 1, 19, 19)).shape == (1, 64, 1, 1)


def test_fused_tower_equals_batchnorm_tower():
    m = _model()
    x = torch.randn(2, 1, 40, 50)
    with torch.no_grad():
        assert torch.allclose(m.tower(x), m.tower.fused()(x), atol=1e-4)


def test_dense_features_equal_patch_features_on_interior_points():
    """Train as you infer: the tracker's dense map at a pixel is the tower applied to its 19x19 patch."""
    m = _model()
    img = textured_image(80, 96)
    dense = {p: DeepTracker(m, precision=p).features(DeepTracker(m, precision=p).pyramid(img), 0)
             for p in ("fp32", "bf16", "mixed")}
    for x, y in [(20, 30), (50, 40), (75, 60)]:
        patch = torch.from_numpy(img[y - 9:y + 10, x - 9:x + 10]).float()[None, None]
        with torch.no_grad():
            vec = m.tower(normalize(patch))[0, :, 0, 0]
        assert dense["fp32"].dtype == torch.float32 and dense["bf16"].dtype == torch.bfloat16
        assert torch.allclose(dense["fp32"][y, x], vec, atol=1e-3)
        # bf16 keeps about 3 significant digits per layer; "mixed" rounds fp32's output to fp16
        assert (dense["bf16"][y, x].float() - vec).norm() < 0.03 * vec.norm()
        assert dense["mixed"].dtype == torch.float16
        assert torch.allclose(dense["mixed"][y, x].float(), vec, atol=1e-3, rtol=1e-3)


def test_gather_windows_and_correlate():
    fmap = torch.randn(2, 8, 30, 40)
    centre = torch.tensor([[20, 15], [0, 0]])
    win, inside = gather_windows(fmap, torch.tensor([1, 0]), centre)
    assert win.shape == (2, 8, WINDOW, WINDOW)
    assert torch.equal(win[0, :, RADIUS, RADIUS], fmap[1, :, 15, 20])
    assert torch.equal(win[0, :, RADIUS + 2, RADIUS - 3], fmap[1, :, 17, 17])
    assert inside[1].sum() == 19 * 19 and not inside[1, 0, 0] and win[1, :, 0, 0].abs().sum() == 0
    query = torch.randn(1, 8)
    logits = correlate(query, win[:1])
    assert logits.shape == (1, WINDOW, WINDOW)
    assert torch.allclose(logits[0, 5, 7], query[0] @ fmap[1, :, 15 - RADIUS + 5, 20 - RADIUS + 7], atol=1e-5)


def test_subpixel_peak_recovers_a_quadratic_maximum():
    grid = torch.arange(WINDOW, dtype=torch.float32)
    true = [(24.3, 10.8), (18.0, 18.0), (3.45, 30.6)]
    maps = torch.stack([-(grid[None] - x) ** 2 - (grid[:, None] - y) ** 2 for x, y in true])
    offset, peak = subpixel_peak(maps)
    expect = torch.tensor(true) - RADIUS
    assert torch.allclose(offset, expect, atol=1e-4)
    assert peak.tolist() == [[24, 11], [18, 18], [3, 31]]
    # the caller's flat argmax gives the same answer; ties go to the first maximum, as argmax
    given = subpixel_peak(maps, maps.flatten(1).argmax(1))
    assert torch.equal(given[0], offset) and torch.equal(given[1], peak)
    tied = torch.zeros(1, WINDOW, WINDOW)
    tied.view(-1)[[1000, 37]] = 1.0  # two equal maxima: the first in row-major order wins
    assert subpixel_peak(tied)[1].tolist() == [[0, 1]]


def test_centre_on_peak_moves_the_argmax_to_the_centre():
    prob = torch.zeros(2, WINDOW, WINDOW)
    prob[0, 3, 30] = 1.0
    prob[0, 4, 30] = 0.5
    prob[1, 18, 18] = 1.0
    c = centre_on_peak(prob)
    assert c[0, RADIUS, RADIUS] == 1.0 and c[0, RADIUS + 1, RADIUS] == 0.5 and c[0].sum() == 1.5
    assert torch.equal(c[1], prob[1])


def test_heads_shapes():
    m = _model()
    prob = torch.softmax(torch.randn(5, WINDOW * WINDOW), 1).view(5, WINDOW, WINDOW)
    assert m.score(prob, torch.randn(5)).shape == (5,)
    assert m.detector(torch.randn(7, 64)).shape == (7,)
    assert m.detector.dense(torch.randn(2, 64, 6, 9)).shape == (2, 6, 9)
    np.testing.assert_allclose(m.detector.dense(torch.ones(1, 64, 2, 2)).detach().numpy(),
                               m.detector(torch.ones(1, 64)).detach().numpy()[0], rtol=1e-5)


@pytest.mark.parametrize("precision", ["fp32", "mixed"])
@pytest.mark.parametrize("dense_pixels, match_tile", [(0, 0), (0, 1), (0, 64), (1 << 20, 64)],
                         ids=["gathered", "tiles of 1 px", "tiles", "dense"])
def test_tracker_matching_equals_training_correlation(dense_pixels, match_tile, precision):
    """Inference scores (channels-last map, gathered, by tiles or dense; fp32 maps, or fp16 maps matched in
    fp32) are the training path's numbers on the same maps."""
    tracker = DeepTracker(_model(), precision=precision, dense_pixels=dense_pixels, tile_dense_pixels=dense_pixels,
                          match_tile=match_tile)
    g = torch.Generator().manual_seed(1)
    prev_map, next_map = torch.randn(30, 40, 8, generator=g), torch.randn(30, 40, 8, generator=g)
    if precision == "mixed":  # the maps as the tracker keeps them; the reference on their values
        prev_map, next_map = prev_map.half(), next_map.half()
        assert tracker.store_dtype == torch.float16
    query = np.array([[5, 7], [39, 29], [0, 0]])
    centre = np.array([[20, 15], [-18, 3], [45, 35]])  # inside, half outside, mostly outside
    _, logits, peak, at = tracker._search(prev_map, next_map, query, centre.astype(np.float64))
    win, inside = gather_windows(next_map.float().permute(2, 0, 1)[None], torch.zeros(3, dtype=torch.long),
                                 torch.from_numpy(centre))
    vec = prev_map.float()[torch.from_numpy(query[:, 1]), torch.from_numpy(query[:, 0])]
    ref = correlate(vec, win).masked_fill(~inside, float("-inf"))
    assert logits.dtype == torch.float32 and torch.equal(torch.isinf(logits), torch.isinf(ref))
    assert torch.allclose(logits[inside], ref[inside], atol=1e-5)
    assert torch.equal(peak, logits.flatten(1).max(1).values) and torch.equal(at, logits.flatten(1).argmax(1))


@pytest.mark.parametrize("dense_pixels, match_tile", [(0, 0), (0, 5), (0, 32), (0, 1024), (1 << 20, 64)],
                         ids=["gathered", "tiles of 5 px", "tiles of 32 px", "one tile", "dense"])
def test_search_chunks_mixing_interior_and_border_windows(dense_pixels, match_tile):
    """Chunks of two: all windows on the map, one reaching off it, a last chunk of one (or tiles of
    one to all five points)."""
    tracker = DeepTracker(_model(), precision="fp32", dense_pixels=dense_pixels, tile_dense_pixels=dense_pixels,
                          chunk=2, match_tile=match_tile)
    g = torch.Generator().manual_seed(2)
    prev_map, next_map = torch.randn(70, 80, 8, generator=g), torch.randn(70, 80, 8, generator=g)
    query = np.array([[5, 7], [60, 50], [30, 30], [79, 69], [40, 20]])
    centre = np.array([[40, 35], [25, 30], [50, 40], [70, 10], [30, 45]])
    _, logits, peak, at = tracker._search(prev_map, next_map, query, centre.astype(np.float64))
    win, inside = gather_windows(next_map.permute(2, 0, 1)[None], torch.zeros(5, dtype=torch.long),
                                 torch.from_numpy(centre))
    vec = prev_map[torch.from_numpy(query[:, 1]), torch.from_numpy(query[:, 0])]
    ref = correlate(vec, win).masked_fill(~inside, float("-inf"))
    assert inside[[0, 1, 2, 4]].all() and not inside[3].all()
    assert torch.equal(torch.isinf(logits), torch.isinf(ref))
    assert torch.allclose(logits[inside], ref[inside], atol=1e-5)
    assert torch.equal(at, logits.flatten(1).argmax(1))


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_inference_tower_equals_the_module(precision):
    """The fused conv+ReLU path (where oneDNN has it) gives the plain module's features."""
    m = _model()
    tower = DeepTracker(m, precision=precision).tower
    x = normalize(torch.from_numpy(textured_image(50, 70)).float()[None, None])
    with torch.no_grad():
        ref = m.tower(x)
    tol = 1e-4 if precision == "fp32" else 0.03
    for out in (tower(x), tower._plain(x)):
        assert out.shape == ref.shape
        assert (out.float() - ref).norm() <= tol * ref.norm()


@pytest.mark.parametrize("dense_pixels, match_tile", [(0, 0), (0, 64), (1 << 20, 64)],
                         ids=["gathered", "tiles", "dense"])
def test_search_without_points(dense_pixels, match_tile):
    tracker = DeepTracker(_model(), precision="fp32", dense_pixels=dense_pixels, tile_dense_pixels=dense_pixels,
                          match_tile=match_tile)
    fmap = torch.randn(30, 40, 8, generator=torch.Generator().manual_seed(3))
    pos, logits, peak, at = tracker._search(fmap, fmap, np.zeros((0, 2)), np.zeros((0, 2)))
    assert pos.shape == (0, 2) and logits.shape == (0, 37, 37) and peak.shape == at.shape == (0,)


@pytest.mark.parametrize("precision, options, shape, path", [
    ("fp32", {}, (50, 80), "dense"),  # 4000 px: up to tile_dense_pixels (4096) dense where tiles apply
    ("fp32", {}, (60, 80), "tiles"),  # 4800 px: by tiles, although under dense_pixels
    ("mixed", {}, (60, 80), "tiles"),
    ("fp32", {"dense_pixels": 0}, (50, 80), "dense"),  # dense_pixels bounds the gathering paths only
    ("fp32", {"tile_dense_pixels": 1 << 20}, (60, 80), "dense"),
    ("fp32", {"match_tile": 0}, (60, 80), "dense"),  # gathered: dense_pixels (32768) holds
    ("fp32", {"match_tile": 0, "dense_pixels": 4000}, (60, 80), "gathered"),
    ("bf16", {}, (60, 80), "dense"),  # bf16 gathers: dense_pixels holds
])
def test_dense_bound_follows_the_matching_path(precision, options, shape, path):
    """``tile_dense_pixels`` bounds the dense levels where the windows are matched by tiles (fp32 on the
    CPU), ``dense_pixels`` where they are gathered; each path gives the training correlation's logits."""
    tracker = DeepTracker(_model(), precision=precision, **options)
    calls = []
    for name in ("_match", "_match_tiles"):
        method = getattr(tracker, name)
        setattr(tracker, name, lambda *a, _m=method, _n=name: (calls.append((_n, a[-1])), _m(*a))[1])
    g = torch.Generator().manual_seed(4)
    prev_map, next_map = (torch.randn(*shape, 8, generator=g).to(tracker.store_dtype) for _ in range(2))
    query = np.array([[5, 7], [40, 30], [70, 45]])
    centre = np.array([[30, 20], [50, 25], [60, 30]])  # windows on the map
    _, logits, _, _ = tracker._search(prev_map, next_map, query, centre.astype(np.float64))
    names = {n for n, _ in calls}
    if path == "tiles":
        assert names == {"_match_tiles"}
    else:
        assert names == {"_match"} and all(dense == (path == "dense") for _, dense in calls)
    win, _ = gather_windows(next_map.float().permute(2, 0, 1)[None], torch.zeros(3, dtype=torch.long),
                            torch.from_numpy(centre))
    ref = correlate(prev_map.float()[torch.from_numpy(query[:, 1]), torch.from_numpy(query[:, 0])], win)
    assert torch.allclose(logits, ref, atol=0.05 if precision == "bf16" else 1e-4)
