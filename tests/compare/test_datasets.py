"""Readers on small fixtures written in each dataset's real format, and the embedded default."""
import logging

import cv2
import numpy as np
import pytest

from compare.datasets import (DatasetError, read_chairs, read_flo, read_homographies_txt, read_hpatches,
                              read_kitti, read_kitti_flow, read_mis, read_sintel, read_tracks_csv, write_flo,
                              write_kitti_flow)
from compare.datasets.synthetic import render_kitti_pair, render_mis_sequence, write_kitti_like, write_mis_like
from compare.metrics import apply_homography
from .helpers import SHARED_DATA, shifted, textured, write_kitti_fixture


# ------------------------------------------------------------------------------------------- formats

def test_flo_round_trip_and_layout(tmp_path):
    flow = np.random.default_rng(0).normal(0, 5, (3, 4, 2)).astype(np.float32)
    p = tmp_path / "a.flo"
    write_flo(p, flow)
    raw = p.read_bytes()
    assert np.frombuffer(raw, "<f4", 1)[0] == np.float32(202021.25)
    assert tuple(np.frombuffer(raw, "<i4", 2, 4)) == (4, 3)  # width, height
    assert np.frombuffer(raw, "<f4", 2, 12).tolist() == flow[0, 0].tolist()  # row-major (u, v)
    np.testing.assert_array_equal(read_flo(p), flow)


@pytest.mark.parametrize("content, match", [(b"\x00" * 20, "not a .flo"), (b"", "too short")])
def test_flo_bad_files_name_the_path(tmp_path, content, match):
    p = tmp_path / "bad.flo"
    p.write_bytes(content)
    with pytest.raises(DatasetError, match=match) as e:
        read_flo(p)
    assert str(p) in str(e.value)


def test_flo_truncated(tmp_path):
    p = tmp_path / "t.flo"
    write_flo(p, np.zeros((4, 4, 2), np.float32))
    p.write_bytes(p.read_bytes()[:-8])
    with pytest.raises(DatasetError, match="header says 4x4"):
        read_flo(p)


def test_kitti_flow_png_channel_order(tmp_path):
    """Hand-made 16-bit PNG: R = u * 64 + 2^15, G = v * 64 + 2^15, B = valid (cv2 writes B, G, R)."""
    raw = np.zeros((2, 3, 3), np.uint16)
    raw[..., 2] = 2**15 + 64 * 3        # u = 3
    raw[..., 1] = 2**15 - 64 * 2 + 32   # v = -1.5
    raw[..., 0] = 1
    raw[1, 2, 0] = 0                    # one invalid pixel
    p = tmp_path / "f.png"
    cv2.imwrite(str(p), raw)
    flow, valid = read_kitti_flow(p)
    np.testing.assert_allclose(flow[0, 0], [3.0, -1.5])
    assert valid.sum() == 5 and not valid[1, 2]
    flow2 = np.random.default_rng(1).uniform(-100, 100, (5, 6, 2)).astype(np.float32)
    write_kitti_flow(p, flow2, np.ones((5, 6), bool))
    back, v = read_kitti_flow(p)
    assert v.all() and np.abs(back - flow2).max() <= 1 / 128 + 1e-6


def test_kitti_flow_rejects_8bit(tmp_path):
    p = tmp_path / "x.png"
    cv2.imwrite(str(p), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(DatasetError, match="16-bit"):
        read_kitti_flow(p)


# -------------------------------------------------------------------------------------------- KITTI

def test_read_kitti_2015(kitti_root):
    ds = read_kitti(kitti_root, "occ")
    assert (ds.name, ds.kind, ds.family, len(ds.items)) == ("kitti2015_occ", "flow", "kitti", 1)
    s = ds.items[0].load()
    assert s.image1.shape == (96, 128, 3) and s.image1.dtype == np.uint8
    assert s.flow.shape == (96, 128, 2) and s.flow.dtype == np.float32
    np.testing.assert_allclose(s.flow[50, 50], [3.0, -2.0])
    assert not s.valid[:10].any() and s.valid[10:].all()
    noc = read_kitti(kitti_root / "training", "noc").items[0].load()  # the training/ folder works too
    assert not noc.valid[:, :10].any()


def test_read_kitti_2012_layout(tmp_path):
    ds = read_kitti(write_kitti_fixture(tmp_path / "k12", folder="colored_0", n=2))
    assert ds.name == "kitti2012_occ" and [p.name for p in ds.items] == ["000000", "000001"]


def test_read_kitti_errors_name_the_path(tmp_path, kitti_root):
    with pytest.raises(DatasetError, match="not found"):
        read_kitti(tmp_path / "nowhere")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match="no KITTI image folder") as e:
        read_kitti(tmp_path / "empty")
    assert str(tmp_path / "empty") in str(e.value)
    for f in (kitti_root / "training" / "flow_noc").iterdir():
        f.unlink()
    with pytest.raises(DatasetError, match="no KITTI pairs"):
        read_kitti(kitti_root, "noc")
    (kitti_root / "training" / "image_2" / "000000_11.png").write_bytes(b"not a png")
    pair = read_kitti(kitti_root, "occ").items[0]
    with pytest.raises(DatasetError, match="000000_11.png: not a readable image"):
        pair.load()


