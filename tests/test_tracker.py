"""DeepTracker: its memory bounds give the same answers as the direct path (point chunks, image
blocks for pairs too large for the feature budget, strip-wise detection), CUDA against the CPU, and
its own argument checks (it is public), fuzzed."""
import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from cvdeeppt import DEFAULTS, MODEL_DEFAULTS, DeepTracker, InputError, load_pretrained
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


def test_points_tracked_on_their_own_without_the_neighbour_logic(pair, points):
    """By default a point's result depends on the other points of the call (neighbour search, fallback,
    regions' votes); with those off, each point is tracked on its own, as by KLT."""
    prev, nxt = pair
    nxt = nxt.copy()
    moved = cv2.warpAffine(prev, np.float32([[1, 0, -25], [0, 1, 9]]), (900, 240), borderMode=cv2.BORDER_REFLECT)
    nxt[60:180, 300:500] = moved[60:180, 300:500]  # a second motion (25 px) over a block
    few = points[:80]
    for kw, alone_only in (({}, False), ({"neighbours": 0, "scale_votes": 0}, True)):  # (neighbours 0: no fallback)
        tracker = DeepTracker(**kw)
        alone = tracker.track(prev, nxt, few, max_level=2)
        among = tracker.track(prev, nxt, points, max_level=2)
        if alone_only:
            np.testing.assert_array_equal(alone.points, among.points[:80])
            np.testing.assert_array_equal(alone.found, among.found[:80])
            np.testing.assert_array_equal(alone.score, among.score[:80])
        else:  # some point moves by over 10 px with the company it keeps
            assert np.abs(alone.points - among.points[:80]).max() > 10


@pytest.mark.parametrize("precision", ["fp32", "mixed"])
def test_tiled_matching_tracks_as_the_gathered_windows(pair, points, precision):
    """``match_tile`` (the windows of a tile's points correlated in one product with the map region they
    cover) gives the gathered windows' results up to the sums' rounding, with points on the image's edges."""
    edge = np.float32([[0, 0], [899, 239], [3, 120], [450, 238], [897, 1]])
    pts = np.concatenate([points, edge])
    gathered = _track(DeepTracker(precision=precision, match_tile=0, dense_pixels=0), pair, pts)
    for tile in (16, 64):
        tracker, calls = DeepTracker(precision=precision, match_tile=tile, tile_dense_pixels=0), []
        by_tiles = tracker._match_tiles
        tracker._match_tiles = lambda *a: (calls.append(len(a[2])), by_tiles(*a))
        tiled = _track(tracker, pair, pts)
        assert calls and max(calls) == len(pts)  # (the first level's search: every point, by tiles)
        close = np.abs(tiled.points - gathered.points).max(1) <= 1e-3
        assert close.mean() >= 0.995 and close[-len(edge):].all(), tile
        assert (tiled.found == gathered.found).mean() >= 0.995


def test_window_buffer_is_per_thread_reused_and_cleared(pair, points):
    import threading

    tracker = DeepTracker(dense_pixels=0, match_tile=0)  # every level gathered through the buffer
    first = _track(tracker, pair, points)
    buf = tracker._scratch.windows
    again = _track(tracker, pair, points)
    assert tracker._scratch.windows is buf  # reused, and reuse changes nothing
    np.testing.assert_array_equal(again.points, first.points)
    seen = []
    thread = threading.Thread(target=lambda: (_track(tracker, pair, points), seen.append(tracker._scratch.windows)))
    thread.start()
    thread.join()
    assert seen and seen[0] is not buf  # another thread, its own block
    tracker.clear_cache()
    assert getattr(tracker._scratch, "windows", None) is None


@pytest.mark.parametrize("max_level", [1, 3])
def test_blocks_on_crops_equal_whole_images(pair, points, max_level):
    """A budget far below this pair's features forces crops; every crop holds the search's reach."""
    whole = DeepTracker()
    blocks = DeepTracker(feature_budget_mb=1)
    h, w = pair[0].shape
    assert blocks._pair_bytes(h, w) > 2**20  # the block path really runs
    guess = points + np.float32([3.0, -2.0])
    for kw in ({}, {"guess": guess}):
        ref = whole.track(*pair, points, max_level=max_level, **kw)
        out = blocks.track(*pair, points, max_level=max_level, **kw)
        # the tower on a crop rounds a few features differently (bf16); the final Lucas-Kanade step
        # may then stop one iteration apart (its eps is 0.01 px)
        np.testing.assert_allclose(out.points, ref.points, atol=1e-3)
        np.testing.assert_array_equal(out.found, ref.found)
        np.testing.assert_allclose(out.score, ref.score, atol=1e-3)


def test_neighbour_flow_is_the_median_of_the_nearest_trusted_others():
    tr = DeepTracker(neighbours=3)
    p = np.array([[0, 0], [1, 0], [2, 0], [3, 0], [100, 0], [101, 0]], np.float64)
    flow = np.array([[1, 1], [2, 2], [3, 3], [50, 50], [-7, 0], [9, 9]], np.float64)
    trusted = np.array([True, True, True, True, True, False])
    out = tr._neighbour_flow(p, flow, trusted)
    np.testing.assert_array_equal(out[0], [3, 3])    # neighbours 1, 2, 3: itself is left out
    np.testing.assert_array_equal(out[3], [2, 2])    # neighbours 2, 1, 0
    np.testing.assert_array_equal(out[5], [3, 3])    # untrusted point 5 is nobody's neighbour
    assert tr._neighbour_flow(p, flow, np.eye(6, dtype=bool)[0]).tolist() == flow.tolist()  # no other
    med, spread = tr._neighbour_flow(p, flow, trusted, with_spread=True)
    np.testing.assert_array_equal(med, out)
    assert spread[0] == 1.0 and spread[3] == 1.0  # |(2,2)-(3,3)|, 0, |(50,50)-(3,3)|: median 1
    assert np.isinf(tr._neighbour_flow(p, flow, np.eye(6, dtype=bool)[0], with_spread=True)[1]).all()
    sub_med, sub_spread = tr._neighbour_flow(p, flow, trusted, with_spread=True, at=np.array([5, 0]))
    np.testing.assert_array_equal(sub_med, med[[5, 0]])
    np.testing.assert_array_equal(sub_spread, spread[[5, 0]])
    # fewer than 3 neighbours cannot agree
    assert np.isinf(DeepTracker(neighbours=2)._neighbour_flow(p, flow, trusted, with_spread=True)[1]).all()
    capped = DeepTracker(neighbours=1, neighbour_pool=2)._neighbour_flow(p, flow, trusted)
    np.testing.assert_array_equal(capped[1], flow[0])  # pool: points 0 and 4 (evenly subsampled)


@pytest.mark.parametrize("budget", [2048.0, 1.0])
def test_neighbours_find_points_beyond_their_own_reach(budget):
    """A 26 px shift without a pyramid: points guessed at zero motion are out of the +-18 px reach,
    and found through the neighbours that were given the motion (on whole images and on crops; the DIS
    hypothesis, which would find them too, off)."""
    img = textured_image(200, 320)
    shift = np.float32([26.0, 3.0])
    nxt = cv2.warpAffine(img, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (320, 200),
                         borderMode=cv2.BORDER_REFLECT)
    rng = np.random.default_rng(1)
    pts = rng.uniform((40, 40), (260, 160), (120, 2)).astype(np.float32)
    guess = pts + shift
    lost = np.arange(0, 120, 6)
    guess[lost] = pts[lost]
    err = {}
    for k in (0, 8):
        r = DeepTracker(neighbours=k, feature_budget_mb=budget, dis_check=0.0).track(img, nxt, pts, guess, max_level=0)
        err[k] = np.abs(r.points[lost] - (pts[lost] + shift)).max(1)
    assert np.median(err[0]) > 5 and np.quantile(err[8], 0.9) < 0.3, err


