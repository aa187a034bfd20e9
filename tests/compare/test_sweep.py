"""``python -m compare.sweep``: a benchmark run per option variant, and their difference."""
import json

import pytest

import compare.methods as methods_mod
from compare.sweep import main, read_variants, variant_folder
from .test_cli import needs_deep


def test_variants_from_text_and_their_folders():
    assert read_variants("level_step=1\n\n# a comment\nfallback_spread=2  fallback_affine=4 # both\n") == [
        ["level_step=1"], ["fallback_spread=2", "fallback_affine=4"]]
    assert variant_folder(["fallback_spread=2", "fallback_affine=4"]) == "fallback_spread=2+fallback_affine=4"
    assert variant_folder(["scales=0.8,1.25"]) == "scales=0.8,1.25" and variant_folder(["a=x/y"]) == "a=x_y"


def test_each_variant_of_the_tuning_file_is_valid_and_changes_a_packaged_models_defaults():
    from pathlib import Path

    import cvdeeppt
    from cvdeeppt.tracker import _check_options

    variants = read_variants((Path(methods_mod.__file__).parent / "tuning.txt").read_text())
    bases = [{**cvdeeppt.DEFAULTS, **own} for own in cvdeeppt.MODEL_DEFAULTS.values()]
    assert len(variants) > 40
    for words in variants:
        options = methods_mod.parse_deep_options(words)
        _check_options(options)  # raises on an unknown name or a bad value
        assert any(base[k] != v for base in bases for k, v in options.items()), f"{words} is a base"


