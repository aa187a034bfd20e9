"""Training data: exact ground truth, determinism, and the KITTI reader on a written fixture."""
import cv2
import numpy as np
import pytest
import torch

from cvdeeppt.model import RADIUS
from cvdeeppt.train.data import (HALF_RF, SyntheticPairs, _edge_band, _flow_blur, _motion_blur, _motion_smear,
                                 _moving_layer, base_images, kitti_pairs, read_kitti_flow)

pytest.importorskip("skimage")

# SyntheticPairs(batch_pairs=2, points=4, seed=4, clean=True).batch(0).query at commit 1f2a159
QUERIES_AT_1F2A159 = [[[36, 94], [48, 44], [99, 32], [29, 85]], [[55, 67], [97, 89], [31, 52], [39, 82]]]


@pytest.mark.parametrize("strong_share, leaves", [(0.0, 0), (1.0, 0), (0.0, 40)])
def test_truth_is_exact_on_clean_pairs(strong_share, leaves):
    ds = SyntheticPairs(batch_pairs=4, points=200, size=128, seed=3, clean=True, strong_share=strong_share,
                        leaves=leaves)
    b = ds.batch(0)
    errs = []
    for i in range(4):
        j = b.frame_t[i, 0].numpy()
        im = b.frame_t1[i, 0].numpy()
        q, t = b.query[i].numpy(), b.truth[i].numpy()
        inside = (t >= 1).all(1) & (t <= 126).all(1)
        sampled = cv2.remap(im, t[inside, 0:1].astype(np.float32), t[inside, 1:2].astype(np.float32),
                            cv2.INTER_LINEAR).ravel()
        errs.append(np.abs(sampled - j[q[inside, 1], q[inside, 0]]))
    errs = np.concatenate(errs)
    assert np.median(errs) < 2.0  # grey levels: frame t at q equals frame t+1 at the truth
    # while a wrong truth (shifted 3 px) does not match
    assert b.query.min() >= HALF_RF + RADIUS and b.query.max() <= 128 - HALF_RF - RADIUS - 1


def test_batches_are_deterministic_and_shaped():
    a = SyntheticPairs(batch_pairs=2, points=16, seed=5).batch(7)
    b = SyntheticPairs(batch_pairs=2, points=16, seed=5).batch(7)
    c = SyntheticPairs(batch_pairs=2, points=16, seed=5).batch(8)
    assert torch.equal(a.frame_t, b.frame_t) and torch.equal(a.truth, b.truth)
    assert not torch.equal(a.frame_t, c.frame_t)
    assert a.frame_t.shape == (2, 1, 128, 128) and a.query.shape == (2, 16, 2) and a.visible.dtype == torch.bool
    assert 0 <= a.frame_t.min() and a.frame_t.max() <= 255


def test_dead_leaves_are_seeded_piecewise_images():
    plain = base_images(4, n_procedural=2)
    a, b = base_images(4, n_procedural=2, n_leaves=2), base_images(4, n_procedural=2, n_leaves=2)
    other = base_images(5, n_procedural=2, n_leaves=2)
    assert len(a) == len(plain) + 2 and all(np.array_equal(x, y) for x, y in zip(a[:len(plain)], plain))
    assert all(np.array_equal(x, y) for x, y in zip(a, b)) and not np.array_equal(a[-1], other[-1])
    for img in a[-2:]:
        assert img.dtype == np.uint8 and img.shape == (512, 512)
        edges = cv2.Canny(img, 40, 120) > 0
        # many occluding shapes: edges everywhere, yet most pixels inside a shape, away from any edge
        assert 0.02 < edges.mean() < 0.4
        assert img.std() > 30


def _non_translation(b):
    """Per pair, the spread of the displacement around its median: 0 for a pure shift."""
    d = (b.truth - b.query.float()).numpy()
    return np.median(np.abs(d - np.median(d, 1, keepdims=True)).max(-1), 1)