def test_fallback_places_untrackable_points_by_their_found_neighbours():
    """Points on a blank patch cannot be matched (status 0); the fallback gives them the motion of the
    textured points around it, and changes nothing else (the DIS hypothesis off, which places them too:
    checked last)."""
    img = textured_image(240, 320)
    img[80:160, 110:210] = 128
    shift = np.float32([6.3, -4.6])
    nxt = cv2.warpAffine(img, np.float32([[1, 0, shift[0]], [0, 1, shift[1]]]), (320, 240),
                         borderMode=cv2.BORDER_REFLECT)
    rng = np.random.default_rng(3)
    blank = rng.uniform((130, 100), (190, 140), (20, 2)).astype(np.float32)
    around = np.concatenate([rng.uniform((40, 30), (280, 70), (60, 2)), rng.uniform((40, 170), (280, 210), (60, 2))])
    pts = np.concatenate([blank, around.astype(np.float32)])
    on, off = DeepTracker(dis_check=0.0), DeepTracker(fallback=False, dis_check=0.0)
    r_on, r_off = on.track(img, nxt, pts, max_level=2), off.track(img, nxt, pts, max_level=2)
    err_on = np.abs(r_on.points[:20] - (blank + shift)).max(1)
    err_off = np.abs(r_off.points[:20] - (blank + shift)).max(1)
    assert not r_on.found[:20].any() and r_on.found[20:].mean() > 0.9
    assert np.quantile(err_on, 0.9) < 0.1 and np.median(err_off) > 1.0, (err_on, err_off)
    # without the fallback, the DIS hypothesis places them: a flat patch correlates alike everywhere (NCC
    # 0), so it is dis_agree that moves them, DIS's motion being that of the found points around (the
    # rules: the learned selector off)
    for agree, placed in ((1.0, True), (0.0, False)):
        r_dis = DeepTracker(fallback=False, dis_agree=agree, dis_select=0.0).track(img, nxt, pts, max_level=2)
        err_dis = np.abs(r_dis.points[:20] - (blank + shift)).max(1)
        assert np.quantile(err_dis, 0.9) < 0.3 if placed else np.median(err_dis) > 1.0, err_dis
    # neighbours that disagree (spread above fallback_spread, no affine fit) place nobody
    strict = DeepTracker(fallback_spread=0.0, fallback_affine=0.0, dis_check=0.0)
    flow, spread = strict._neighbour_flow(pts.astype(np.float64), (r_on.points - pts).astype(np.float64),
                                          r_on.found, with_spread=True)
    r_strict = strict.track(img, nxt, pts, max_level=2)
    moved = spread[:20] <= 0.0
    np.testing.assert_array_equal(r_strict.points[:20][~moved], r_off.points[:20][~moved])
    np.testing.assert_array_equal(r_on.found, r_off.found)
    np.testing.assert_array_equal(r_on.score, r_off.score)
    kept = (r_on.score >= on.options["trust_threshold"]) | r_on.found  # trusted or found: their own match stands
    np.testing.assert_array_equal(r_on.points[kept], r_off.points[kept])


def test_coarse_to_fine_visits_every_level_step_th_level_and_computes_only_those(pair, points):
    default = DeepTracker()
    assert [default._levels(t) for t in range(5)] == [[0], [1, 0], [2, 0], [3, 2, 0], [4, 3, 2, 0]]
    old = DeepTracker(level_step=2, coarse_floor=1)  # the defaults before coarse_floor
    assert [old._levels(t) for t in range(6)] == [[0], [1, 0], [2, 0], [3, 1, 0], [4, 2, 0], [5, 3, 1, 0]]
    assert DeepTracker(coarse_floor=1)._levels(3) == [3, 2, 1, 0] and DeepTracker(level_step=5)._levels(3) == [3, 0]
    assert DeepTracker(level_step=2, coarse_floor=2)._levels(3) == [3, 0]
    # the top is searched whatever the floor
    assert DeepTracker(coarse_floor=4)._levels(3) == [3, 0] and DeepTracker(coarse_floor=4)._levels(1) == [1, 0]
    for kw, computed in (({}, [0, 2, 3]), ({"level_step": 2, "coarse_floor": 1}, [0, 1, 3])):
        tracker = DeepTracker(fb_check=0.0, **kw)
        tracker.track(pair[0], pair[1], points, max_level=3)
        assert sorted(tracker.pyramid(pair[0]).features) == sorted(tracker.pyramid(pair[1]).features) == computed


def _misplaced(pair, points):
    """The pair's points, their truth, those away from the reflected border, and estimates of which every
    other one is (6, -4) px off."""
    p = points.astype(np.float64)
    truth = p * 1.01 + (3.5, -2.0)  # the pair's warp
    inner = (np.abs(truth - (450, 120)) < (420, 90)).all(1)
    est = truth.astype(np.float32)
    est[::2] += (6.0, -4.0)
    return p, truth, inner, est


def test_dis_hypothesis_moves_misplaced_points_to_a_consistent_dense_flow_and_leaves_right_ones(pair, points):
    prev, nxt = pair
    p, truth, inner, est = _misplaced(pair, points)
    out = DeepTracker()._dis_hypothesis(prev, nxt, p, est, (21, 21))  # (on by default)
    err = np.abs(out - truth).max(1)
    wrong, right = np.zeros(len(p), bool), np.zeros(len(p), bool)
    wrong[::2], right[1::2] = inner[::2], inner[1::2]
    assert np.mean(err[wrong] < 0.5) > 0.95 and np.mean(err[right] < 0.1) > 0.99
    assert np.mean((out[right] == est[right]).all(1)) > 0.95  # (a right point mostly stays exactly where it was)
    assert np.array_equal(est[1::2], truth[1::2].astype(np.float32))  # the input is not modified
    strict = DeepTracker(dis_margin=2.0)._dis_hypothesis(prev, nxt, p, est, (21, 21))  # gains < 2
    np.testing.assert_array_equal(strict, est)
    # whatever the NCC, DIS's motion wins where it is nearer the found neighbours' motion (by dis_agree)
    found = np.zeros(len(p), bool)
    found[1::2] = True  # the right points
    smooth = DeepTracker(dis_margin=2.0)._dis_hypothesis(prev, nxt, p, est, (21, 21), found)
    err = np.abs(smooth - truth).max(1)
    assert np.mean(err[wrong] < 0.5) > 0.95 and np.mean((smooth[right] == est[right]).all(1)) > 0.95
    for off in ({"dis_agree": 0.0}, {"neighbours": 0}, {"dis_agree": 7.0}):  # (the misplaced are 6 px off)
        np.testing.assert_array_equal(DeepTracker(dis_margin=2.0, **off)._dis_hypothesis(
            prev, nxt, p, est, (21, 21), found), est)