# ------------------------------------------------------------------------------------------- Sintel

def test_read_sintel(tmp_path):
    base = tmp_path / "sintel" / "training"
    a = textured(5)
    for p in ("clean", "final"):
        (base / p / "alley").mkdir(parents=True)
        cv2.imwrite(str(base / p / "alley" / "frame_0001.png"), a)
        cv2.imwrite(str(base / p / "alley" / "frame_0002.png"), shifted(a, 1, 1))
    for d in ("flow", "occlusions", "invalid"):
        (base / d / "alley").mkdir(parents=True)
    write_flo(base / "flow" / "alley" / "frame_0001.flo", np.ones((96, 128, 2), np.float32))
    occ = np.zeros((96, 128), np.uint8)
    occ[:5] = 255
    inv = np.zeros((96, 128), np.uint8)
    inv[:, -7:] = 255
    cv2.imwrite(str(base / "occlusions" / "alley" / "frame_0001.png"), occ)
    cv2.imwrite(str(base / "invalid" / "alley" / "frame_0001.png"), inv)
    dss = read_sintel(tmp_path / "sintel")
    assert [d.name for d in dss] == ["sintel_clean", "sintel_final"]
    assert [p.name for p in dss[1].items] == ["alley/frame_0001"]
    s = dss[0].items[0].load()
    assert s.valid.sum() == (96 - 5) * (128 - 7)
    assert not s.valid[:5].any() and not s.valid[:, -7:].any()
    with pytest.raises(DatasetError, match="flow folder not found"):
        read_sintel(tmp_path)


# ------------------------------------------------------------------------------------- FlyingChairs

def test_read_chairs_both_namings(chairs_root):
    ds = read_chairs(chairs_root)
    assert sorted(p.name for p in ds.items) == ["0000000", "00001"]
    by_name = {p.name: p.load() for p in ds.items}
    np.testing.assert_allclose(by_name["00001"].flow[3, 3], [2.0, 1.0])
    np.testing.assert_allclose(by_name["0000000"].flow[3, 3], [-1.5, 2.5])
    assert by_name["00001"].valid.all()


def test_read_chairs_empty(tmp_path):
    with pytest.raises(DatasetError, match="no FlyingChairs pairs"):
        read_chairs(tmp_path)


# ------------------------------------------------------------------------------------------ HPatches

def _hpatches_seq(folder, H):
    folder.mkdir(parents=True)
    a = textured(9)
    cv2.imwrite(str(folder / "1.ppm"), a)
    cv2.imwrite(str(folder / "2.ppm"), cv2.warpPerspective(a, H, (a.shape[1], a.shape[0])))
    (folder / "H_1_2").write_text("\n".join("  ".join(f"{v:.6g}" for v in row) for row in H) + "\n")


def test_read_hpatches_single_and_parent(tmp_path):
    H = np.array([[1.02, 0.01, 3.0], [-0.01, 0.98, -2.0], [1e-5, 0, 1.0]])
    _hpatches_seq(tmp_path / "hp" / "v_test", H)
    for root in (tmp_path / "hp", tmp_path / "hp" / "v_test"):
        ds = read_hpatches(root)
        assert (ds.kind, [p.name for p in ds.items]) == ("homography", ["v_test 1-2"])
        np.testing.assert_allclose(ds.items[0].load().homography, H, rtol=1e-5)
    (tmp_path / "hp" / "v_test" / "H_1_2").write_text("1 2 3\n")
    with pytest.raises(DatasetError, match="expected 9 numbers"):
        read_hpatches(tmp_path / "hp").items[0].load()


def test_half_an_hpatches_pair_is_skipped_with_a_warning(tmp_path, caplog):
    H = np.array([[1.0, 0, 2.0], [0, 1.0, -1.0], [0, 0, 1.0]])
    seq = tmp_path / "v_test"
    _hpatches_seq(seq, H)
    cv2.imwrite(str(seq / "3.ppm"), cv2.imread(str(seq / "2.ppm")))  # an image without its H_1_3
    (seq / "H_1_4").write_text((seq / "H_1_2").read_text())  # a homography without its 4.ppm
    with caplog.at_level("WARNING", logger="compare"):
        ds = read_hpatches(seq)
    assert [p.name for p in ds.items] == ["v_test 1-2"]
    assert "3.ppm without H_1_3; pair 1-3 skipped" in caplog.text and "H_1_4 without 4.ppm" in caplog.text


