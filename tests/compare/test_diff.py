"""``python -m compare.diff``: the change between benchmark runs."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from compare.__main__ import main as compare_main
from compare.diff import differences, load_run, main, markdown, run_label

REPO = Path(__file__).resolve().parents[2]


def _flow(acc1, acc2, acc3, kept, acc3_kept=None):
    out = {"acc1": acc1, "acc2": acc2, "acc3": acc3, "acc5": acc3, "kept": kept, "n_points": 100}
    return out if acc3_kept is None else {**out, "acc3_kept": acc3_kept}


def _write_run(folder: Path, results: dict, options: dict) -> Path:
    folder.mkdir(parents=True)
    (folder / "results.json").write_text(json.dumps(results))
    (folder / "run.json").write_text(json.dumps({"deep_options": options, "methods": []}))
    return folder


def _mis(inl3, inl5, kept):
    return {"homography": {"deep": {"inlier3": inl3, "inlier5": inl5, "kept": kept, "backproj_mean": 1.0}}}


def test_changes_are_percentage_points_against_the_base(tmp_path):
    base = _write_run(tmp_path / "base", {
        "kitti": {"all": {"deep": _flow(0.80, 0.85, 0.90, 0.70, 0.96), "klt": _flow(0.5, 0.6, 0.7, 0.9)},
                  "motion<=18": {"deep": _flow(0.9, 0.9, 0.9, 0.9)}},
        "mis": _mis(0.9, 0.95, 0.8)}, {"precision": "mixed"})
    run = _write_run(tmp_path / "lvl", {
        "kitti": {"all": {"deep": _flow(0.825, 0.85, 0.88, 0.75, 0.95)}},
        "mis": _mis(0.91, None, 0.8)}, {"precision": "mixed", "level_step": 1, "scales": [0.75, 1.33]})
    diff = differences(load_run(base), [load_run(run)])
    assert diff["methods"] == ["deep", "klt"]
    assert diff["base"]["deep"]["kitti"] == {"acc1": 0.80, "acc2": 0.85, "acc3": 0.90, "kept": 0.70, "acc3_kept": 0.96}
    assert diff["base"]["klt"]["kitti"]["acc3_kept"] is None  # (a run without the figure)
    ch = diff["runs"][0]["changes"]
    assert ch["deep"]["kitti"] == pytest.approx({"acc1": 2.5, "acc2": 0.0, "acc3": -2.0, "kept": 5.0,
                                                 "acc3_kept": -1.0})
    assert ch["deep"]["mis"]["inlier3"] == pytest.approx(1.0) and ch["deep"]["mis"]["inlier5"] is None
    assert "klt" not in ch  # the run has no klt: no row of changes for it
    assert diff["runs"][0]["label"] == "level_step=1 scales=0.75,1.33"  # what differs from the base
    text = markdown(diff)
    assert "kitti 1 px / 2 px / 3 px / kept / kept 3 px" in text
    assert "| base (%) | 80.0 / 85.0 / 90.0 / 70.0 / 96.0 | 90.0 / 95.0 / 80.0 |" in text
    assert "| level_step=1 scales=0.75,1.33 | +2.5 / +0.0 / -2.0 / +5.0 / -1.0 | +1.0 / — / +0.0 |" in text
    assert "### klt" in text and "| level_step=1 scales=0.75,1.33 | — | — |" in text


def test_labels_name_options_else_the_folder(tmp_path):
    base = {"folder": "x/base", "options": {"fb_check": 0.0, "refine": True}}
    assert run_label({"folder": "x/b", "options": {"fb_check": 2.0, "refine": True}}, base) == "fb_check=2"
    assert run_label({"folder": "x/b", "options": {"fb_check": 0.0, "refine": False}}, base) == "refine=false"
    assert run_label({"folder": "x/b", "options": {"refine": True}}, base) == "fb_check default"
    assert run_label({"folder": "x/other", "options": {"fb_check": 0.0, "refine": True}}, base) == "other"
    assert run_label({"folder": "x/s", "options": {"scales": []}}, {"folder": "b", "options": {}}) == "scales="


def test_bad_folders_exit_2_and_name_them(tmp_path, capsys):
    good = _write_run(tmp_path / "good", {"kitti": {"all": {"deep": _flow(0.8, 0.85, 0.9, 0.7)}}}, {})
    (tmp_path / "empty").mkdir()
    assert main([str(good), str(tmp_path / "empty")]) == 2
    err = capsys.readouterr().err
    assert "empty" in err and "results.json and run.json" in err
    other = _write_run(tmp_path / "other", {"chairs": {"all": {"dis": _flow(0.8, 0.85, 0.9, 0.7)}}}, {})
    assert main([str(good), str(other)]) == 2
    assert "share no method and dataset" in capsys.readouterr().err
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "results.json").write_text("[1]")
    (bad / "run.json").write_text("{}")
    assert main([str(good), str(bad)]) == 2
    assert "bad: expected JSON objects" in capsys.readouterr().err
    # objects of the wrong shape (they ended in AttributeError / TypeError)
    flat = _write_run(tmp_path / "flat", {"a": 1}, {})
    assert main([str(good), str(flat)]) == 2
    assert "flat: expected results.json to map each dataset" in capsys.readouterr().err
    listed = _write_run(tmp_path / "listed", {"kitti": {"all": {"deep": _flow(0.8, 0.85, 0.9, 0.7)}}}, [1, 2])
    assert main([str(good), str(listed)]) == 2
    assert "listed: expected run.json's deep_options to be an object, got list" in capsys.readouterr().err
    # outputs that cannot be written: said before the tables are printed
    same = _write_run(tmp_path / "same", {"kitti": {"all": {"deep": _flow(0.8, 0.85, 0.9, 0.7)}}}, {"refine": False})
    for flag, target in (("--out", tmp_path), ("--json", tmp_path / "no" / "d.json")):
        assert main([str(good), str(same), flag, str(target)]) == 2
        captured = capsys.readouterr()
        assert f"{flag} {target}: expected a file in an existing folder" in captured.err and not captured.out


def test_the_same_data_under_another_spelling_is_the_same_benchmark(tmp_path, capsys):
    figures = {"kitti": {"all": {"deep": _flow(0.8, 0.85, 0.9, 0.7)}}}
    runs = []
    for name, root, options in (("a", "../data/kitti", {}), ("b", "/abs/data/kitti", {"refine": False})):
        folder = _write_run(tmp_path / name, figures, options)
        (folder / "run.json").write_text(json.dumps({"deep_options": options, "points": 1000, "datasets": [
            {"name": "kitti", "root": root, "items": 1}]}))
        runs.append(str(folder))
    assert main(runs) == 0
    assert "not the same benchmark" not in capsys.readouterr().err
    (tmp_path / "b" / "run.json").write_text(json.dumps({"deep_options": {"refine": False}, "points": 500}))
    assert main(runs) == 0
    assert "(run.json: its points differs)" in capsys.readouterr().err


def test_two_benchmark_runs_end_to_end(tmp_path, chairs_root):
    """Two real ``python -m compare`` runs that differ in their points; the diff reads their folders."""
    outs = []
    for seed in (0, 1):
        out = tmp_path / f"seed{seed}"
        assert compare_main(["--chairs", str(chairs_root), "--methods", "klt,dis", "--points", "40", "--seed",
                             str(seed), "--out", str(out), "--no-progress"]) == 0
        outs.append(out)
    md, js = tmp_path / "diff.md", tmp_path / "diff.json"
    r = subprocess.run([sys.executable, "-m", "compare.diff", *map(str, outs), "--out", str(md), "--json", str(js)],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "is not the same benchmark" in r.stderr and "its seed differs" in r.stderr  # (the points differ)
    assert r.stdout == md.read_text() and "### klt" in r.stdout and "### dis" in r.stdout
    diff = json.loads(js.read_text())
    assert diff["methods"] == ["klt", "dis"] and diff["runs"][0]["label"] == "seed1"
    base = json.loads((outs[0] / "results.json").read_text())["chairs"]["all"]["klt"]
    other = json.loads((outs[1] / "results.json").read_text())["chairs"]["all"]["klt"]
    assert diff["runs"][0]["changes"]["klt"]["chairs"]["acc1"] == pytest.approx(100 * (other["acc1"] - base["acc1"]))