def test_dis_hypothesis_leaves_points_whose_patch_is_saturated(pair, points):
    """A specular highlight stays where it is while the surface moves: no DIS move where the point's
    patch (or DIS's) holds a pixel at dis_saturation or above."""
    prev, nxt = (np.minimum(img, 240) for img in pair)  # (the texture reaches 253 in places)
    p, truth, inner, est = _misplaced(pair, points)
    lit = np.zeros(len(p), bool)
    lit[::4] = inner[::4]  # half the misplaced points get a saturated pixel 4 px from them in frame t
    glint = prev.copy()
    at = np.rint(p[lit] + (4, 0)).astype(int)
    glint[at[:, 1], at[:, 0]] = 255
    dark = np.zeros(len(p), bool)
    dark[2::4] = inner[2::4]  # the other misplaced points, far enough from every glint to have none
    far = np.abs(p[dark][:, None] - p[lit][None]).max(2).min(1) > 12
    for saturation, stays in ((250, True), (256, False)):
        out = DeepTracker(dis_saturation=saturation)._dis_hypothesis(glint, nxt, p, est, (21, 21))
        kept = (out == est).all(1)
        assert np.mean(kept[lit]) > 0.99 if stays else np.mean(kept[lit]) < 0.05
        assert np.mean(kept[dark][far]) < 0.05
    with pytest.raises(InputError, match="dis_saturation"):
        DeepTracker(dis_saturation=257)


def test_dis_hypothesis_keeps_status_and_score_and_pads_small_images(pair, points):
    prev, nxt = pair
    on, off = DeepTracker().track(prev, nxt, points), DeepTracker(dis_check=0.0).track(prev, nxt, points)
    np.testing.assert_array_equal(on.found, off.found)
    np.testing.assert_array_equal(on.score, off.score)
    # OpenCV's DIS rejects images under about 9 px and crashes on some under 16 px high: padded to 32 px
    res = DeepTracker().track(prev[100:112], nxt[100:112], points[:20] % (899, 11), max_level=0)
    assert res.points.shape == (20, 2)
    for rows in (16, 24):  # and it still moves misplaced points there (the frames' rows 100 on)
        p = np.stack([np.linspace(20, 860, 100), np.full(100, rows / 2)], 1)
        truth = (p + (0, 100)) * 1.01 + (3.5, -2.0) - (0, 100)  # the pair's warp, in the strip
        est = truth.copy()
        est[::2] += (6.0, -4.0)
        out = DeepTracker()._dis_hypothesis(prev[100:100 + rows], nxt[100:100 + rows], p, est, (21, 21))
        err = np.abs(out - truth).max(1)
        assert np.mean(err[::2] < 0.5) > 0.9 and np.mean(err[1::2] < 0.1) > 0.99


def test_backward_pass_searches_no_initial_window(pair, points, monkeypatch):
    tracker = DeepTracker(neighbours=0, keep_initial=True, scales=())
    seen = []
    chunk = tracker._deep_chunk
    monkeypatch.setattr(tracker, "_deep_chunk", lambda *a: seen.append(a[6]) or chunk(*a))  # keep_initial
    tracker.track(pair[0], pair[1], points, max_level=1)
    assert seen == [True, False]  # forward with the initial-guess window, backward without
    # and without it, each visited level searches one window per point chunk
    prev_pyr, next_pyr = tracker.pyramid(pair[0]), tracker.pyramid(pair[1])
    p = points.astype(np.float64)
    search, calls = tracker._search, []
    monkeypatch.setattr(tracker, "_search", lambda *a: calls.append(1) or search(*a))
    for keep, more in ((False, False), (True, True)):
        calls.clear()
        chunk(prev_pyr, next_pyr, p, np.zeros_like(p), [], 3, keep)
        assert (len(calls) > len(tracker._levels(3))) == more, calls


def _zoomed(factor, h=240, w=320):
    """Frame t and frame t + 1 = frame t zoomed by ``factor`` about its centre (and shifted), with good
    points and their exact positions in frame t + 1."""
    img = textured_image(h, w, 1)
    m = cv2.getRotationMatrix2D((w / 2, h / 2), 0.0, factor)
    m[:, 2] += (2.7, -1.9)
    nxt = cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    pts = cv2.goodFeaturesToTrack(img, 400, 0.01, 6).reshape(-1, 2)
    truth = pts @ m[:, :2].T + m[:, 2]
    lo, hi = 20, np.array([w, h]) - 20
    keep = ((truth >= lo) & (truth < hi)).all(1) & ((pts >= lo) & (pts < hi)).all(1)
    return img, nxt, pts[keep].astype(np.float32), truth[keep]


@pytest.mark.parametrize("model", ["deeppt", "deeppt_fast"])
def test_scale_search_finds_points_on_a_zoomed_image(model):
    """Frame t + 1 is frame t shrunk to 0.7: the plain search loses many points; searching the
    low-score ones with frame t resized (``scales``) finds more of them, and leaves the others alone.
    (The fallback's affine fit and the DIS hypothesis, which place many of the points the plain search
    loses, are off in both.)"""
    img, nxt, pts, truth = _zoomed(0.7)
    on = DeepTracker(model, fallback_affine=0.0, dis_check=0.0)
    off = DeepTracker(model, scales=(), fallback_affine=0.0, dis_check=0.0)
    r_on, r_off = on.track(img, nxt, pts, max_level=3), off.track(img, nxt, pts, max_level=3)
    right_on = np.linalg.norm(r_on.points - truth, axis=1) <= 3
    right_off = np.linalg.norm(r_off.points - truth, axis=1) <= 3
    assert len(pts) > 100 and right_on.mean() >= right_off.mean() + 0.05, (right_on.mean(), right_off.mean())
    # points whose own match scored at the threshold are not searched again: they stay where they went
    kept = r_off.score >= off.options["trust_threshold"]
    assert kept.sum() > 20
    np.testing.assert_array_equal(r_on.points[kept], r_off.points[kept])
    # a match of resized features stands only where it is found: more points found, as often right
    assert r_on.found.sum() > r_off.found.sum() and right_on[r_on.found].mean() >= right_off[r_off.found].mean()


@pytest.mark.parametrize("model", ["deeppt", "deeppt_fast"])
def test_refinement_does_not_slide_zoomed_points_away(model):
    """Under a zoom to 0.8 the matcher places the points, and the translation-only Lucas-Kanade step can
    slide them a few px onto a minimum it confirms both ways; the matcher's logit there vetoes it (the DIS
    hypothesis, which would bring some of them back, off)."""
    img, nxt, pts, truth = _zoomed(0.8)
    checked = DeepTracker(model, dis_check=0.0).track(img, nxt, pts, max_level=3)
    free = DeepTracker(model, refine_logit_drop=1e9, dis_check=0.0).track(img, nxt, pts, max_level=3)
    right_checked = np.linalg.norm(checked.points - truth, axis=1) <= 3
    right_free = np.linalg.norm(free.points - truth, axis=1) <= 3
    assert right_checked.mean() >= right_free.mean() + 0.05, (right_checked.mean(), right_free.mean())
    assert right_checked[checked.found].mean() >= 0.95


def test_logit_at_is_the_matchers_correlation_bilinear():
    tracker = DeepTracker()
    img = textured_image(60, 90, 3)
    nxt = np.roll(img, 2, axis=1)
    prev_pyr, next_pyr = tracker.pyramid(img), tracker.pyramid(nxt)
    a, b = tracker.features(prev_pyr, 0).float(), tracker.features(next_pyr, 0).float()
    p = np.array([[20.0, 30.0], [40.3, 10.0]])  # the second one's query pixel is (40, 10)
    pos = np.array([[22.0, 31.0], [45.8, 12.0]])  # at (22, 31); half-way between (45, 12) and (46, 12)
    got = tracker._logit_at(prev_pyr, next_pyr, p, pos)
    want = [float(a[30, 20] @ b[31, 22]), float(a[10, 40] @ (b[12, 45] + b[12, 46])) / 2]
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
    # without a cached map (pairs tracked on crops) the vectors come from their patches
    bare_prev, bare_next = type(prev_pyr)(img), type(next_pyr)(nxt)
    np.testing.assert_allclose(tracker._logit_at(bare_prev, bare_next, p, pos), got, rtol=0.05, atol=0.5)