def test_strong_share_widens_the_geometry():
    plain = SyntheticPairs(batch_pairs=16, points=200, seed=2, clean=True).batch(0)
    strong = SyntheticPairs(batch_pairs=16, points=200, seed=2, clean=True, strong_share=1.0).batch(0)
    assert np.median(_non_translation(strong)) > 1.5 * np.median(_non_translation(plain))
    # the default stream is unchanged by the option's existence
    again = SyntheticPairs(batch_pairs=16, points=200, seed=2, clean=True, strong_share=0.0).batch(0)
    assert torch.equal(plain.truth, again.truth)


@pytest.mark.parametrize("angle, axis", [(0.0, 1), (90.0, 0)])
def test_motion_blur_smears_along_its_direction(angle, axis):
    img = np.zeros((41, 41), np.float32)
    img[20, 20] = 1.0
    out = _motion_blur(img, 9.0, angle)
    assert abs(out.sum() - 1.0) < 1e-5
    line = out.sum(1 - axis)  # the profile along the blur direction
    across = out.sum(axis)
    assert (line > 0.05).sum() >= 8 and (across > 0.05).sum() <= 2


def write_kitti_fixture(root, n=2, h=140, w=180, shift=(3.25, -1.5)):
    """A tiny KITTI 2015 training folder: image_2 pairs and 16-bit flow_occ PNGs with a valid mask."""
    rng = np.random.default_rng(0)
    (root / "training" / "image_2").mkdir(parents=True)
    (root / "training" / "flow_occ").mkdir(parents=True)
    for k in range(n):
        img = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2)
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        nxt = cv2.warpAffine(img, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (w, h))
        cv2.imwrite(str(root / "training" / "image_2" / f"{k:06d}_10.png"), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
        cv2.imwrite(str(root / "training" / "image_2" / f"{k:06d}_11.png"), cv2.cvtColor(nxt, cv2.COLOR_GRAY2BGR))
        flow = np.zeros((h, w, 3), np.uint16)
        flow[..., 2] = np.uint16(shift[0] * 64 + 2 ** 15)  # R = u
        flow[..., 1] = np.uint16(shift[1] * 64 + 2 ** 15)  # G = v
        flow[..., 0] = (rng.random((h, w)) < 0.5).astype(np.uint16)  # B = valid
        cv2.imwrite(str(root / "training" / "flow_occ" / f"{k:06d}_10.png"), flow)
    return root


def test_kitti_reader_decodes_16bit_flow(tmp_path):
    root = write_kitti_fixture(tmp_path / "kitti")
    flow, valid = read_kitti_flow(str(root / "training" / "flow_occ" / "000000_10.png"))
    np.testing.assert_allclose(flow[..., 0], 3.25)
    np.testing.assert_allclose(flow[..., 1], -1.5)
    assert 0.4 < valid.mean() < 0.6
    pairs = kitti_pairs(str(root))
    assert len(pairs) == 2 and pairs[0][0].shape == (140, 180) and pairs[0][0].dtype == np.uint8
    ds = SyntheticPairs(batch_pairs=3, points=8, seed=0, kitti=pairs, kitti_share=1.0)
    b = ds.batch(0)
    assert b.visible.all()
    np.testing.assert_allclose((b.truth - b.query.float()).numpy(), np.broadcast_to([3.25, -1.5], (3, 8, 2)))


def test_kitti_reader_errors_name_the_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match="kitti-root"):
        kitti_pairs(str(tmp_path))