# ----------------------------------------------------------------------------------------------- MIS

def _mis_frames(seq, n=3):
    (seq / "frames").mkdir(parents=True)
    a = textured(3)
    for k in range(n):
        cv2.imwrite(str(seq / "frames" / f"{k}.png"), shifted(a, 2 * k, 0))
    return a


def test_read_mis_homographies_and_tracks(tmp_path):
    seq = tmp_path / "mis" / "seq_a"
    _mis_frames(seq, 3)
    (seq / "homographies.txt").write_text(
        "# i j h00 ... h22\n0 1 1 0 2 0 1 0 0 0 1  # frame 0 -> 1\n\n0 2 1 0 4 0 1 0 0 0 1\n")
    (seq / "tracks.csv").write_text("frame,track,x,y,visible\n0,7,10,20,1\n1,7,12,20,1\n2,7,14,20,0\n0,9,30,30,1\n")
    other = tmp_path / "mis" / "no_gt"
    _mis_frames(other, 2)
    ds = read_mis(tmp_path / "mis")
    assert [s.name for s in ds.items] == ["seq_a"]
    s = ds.items[0]
    assert [(i, j) for i, j, _ in s.homographies] == [(0, 1), (0, 2)]
    np.testing.assert_allclose(s.homographies[1][2], [[1, 0, 4], [0, 1, 0], [0, 0, 1]])
    assert s.tracks.ids.tolist() == [7, 9]
    np.testing.assert_allclose(s.tracks.positions[0, 1], [12, 20])
    assert s.tracks.visible.tolist() == [[True, True, False], [True, False, False]]
    assert np.isnan(s.tracks.positions[1, 1]).all()
    assert len(s.load_frames()) == 3


def test_read_mis_frame_order_is_numeric(tmp_path):
    seq = tmp_path / "s"
    (seq / "frames").mkdir(parents=True)
    a = textured(1)
    for k in (10, 9, 2):
        cv2.imwrite(str(seq / "frames" / f"f{k}.png"), np.full_like(a, k))
    (seq / "tracks.csv").write_text("frame,track,x,y\n0,1,5,5\n")
    frames = read_mis(seq).items[0].load_frames()
    assert [int(f[0, 0, 0]) for f in frames] == [2, 9, 10]