@needs_deep
def test_a_sweep_runs_each_variant_once_and_resumes(tmp_path, chairs_root, capsys):
    out = tmp_path / "sweep"
    argv = ["--chairs", str(chairs_root), "--methods", "deep_fast,klt", "--points", "30", "--option", "fb_check=0",
            "--vary", "refine=false", "--vary", "fb_check=2 neighbours=4", "--out", str(out), "--no-progress"]
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert (out / "diff.md").read_text() in printed
    folders = {"base", "refine=false", "fb_check=2+neighbours=4"}
    assert folders <= {p.name for p in out.iterdir()}
    runs = {name: json.loads((out / name / "run.json").read_text()) for name in folders}
    assert runs["base"]["deep_options"] == {"fb_check": 0.0}
    assert runs["refine=false"]["deep_options"] == {"fb_check": 0.0, "refine": False}
    assert runs["fb_check=2+neighbours=4"]["deep_options"] == {"fb_check": 2.0, "neighbours": 4}  # the variant wins
    diff = json.loads((out / "diff.json").read_text())
    assert [r["label"] for r in diff["runs"]] == ["refine=false", "fb_check=2 neighbours=4"]
    changes = diff["runs"][0]["changes"]
    # options leave KLT
    assert changes["klt"]["chairs"] == {"acc1": 0.0, "acc2": 0.0, "acc3": 0.0, "kept": 0.0, "acc3_kept": 0.0}
    base = json.loads((out / "base" / "results.json").read_text())["chairs"]["all"]["deep_fast"]
    raw = json.loads((out / "refine=false" / "results.json").read_text())["chairs"]["all"]["deep_fast"]
    assert changes["deep_fast"]["chairs"]["acc1"] == pytest.approx(100 * (raw["acc1"] - base["acc1"]))
    assert raw["median_epe"] != base["median_epe"]  # the variant ran as asked
    assert methods_mod._DEEP_OPTIONS == {}  # nothing outlives the runs

    stamps = {name: (out / name / "results.json").stat().st_mtime_ns for name in folders}
    assert main(argv[:-3] + ["--vary", "refine_levels=1", "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert err.count("holds this run already; not run again") == 3
    assert all((out / name / "results.json").stat().st_mtime_ns == t for name, t in stamps.items())
    assert (out / "refine_levels=1" / "results.json").is_file()
    assert len(json.loads((out / "diff.json").read_text())["runs"]) == 3

    # weights that are not those the run recorded: run again
    info = json.loads((out / "base" / "run.json").read_text())
    info["deep_fast_weights"]["sha256"] = "0" * 64
    (out / "base" / "run.json").write_text(json.dumps(info))
    assert main(argv) == 0
    assert capsys.readouterr().err.count("not run again") == 2
    assert (out / "base" / "results.json").stat().st_mtime_ns != stamps["base"]

    # another point count is another benchmark: the base runs again
    assert main(["--chairs", str(chairs_root), "--methods", "deep_fast", "--points", "20", "--option", "fb_check=0",
                 "--vary", "refine=false", "--out", str(out), "--no-progress"]) == 0
    assert "not run again" not in capsys.readouterr().err
    assert json.loads((out / "base" / "run.json").read_text())["points"] == 20


@needs_deep
@pytest.mark.parametrize("extra,says", [
    ([], "no variant"), (["--vary", "nosuch=1"], "--vary nosuch=1: --option nosuch=1: unknown option"),
    (["--vary", "refine=false", "--vary", "refine=false"], "given twice"),
    (["--vary", "refine=false", "--methods", "klt,dis"], "no Deep-PT method"),
    (["--vary-file", "/nonexistent/variants.txt"], "--vary-file /nonexistent/variants.txt: cannot be read"),
    # a value the tracker refuses is found before the base run (it used to end the sweep after it)
    (["--vary", "refine=false", "--vary", "dis_fine=5"], "--vary dis_fine=5: DeepTracker: option dis_fine"),
    (["--vary", "score_threshold=-1"], "--vary score_threshold=-1: "),
    (["--option", "neighbours=2.5", "--vary", "refine=false"], "--option neighbours=2.5: expected an integer"),
    (["--option", "scales=9", "--vary", "fb_check=2"], "--option: DeepTracker: option scales")])  # not the variant's
def test_bad_sweeps_exit_2_and_say_why(tmp_path, chairs_root, capsys, monkeypatch, extra, says):
    monkeypatch.setattr("compare.sweep.compare_main", lambda argv: pytest.fail("ran a benchmark"))
    out = tmp_path / "sweep"
    assert main(["--chairs", str(chairs_root), "--out", str(out), "--no-progress", *extra]) == 2
    assert says in capsys.readouterr().err
    assert not out.exists()


@needs_deep
def test_an_out_that_is_a_file_or_under_one_exits_2(tmp_path, chairs_root, capsys):
    afile = tmp_path / "afile"
    afile.write_text("mine")
    for out, says in ((afile, "expected a folder, and that is a file"), (afile / "sub", "cannot make that folder")):
        # (one under a file was a NotADirectoryError traceback when the base run's folder was made)
        assert main(["--chairs", str(chairs_root), "--vary", "refine=false", "--out", str(out), "--no-progress"]) == 2
        assert f"--out {out}: {says}" in capsys.readouterr().err and afile.read_text() == "mine"


def test_a_recorded_run_that_evaluated_nothing_is_not_taken_for_done(tmp_path):
    from compare.sweep import _done

    folder = tmp_path / "base"
    folder.mkdir()
    argv = ["--chairs", "x", "--methods", "deep", "--out", str(folder), "--no-progress"]
    (folder / "run.json").write_text(json.dumps({"command": "python -m compare " + " ".join(argv)}))
    (folder / "results.json").write_text(json.dumps({"chairs": {}}))  # compare's exit 1: nothing evaluated
    assert not _done(folder, argv)


@needs_deep
def test_a_bad_line_of_the_vary_file_is_named_as_the_files(tmp_path, chairs_root, capsys):
    lines = tmp_path / "variants.txt"
    lines.write_text("refine=false\nnosuch=1  # a typo\n")
    assert main(["--chairs", str(chairs_root), "--vary-file", str(lines), "--out", str(tmp_path / "s"),
                 "--no-progress"]) == 2
    assert f"--vary-file {lines}: nosuch=1: --option nosuch=1: unknown option" in capsys.readouterr().err


def test_a_bad_benchmark_argument_exits_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["--vary", "refine=false", "--points", "many", "--out", str(tmp_path / "s")])
    assert e.value.code == 2 and "--points" in capsys.readouterr().err