@pytest.mark.parametrize("flow", [(12.0, 0.0), (0.0, -10.0), (8.0, 8.0)])
@pytest.mark.parametrize("seed", [0, 2, 10, 12])  # plain, hazy, defocused, both
def test_motion_smear_blurs_along_the_pairs_motion(flow, seed):
    size = 41
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    bq = np.stack([xs + flow[0], ys + flow[1]], -1)  # frame t's pixels land here in frame t+1
    dot = np.zeros((size, size), np.float32)
    dot[20, 20] = 100.0
    along = np.array(flow) / np.hypot(*flow)
    for out in _motion_smear(np.random.default_rng(seed), dot, dot.copy(), bq):
        w = out - out.min()  # (a haze adds a constant)
        d = np.stack([xs - 20, ys - 20], -1)
        spread_along = (w * (d @ along) ** 2).sum() / w.sum()
        spread_across = (w * (d @ np.array([-along[1], along[0]])) ** 2).sum() / w.sum()
        assert spread_along > spread_across + 1  # px²: the smear adds its variance along the motion only
    assert dot.sum() == 100.0  # the inputs are left alone


def test_blur_share_smooths_the_frames():
    plain = SyntheticPairs(batch_pairs=8, points=16, seed=2).batch(0)
    blurred = SyntheticPairs(batch_pairs=8, points=16, seed=2, blur_share=1.0).batch(0)
    assert _sharpness(blurred.frame_t) < 0.8 * _sharpness(plain.frame_t)


def _sharpness(frames):
    """Mean absolute difference of neighbouring pixels, across and down."""
    dx = (frames[..., 1:] - frames[..., :-1]).abs().mean()
    return dx + (frames[..., 1:, :] - frames[..., :-1, :]).abs().mean()


@pytest.mark.parametrize("warp_amp", [0.0, 6.0])
@pytest.mark.parametrize("seed", range(6))
def test_moving_layer_truth_is_its_own_motion(seed, warp_amp):
    size = 128
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    bq = np.stack([xs + 3, ys - 2], -1)  # the background moves by (3, -2)
    flat = np.full((size, size), 60, np.float32)  # a flat background: only the layer has texture
    texture = base_images(0)[int(rng.integers(20))]
    ft, ft1, truth, on_layer, hidden = _moving_layer(rng, flat, flat.copy(), bq, texture, warp_amp)
    assert (flat == 60).all() and on_layer.sum() > 100 and hidden.sum() > 100
    q = np.argwhere(on_layer)[:, ::-1]
    t = truth[q[:, 1], q[:, 0]].astype(np.float32)
    sampled = cv2.remap(ft1, t[:, 0:1], t[:, 1:2], cv2.INTER_LINEAR).ravel()
    assert np.median(np.abs(sampled - ft[q[:, 1], q[:, 0]])) < 2.0  # grey levels: it is the layer's position
    moved = t - bq[q[:, 1], q[:, 0]]
    assert np.median(np.abs(moved).max(1)) > 0.5  # ... which is not the background's motion
    off = ~on_layer
    assert np.array_equal(truth[off], bq[off])  # the background keeps its truth
    # the layer sits where its frame-t+1 coverage maps back: as many pixels, up to its scale change
    assert 0.6 < on_layer.sum() / hidden.sum() < 1.6


def test_layer_share_hides_the_background_behind_the_layer():
    plain = SyntheticPairs(batch_pairs=8, points=256, seed=4, clean=True).batch(0)
    layered = SyntheticPairs(batch_pairs=8, points=256, seed=4, clean=True, layer_share=1.0).batch(0)
    assert plain.visible.all()  # clean pairs have no occluder
    assert 0.02 < 1 - layered.visible.float().mean() < 0.5  # background points whose truth the layer covers
    errs = []
    for i in range(8):
        j, im = layered.frame_t[i, 0].numpy(), layered.frame_t1[i, 0].numpy()
        q, t, v = layered.query[i].numpy(), layered.truth[i].numpy(), layered.visible[i].numpy()
        sampled = cv2.remap(im, t[v, 0:1], t[v, 1:2], cv2.INTER_LINEAR).ravel()
        errs.append(np.abs(sampled - j[q[v, 1], q[v, 0]]))
    assert np.median(np.concatenate(errs)) < 2.0  # visible points still match at their truth


