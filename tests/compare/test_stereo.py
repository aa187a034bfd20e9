"""The rectified-stereo protocol (``--stereo``): reader, margin, metrics and a run, on a pair written by the test."""
import json
import logging

import cv2
import numpy as np
import pytest

from compare.__main__ import main
from compare.diff import main as diff_main
from compare.benchmark import evaluate, load_methods
from compare.datasets import DatasetError, read_calibration, read_stereo, read_stereo_sets
from compare.metrics import epipolar_error, stereo_summary
from compare.protocols import run_stereo_pair, stereo_margin
from .helpers import SHARED_DATA, shifted, textured

DISPARITY = 20.0


def _write_pair(root, name="0000", disparity=DISPARITY, size=(192, 256), seed=0, suffix=".png"):
    """A rectified pair: the right view is the left one moved left by ``disparity`` px (a fronto-parallel plane)."""
    left = textured(seed, *size)
    for side, img in (("left", left), ("right", shifted(left, -disparity, 0.0))):
        (root / side).mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(root / side / f"{name}{suffix}"), img)
    return left


def test_epipolar_error_is_the_row_offset_at_a_positive_disparity():
    p = np.array([[50.0, 10.0]] * 6)
    q = np.array([[30.0, 10.0], [30.0, 12.5], [49.9, 9.0], [50.0, 10.0], [60.0, 10.0], [np.nan, 10.0]])
    e = epipolar_error(p, q)
    assert e.tolist() == [0.0, 2.5, 1.0, np.inf, np.inf, np.inf]  # staying put or moving right is wrong
    s = stereo_summary(e, np.array([1, 1, 0, 1, 1, 0], bool), [0.5, 1.5])
    assert s["epi1"] == pytest.approx(2 / 6) and s["epi3"] == pytest.approx(3 / 6)
    assert s["disparity_positive"] == pytest.approx(3 / 6) and s["kept"] == pytest.approx(4 / 6)
    assert s["epi1_kept"] == pytest.approx(1 / 4) and s["seconds"] == 1.0 and s["n_points"] == 6
    assert s["median_epi"] == np.inf  # half the points have no finite error
    with pytest.raises(ValueError, match="differ"):
        epipolar_error(p, q[:2])


def test_read_stereo_pairs_names_and_problems(tmp_path, caplog):
    _write_pair(tmp_path, "0001")
    _write_pair(tmp_path, "0000", suffix=".jpg")
    cv2.imwrite(str(tmp_path / "left" / "0002.png"), textured(3))  # no right view
    (tmp_path / "left" / "notes.txt").write_text("not an image")
    with caplog.at_level(logging.WARNING, logger="compare"):
        ds = read_stereo(tmp_path)
    assert (ds.name, ds.kind, ds.family) == ("stereo", "stereo", "stereo")
    assert [p.name for p in ds.items] == ["0000", "0001"]
    assert "0002" in caplog.text and "without the other view" in caplog.text
    left, right = ds.items[1].load()
    assert left.shape == right.shape == (192, 256, 3) and left.dtype == np.uint8
    cv2.imwrite(str(tmp_path / "right" / "0001.png"), textured(1, 100, 100))
    with pytest.raises(DatasetError, match="0001.png: size 100x100 differs"):
        ds.items[1].load()
    (tmp_path / "one" / "left").mkdir(parents=True)
    with pytest.raises(DatasetError, match="no right/ folder"):
        read_stereo(tmp_path / "one")
    (tmp_path / "empty" / "left").mkdir(parents=True)
    (tmp_path / "empty" / "right").mkdir()
    with pytest.raises(DatasetError, match="no image name in both"):
        read_stereo(tmp_path / "empty")