def test_scaled_queries_are_the_dense_features_of_the_resized_image():
    tracker = DeepTracker()
    img = textured_image(60, 90, 2)
    pyr = tracker.pyramid(img).rescaled(0.8)
    assert pyr.levels[0].shape == (48, 72) and pyr.factor == (0.8, 0.8)
    assert tracker.pyramid(img).rescaled(0.8) is pyr  # made once, kept with its pyramid
    q = np.array([[0, 0], [71, 47], [3, 40], [35, 20], [70, 1]], np.float64)  # corners: the reflect padding
    dense = tracker.features(pyr, 0)[q[:, 1].astype(int), q[:, 0].astype(int)]
    torch.testing.assert_close(tracker._patch_features(pyr.levels[0], q).float(), dense.float(), atol=2e-2,
                               rtol=2e-2)


def test_scaled_queries_on_crops_equal_whole_images():
    img, nxt, pts, _ = _zoomed(0.72, 200, 420)
    whole, blocks = DeepTracker(), DeepTracker(feature_budget_mb=1)
    assert blocks._pair_bytes(200, 420) > 2**20  # the block path really runs
    won = []
    search = blocks._scale_search
    blocks._scale_search = lambda *a: (lambda r: won.append((r[3] != 1).sum()) or r)(search(*a))
    ref, out = whole.track(img, nxt, pts, max_level=3), blocks.track(img, nxt, pts, max_level=3)
    assert sum(won) > 10  # and the scale search with it, on crops
    # the tower on a crop rounds a few features differently (bf16): a decision at a threshold may flip
    assert (np.abs(out.points - ref.points).max(1) <= 1e-3).mean() >= 0.99
    assert (out.found != ref.found).mean() <= 0.01