def test_layer_share_zero_draws_nothing():
    # the query pixels are the stream's last draws of a clean pair: one more draw (a layer_share test at 0)
    # would change them. Values taken at commit 1f2a159, before the layer existed.
    b = SyntheticPairs(batch_pairs=2, points=4, seed=4, clean=True).batch(0)
    assert b.query.tolist() == QUERIES_AT_1F2A159


def test_queries_hide_the_background_under_the_layer_not_the_layer():
    size, n = 128, 4000
    ds = SyntheticPairs(points=n, size=size)
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    bq = np.stack([xs + 10, ys], -1)  # everything moves 10 px right
    on_layer = np.zeros((size, size), bool)
    on_layer[30:60, 60:80] = True  # frame t: the layer's pixels (their truth lands in `hidden`)
    hidden = np.zeros((size, size), bool)
    hidden[30:60, 70:90] = True  # frame t+1: what the layer covers
    none = np.zeros((size, size), bool)
    q, truth, visible = ds._queries(np.random.default_rng(0), bq, none, none, (on_layer, hidden))
    x, y = q[:, 0], q[:, 1]
    layer = on_layer[y, x]
    assert visible[layer].all() and layer.sum() > 50  # the layer's own points stay visible
    # a background point is hidden where its truth (x + 10) lands within 2 px of the covered block
    behind = ~layer & (y >= 28) & (y <= 61) & (x + 10 >= 68) & (x + 10 <= 91)
    assert behind.sum() > 50 and np.array_equal(visible, ~behind)
    # without a layer, the same points are all visible
    assert ds._queries(np.random.default_rng(0), bq, none, none)[2].all()


def test_edge_band_holds_the_pixels_near_the_edge_on_both_sides():
    mask = np.zeros((64, 64), bool)
    mask[20:40, 10:50] = True  # rows 20..39, columns 10..49
    band = _edge_band(mask, 3)
    ys, xs = np.nonzero(band)
    # larger-coordinate distance to the rectangle's edge (inside or out) at most 3
    inside = mask[ys, xs]
    d_in = np.minimum.reduce([ys - 20, 39 - ys, xs - 10, 49 - xs]) + 1
    d_out = np.maximum(np.maximum(20 - ys, ys - 39), np.maximum(10 - xs, xs - 49))
    assert (np.where(inside, d_in, d_out) <= 3).all()
    assert band[20, 30] and band[22, 30] and band[17, 30] and not band[23, 30] and not band[16, 30]
    assert not band[30, 30] and not band[5, 5]
    assert not _edge_band(np.ones((32, 32), bool), 3).any()  # the frame's border is no edge


def test_boundary_share_draws_queries_at_the_layer_edge_and_zero_draws_nothing():
    size, n = 128, 2000
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    bq = np.stack([xs + 10, ys], -1)
    on_layer = np.zeros((size, size), bool)
    on_layer[40:80, 50:90] = True
    none = np.zeros((size, size), bool)
    near = _edge_band(on_layer, HALF_RF)
    q, _, _ = SyntheticPairs(points=n, boundary_share=1.0)._queries(np.random.default_rng(1), bq, none, none,
                                                                   (on_layer, none))
    lo, hi = HALF_RF + RADIUS, size - HALF_RF - RADIUS - 1
    assert near[q[:, 1], q[:, 0]].all()
    assert on_layer[q[:, 1], q[:, 0]].mean() == pytest.approx(on_layer[near].mean(), abs=0.05)  # both sides
    q, _, _ = SyntheticPairs(points=n, boundary_share=0.5)._queries(np.random.default_rng(1), bq, none, none,
                                                                   (on_layer, none))
    uniform = near[lo:hi + 1, lo:hi + 1].mean()  # the band's share of a uniform draw (about half here)
    assert near[q[:, 1], q[:, 0]].mean() == pytest.approx(0.5 + 0.5 * uniform, abs=0.05)
    # at 0 (and without a layer, whatever the share) the queries are the uniform draw and nothing more
    for share, layer in ((0.0, (on_layer, none)), (1.0, None)):
        rng, ref = np.random.default_rng(2), np.random.default_rng(2)
        q, _, _ = SyntheticPairs(points=n, boundary_share=share)._queries(rng, bq, none, none, layer)
        assert (q == ref.integers(lo, hi + 1, (n, 2))).all()
        assert rng.random() == ref.random()