def test_margin_and_points_keep_clear_of_the_left_border(tmp_path):
    left = _write_pair(tmp_path, disparity=DISPARITY)
    right = shifted(left, -DISPARITY, 0.0)
    g1, g2 = (cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) for x in (left, right))
    assert DISPARITY - 1 <= stereo_margin(g1, g2) <= DISPARITY + 1
    assert stereo_margin(np.zeros_like(g1), np.zeros_like(g2)) is None  # no matches: no margin
    seen = {}

    def truth(prev, next, pts):  # the true match, and a record of what the method got
        seen["pts"] = pts.copy()
        return pts - np.float32([DISPARITY, 0.0]), np.ones(len(pts), bool), 0.0

    def still(prev, next, pts):  # stays put: on its row, at disparity 0
        return pts.copy(), np.ones(len(pts), bool), 0.0

    before = left.copy()
    run = run_stereo_pair(left, right, {"truth": truth, "still": still}, 300, np.random.default_rng(0),
                          stereo_margin(g1, g2))
    np.testing.assert_array_equal(left, before)
    assert 50 < len(run.p0) <= 300 and run.p0[:, 0].min() >= DISPARITY - 1
    np.testing.assert_array_equal(seen["pts"].reshape(-1, 2), run.p0)
    assert (epipolar_error(run.p0, run.pred["truth"]) == 0).all()
    assert np.isinf(epipolar_error(run.p0, run.pred["still"])).all()


