"""``python -m compare.speed``: its inputs, its growth fit, a quick run end to end, the memory child."""
import inspect
import json

import numpy as np
import pytest

from compare import speed


def test_frames_and_points():
    frames = speed.make_frames((320, 240), 3)
    assert len(frames) == 3 and all(f.shape == (240, 320) and f.dtype == np.uint8 for f in frames)
    assert not np.array_equal(frames[0], frames[1])  # each frame moves
    np.testing.assert_array_equal(frames[2], speed.make_frames((320, 240), 3)[2])  # seeded
    pts = speed.make_points(frames[0], 5000)
    assert pts.shape == (5000, 1, 2) and pts.dtype == np.float32
    assert (pts[..., 0] >= 0).all() and (pts[..., 0] <= 319).all() and (pts[..., 1] <= 239).all()


def test_growth_exponent():
    x = [100, 1000, 10000]
    assert speed._exponent(x, [2e-3 * v for v in x]) == pytest.approx(1.0)
    assert speed._exponent(x, [0.5 + 0 * v for v in x]) == pytest.approx(0.0, abs=1e-9)


def test_quick_run_prints_and_writes_every_table(tmp_path, capsys):
    assert speed.main(["--quick", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    for title in ("Per call: 1242x375, 1000 points", "by stage", "by section", "Detection: 1242x375",
                  "against points", "against image size"):
        assert title in text
    result = json.loads((tmp_path / "speed.json").read_text())
    assert set(result["sections"]) == {"deeppt", "deeppt_fast"}
    assert set(result["detection"]) == {"cv2", "deeppt", "deeppt_fast"} and min(result["detection"].values()) > 0
    for row in result["sections"].values():  # every timed section ran (the scale search's only where a
        # point scored low), and no two overlap
        assert all(row[name] > 0 for name in speed.SECTIONS if name != "resized query patches")
        assert 0 <= row["the rest"] < row["total"]
    for row in result["profile"].values():  # the towers timed inside the cold call: parts of its total
        assert row["tower_prev"] > 0 and row["tower_next"] > 0 and row["match_score_refine"] > 0
        assert row["total"] == pytest.approx(row["tower_prev"] + row["tower_next"] + row["match_score_refine"])
    for mode in ("video", "cold"):
        assert set(result["headline"][mode]) == {"deep", "deep_fast", "klt_fb", "dis"}
        assert all(t > 0 for t in result["headline"][mode].values())
    assert (tmp_path / "speed.md").read_text().strip() == text.split("\nwritten:")[0].strip()


def test_memory_child_reports_peak_rss():
    r = speed._memory((320, 240), 50, "deeppt_fast", "auto")
    assert r["peak_mb"] >= r["baseline_mb"] > 0 and r["seconds"] > 0


def test_options_reach_every_deep_tracker(tmp_path, capsys, monkeypatch):
    """``--option`` builds every Deep-PT tracker of the run with it (the headline's, whose caches the cold
    calls clear, the stage table's and the section table's), is recorded, and is reset afterwards."""
    import cvdeeppt
    import compare.methods as methods_mod

    built = []

    class Spy(cvdeeppt.DeepTracker):
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            built.append(self)

    cleared, clear = [], speed._clear_deep_cache

    def spy_clear(model, method=None):
        cleared.append(method is None or method in methods_mod._ABLATION_TRACKERS)
        clear(model, method)

    monkeypatch.setattr(cvdeeppt, "DeepTracker", Spy)
    monkeypatch.setattr(speed, "_clear_deep_cache", spy_clear)
    assert speed.main(["--quick", "--option", "fb_check=0", "--option", "scales=", "--out", str(tmp_path)]) == 0
    assert "Deep-PT options: fb_check=0.0, scales=[]." in capsys.readouterr().out
    assert json.loads((tmp_path / "speed.json").read_text())["deep_options"] == {"fb_check": 0.0, "scales": []}
    assert len(built) >= 6 and all(t.options["fb_check"] == 0 and t.options["scales"] == () for t in built)
    assert cleared and all(cleared)  # the cold calls emptied the trackers the methods ran through
    assert methods_mod._DEEP_OPTIONS == {}


@pytest.mark.parametrize("text,says", [("nosuch=1", "unknown option 'nosuch'"), ("fb_check=-1", "fb_check")])
def test_bad_option_names_the_argument(tmp_path, capsys, text, says):
    assert speed.main(["--quick", "--option", text, "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "--option" in err and says in err, err
    assert not (tmp_path / "o").exists()


def test_memory_child_takes_the_options():
    r = speed._memory((320, 240), 50, "deeppt_fast", "auto", ["fb_check=0"])
    assert r["peak_mb"] >= r["baseline_mb"] > 0 and r["seconds"] > 0


def test_lucas_kanade_parameters_reach_every_method_and_are_reset(tmp_path, capsys, monkeypatch):
    """``--win-size`` / ``--max-level`` reach KLT-FB's and every Deep-PT call of the run (and the memory
    child's arguments), are printed and recorded, and LK_PARAMS is restored afterwards."""
    import cvdeeppt
    import compare.methods as methods_mod

    before = dict(methods_mod.LK_PARAMS)
    seen, track = [], cvdeeppt.DeepTracker.track
    signature = inspect.signature(track)

    def spy(self, *args, **kw):
        bound = signature.bind(self, *args, **kw)
        bound.apply_defaults()
        seen.append((bound.arguments["max_level"], tuple(bound.arguments["win_size"])))
        return track(self, *args, **kw)

    monkeypatch.setattr(cvdeeppt.DeepTracker, "track", spy)
    assert speed.main(["--quick", "--win-size", "15", "--max-level", "2", "--out", str(tmp_path)]) == 0
    assert "KLT-FB's and Deep-PT's winSize (15, 15), maxLevel 2." in capsys.readouterr().out
    lk = json.loads((tmp_path / "speed.json").read_text())["lk_params"]
    assert lk["winSize"] == [15, 15] and lk["maxLevel"] == 2
    assert seen and set(seen) == {(2, (15, 15))}
    assert methods_mod.LK_PARAMS == before
    args = speed.build_parser().parse_args(["--win-size", "15", "--max-level", "2"])
    assert speed._lk_args(args) == ["--win-size", "15", "--max-level", "2"]
    assert speed._lk_args(speed.build_parser().parse_args([])) == []


@pytest.mark.parametrize("argv,says", [(["--win-size", "2"], "--win-size: expected a side of 3 to 1024 px, got 2"),
                                       (["--max-level", "17"], "--max-level: expected 0 to 16, got 17")])
def test_bad_lucas_kanade_parameter_names_the_argument(tmp_path, capsys, argv, says):
    assert speed.main(["--quick", *argv, "--out", str(tmp_path / "o")]) == 2
    assert says in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_memory_child_takes_the_lucas_kanade_parameters():
    r = speed._memory((320, 240), 50, "deeppt_fast", "auto", (), ["--win-size", "15", "--max-level", "2"])
    assert r["peak_mb"] >= r["baseline_mb"] > 0 and r["seconds"] > 0


def test_an_unusable_out_or_kitti_image_ends_the_run_before_any_timing(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(speed, "_time_sequence", lambda *a, **k: pytest.fail("timed something"))
    afile = tmp_path / "afile.txt"
    afile.write_text("mine")
    for out, why in ((afile, "expected a folder, and that is a file"), (afile / "sub", "cannot make that folder")):
        assert speed.main(["--quick", "--out", str(out)]) == 2
        assert f"--out {out}: {why}" in capsys.readouterr().err
    assert afile.read_text() == "mine"
    kitti = tmp_path / "kitti"
    kitti.mkdir()
    assert speed.main(["--quick", "--kitti", str(kitti), "--out", str(tmp_path / "o")]) == 2
    assert f"--kitti: no image_2/*_10.png under {kitti}" in capsys.readouterr().err
    junk = kitti / "training" / "image_2" / "000000_10.png"
    junk.parent.mkdir(parents=True)
    junk.write_bytes(b"not a png")  # (the rendered frames used to stand in for it, without a word)
    assert speed.main(["--quick", "--kitti", str(kitti), "--out", str(tmp_path / "o")]) == 2
    assert "--kitti: cannot read" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()  # (a bad --kitti used to leave an empty --out folder)