def _half_zoomed(factor, h=240, w=480):
    """A low-contrast, noisy frame t whose left half shrinks by ``factor`` about its centre in frame
    t + 1 while its right half shifts (and gets noisier, so that some of its points score low too):
    points well inside either part, their exact positions, and which part they are in (True: the
    zoomed one)."""
    img = 128 + (textured_image(h, w, 1).astype(np.float32) - 128) * 0.5
    zoom = np.array([[factor, 0, w / 4 * (1 - factor) + 2.7], [0, factor, h / 2 * (1 - factor) - 1.9]])
    shift = np.array([[1, 0, 3.3], [0, 1, 1.2]])
    warp = [cv2.warpAffine(img, m, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
            for m in (zoom, shift)]
    rng = np.random.default_rng(1)
    noise = np.where(np.arange(w) < w // 2, 1.0, 12.0)
    a, b = (np.clip(x + rng.normal(0, 1, x.shape) * sd, 0, 255).astype(np.uint8)
            for x, sd in ((img, 1.0), (np.where(np.arange(w) < w // 2, *warp), noise)))
    pts = cv2.goodFeaturesToTrack(a, 600, 0.01, 6).reshape(-1, 2)
    zoomed = pts[:, 0] < 0.4 * w
    truth = np.where(zoomed[:, None], pts @ zoom[:, :2].T + zoom[:, 2], pts @ shift[:, :2].T + shift[:, 2])
    size = np.array([w, h])
    keep = ((truth >= 20) & (truth < size - 20)).all(1) & ((pts >= 20) & (pts < size - 20)).all(1)
    keep &= np.where(zoomed, truth[:, 0] < w / 2 - 30, pts[:, 0] > w / 2 + 30)  # off the seam in both frames
    return a, b, pts[keep].astype(np.float32), truth[keep], zoomed[keep]


@pytest.mark.parametrize("model", ["deeppt", "deeppt_fast"])
def test_a_region_votes_for_its_factor(model):
    """Where most of a region's points are matched reliably only with frame t resized (a dim surface
    shrinking to 0.65), the region's factor places its low-score points, found or not; a region that
    only shifts is left exactly as it was, its low-score points included."""
    img, nxt, pts, truth, zoomed = _half_zoomed(0.65)
    # (without the fallback's affine fit, which places many of those points too)
    on = DeepTracker(model, fallback_affine=0.0).track(img, nxt, pts, max_level=3)
    off = DeepTracker(model, scale_votes=0, fallback_affine=0.0).track(img, nxt, pts, max_level=3)
    right_on = np.linalg.norm(on.points - truth, axis=1) <= 3
    right_off = np.linalg.norm(off.points - truth, axis=1) <= 3
    assert zoomed.sum() > 100 and (~zoomed).sum() > 100
    assert (off.score[~zoomed] < DEFAULTS["trust_threshold"]).sum() >= 10  # the shifted half has some too
    assert right_on[zoomed].mean() >= right_off[zoomed].mean() + 0.05, (right_on[zoomed].mean(),
                                                                         right_off[zoomed].mean())
    assert right_on[on.found].mean() >= min(0.95, right_off[off.found].mean())
    np.testing.assert_array_equal(on.points[~zoomed], off.points[~zoomed])
    np.testing.assert_array_equal(on.found[~zoomed], off.found[~zoomed])


def test_a_packaged_models_own_defaults_replace_defaults_and_the_callers_options_replace_both():
    from cvdeeppt.tracker import _check_options
    from cvdeeppt.weights import WEIGHTS

    assert set(MODEL_DEFAULTS) == set(WEIGHTS)
    for name, own in MODEL_DEFAULTS.items():
        assert set(own) <= set(DEFAULTS) and all(own[k] != DEFAULTS[k] for k in own), name
        _check_options(own)  # each a valid value of its option
        options = DeepTracker(name).options
        assert all(options[k] == own.get(k, v) for k, v in DEFAULTS.items()), name
    assert DeepTracker("deeppt_fast").options["scale_votes"] == MODEL_DEFAULTS["deeppt_fast"]["scale_votes"] != 32
    assert DeepTracker("deeppt_fast", scale_votes=32).options["scale_votes"] == 32
    # an instance of the packaged weights tracks as their name; other weights take DEFAULTS
    assert DeepTracker(load_pretrained("deeppt_fast")).options["scale_votes"] == MODEL_DEFAULTS["deeppt_fast"][
        "scale_votes"]
    other = load_pretrained("deeppt_fast")
    with torch.no_grad():
        next(other.parameters()).mul_(1.01)
    assert DeepTracker(other).options["scale_votes"] == DEFAULTS["scale_votes"]

def test_repr_names_the_model_device_precision_and_only_the_changed_options():
    plain = "DeepTracker('deeppt', device='cpu', precision='fp32' (float32))"
    assert repr(DeepTracker("deeppt", precision="fp32")) == plain
    r = repr(DeepTracker("deeppt_fast", precision="mixed", dis_fine=0, scales=[0.7, 1.4]))
    assert r.startswith("DeepTracker('deeppt_fast', device='cpu', precision='mixed' (float32, maps float16), "), r
    assert "dis_fine=0" in r and "scales=(0.7, 1.4)" in r
    # the model's own default (deeppt_fast's scale_votes 64) is no change; DEFAULTS' value for it is one
    assert "scale_votes" not in repr(DeepTracker("deeppt_fast"))
    assert "scale_votes=32" in repr(DeepTracker("deeppt_fast", scale_votes=32))
    other = load_pretrained("deeppt_fast")
    with torch.no_grad():
        next(other.parameters()).mul_(1.01)
    assert repr(DeepTracker(other)).startswith("DeepTracker(DeepPT(channels=16, out_channels=32) (own weights), ")



def test_nearest_points_put_each_point_first_then_the_others_nearest_first():
    tracker = DeepTracker()
    p = np.array([[0, 0], [1, 0], [5, 0], [0, 0.5], [10, 10]], np.float64)
    np.testing.assert_array_equal(tracker._nearest(p, np.array([0, 4]), 3), [[0, 3, 1], [4, 2, 1]])
    np.testing.assert_array_equal(tracker._nearest(p, np.array([2]), 32), [[2, 1, 0, 3, 4]])  # all there are
    np.testing.assert_array_equal(tracker._nearest(p[:1], np.array([0]), 32), [[0]])
    dup = np.array([[3, 3], [3, 3], [9, 9]], np.float64)  # a point at another's place is another point
    np.testing.assert_array_equal(tracker._nearest(dup, np.array([0, 1]), 2), [[0, 1], [1, 0]])
    pooled = DeepTracker(neighbour_pool=2)  # candidates: points 0 and 4 (evenly subsampled)
    np.testing.assert_array_equal(pooled._nearest(p, np.array([0, 2]), 3), [[0, 4], [2, 0]])


def test_weak_matches_need_their_trusted_neighbours_agreement():
    tracker = DeepTracker()
    p = np.array([[10, 10], [12, 10], [10, 12], [12, 12], [11, 11], [11, 13], [13, 11]], np.float64)
    est = p + [3.0, 0.0]  # all move by (3, 0) ...
    est[4] += [4.5, 0.0]  # ... but a weak one that went 4.5 px further: doubted
    est[5] += [-3.5, 2.0]  # a weak one within 4 px of its neighbours: kept
    est[6] += [9.0, 9.0]  # a trusted one that went far: trusted points are not checked
    sc = np.array([0.9, 0.9, 0.9, 0.9, 0.6, 0.6, 0.9], np.float32)
    on_border, eig = np.zeros(len(p), bool), np.ones(len(p))
    found = np.ones(len(p), bool)
    doubted = tracker._doubted(p, est, sc, on_border, eig, found, 1e-4)
    np.testing.assert_array_equal(doubted, [False, False, False, False, True, False, False])
    assert not tracker._doubted(p, est, sc, on_border, eig, found & (np.arange(7) != 4), 1e-4).any()  # found only
    assert not DeepTracker(weak_check=0.0)._doubted(p, est, sc, on_border, eig, found, 1e-4).any()


def test_weak_check_only_withdraws_status(pair, points):
    """Off or on, the points go to the same places where they are found; on, some weak ones lose their
    status but stay where they went (a high trust_threshold and a tight check, so that some do)."""
    kw = dict(trust_threshold=0.95, dis_check=0.0)  # (the DIS hypothesis's learned choice reads the status)
    on = DeepTracker(weak_check=0.1, **kw).track(pair[0], pair[1], points, max_level=1)
    off = DeepTracker(weak_check=0.0, **kw).track(pair[0], pair[1], points, max_level=1)
    assert not (on.found & ~off.found).any()
    np.testing.assert_array_equal(on.points[on.found], off.points[on.found])
    lost = off.found & ~on.found
    assert lost.sum() > 10
    np.testing.assert_array_equal(on.points[lost], off.points[lost])


def _zoomed_112(img):
    """``img`` zoomed by 1.12 about its centre and shifted by (3, -2): the pair and the affine map."""
    h, w = img.shape
    m = np.float32([[1.12, 0, 3.0 - 0.06 * w], [0, 1.12, -2.0 - 0.06 * h]])
    return cv2.warpAffine(img, m, (w, h), borderMode=cv2.BORDER_REFLECT), m


def _hole_and_ring(seed):
    """20 points in a hole (130-190 x 100-140 of a 320x240 image), 130 around it, 20 to 80 px away."""
    rng = np.random.default_rng(seed)
    hole = rng.uniform((130, 100), (190, 140), (20, 2))
    ring = np.concatenate([rng.uniform((50, 40), (270, 70), (50, 2)), rng.uniform((50, 170), (270, 200), (50, 2)),
                           rng.uniform((60, 80), (95, 160), (15, 2)), rng.uniform((225, 80), (260, 160), (15, 2))])
    return np.concatenate([hole, ring]).astype(np.float32)


def test_fallback_fits_an_affine_motion_where_the_surface_zooms():
    """A blank patch in a pair zoomed by 1.12, with the median motion off (``fallback_spread=0``): the
    found points around it fit an affine motion, which places the blank points; found and trusted
    points are the same without it (``fallback_affine=0``: the blank points stay where their own match
    went). The DIS hypothesis, which places them too, is off in both."""
    img = textured_image(240, 320)
    img[80:160, 110:210] = 128
    nxt, m = _zoomed_112(img)
    pts = _hole_and_ring(5)
    truth = pts @ m[:, :2].T + m[:, 2]
    on = DeepTracker(fallback_spread=0.0, dis_check=0.0)
    off = DeepTracker(fallback_spread=0.0, fallback_affine=0.0, dis_check=0.0)
    r_on, r_off = on.track(img, nxt, pts, max_level=2), off.track(img, nxt, pts, max_level=2)
    err_on = np.abs(r_on.points[:20] - truth[:20]).max(1)
    err_off = np.abs(r_off.points[:20] - truth[:20]).max(1)
    assert not r_on.found[:20].any() and np.abs(r_on.points[20:] - truth[20:]).max(1).mean() < 0.5
    # (the neighbours' own errors, a few tenths of a px, grow with the distance the fit reaches over)
    assert np.median(err_on) < 1.0 and np.quantile(err_on, 0.9) < 2.0 and np.median(err_off) > 2.0, (err_on, err_off)
    np.testing.assert_array_equal(r_on.found, r_off.found)
    np.testing.assert_array_equal(r_on.score, r_off.score)
    kept = (r_on.score >= on.options["trust_threshold"]) | r_on.found
    assert kept[20:].mean() > 0.9
    np.testing.assert_array_equal(r_on.points[kept], r_off.points[kept])


def test_fallback_takes_the_guess_the_matcher_prefers(monkeypatch):
    """Where both the median and the affine motion of a hole's neighbours apply, on a textured pair
    zoomed by 1.12 (unrefined guesses): the affine one, exact, has the higher logit and wins; without
    it, or where the logits tie, the median motion, which misses by pixels, stands."""
    img = textured_image(240, 320)
    nxt, m = _zoomed_112(img)
    p = _hole_and_ring(6).astype(np.float64)
    truth = p @ m[:, :2].T + m[:, 2]
    found = np.arange(len(p)) >= 20
    est = np.where(found[:, None], truth, p).astype(np.float32)  # the hole's own matches: nowhere
    sc = np.where(found, 0.9, 0.1).astype(np.float32)
    kw = dict(win_size=(21, 21), criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
              min_eig_threshold=1e-4)
    both = DeepTracker(refine=False, fallback_spread=100.0, fallback_affine=100.0)
    median = DeepTracker(refine=False, fallback_spread=100.0, fallback_affine=0.0)
    err_both = np.abs(both._fallback(img, nxt, p, est, found, sc, **kw)[:20] - truth[:20]).max(1)
    err_median = np.abs(median._fallback(img, nxt, p, est, found, sc, **kw)[:20] - truth[:20]).max(1)
    assert np.median(err_median) > 2.0 and np.quantile(err_both, 0.9) < 0.2, (err_both, err_median)
    # refined, each guess by Lucas-Kanade on fallback_levels levels, near the truth (the zoom biases its
    # translation-only step by tenths of a px)
    refined, levels = DeepTracker(fallback_spread=100.0, fallback_affine=100.0), []
    plain = refined._refine
    monkeypatch.setattr(refined, "_refine", lambda *a, **k: levels.append(k.get("levels")) or plain(*a, **k))
    err = np.abs(refined._fallback(img, nxt, p, est, found, sc, **kw)[:20] - truth[:20]).max(1)
    assert levels == [1, 1] and np.median(err) < 0.3, (levels, err)
    monkeypatch.setattr(both, "_logit_at", lambda prev_pyr, next_pyr, p, pos: np.zeros(len(p)))  # a tie
    np.testing.assert_array_equal(both._fallback(img, nxt, p, est, found, sc, **kw),
                                  median._fallback(img, nxt, p, est, found, sc, **kw))


def test_neighbour_affine_recovers_an_affine_flow():
    """The fit recovers an affine flow from found points only, needs 5 of them, refuses a gradient over
    1 px per px, and gives no gradient across a line of neighbours."""
    tracker = DeepTracker()
    rng = np.random.default_rng(1)
    p = rng.uniform(0, 200, (300, 2))
    a, t = np.array([[0.1, -0.05], [0.08, 0.12]]), np.array([4.0, -3.0])
    flow = p @ a.T + t
    found = np.ones(len(p), bool)
    found[::3] = False  # fitted to found points only: the others' flow is noise
    flow[~found] += rng.normal(0, 50, (int((~found).sum()), 2))
    at = np.arange(0, len(p), 3)
    pred, residual = tracker._neighbour_affine(p, flow, found, at)
    np.testing.assert_allclose(pred, p[at] @ a.T + t, atol=0.05)
    assert residual.max() < 0.1
    for n, fits in ((4, False), (5, True)):  # found points other than the points of ``at``
        few = np.zeros(len(p), bool)
        few[1:3 * n:3] = True
        _, residual = tracker._neighbour_affine(p, flow, few, at[:5])
        assert (np.isfinite(residual).all() if fits else np.isinf(residual).all()), (n, residual)
    steep = p @ np.array([[1.5, 0.0], [0.0, 0.2]]).T  # a motion that grows 1.5 px per px
    _, residual = tracker._neighbour_affine(p, steep, found, at)
    assert np.isinf(residual).all()
    line = np.array([[x, 50.0] for x in range(0, 80, 10)] + [[35.0, 70.0]])  # 8 found on a line, one off it
    flow_line = line @ a.T + t
    on_line = np.arange(len(line)) < 8
    pred, residual = tracker._neighbour_affine(line, flow_line, on_line, np.array([8]))
    along = np.array([35.0, 50.0]) @ a.T + t  # the line's motion where the point projects on it
    np.testing.assert_allclose(pred[0], along, atol=0.01)
    assert residual[0] < 0.01


def test_the_fallback_leaves_kept_points_where_they_are(pair, points):
    tracker = DeepTracker()
    p = points.astype(np.float64)
    est = (p + 3.0).astype(np.float32)
    found, sc = np.zeros(len(p), bool), np.zeros(len(p), np.float32)
    found[::2] = True  # neighbours for the others, all not found (and gone elsewhere)
    est[1::2] -= 8.0
    sc[1::4] = 0.8  # of those, trusted ones (at trust_threshold 0.75)
    sc[3::4] = 0.6  # and ones found-worthy by their score alone (score_threshold 0.5): not trusted
    kw = dict(win_size=(21, 21), criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01),
              min_eig_threshold=1e-4)
    moved = tracker._fallback(pair[0], pair[1], p, est, found, sc, **kw)
    assert (np.abs(moved[3::4] - est[3::4]).max(1) > 0).mean() > 0.5  # untrusted and not found: moved
    np.testing.assert_array_equal(moved[::2], est[::2])  # found points never move
    np.testing.assert_array_equal(moved[1::4], est[1::4])  # nor trusted ones
    keep = np.ones(len(p), bool)
    np.testing.assert_array_equal(tracker._fallback(pair[0], pair[1], p, est, found, sc, keep=keep, **kw), est)


def test_scale_threshold_gates_the_resized_matches():
    """Out of reach (2 > any score), no resized match stands (with the regions' votes off, whose
    matches stand without it): the positions and scores are the plain search's (without the backward
    check, whose own pass takes resized matches on score alone, and the fallback), and so is the status
    except where a resized match was turned down."""
    img, nxt, pts, _ = _zoomed(0.75, 120, 160)
    kw = dict(fb_check=0.0, fallback=False, scale_votes=0, dis_check=0.0)  # (the DIS choice reads the score)
    plain = DeepTracker(scales=(), **kw).track(img, nxt, pts, max_level=3)
    gated = DeepTracker(scale_threshold=2.0, **kw).track(img, nxt, pts, max_level=3)
    free = DeepTracker(**kw).track(img, nxt, pts, max_level=3)
    # votes out of reach too: the same answer as with them off
    unvoted = DeepTracker(scale_threshold=2.0, scale_margin=1e9, **{**kw, "scale_votes": 32}).track(
        img, nxt, pts, max_level=3)
    np.testing.assert_array_equal(unvoted.points, gated.points)
    np.testing.assert_array_equal(unvoted.found, gated.found)
    np.testing.assert_array_equal(gated.points, plain.points)
    np.testing.assert_array_equal(gated.score, plain.score)
    # a point whose resized match was turned down is not found, whatever its own score (so only points
    # searched again, under trust_threshold, can lose their status); the others' status is the plain one's
    differs = gated.found != plain.found
    assert differs.any()  # this pair has such points (found at scale 1 with a score under trust_threshold)
    assert not (differs & (plain.score >= DEFAULTS["trust_threshold"])).any() and not gated.found[differs].any()
    assert free.found.sum() > plain.found.sum()


def test_feature_strips_equal_one_strip(pair):
    one = DeepTracker()
    many = DeepTracker(tile_pixels=900 * 17)  # strips of 17 rows
    for level in (0, 1):
        a, b = one.features(one.pyramid(pair[0]), level), many.features(many.pyramid(pair[0]), level)
        assert a.shape == b.shape and a.is_contiguous() and b.is_contiguous()
        torch.testing.assert_close(a.float(), b.float(), atol=1e-2, rtol=1e-2)


def test_lazy_maps_track_as_whole_maps_and_compute_only_the_tiles_searched(pair, points):
    """``lazy_tile``: for few points a level's map is computed only on the tiles the searches reach (the
    rest zeros), their vectors the whole map's (valid convolutions), so the results are those of whole
    maps; asking for the whole map computes the rest; many points take the whole map at once."""
    few = points[:12]
    whole, lazy = DeepTracker(lazy_tile=0), DeepTracker()
    ref, out = _track(whole, pair, few), _track(lazy, pair, few)
    np.testing.assert_allclose(out.points, ref.points, atol=1e-4)
    np.testing.assert_array_equal(out.found, ref.found)
    np.testing.assert_allclose(out.score, ref.score, atol=1e-5)
    assert not whole.pyramid(pair[1]).missing
    t = DEFAULTS["lazy_tile"]
    for img in pair:
        pyr, full = lazy.pyramid(img), whole.features(whole.pyramid(img), 0).float()
        missing = pyr.missing[0]
        assert 0.3 < missing.mean() < 1.0  # level 0 by tiles (level 1, 120 x 450, whole: 12 windows reach most)
        done = torch.from_numpy(np.repeat(np.repeat(~missing, t, 0), t, 1)[:240, :900])
        partial = pyr.features[0].float()
        torch.testing.assert_close(partial[done], full[done], atol=1e-4, rtol=1e-4)
        assert (partial[~done] == 0).all()
        torch.testing.assert_close(lazy.features(pyr, 0).float(), full, atol=1e-4, rtol=1e-4)
        assert 0 not in pyr.missing
    many = DeepTracker()
    _track(many, pair, points)
    assert not many.pyramid(pair[0]).missing and not many.pyramid(pair[1]).missing
    # no box: nothing computed yet, the map all zeros and all missing
    empty = DeepTracker()
    pyr = empty.pyramid(pair[0])
    fmap = empty.features(pyr, 0, np.zeros((0, 4), np.int64))
    assert fmap.shape == full.shape and not fmap.any() and pyr.missing[0].all()
    # a share of 0: the whole map at the first search
    eager = DeepTracker(lazy_share=0.0)
    _track(eager, pair, few)
    assert not eager.pyramid(pair[1]).missing


def test_touched_tiles_are_those_the_boxes_overlap():
    boxes = np.array([[0, 0, 0, 0], [31, 40, 32, 40], [95, 10, 200, 10], [-5, 70, -1, 90]])
    want = np.zeros((3, 4), bool)
    want[0, 0] = True
    want[1, 0:2] = True
    want[0, 2:4] = True  # clipped to the grid
    want[2, 0] = True  # (off the left edge: the first column)
    np.testing.assert_array_equal(DeepTracker._touched(boxes, (3, 4), 32), want)


def test_crops_cover_the_marked_tiles_exactly_in_few_widths():
    from cvdeeppt.tracker import HALF_RF, _crops, _crops_cost

    grid = np.zeros((3, 12), bool)
    grid[0, :2] = grid[0, 3] = True
    grid[2, 1:12] = True  # a run of 11 tiles: 4 + 4 + 2 + 1
    crops = _crops(grid)
    assert crops == [(0, 0, 2), (0, 3, 1), (2, 1, 4), (2, 5, 4), (2, 9, 2), (2, 11, 1)]
    covered = np.zeros_like(grid)
    for r, c, k in crops:
        assert not covered[r, c:c + k].any()
        covered[r, c:c + k] = True
    np.testing.assert_array_equal(covered, grid)
    assert _crops_cost(grid, 32) == sum((32 + 2 * HALF_RF) * (k * 32 + 2 * HALF_RF) for _, _, k in crops)
    assert _crops(np.zeros((2, 2), bool)) == []


def test_a_track_call_hashes_each_image_once(pair, points, monkeypatch):
    import cvdeeppt.tracker as tracker_module

    tracker, calls = DeepTracker(), []
    blake2b = tracker_module.hashlib.blake2b
    monkeypatch.setattr(tracker_module.hashlib, "blake2b", lambda *a, **k: calls.append(1) or blake2b(*a, **k))
    tracker.track(pair[0], pair[1], points, max_level=2)
    assert len(calls) == 2
    own = tracker.pyramid(pair[0]).levels[0]
    assert tracker.pyramid(own) is tracker.pyramid(pair[0].copy()) and len(calls) == 4
    with pytest.raises(ValueError, match="read-only"):
        own[0, 0] = 1  # what the identity lookup relies on


def test_read_only_levels_raise_no_warnings(pair, points):
    import warnings

    tracker = DeepTracker(feature_budget_mb=1.0)  # the block path too: crops are views of read-only levels
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        tracker.track(pair[0], pair[1], points[:50], max_level=2)
        tracker.trackability(tracker.pyramid(pair[0]).levels[0])


def test_strip_wise_detection_equals_whole_image():
    img = textured_image(300, 200)
    ref = DeepTracker().trackability(img)
    out = DeepTracker(feature_budget_mb=0.01, tile_pixels=2000).trackability(img)
    np.testing.assert_allclose(out, ref, atol=1e-5)


def test_mixed_precision_tracks_as_fp32_with_half_the_feature_memory(pair, points):
    """"mixed" (what "auto" gives where bf16 is not native): the fp32 tower and matching, the maps
    kept in fp16: positions within 0.01 px of fp32's for 99 % of the points, status equal for 99 %, with the
    refinement given cv2's default budget (30 iterations, 0.01 px: the cap raised to it); with the default
    cap (steps under 0.03 px stop Lucas-Kanade, so two starts a hundredth of a px apart may stop that far
    apart), within 0.03 px."""
    converged = dict(refine_iterations=30, refine_epsilon=0.01)
    fp32, mixed = DeepTracker(precision="fp32", **converged), DeepTracker(precision="mixed", **converged)
    ref, out = _track(fp32, pair, points), _track(mixed, pair, points)
    assert np.quantile(np.abs(out.points - ref.points).max(1), 0.99) <= 0.01
    assert (out.found == ref.found).mean() >= 0.99
    # with the default budget: within the refinement's epsilon
    ref_d, out_d = _track(DeepTracker(precision="fp32"), pair, points), _track(DeepTracker(precision="mixed"), pair,
                                                                               points)
    assert np.quantile(np.abs(out_d.points - ref_d.points).max(1), 0.99) <= DEFAULTS["refine_epsilon"]
    assert (out_d.found == ref_d.found).mean() >= 0.99
    maps = [t.features(t.pyramid(pair[0]), 0) for t in (fp32, mixed)]
    assert maps[1].dtype == torch.float16 and maps[0].nbytes == 2 * maps[1].nbytes
    assert fp32._pair_bytes(1000, 1000) == 2 * mixed._pair_bytes(1000, 1000)  # the blocks' budget counts fp16


@pytest.mark.parametrize("native", [True, False])
def test_auto_precision_is_bf16_where_native_else_mixed(monkeypatch, native):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: native)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: native)
    monkeypatch.setattr(torch.backends.mkldnn, "is_available", lambda: True)
    tracker = DeepTracker()
    want = (torch.bfloat16, torch.bfloat16) if native else (torch.float32, torch.float16)
    assert (tracker.dtype, tracker.store_dtype) == want


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("precision", ["fp32", "mixed", "auto"])
def test_cuda_matches_cpu(pair, points, precision):
    """The same code path on a GPU: positions within 0.05 px of the CPU's for 99 % of the points
    (fp32 and mixed; 0.1 px with each device's own default precision), status equal for 98 %."""
    cpu = _track(DeepTracker(precision=precision), pair, points)
    gpu = _track(DeepTracker(device="cuda", precision=precision), pair, points)
    d = np.abs(gpu.points - cpu.points).max(1)
    assert np.quantile(d, 0.99) <= (0.1 if precision == "auto" else 0.05)
    assert (gpu.found == cpu.found).mean() >= 0.98


@pytest.mark.parametrize("kwargs, match", [
    ({"model": 5}, "model: expected"),
    ({"device": "tpu"}, "device: expected"),
    ({"cache": 3}, "unknown options"),
    ({"chunk": 0}, "option chunk: expected an int >= 1"),
    ({"score_threshold": "high"}, "option score_threshold: expected a finite float"),
    ({"fb_check": float("nan")}, "option fb_check: expected a finite float"),
    ({"refine": 1}, "option refine: expected a bool"),
    ({"precision": "fp16"}, "option precision: expected 'auto', 'fp32', 'bf16' or 'mixed'"),
    ({"neighbours": -1}, "option neighbours: expected an int >= 0"),
    ({"neighbour_pool": 0}, "option neighbour_pool: expected an int >= 1"),
    ({"scales": 0.8}, "option scales: expected a tuple of factors in"),
    ({"scales": (0.8, 1.0)}, "option scales: expected a tuple of factors in"),
    ({"scales": (0.1,)}, "option scales: expected a tuple of factors in"),
    ({"scales": (float("nan"),)}, "option scales: expected a tuple of factors in"),
    ({"scales": (True,)}, "option scales: expected a tuple of factors in"),
    ({"scales": ("0.8",)}, "option scales: expected a tuple of factors in"),
    ({"scale_votes": -1}, "option scale_votes: expected an int >= 0"),
    ({"scale_votes": 2.5}, "option scale_votes: expected an int >= 0 and <= 256"),
    ({"scale_votes": 257}, "option scale_votes: expected an int >= 0 and <= 256"),
    ({"scale_margin": -1.0}, "option scale_margin: expected a finite float >= 0"),
    ({"trust_threshold": float("inf")}, "option trust_threshold: expected a finite float >= 0"),
    ({"weak_check": -1.0}, "option weak_check: expected a finite float >= 0"),
    ({"fallback_affine": -1.0}, "option fallback_affine: expected a finite float >= 0"),
    ({"fallback_levels": -1}, "option fallback_levels: expected an int >= 0"),
    ({"refine_levels": 1.0}, "option refine_levels: expected an int >= 0"),
    ({"match_tile": -1}, "option match_tile: expected an int >= 0 and <= 1024"),
    ({"match_tile": 2048}, "option match_tile: expected an int >= 0 and <= 1024"),
    ({"tile_dense_pixels": -1}, "option tile_dense_pixels: expected an int >= 0"),
    ({"lazy_tile": -1}, "option lazy_tile: expected an int >= 0 and <= 4096"),
    ({"lazy_tile": 8192}, "option lazy_tile: expected an int >= 0 and <= 4096"),
    ({"lazy_share": 1.5}, "option lazy_share: expected a finite float >= 0 and <= 1.0"),
    ({"lazy_share": -0.1}, "option lazy_share: expected a finite float >= 0 and <= 1.0"),
])
def test_constructor_checks(kwargs, match):
    with pytest.raises(InputError, match=match):
        DeepTracker(**kwargs)


def test_lucas_kanade_without_a_pyramid_is_an_option(pair, points):
    """``refine_levels=0`` and ``fallback_levels=0`` (cv2's maxLevel 0) are accepted and refine as well
    on a small motion."""
    r = _track(DeepTracker(refine_levels=0, fallback_levels=0), pair, points)
    truth = points * 1.01 + np.float32([3.5, -2.0])
    assert np.median(np.abs(r.points - truth).max(1)[r.found]) < 0.1


@pytest.fixture(scope="module")
def tracker():
    return DeepTracker()


@pytest.mark.parametrize("args, kwargs, match", [
    ((np.zeros((20, 20), np.float32), np.zeros((20, 20), np.uint8), np.zeros((1, 2))), {}, "prev_gray: expected"),
    ((np.zeros((20, 20), np.uint8), np.zeros((21, 20), np.uint8), np.zeros((1, 2))), {},
     "next_gray: expected the shape"),
    ((np.zeros((20, 20), np.uint8),) * 2 + (np.zeros((1, 1, 2)),), {}, r"points: expected an \(N, 2\) float"),
    ((np.zeros((20, 20), np.uint8),) * 2 + (np.zeros((1, 2), np.int64),), {}, "points: expected"),
    ((np.zeros((20, 20), np.uint8),) * 2 + (np.zeros((2, 2)),), {"guess": np.zeros((1, 2))}, "guess: expected"),
    ((np.zeros((20, 20), np.uint8),) * 2 + (np.zeros((1, 2)),), {"max_level": -1}, "max_level"),
    ((np.zeros((20, 20), np.uint8),) * 2 + (np.zeros((1, 2)),), {"win_size": (2, 2)}, "winSize"),
])
def test_track_checks(tracker, args, kwargs, match):
    with pytest.raises(InputError, match=match):
        tracker.track(*args, **kwargs)
    with pytest.raises(InputError, match="gray: expected"):
        tracker.trackability(np.zeros((4, 4, 3), np.uint8))


@settings(max_examples=30, deadline=None, derandomize=True)
@given(h=st.integers(1, 40), w=st.integers(1, 40), n=st.integers(0, 6),
       dtype=st.sampled_from([np.float32, np.float64]), scale=st.sampled_from([1.0, 50.0, 1e9]),
       level=st.integers(0, 5))
def test_track_fuzz(tracker, h, w, n, dtype, scale, level):
    """Any shape of image and points: documented outputs, inputs untouched, nothing else raised."""
    rng = np.random.default_rng(h * 41 + w)
    a = rng.integers(0, 256, (h, w), dtype=np.uint8)
    b = np.roll(a, 1, 1)
    pts = (rng.standard_normal((n, 2)) * scale).astype(dtype)
    copies = [x.copy() for x in (a, b, pts)]
    r = tracker.track(a, b, pts, max_level=level)
    assert r.points.shape == (n, 2) and r.points.dtype == np.float32
    assert r.found.shape == (n,) and r.found.dtype == bool and r.score.shape == (n,)
    for x, c in zip((a, b, pts), copies):
        np.testing.assert_array_equal(x, c)


def test_equally_near_neighbours_go_to_the_lower_point_index_whatever_the_other_candidates():
    tracker = DeepTracker()
    # point 0 at the centre; points 1-4 (shuffled) all 1 px from it; points 5-12 farther
    ring = np.array([[0, 1], [1, 0], [0, -1], [-1, 0]], np.float64)
    far = np.random.default_rng(0).uniform(5, 50, (8, 2))
    p = np.concatenate([[[10, 10]], 10 + ring, 10 + far])
    for pool in (np.arange(13), np.arange(1, 5), np.array([0, 2, 3, 4, 7, 9]), np.array([3, 4, 5, 6, 11, 12])):
        tied = [i for i in pool if 1 <= i <= 4]
        np.testing.assert_array_equal(tracker._others(p, pool, np.array([0]), 2)[0], tied[:2])


@pytest.mark.parametrize("criteria, capped", [
    ((cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01), (10, 0.03)),  # cv2's default: capped
    ((cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 5, 0.1), (5, 0.1)),     # tighter: as given
    ((cv2.TERM_CRITERIA_COUNT, 20, 0.5), (10, 0.03)),  # no EPS flag: cv2 reads epsilon as 0.01
    ((cv2.TERM_CRITERIA_EPS, 3, 0.05), (10, 0.05)),    # no COUNT flag: cv2 reads the count as 30
])
def test_refinement_termination_is_capped_at_its_tuned_budget(pair, points, criteria, capped, monkeypatch):
    from cvdeeppt import _opencv

    seen, lk = [], _opencv.calcOpticalFlowPyrLK

    def spy(*args, **kw):
        if kw.get("flags") == cv2.OPTFLOW_USE_INITIAL_FLOW and "minEigThreshold" in kw:
            seen.append(kw["criteria"])  # the refinement's calls (the texture measure passes other flags)
        return lk(*args, **kw)

    monkeypatch.setattr(_opencv, "calcOpticalFlowPyrLK", spy)
    out = _track(DeepTracker(), pair, points, criteria=criteria)
    assert seen and set(seen) == {(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, *capped)}
    monkeypatch.setattr(_opencv, "calcOpticalFlowPyrLK", lk)
    same = _track(DeepTracker(), pair, points, criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, *capped))
    np.testing.assert_array_equal(out.points, same.points)
    np.testing.assert_array_equal(out.found, same.found)


def test_refinement_budget_options_lift_the_cap(pair, points):
    default = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01)
    capped = _track(DeepTracker(), pair, points, criteria=default)
    free = _track(DeepTracker(refine_iterations=30, refine_epsilon=0.0), pair, points, criteria=default)
    assert np.abs(free.points - capped.points).max() > 1e-3  # more iterations move some points
    with pytest.raises(InputError, match="refine_iterations"):
        DeepTracker(refine_iterations=0)
    with pytest.raises(InputError, match="refine_epsilon"):
        DeepTracker(refine_epsilon=-1.0)