def test_read_mis_video(tmp_path):
    seq = tmp_path / "vid"
    seq.mkdir()
    a = textured(2)
    w = cv2.VideoWriter(str(seq / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (a.shape[1], a.shape[0]))
    if not w.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    for k in range(4):
        w.write(shifted(a, k, 0))
    w.release()
    (seq / "homographies.txt").write_text("0 3 1 0 3 0 1 0 0 0 1\n")
    s = read_mis(seq).items[0]
    frames = s.load_frames()
    assert len(frames) == 4 and frames[0].shape == a.shape


def test_read_mis_problems_are_reported(tmp_path, caplog):
    bad = tmp_path / "mis" / "bad_line"
    _mis_frames(bad, 2)
    (bad / "homographies.txt").write_text("0 1 1 0 0\n")
    nogt = tmp_path / "mis" / "nogt"
    _mis_frames(nogt, 2)
    with caplog.at_level(logging.WARNING, logger="compare"):
        with pytest.raises(DatasetError, match="no usable MIS sequence"):
            read_mis(tmp_path / "mis")
    text = caplog.text
    assert "homographies.txt:1: 5 fields" in text and str(nogt) in text and "no ground truth" in text
    with pytest.raises(DatasetError, match="not found"):
        read_mis(tmp_path / "absent")


def test_homographies_and_tracks_parsers_reject_garbage(tmp_path):
    p = tmp_path / "h.txt"
    p.write_text("0 1 0 0 0 0 0 0 0 0 0\n")
    with pytest.raises(DatasetError, match="singular"):
        read_homographies_txt(p)
    t = tmp_path / "t.csv"
    t.write_text("frame,x,y\n0,1,2\n")
    with pytest.raises(DatasetError, match="track"):
        read_tracks_csv(t)


# --------------------------------------------------------------------------------- embedded default

def _photometric_residual(img1, img2, flow, valid):
    """Median |I1 - a I2(x + flow) - b| over valid pixels, with a, b fitted (gain and bias change)."""
    h, w = valid.shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    g1 = cv2.cvtColor(img1, cv2.COLOR_BGR2GRAY).astype(np.float32)
    g2 = cv2.cvtColor(img2, cv2.COLOR_BGR2GRAY).astype(np.float32)
    warped = cv2.remap(g2, xx + flow[..., 0], yy + flow[..., 1], cv2.INTER_LINEAR)
    A = np.stack([warped[valid], np.ones(valid.sum())], 1)
    coef = np.linalg.lstsq(A, g1[valid], rcond=None)[0]
    return float(np.median(np.abs(g1[valid] - A @ coef)))


def test_kitti_like_ground_truth_explains_the_images(tmp_path):
    write_kitti_like(tmp_path, n_pairs=1, seed=3, size=(320, 96))
    occ = read_kitti(tmp_path, "occ").items[0].load()
    noc = read_kitti(tmp_path, "noc").items[0].load()
    assert noc.image1.shape == (96, 320, 3)
    assert (noc.valid <= occ.valid).all()
    np.testing.assert_allclose(noc.flow[noc.valid], occ.flow[noc.valid])
    res = _photometric_residual(noc.image1, noc.image2, noc.flow, noc.valid)
    zero = _photometric_residual(noc.image1, noc.image2, np.zeros_like(noc.flow), noc.valid)
    assert res < 3.0 < zero, (res, zero)  # noise sigma 2 in each frame: about 1.9 expected


def test_kitti_like_has_driving_motion():
    img1, img2, flow, v_occ, v_noc = render_kitti_pair(np.random.default_rng(1))
    mag = np.linalg.norm(flow, axis=-1)
    assert img1.shape == (192, 640, 3) and img1.dtype == np.uint8
    assert 35 < mag[v_occ].max() < 120          # large displacements near the bottom
    assert (v_noc <= v_occ).all() and v_noc.sum() < v_occ.sum()  # occlusions / out of view
    assert not v_occ[0].all()                   # no ground truth in the sky
    h = flow.shape[0]
    assert flow[h - 1, :, 1].mean() > flow[h // 2, :, 1].mean() > 0  # expansion below the horizon


def test_mis_like_ground_truth(tmp_path):
    frames, homs, tracks = render_mis_sequence(np.random.default_rng(4), (160, 128), 4, deform=False)
    g = [cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in frames]
    for i, j, H in homs:
        back = cv2.warpPerspective(g[j], H, (160, 128), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
        m = cv2.warpPerspective(np.ones_like(g[j]), H, (160, 128), flags=cv2.WARP_INVERSE_MAP) > 0
        m[:8], m[-8:], m[:, :8], m[:, -8:] = False, False, False, False
        err = np.median(np.abs(back.astype(float) - g[i])[m])
        ident = np.median(np.abs(g[j].astype(float) - g[i])[m])
        assert err < ident, (i, j, err, ident)
    # without deformation the tracks follow the homographies exactly
    H03 = [H for i, j, H in homs if (i, j) == (0, 3)][0]
    np.testing.assert_allclose(apply_homography(H03, tracks.positions[:, 0]), tracks.positions[:, 3], atol=1e-3)
    _, _, t2 = render_mis_sequence(np.random.default_rng(4), (160, 128), 4, deform=True)
    assert len(t2.ids) > 20 and t2.visible[:, 0].mean() > 0.8
    # written and read back in the MIS format
    write_mis_like(tmp_path, seed=1, size=(160, 128), n_frames=3)
    ds = read_mis(tmp_path)
    assert sorted(s.name for s in ds.items) == ["deformation", "homography"]
    by = {s.name: s for s in ds.items}
    assert by["homography"].homographies and by["homography"].tracks is None
    assert by["deformation"].tracks is not None and not by["deformation"].homographies


# ------------------------------------------------------------------------------------- shared data

@pytest.mark.skipif(not SHARED_DATA.is_dir(), reason=f"{SHARED_DATA} absent")
def test_readers_find_the_shared_data():
    k = read_kitti(SHARED_DATA / "kitti2015")
    assert [p.name for p in k.items] == ["000010"]
    s = k.items[0].load()
    assert s.image1.shape == (375, 1242, 3) and 0.2 < s.valid.mean() < 0.3  # 24.0 % per PROVENANCE.md
    sintel = read_sintel(SHARED_DATA / "sintel")
    assert [d.name for d in sintel] == ["sintel_clean", "sintel_final"]
    assert sorted(p.name for p in sintel[0].items) == ["alley_1/frame_0002", "cave_2/frame_0002",
                                                       "market_5/frame_0002"]
    assert len(read_chairs(SHARED_DATA / "flyingchairs").items) == 10
    hp = read_hpatches(SHARED_DATA / "hpatches")
    assert [p.name for p in hp.items] == [f"v_graffiti 1-{k}" for k in range(2, 7)]