def test_evaluate_and_the_command_report_the_stereo_set(tmp_path, capsys):
    root = tmp_path / "pairs"
    for i in range(2):
        _write_pair(root, f"{i:04d}", seed=i)
    methods, unavailable = load_methods(["klt", "dis"])
    assert not unavailable
    (res,), failed = evaluate([read_stereo(root)], methods, points=200, progress=False)
    assert not failed and res.n_items == 2 and set(res.metrics) == {"epipolar"}
    m = res.metrics["epipolar"]
    assert m["dis"]["epi1"] > 0.8 and m["klt"]["epi1"] > 0.8  # a 20 px shift of a smooth texture: both find most
    assert set(res.errors) == {"klt", "dis"}
    out = tmp_path / "out"
    assert main(["--stereo", str(root), "--methods", "klt,dis", "--points", "200", "--out", str(out),
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "rectified stereo, left to right" in printed and "| dis |" in printed
    results = json.loads((out / "results.json").read_text())
    assert results["stereo"]["epipolar"]["dis"]["n_points"] == m["dis"]["n_points"]
    run = json.loads((out / "run.json").read_text())
    assert run["datasets"] == [{"name": "stereo", "root": str(root), "items": 2}]
    assert (out / "accuracy_stereo.png").is_file() or "no plots" in (out / "report.md").read_text()
    figure = cv2.imread(str(out / "qualitative_stereo.png"))  # a panel per method, lines green where right
    assert figure.shape[1] >= 256 and figure.shape[0] / figure.shape[1] == pytest.approx(2 * 192 / 256, rel=0.01)
    q = res.qualitative
    np.testing.assert_array_equal(q.errors["dis"], epipolar_error(q.p0, q.pred["dis"]))
    assert (q.errors["dis"] <= 1).mean() > 0.5  # most on their row at the known disparity
    assert q.what == "of the epipolar line"
    assert diff_main([str(out), str(out)]) == 0  # compare.diff reads the stereo figures
    table = capsys.readouterr().out
    assert "stereo row 1 px / row 3 px / kept" in table and "+0.0 / +0.0 / +0.0" in table


def test_pairs_without_a_known_margin_or_points_beyond_it_are_skipped_with_a_warning(tmp_path, caplog):
    # (with too few SIFT matches the margin was 0, and points were drawn where their match lies outside the
    # right image)
    _write_pair(tmp_path / "small", disparity=10.0, size=(24, 32))  # too small for 20 SIFT matches
    flat = tmp_path / "flat"
    for side in ("left", "right"):
        (flat / side).mkdir(parents=True)
        cv2.imwrite(str(flat / side / "0000.png"), np.full((64, 64, 3), 128, np.uint8))
    methods, _ = load_methods(["dis"])
    with caplog.at_level(logging.WARNING, logger="compare"):
        out, _ = evaluate([read_stereo(tmp_path / "small", "small"), read_stereo(flat, "flat")], methods, points=50,
                          progress=False)
    assert [r.n_items for r in out] == [0, 0]
    assert caplog.text.count("fewer than 20 SIFT matches") == 2 and "pair skipped" in caplog.text
    seen = []

    def track(prev, next, pts):
        seen.append(len(pts))
        return pts, np.ones(len(pts), bool), 0.0

    left = textured(0, 96, 128)
    run = run_stereo_pair(left, shifted(left, -20, 0), {"m": track}, 50, np.random.default_rng(0), margin=200.0)
    assert len(run.p0) == 0 and not seen  # nothing that far from the left border: nothing tracked


def test_one_name_twice_in_a_folder_is_said(tmp_path, caplog):
    _write_pair(tmp_path, "0000")
    cv2.imwrite(str(tmp_path / "left" / "0000.jpg"), textured(5, 192, 256))
    with caplog.at_level(logging.WARNING, logger="compare"):
        ds = read_stereo(tmp_path)
    assert ds.items[0].left.name == "0000.jpg" and "0000.jpg and 0000.png have one name" in caplog.text


def test_a_bad_stereo_root_is_reported_and_the_run_goes_on(tmp_path, capsys):
    root = tmp_path / "pairs"
    _write_pair(root)
    assert main(["--stereo", str(tmp_path / "missing"), "--stereo", str(root), "--methods", "dis", "--points",
                 "50", "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "--stereo" in err and "missing: stereo folder not found" in err


@pytest.mark.skipif(not (SHARED_DATA / "surgical" / "surgt_labelling_stereo_sample").is_dir(),
                    reason="../shared/data/surgical/surgt_labelling_stereo_sample absent")
def test_reads_the_shared_surgical_stereo_pairs():
    ds = read_stereo(SHARED_DATA / "surgical" / "surgt_labelling_stereo_sample")
    assert [p.name for p in ds.items] == [f"{i:04d}" for i in range(10)]
    left, right = ds.items[0].load()
    assert left.shape == (1024, 1280, 3)
    margin = stereo_margin(*(cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) for x in (left, right)))
    assert 80 < margin < 100  # PROVENANCE.md: disparities of about 72 to 91 px
    pairs, video = read_stereo_sets(SHARED_DATA / "surgical" / "surgt_labelling_stereo_sample")
    assert pairs.name == "stereo" and [p.name for p in video.items] == [f"video.mp4 {i:04d}" for i in range(10)]
    left, right = video.items[0].load()  # (2560x1024 side by side, rectified by calibration.yaml)
    assert left.shape == right.shape == (1024, 1280, 3)
    margin = stereo_margin(*(cv2.cvtColor(x, cv2.COLOR_BGR2GRAY) for x in (left, right)))
    assert 74 < margin < 250  # PROVENANCE.md: disparity about 74 px at frame 0 (the median: nearer tissue has more)
    dy, d = _sift_rows(left, right)  # rectified: on their rows, to the left (raw halves: most are not)
    assert abs(np.median(dy)) < 0.5 and ((np.abs(dy) <= 2) & (d > 0)).mean() > 0.9


def _sift_rows(left, right):
    """Row offsets and disparities of the SIFT matches (Lowe's ratio 0.75) of a pair."""
    sift = cv2.SIFT_create(2000)
    (k1, d1), (k2, d2) = (sift.detectAndCompute(cv2.cvtColor(x, cv2.COLOR_BGR2GRAY), None) for x in (left, right))
    m = [a for a, b in cv2.BFMatcher().knnMatch(d1, d2, k=2) if a.distance < 0.75 * b.distance]
    p1 = np.float32([k1[a.queryIdx].pt for a in m])
    p2 = np.float32([k2[a.trainIdx].pt for a in m])
    return p2[:, 1] - p1[:, 1], p1[:, 0] - p2[:, 0]


def _write_video(root, disparity=12.0, n=3, size=(96, 128), T=(-1.0, 0.0, 0.0), calibration=True, dy=0.0):
    """A side-by-side video of ``n`` frames (left half the left view; the right view moved left by
    ``disparity`` px and down by ``dy``) and a calibration of two ideal cameras side by side, the right one's
    principal point ``dy`` lower (rectification brings the rows together)."""
    root.mkdir(parents=True, exist_ok=True)
    h, w = size
    writer = cv2.VideoWriter(str(root / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10, (2 * w, h))
    assert writer.isOpened()
    for i in range(n):
        left = textured(i, h, w)
        writer.write(np.hstack([left, shifted(left, -disparity, dy)]))
    writer.release()
    if calibration:
        fs = cv2.FileStorage(str(root / "calibration.yaml"), cv2.FILE_STORAGE_WRITE)
        M = np.array([[100.0, 0, (w - 1) / 2], [0, 100.0, (h - 1) / 2], [0, 0, 1]])
        M2 = M + np.array([[0, 0, 0], [0, 0, dy], [0, 0, 0]])
        for key, value in (("M1", M), ("D1", np.zeros((1, 5))), ("M2", M2), ("D2", np.zeros((1, 5))),
                           ("R", np.eye(3)), ("T", np.array([T]))):
            fs.write(key, value)
        fs.release()


def test_a_side_by_side_video_with_its_calibration_is_split_and_rectified(tmp_path):
    _write_video(tmp_path / "v")
    ds = read_stereo(tmp_path / "v")
    assert ds.kind == "stereo" and [p.name for p in ds.items] == ["clip.avi 0000", "clip.avi 0001", "clip.avi 0002"]
    left, right = ds.items[2].load()
    assert left.shape == right.shape == (96, 128, 3)
    # ideal cameras side by side: the rectified views are the halves themselves (but for JPEG's and remap's loss)
    assert np.abs(left.astype(int) - textured(2, 96, 128)).mean() < 3
    assert np.abs(ds.items[0].load()[0].astype(int) - textured(0, 96, 128)).mean() < 3  # decoded again from 0
    methods, _ = load_methods(["klt"])
    (res,), failed = evaluate([ds], methods, points=100, progress=False)
    assert not failed and res.n_items == 3 and res.metrics["epipolar"]["klt"]["epi1"] > 0.8


def test_the_rectification_brings_the_rows_together(tmp_path):
    # (with ideal cameras alone, a rectification that did nothing passed)
    _write_video(tmp_path / "v", n=1, dy=6.0, size=(120, 160))
    left, right = read_stereo(tmp_path / "v").items[0].load()
    dy, d = _sift_rows(left, right)
    assert len(dy) > 20 and abs(np.median(dy)) < 0.5 and np.median(d) > 8
    raw = cv2.VideoCapture(str(tmp_path / "v" / "clip.avi")).read()[1]
    dy_raw, _ = _sift_rows(raw[:, :160], raw[:, 160:])
    assert abs(np.median(dy_raw) - 6) < 0.5  # the halves as written: 6 px apart


def test_calibration_files_in_each_form_and_their_problems(tmp_path):
    M = [[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]]
    for ext in ("yaml", "xml", "json"):
        path = tmp_path / f"c.{ext}"
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
        for key, value in (("K1", M), ("D1", np.zeros((1, 4))), ("K2", M), ("D2", np.zeros((8, 1))),
                           ("R", np.zeros((3, 1))), ("T", np.array([[-1.0], [0], [0]]))):
            fs.write(key, np.array(value))
        fs.release()
        c = read_calibration(path)  # K1 / K2 for M1 / M2, 4 and 8 coefficients, a rotation vector, a 3x1 T
        assert c["M1"].shape == (3, 3) and c["D1"].size == 4 and c["D2"].size == 8
        np.testing.assert_allclose(c["R"], np.eye(3), atol=1e-12)
        assert c["T"].shape == (3,)
    bad = tmp_path / "bad.yaml"
    bad.write_text("%YAML:1.0\n---\nM1: [1, 2\n")
    with pytest.raises(DatasetError, match="bad.yaml: not a readable OpenCV FileStorage file"):
        read_calibration(bad)
    bad.write_text("%YAML:1.0\n---\nM1: 3.0\n")
    with pytest.raises(DatasetError, match="bad.yaml: M1 is not an OpenCV matrix"):
        read_calibration(bad)
    fs = cv2.FileStorage(str(bad), cv2.FILE_STORAGE_WRITE)
    for key in ("M1", "D1", "M2", "D2", "R", "T"):
        fs.write(key, np.full((3, 3), np.nan) if key == "R" else np.eye(3) if key.startswith("M") else
                 np.zeros((1, 5)) if key.startswith("D") else np.zeros((1, 3)))
    fs.release()
    with pytest.raises(DatasetError, match="R holds a value that is not finite"):
        read_calibration(bad)


def test_a_bad_calibration_beside_image_pairs_leaves_the_pairs_and_the_run(tmp_path, capsys):
    # (a file OpenCV cannot parse ended the whole run with a SystemError)
    _write_pair(tmp_path, "0000")
    _write_video(tmp_path, n=1)
    (tmp_path / "calibration.yaml").write_text("%YAML:1.0\n---\nM1: [1, 2\n")
    assert main(["--stereo", str(tmp_path), "--methods", "dis", "--points", "50", "--out", str(tmp_path / "out"),
                 "--no-progress"]) == 0
    assert "not a readable OpenCV FileStorage file" in capsys.readouterr().err


class _FailingCapture:
    """cv2.VideoCapture, but read() fails at frame ``bad`` and the header counts two frames more."""

    real = cv2.VideoCapture
    bad = 1

    def __init__(self, path):
        self._cap, self._i = self.real(path), 0

    def __getattr__(self, name):
        return getattr(self._cap, name)

    def get(self, prop):
        return self._cap.get(prop) + 2 if prop == cv2.CAP_PROP_FRAME_COUNT else self._cap.get(prop)

    def read(self):
        ok, img = self._cap.read()
        self._i += 1
        return (False, None) if self._i - 1 == self.bad else (ok, img)


def test_frames_that_do_not_decode_are_named_and_the_capture_is_released(tmp_path, monkeypatch, caplog):
    _write_video(tmp_path, n=3)
    with caplog.at_level(logging.WARNING, logger="compare"):
        monkeypatch.setattr(cv2, "VideoCapture", _FailingCapture)
        ds = read_stereo(tmp_path)
    assert len(ds.items) == 3 and "3 frames decode, its header counts 5" in caplog.text
    ds.items[0].load()
    with pytest.raises(DatasetError, match="frame 1 could not be decoded"):
        ds.items[1].load()
    with pytest.raises(DatasetError, match="frame 1 could not be decoded, so neither can frame 2"):
        ds.items[2].load()
    monkeypatch.undo()
    ok = read_stereo(tmp_path)
    ok.items[2].load()
    assert ok.items[2]._video._cap is None  # released after the last frame
    ok.items[1].load()  # (opened again for an earlier one)


@pytest.mark.parametrize("problem, match", [
    ("no-video", "calibration.yaml but no video"),
    ("missing-key", "no matrix T"),
    ("bad-shape", "R of shape"),
    ("vertical", "one above the other"),
    ("swapped", "the left half is the right camera"),
])
def test_a_video_layout_problem_is_named(tmp_path, problem, match):
    root = tmp_path / "v"
    _write_video(root, n=1, T=(0.0, -1.0, 0.0) if problem == "vertical" else (1.0, 0.0, 0.0) if problem == "swapped"
                 else (-1.0, 0.0, 0.0))
    if problem == "no-video":
        (root / "clip.avi").unlink()
    if problem in ("missing-key", "bad-shape"):
        fs = cv2.FileStorage(str(root / "calibration.yaml"), cv2.FILE_STORAGE_WRITE)
        for key in ("M1", "D1", "M2", "D2") + (("R",) if problem == "missing-key" else ()):
            fs.write(key, np.eye(3) if key.startswith("M") or key == "R" else np.zeros((1, 5)))
        if problem == "bad-shape":
            fs.write("R", np.eye(2))
            fs.write("T", np.array([[-1.0, 0, 0]]))
        fs.release()
    with pytest.raises(DatasetError, match=match):  # when the set is read, before any pair
        read_stereo(root)


def test_a_folder_with_both_layouts_gives_both_sets(tmp_path, caplog):
    _write_pair(tmp_path, "0000")
    _write_video(tmp_path, n=2)
    pairs, video = read_stereo_sets(tmp_path)
    assert (pairs.name, [p.name for p in pairs.items]) == ("stereo", ["0000"])
    assert (video.name, [p.name for p in video.items]) == ("stereo_video", ["clip.avi 0000", "clip.avi 0001"])
    assert [d.name for d in read_stereo_sets(tmp_path / "left" / "..")] == ["stereo", "stereo_video"]
    (tmp_path / "clip.avi").unlink()  # a calibration without its video: the pairs alone, and a warning
    with caplog.at_level(logging.WARNING, logger="compare"):
        assert [d.name for d in read_stereo_sets(tmp_path)] == ["stereo"]
    assert "no video" in caplog.text
    with pytest.raises(ValueError, match="layout"):
        read_stereo(tmp_path, layout="both")