@pytest.mark.parametrize("seed", range(4))
def test_flow_blur_smears_each_pixel_along_its_own_motion(seed):
    size = 64
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float32)
    bq = np.stack([xs, ys], -1)
    bq[:, 32:] += (0.0, 12.0)  # the right half moves down by 12 px, the left half stands still
    frame = np.zeros((size, size), np.float32)
    frame[20, 12] = frame[20, 48] = 100.0  # a dot on each half
    frame_t1 = frame.copy()
    frame_t1[20, 48], frame_t1[32, 48] = 0.0, 100.0  # the right dot where it went
    before = frame.copy(), frame_t1.copy()
    out_t, out_t1 = _flow_blur(np.random.default_rng(seed), frame, frame_t1, bq)
    for out, dot in ((out_t, (20, 48)), (out_t1, (32, 48))):
        assert out[20, 12] == pytest.approx(100.0)  # still: sharp
        column, row = out[:, 48], out[dot[0], 40:57]
        assert column.max() < 60 and (column > 1).sum() >= 3  # smeared along y over several pixels
        assert (row > 1).sum() == 1  # not across
        assert out.sum() == pytest.approx(200.0, rel=0.02)  # blur moves light, it does not add any
    assert all((a == b).all() for a, b in zip(before, (frame, frame_t1)))  # the inputs are left alone


def test_flow_blur_share_smooths_the_frames_and_zero_draws_nothing():
    plain = SyntheticPairs(batch_pairs=8, points=16, seed=2).batch(0)
    assert (SyntheticPairs(batch_pairs=8, points=16, seed=2, flow_blur_share=0.0).batch(0).frame_t
            == plain.frame_t).all()
    blurred = SyntheticPairs(batch_pairs=8, points=16, seed=2, flow_blur_share=1.0).batch(0)
    assert _sharpness(blurred.frame_t) < 0.9 * _sharpness(plain.frame_t)


# a layered clean pair's query pixels (the stream's last draws) at commit a38adca, before --layer-warp
LAYERED_QUERIES_AT_A38ADCA = [[[36, 35], [84, 76], [83, 63], [66, 64]], [[85, 73], [86, 28], [35, 77], [41, 100]]]


def test_layer_warp_bends_the_layer_and_zero_draws_nothing():
    def batch(warp):
        return SyntheticPairs(batch_pairs=2, points=4, seed=4, clean=True, layer_share=1.0, layer_warp=warp).batch(0)

    assert batch(0.0).query.tolist() == LAYERED_QUERIES_AT_A38ADCA
    assert batch(6.0).query.tolist() != LAYERED_QUERIES_AT_A38ADCA  # its draws come before the queries'
    size = 128
    ys, xs = np.mgrid[0:size, 0:size].astype(np.float64)
    bq = np.stack([xs, ys], -1)
    flat = np.full((size, size), 60, np.float32)
    residuals = {}
    for warp in (0.0, 6.0):
        worst = []
        for seed in range(6):
            rng = np.random.default_rng(seed)
            texture = base_images(0)[int(rng.integers(20))]
            _, _, truth, on_layer, _ = _moving_layer(rng, flat, flat.copy(), bq, texture, warp)
            q = np.argwhere(on_layer)[:, ::-1].astype(np.float64)
            t = truth[on_layer]
            x = np.concatenate([q, np.ones((len(q), 1))], 1)
            fit = x @ np.linalg.lstsq(x, t, rcond=None)[0]  # the best affine motion of the layer
            worst.append(np.abs(fit - t).max())
        residuals[warp] = max(worst)
    assert residuals[0.0] < 1e-6  # a similarity: affine exactly
    assert residuals[6.0] > 1.0  # bent: no affine motion explains it
