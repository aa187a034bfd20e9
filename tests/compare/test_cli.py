"""End-to-end runs of ``python -m compare``."""
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import compare.methods as methods_mod
from compare.__main__ import main
from .helpers import SHARED_DATA

REPO = Path(__file__).resolve().parents[2]


def _results(out: Path) -> dict:
    return json.loads((out / "results.json").read_text())


def _check_flow_metrics(v: dict):
    assert 0 <= v["acc1"] <= v["acc2"] <= v["acc3"] <= v["acc5"] <= 1
    assert 0 <= v["kept"] <= 1 and v["n_points"] > 0 and v["seconds"] > 0
    assert v["median_epe"] >= 0


def test_help_from_the_command_line():
    r = subprocess.run([sys.executable, "-m", "compare", "--help"], cwd=REPO, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0
    for flag in ("--kitti", "--kitti-gt", "--mis", "--sintel", "--chairs", "--hpatches", "--methods",
                 "--max-motion", "--points", "--seed", "--criteria", "--win-size", "--max-level", "--out"):
        assert flag in r.stdout


def test_default_run_end_to_end(tmp_path, capsys):
    out = tmp_path / "res"
    assert main(["--methods", "klt,klt_fb,dis", "--points", "100", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "## default_kitti" in printed and "| klt_fb |" in printed and "Deep-PT (paper)" in printed
    res = _results(out)
    assert set(res) == {"default_kitti", "default_mis"}
    assert set(res["default_kitti"]) == {"all", "motion<=18", "jump>10"}
    for subset in res["default_kitti"].values():
        assert set(subset) == {"klt", "klt_fb", "dis"}
        for v in subset.values():
            _check_flow_metrics(v)
    k = res["default_kitti"]["all"]
    assert k["klt"]["n_points"] == 400  # 4 pairs x 100 points
    # forward-backward returns the forward positions: same accuracy, fewer points kept
    assert k["klt_fb"]["acc3"] == k["klt"]["acc3"] and k["klt_fb"]["kept"] <= k["klt"]["kept"]
    assert 0.5 < k["klt"]["acc3"] < 0.99 and 0.5 < k["dis"]["acc3"] < 0.99
    assert res["default_kitti"]["motion<=18"]["klt"]["n_points"] < 400
    mis = res["default_mis"]
    h = mis["homography"]["klt_fb"]
    assert set(h) >= {"backproj_mean", "backproj_std", "inlier3", "inlier5"}
    assert 0 <= h["inlier3"] <= h["inlier5"] <= 1 and h["backproj_mean"] > 0
    t = mis["tracks"]["dis"]
    assert 0 <= t["track_acc1"] <= t["track_acc2"] <= t["track_acc4"] <= t["track_acc8"] <= 1
    assert 0 < t["survival"] <= 1
    for png in ("accuracy_default_kitti.png", "accuracy_default_mis.png", "seconds.png",
                "qualitative_default_kitti.png", "qualitative_default_mis.png"):
        img = cv2.imread(str(out / png))
        assert img is not None and img.shape[0] > 100, png
    report = (out / "report.md").read_text()
    assert "78.2" in report and "2.71 ± 2.81" in report
    run = json.loads((out / "run.json").read_text())
    assert run["embedded_default"] and run["points"] == 100


def test_bad_paths_are_reported_and_the_run_goes_on(tmp_path, chairs_root, capsys):
    out = tmp_path / "res"
    (tmp_path / "empty").mkdir()
    missing = tmp_path / "missing_kitti"
    rc = main(["--kitti", str(missing), "--sintel", str(tmp_path / "empty"), "--chairs", str(chairs_root),
               "--methods", "klt", "--points", "50", "--out", str(out), "--no-progress"])
    assert rc == 0
    err = capsys.readouterr().err
    assert str(missing) in err and str(tmp_path / "empty") in err
    res = _results(out)
    assert list(res) == ["chairs"]
    assert res["chairs"]["all"]["klt"]["acc1"] > 0.8  # pure shifts of a smooth texture


def test_without_matplotlib_the_run_says_so_first_and_writes_all_but_the_plots(tmp_path, chairs_root, capsys,
                                                                                 monkeypatch):
    monkeypatch.setitem(sys.modules, "matplotlib", None)  # import matplotlib raises ImportError
    out = tmp_path / "res"
    assert main(["--chairs", str(chairs_root), "--methods", "klt", "--points", "30", "--out", str(out),
                 "--no-progress"]) == 0
    captured = capsys.readouterr()
    assert "no plots: matplotlib is not installed" in captured.err and "| klt |" in captured.out
    names = {p.name for p in out.iterdir()}
    assert {"results.json", "run.json", "report.md"} <= names  # (the qualitative image is OpenCV's own drawing)
    assert not [n for n in names if n.startswith(("accuracy_", "seconds"))], names
    report = (out / "report.md").read_text()
    assert "No accuracy or time plots: matplotlib is not installed" in report and report.count("## Plots") == 1


def test_an_unusable_out_or_max_motion_ends_the_run_before_it_starts(tmp_path, chairs_root, capsys, monkeypatch):
    ran = []
    monkeypatch.setattr("compare.__main__.evaluate", lambda *a, **k: ran.append(1))
    afile = tmp_path / "afile.txt"
    afile.write_text("mine")
    for args, says in ((["--out", str(afile)], "expected a folder, and that is a file"),
                       (["--out", str(afile / "sub")], "cannot make that folder"),
                       (["--max-motion", "nan"], "--max-motion: expected a finite number of px > 0, got nan"),
                       (["--max-motion", "0"], "--max-motion"), (["--max-motion=-5"], "--max-motion")):
        argv = ["--chairs", str(chairs_root), "--methods", "klt", "--no-progress"]
        assert main(argv + (args if "--out" in args else args + ["--out", str(tmp_path / "o")])) == 2, args
        assert says in capsys.readouterr().err
    assert not ran and afile.read_text() == "mine" and not (tmp_path / "o").exists()


def test_ctrl_c_is_one_line_and_exit_130(tmp_path, chairs_root, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr("compare.__main__.evaluate", interrupted)
    argv = ["--chairs", str(chairs_root), "--methods", "klt", "--out", str(tmp_path / "o"), "--no-progress"]
    assert main(argv) == 130
    err = capsys.readouterr().err
    assert "interrupted: no results written" in err and "Traceback" not in err


def test_nothing_evaluated_exits_1_and_an_earlier_runs_plots_go(tmp_path, capsys):
    from .helpers import write_kitti_fixture
    root = write_kitti_fixture(tmp_path / "kitti")
    out = tmp_path / "res"
    assert main(["--kitti", str(root), "--methods", "klt", "--points", "30", "--out", str(out),
                 "--no-progress"]) == 0
    assert list(out.glob("accuracy_*.png"))
    flow = next((root / "training" / "flow_occ").glob("*.png"))
    flow.write_bytes(b"not a png")  # the only pair's ground truth: unreadable
    assert main(["--kitti", str(root), "--methods", "klt", "--points", "30", "--out", str(out),
                 "--no-progress"]) == 1
    assert "nothing could be evaluated" in capsys.readouterr().err
    assert not list(out.glob("accuracy_*.png")) and (out / "results.json").exists()


def test_nothing_readable_exits_nonzero(tmp_path, capsys):
    assert main(["--kitti", str(tmp_path / "nope"), "--methods", "klt", "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 1
    assert "nope" in capsys.readouterr().err


def test_unknown_method_is_an_argument_error(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--methods", "klt,rlof"])
    assert e.value.code == 2 and "rlof" in capsys.readouterr().err


def test_deep_unavailable_is_one_message_and_the_rest_runs(tmp_path, chairs_root, capsys, monkeypatch):
    def broken():
        raise methods_mod.MethodUnavailable("deep: cvdeeppt.calcOpticalFlowDeep cannot be imported (test)")

    monkeypatch.setattr(methods_mod, "_import_deep", broken)
    out = tmp_path / "res"
    assert main(["--chairs", str(chairs_root), "--methods", "deep,klt", "--points", "30", "--out", str(out),
                 "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert err.count("cvdeeppt.calcOpticalFlowDeep cannot be imported") == 1
    assert list(_results(out)["chairs"]["all"]) == ["klt"]
    assert "deep" in json.loads((out / "run.json").read_text())["unavailable"]


def test_a_method_failing_mid_run_is_left_out(tmp_path, chairs_root, capsys, monkeypatch):
    calls = {"n": 0}
    real = methods_mod.track_dis

    def flaky(prev, nxt, pts):
        calls["n"] += 1
        if calls["n"] >= 3:  # warm-up and first pair succeed
            raise RuntimeError("boom")
        return real(prev, nxt, pts)

    monkeypatch.setitem(methods_mod._METHODS, "dis", flaky)
    out = tmp_path / "res"
    assert main(["--chairs", str(chairs_root), "--methods", "klt,dis", "--points", "30", "--out", str(out),
                 "--no-progress"]) == 0
    assert "method dis failed" in capsys.readouterr().err
    res = _results(out)
    assert list(res["chairs"]["all"]) == ["klt"]
    assert "boom" in json.loads((out / "run.json").read_text())["failed"]["dis"]


def test_a_pair_without_valid_ground_truth_leaves_every_method_in(tmp_path, capsys):
    """cv2's trackers reject an empty point set: a pair with no valid point is skipped before any method
    runs, so no method is taken for failed on the pairs after it."""
    from compare.datasets.io import read_kitti_flow, write_kitti_flow
    from .helpers import write_kitti_fixture
    root = write_kitti_fixture(tmp_path / "kitti", n=2)
    gt = root / "training" / "flow_occ" / "000000_10.png"
    flow, valid = read_kitti_flow(gt)
    write_kitti_flow(gt, flow, np.zeros_like(valid))
    out = tmp_path / "res"
    assert main(["--kitti", str(root), "--methods", "klt,klt_fb,dis", "--points", "30", "--out", str(out),
                 "--no-progress"]) == 0
    assert "no point with valid ground truth" in capsys.readouterr().err
    assert list(_results(out)["kitti2015_occ"]["all"]) == ["klt", "klt_fb", "dis"]
    assert "failed" not in json.loads((out / "run.json").read_text()) or \
        not json.loads((out / "run.json").read_text())["failed"]


@pytest.mark.parametrize("shape", [(12, 200), (5, 5), (240, 320)])
def test_dis_takes_small_images_many_points_and_none(shape):
    """OpenCV's DIS crashes on some images under 16 px high: smaller images are padded; cv2.remap's maps
    stay under SHRT_MAX rows however many the points."""
    from .helpers import shifted, textured
    a = cv2.cvtColor(textured(3, 240, 320), cv2.COLOR_BGR2GRAY)[:shape[0], :shape[1]].copy()
    b = shifted(a, 2.0, 0.0)
    for n in (0, 7, 40000):
        pts = np.random.default_rng(n).uniform((2, 0), (shape[1] - 3, shape[0] - 1), (n, 1, 2)).astype(np.float32)
        p, status, _ = methods_mod.track_dis(a, b, pts)
        assert p.shape == (n, 2) and p.dtype == np.float32 and status.shape == (n,) and status.all()
        assert np.isfinite(p).all()
        if n and min(shape) >= 12:
            assert abs(np.median(p[:, 0] - pts[:, 0, 0]) - 2.0) < 0.3


def test_dis_on_a_small_image_does_not_change_later_calls():
    """cv2's DIS lowers its own finest scale for good on an image too small for it: each call has its own."""
    from .helpers import shifted, textured
    a = cv2.cvtColor(textured(4, 240, 320), cv2.COLOR_BGR2GRAY)
    b = shifted(a, 3.3, -1.2)
    pts = np.random.default_rng(0).uniform((0, 0), (319, 239), (300, 1, 2)).astype(np.float32)
    before, _, _ = methods_mod.track_dis(a, b, pts)
    methods_mod.track_dis(a[:5, :5].copy(), b[:5, :5].copy(), pts[:3] % 4)
    after, _, _ = methods_mod.track_dis(a, b, pts)
    np.testing.assert_array_equal(before, after)


def _deep_importable() -> bool:
    try:
        from cvdeeppt import calcOpticalFlowDeep  # noqa: F401
    except Exception:
        return False
    return True


needs_deep = pytest.mark.skipif(not _deep_importable(), reason="cvdeeppt.calcOpticalFlowDeep cannot be imported")


@needs_deep
def test_deep_runs_through_the_harness(tmp_path, chairs_root):
    """deep gets the same points as the others and its numbers land in the results (quality is
    cvdeeppt's own tests' business; here the harness is checked)."""
    out = tmp_path / "res"
    assert main(["--chairs", str(chairs_root), "--methods", "deep,klt", "--points", "40", "--out", str(out),
                 "--no-progress"]) == 0
    res = _results(out)["chairs"]["all"]
    assert set(res) == {"deep", "klt"}
    _check_flow_metrics(res["deep"])
    assert res["deep"]["n_points"] == res["klt"]["n_points"]
    assert json.loads((out / "run.json").read_text())["failed"] == {}


@needs_deep
def test_default_run_with_deep(tmp_path):
    out = tmp_path / "res"
    assert main(["--methods", "deep,klt_fb", "--points", "100", "--out", str(out), "--no-progress"]) == 0
    res = _results(out)
    for subset in res["default_kitti"].values():
        assert set(subset) == {"deep", "klt_fb"}
        _check_flow_metrics(subset["deep"])
        assert subset["deep"]["n_points"] == subset["klt_fb"]["n_points"]
    assert set(res["default_mis"]["homography"]) == {"deep", "klt_fb"}
    assert set(res["default_mis"]["tracks"]) == {"deep", "klt_fb"}


@pytest.mark.skipif(not (SHARED_DATA / "kitti2015").is_dir(), reason=f"{SHARED_DATA} absent")
def test_shared_kitti_numbers_are_sane(tmp_path):
    """KLT with 21x21 windows and 3 levels measured 74.5 % within 3 px on this pair (DESIGN.md)."""
    out = tmp_path / "res"
    assert main(["--kitti", str(SHARED_DATA / "kitti2015"), "--methods", "klt,klt_fb", "--out", str(out),
                 "--no-progress"]) == 0
    k = _results(out)["kitti2015_occ"]["all"]
    assert k["klt_fb"]["n_points"] >= 500
    assert 0.65 <= k["klt_fb"]["acc3"] <= 0.85
    assert k["klt_fb"]["acc3"] == k["klt"]["acc3"] and k["klt_fb"]["kept"] < k["klt"]["kept"]


@needs_deep
def test_deep_ablations_differ_from_deep_only_where_they_should():
    """Each variant is deep with one part changed: the same statuses (deep_own: the same positions of
    status-1 points, too), answers of the same layout."""
    from compare.methods import get_method
    from tests.conftest import textured_image

    img = textured_image(160, 240)
    img[50:110, 80:160] = 128  # a blank patch: low scores there, so the fallback has work
    nxt = cv2.warpAffine(img, np.float32([[1, 0, 4.3], [0, 1, -2.6]]), (240, 160), borderMode=cv2.BORDER_REFLECT)
    pts = np.random.default_rng(0).uniform(20, 140, (80, 1, 2)).astype(np.float32)
    ref, st, _ = get_method("deep")(img, nxt, pts)
    for name in ("deep_raw", "deep_init", "deep_own", "deep_median", "deep_noscale", "deep_novote", "deep_mixed"):
        p, s, dt = get_method(name)(img, nxt, pts)
        assert p.shape == ref.shape and p.dtype == np.float32 and s.dtype == bool and dt > 0
    from compare.methods import _ABLATION_TRACKERS

    assert _ABLATION_TRACKERS["deep_noscale"].options["scales"] == ()  # the one part changed
    assert _ABLATION_TRACKERS["deep_novote"].options["scale_votes"] == 0
    assert _ABLATION_TRACKERS["deep_median"].options["fallback_affine"] == 0
    assert _ABLATION_TRACKERS["deep_mixed"].store_dtype == torch.float16
    own, st_own, _ = get_method("deep_own")(img, nxt, pts)
    np.testing.assert_array_equal(st_own, st)
    np.testing.assert_array_equal(own[st], ref[st])
    # the fallback moved some status-0 points (seen with the DIS hypothesis off: it places the blank
    # patch's points without the fallback too)
    from compare.methods import set_deep_options

    set_deep_options({"dis_check": 0.0})
    try:
        ref, st, _ = get_method("deep")(img, nxt, pts)
        own, st_own, _ = get_method("deep_own")(img, nxt, pts)
    finally:
        set_deep_options(None)
    np.testing.assert_array_equal(st_own, st)
    assert (np.abs(own - ref).max(1) > 0.5).any()


@needs_deep
def test_weights_file_is_used_and_recorded(tmp_path, chairs_root):
    import hashlib

    import torch

    from cvdeeppt.weights import load_pretrained

    model = load_pretrained()
    same, other = tmp_path / "same.pt", tmp_path / "other.pt"
    torch.save({"config": model.config, "state_dict": model.state_dict()}, same)
    state = {k: v.clone() for k, v in model.state_dict().items()}
    first = [k for k in state if k.startswith("tower") and k.endswith("weight")][0]
    state[first] = torch.randn(state[first].shape, generator=torch.Generator().manual_seed(0))  # another tower
    torch.save({"config": model.config, "state_dict": state}, other)
    runs = {}
    for name, extra in (("packaged", []), ("same", ["--weights", str(same)]), ("other", ["--weights", str(other)])):
        out = tmp_path / name
        assert main(["--chairs", str(chairs_root), "--methods", "deep,deep_own", "--points", "40",
                     "--out", str(out), "--no-progress"] + extra) == 0
        runs[name] = (_results(out)["chairs"]["all"], json.loads((out / "run.json").read_text())["deep_weights"])
    assert runs["same"][1] == {"path": str(same), "sha256": hashlib.sha256(same.read_bytes()).hexdigest(),
                               "selectors": None}
    assert runs["packaged"][1]["path"] is None
    from compare.methods import _DEEP_MODEL

    assert _DEEP_MODEL["model"] == "deeppt"  # the run gave the packaged weights back
    for m in ("deep", "deep_own"):
        assert runs["same"][0][m]["acc1"] == runs["packaged"][0][m]["acc1"]
        assert runs["other"][0][m]["median_epe"] != runs["packaged"][0][m]["median_epe"]


def test_weights_leave_deep_fast_alone_and_run_json_records_its_sha(tmp_path, chairs_root, capsys):
    from cvdeeppt.weights import WEIGHTS

    out = tmp_path / "o"
    assert main(["--chairs", str(chairs_root), "--methods", "deep_fast", "--points", "20", "--out", str(out),
                 "--no-progress", "--weights", str(tmp_path / "unused.pt")]) == 0
    assert "neither deep nor a variant of it" in capsys.readouterr().err
    run = json.loads((out / "run.json").read_text())
    assert run["deep_fast_weights"] == {"path": None, "sha256": WEIGHTS["deeppt_fast"][1]}
    assert run["deep_weights"] is None and run["methods"] == ["deep_fast"]


def test_selectors_for_your_own_weights_reach_deep_and_run_json(tmp_path, chairs_root, capsys, monkeypatch):
    import hashlib

    from cvdeeppt.train.selector import main as fit_selector
    from cvdeeppt.weights import load_pretrained

    model = load_pretrained()
    with torch.no_grad():
        next(model.parameters()).mul_(1.01)
    weights, first, fine = tmp_path / "mine.pt", tmp_path / "first.json", tmp_path / "fine.json"
    torch.save({"config": model.config, "state_dict": model.state_dict()}, weights)
    for out, extra in ((first, []), (fine, ["--finest-scale", "0"])):
        fit_selector(["--weights", str(weights), "--out", str(out), "--pairs", "1", "--points", "40", "--no-progress",
                      *extra])
    common = ["--chairs", str(chairs_root), "--methods", "deep,deep_own", "--points", "40", "--no-progress"]
    out = tmp_path / "with"
    import cvdeeppt

    built, tracker_class = [], cvdeeppt.DeepTracker

    class Spy(tracker_class):  # records what each method's tracker is built with
        def __init__(self, model, *args, **kw):
            super().__init__(model, *args, **kw)
            built.append((model, self.selector, self.fine_selector))

    monkeypatch.setattr(cvdeeppt, "DeepTracker", Spy)
    assert main(common[:3] + ["deep,deep_own,deep_fast"] + common[4:] + [
        "--out", str(out), "--weights", str(weights), "--selector", str(first), "--selector", str(fine)]) == 0
    monkeypatch.setattr(cvdeeppt, "DeepTracker", tracker_class)
    # deep and its variant track with the files' selectors, deep_fast with its own packaged ones
    mine = [(s1, s2) for m, s1, s2 in built if not isinstance(m, str)]
    assert len(mine) == 2 and all(s1.to_json() == first.read_text() and s2.to_json() == fine.read_text()
                                  for s1, s2 in mine)
    # ... and deep_fast as it runs without them
    alone = tmp_path / "fast"
    assert main(common[:3] + ["deep_fast"] + common[4:] + ["--out", str(alone)]) == 0
    assert _results(out)["chairs"]["all"]["deep_fast"]["acc1"] == _results(alone)["chairs"]["all"]["deep_fast"]["acc1"]
    assert _results(out)["chairs"]["all"]["deep_fast"]["median_epe"] == \
        _results(alone)["chairs"]["all"]["deep_fast"]["median_epe"]
    run = json.loads((out / "run.json").read_text())
    assert run["deep_weights"]["selectors"] == [{"path": str(f), "sha256": hashlib.sha256(f.read_bytes()).hexdigest()}
                                                for f in (first, fine)]
    assert methods_mod._DEEP_MODEL["selectors"] is None  # the run gave the packaged weights back
    capsys.readouterr()
    for extra, match in ((["--selector", str(first)], "give --weights FILE too"),
                         (["--weights", str(weights)] + ["--selector", str(first)] * 3, "at most 2"),
                         (["--weights", str(tmp_path / "mine.pt"), "--selector", str(fine)], "finest scale 0")):
        assert main(common + ["--out", str(tmp_path / "bad")] + extra) == 2
        assert match in capsys.readouterr().err


def test_bad_weights_file_names_the_argument(tmp_path, chairs_root, capsys):
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a weights file")
    assert main(["--chairs", str(chairs_root), "--methods", "deep", "--weights", str(bad), "--option", "fb_check=2",
                 "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    assert "--weights" in capsys.readouterr().err
    assert methods_mod._DEEP_OPTIONS == {}  # the options given with it do not outlive the run


def test_lk_params_reach_every_lucas_kanade_call_and_run_json(tmp_path, chairs_root, monkeypatch):
    seen, lk = set(), cv2.calcOpticalFlowPyrLK

    def spy(*args, **kw):
        seen.add((kw.get("winSize"), kw.get("maxLevel"), kw.get("criteria")))
        return lk(*args, **kw)

    def deep(prev, nxt, pts, next_pts, **kw):  # what calcOpticalFlowDeep is given
        kw.pop("model")
        seen.add((kw["winSize"], kw["maxLevel"], kw["criteria"]))
        return pts.copy(), np.ones((len(pts), 1), np.uint8), np.zeros((len(pts), 1), np.float32)

    monkeypatch.setattr(methods_mod.cv2, "calcOpticalFlowPyrLK", spy)
    monkeypatch.setattr(methods_mod, "_import_deep", lambda: deep)
    out = tmp_path / "res"
    default = dict(methods_mod.LK_PARAMS)
    assert main(["--chairs", str(chairs_root), "--methods", "deep,klt,klt_fb", "--points", "30", "--criteria",
                 "30", "0.01", "--win-size", "15", "--max-level", "2", "--out", str(out), "--no-progress"]) == 0
    asked = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    assert seen == {((15, 15), 2, asked)}
    run = json.loads((out / "run.json").read_text())["lk_params"]
    assert run == {"winSize": [15, 15], "maxLevel": 2, "criteria": list(asked)}
    assert methods_mod.LK_PARAMS == default  # restored for later callers
    main(["--chairs", str(chairs_root), "--methods", "klt", "--points", "30", "--out", str(out), "--no-progress"])
    run = json.loads((out / "run.json").read_text())["lk_params"]
    assert run == {"winSize": list(default["winSize"]), "maxLevel": default["maxLevel"],
                   "criteria": list(default["criteria"])}


@pytest.mark.parametrize("args", [
    ["--criteria", "0", "0.03"], ["--criteria", "2.5", "0.03"], ["--criteria", "10", "-1"], ["--criteria", "10", "nan"],
    ["--criteria", "inf", "0.03"], ["--win-size", "2"], ["--win-size", "2000"], ["--max-level", "-1"],
    ["--max-level", "17"]])
def test_bad_lk_params_name_the_argument(tmp_path, chairs_root, capsys, args):
    assert main(["--chairs", str(chairs_root), "--methods", "klt", *args, "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 2
    assert args[0] in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@needs_deep
def test_options_reach_every_deep_method_and_run_json(tmp_path, chairs_root):
    """``--option refine=false`` makes deep what deep_raw is (deep_fast too changes), run.json records
    it and each packaged model's own values, and the run leaves the defaults to later callers."""
    import cvdeeppt

    runs = {}
    for name, extra in (("plain", []), ("options", ["--option", "refine=false", "--option", "precision=mixed"])):
        out = tmp_path / name
        assert main(["--chairs", str(chairs_root), "--methods", "deep,deep_fast,deep_raw", "--points", "40",
                     "--out", str(out), "--no-progress"] + extra) == 0
        info = json.loads((out / "run.json").read_text())
        runs[name] = (_results(out)["chairs"]["all"], info["deep_options"])
        assert info["model_defaults"] == cvdeeppt.MODEL_DEFAULTS  # (no tuple among their values)
    plain, options = runs["plain"][0], runs["options"][0]

    def figures(m):  # (the median point is one DIS places, the same either way, on this fixture)
        return tuple(m[k] for k in ("median_epe", "acc1", "acc2", "acc3", "kept"))

    assert figures(plain["deep"]) != figures(plain["deep_raw"])  # the refinement moves points here
    assert figures(options["deep"]) == figures(options["deep_raw"])
    assert figures(options["deep_fast"]) != figures(plain["deep_fast"])
    assert runs["options"][1] == {"refine": False, "precision": "mixed"} and runs["plain"][1] == {}
    assert methods_mod._DEEP_OPTIONS == {} and methods_mod._ABLATION_TRACKERS == {}


@needs_deep
@pytest.mark.parametrize("text,says", [
    ("refine", "KEY=VALUE"), ("=1", "KEY=VALUE"), ("nosuch=1", "unknown option 'nosuch'"),
    ("refine=maybe", "expected true or false"), ("neighbours=2.5", "expected an integer"),
    ("fb_check=far", "expected a number"), ("scales=0.8,x", "comma-separated factors"),
    ("score_threshold=-1", "score_threshold"), ("precision=fp8", "precision"), ("scales=1", "scales")])
def test_bad_option_names_the_argument(tmp_path, chairs_root, capsys, text, says):
    assert main(["--chairs", str(chairs_root), "--methods", "deep", "--option", text, "--out", str(tmp_path / "o"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "--option" in err and says in err, err
    assert not (tmp_path / "o").exists() and methods_mod._DEEP_OPTIONS == {}


@needs_deep  # (the options are read against cvdeeppt.DEFAULTS)
def test_options_without_a_deep_method_are_not_used(tmp_path, chairs_root, capsys):
    out = tmp_path / "o"
    assert main(["--chairs", str(chairs_root), "--methods", "klt", "--option", "refine=false", "--points", "20",
                 "--out", str(out), "--no-progress"]) == 0
    assert "no Deep-PT method among --methods" in capsys.readouterr().err
    assert json.loads((out / "run.json").read_text())["deep_options"] == {}


@needs_deep  # (the options are read against cvdeeppt.DEFAULTS)
def test_parse_deep_options_reads_a_command_line_and_its_json():
    """The parser behind both commands' ``--option``: a later value wins, ``scales=`` is none, and
    what run.json / speed.json record is JSON's kind (the tuple a list)."""
    got = methods_mod.parse_deep_options(["fb_check=2", "scales=0.8, 1.25", "refine=off", "fb_check=0", "neighbours=4"])
    assert got == {"fb_check": 0.0, "scales": (0.8, 1.25), "refine": False, "neighbours": 4}
    assert methods_mod.options_json(got) == {"fb_check": 0.0, "scales": [0.8, 1.25], "refine": False, "neighbours": 4}
    assert json.loads(json.dumps(methods_mod.options_json(got))) == methods_mod.options_json(got)
    assert methods_mod.parse_deep_options(["scales="]) == {"scales": ()} and methods_mod.parse_deep_options([]) == {}
    with pytest.raises(ValueError, match=r"^--option neighbours=2\.5: expected an integer"):
        methods_mod.parse_deep_options(["fb_check=1", "neighbours=2.5"])


def test_parse_deep_options_says_when_cvdeeppt_does_not_import(monkeypatch):
    monkeypatch.setitem(sys.modules, "cvdeeppt", None)  # ``import cvdeeppt`` raises ImportError
    with pytest.raises(ValueError, match=r"^--option fb_check=0: needs cvdeeppt, which does not import"):
        methods_mod.parse_deep_options(["fb_check=0"])


def test_options_of_a_classical_run_need_no_cvdeeppt(tmp_path, chairs_root, monkeypatch, capsys):
    """A run without a Deep-PT method does not read --option (its kinds come from cvdeeppt): it warns and runs."""
    monkeypatch.setitem(sys.modules, "cvdeeppt", None)  # ``import cvdeeppt`` raises ImportError
    out = tmp_path / "o"
    assert main(["--chairs", str(chairs_root), "--methods", "klt,dis", "--option", "refine=false", "--points", "20",
                 "--out", str(out), "--no-progress"]) == 0
    assert "no Deep-PT method among --methods" in capsys.readouterr().err
    assert json.loads((out / "run.json").read_text())["deep_options"] == {}
