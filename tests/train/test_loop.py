"""The training command: all three stages run, checkpoint, resume, and produce loadable weights."""
import json

import pytest
import torch

from cvdeeppt.model import DeepPT, correlate, gather_windows, normalize
from cvdeeppt.train.__main__ import main
from cvdeeppt.train.data import HALF_RF, SyntheticPairs
from cvdeeppt.train.loop import point_logits
from cvdeeppt.weights import load_pretrained
from tests.train.test_data import write_kitti_fixture

pytest.importorskip("skimage")


def test_three_stages_resume_and_load(tmp_path):
    out = tmp_path / "run"
    args = ["--out", str(out), "--steps", "2,1,1", "--batch-pairs", "2", "--points", "16", "--size", "96",
            "--workers", "0", "--channels", "8", "--out-channels", "16"]
    main(args)
    log = [json.loads(line) for line in open(out / "train.log")]
    assert [r["stage"] for r in log if r.get("done")] == [1, 2, 3]
    summary = json.loads(open(out / "summary.json").read())
    model = load_pretrained(path=out / "deeppt.pt", sha256=summary["sha256"])
    assert model.config == {"channels": 8, "out_channels": 16}
    # a finished run resumes to the same weights without training again
    before = (out / "deeppt.pt").read_bytes()
    main(args)
    a = torch.load(out / "deeppt.pt", weights_only=True)["state_dict"]
    b = torch.load(__import__("io").BytesIO(before), weights_only=True)["state_dict"]
    assert all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("old_style", [False, True])
def test_resume_at_a_stage_boundary(tmp_path, monkeypatch, old_style):
    """A run stopped right after a stage ended (its checkpoint says: next stage, step 0) resumes that
    stage with its own optimizer: it trains the next head and leaves the frozen parts as they were;
    also from such a checkpoint written by an earlier version, with the finished stage's optimizer."""
    import cvdeeppt.train.loop as loop

    out = tmp_path / "run"
    args = ["--out", str(out), "--steps", "2,2,2", "--batch-pairs", "2", "--points", "16", "--size", "96",
            "--workers", "0", "--channels", "8", "--out-channels", "16"]
    step = loop._stage_step

    def stop_at_stage_3(stage, *a, **k):
        if stage == 3:
            raise KeyboardInterrupt  # as a user's Ctrl-C (or a kill) right after stage 2's checkpoint
        return step(stage, *a, **k)

    monkeypatch.setattr(loop, "_stage_step", stop_at_stage_3)
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 130
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["state"]["stage"] == 3 and ck["state"]["step"] == 0 and ck["optimizer"] is None
    if old_style:  # as earlier versions wrote it: the finished stage's optimizer (the score head's moments)
        model = DeepPT(8, 16)
        model.load_state_dict(ck["model"])
        opt = torch.optim.Adam(model.score.parameters())
        model.score(torch.rand(3, 37, 37), torch.rand(3)).sum().backward()
        opt.step()
        torch.save({**ck, "optimizer": opt.state_dict()}, out / "checkpoint.pt")
    monkeypatch.setattr(loop, "_stage_step", step)
    main(args)
    log = [json.loads(line) for line in open(out / "train.log")]
    assert [(r["stage"], r["steps"]) for r in log if r.get("done")] == [(1, 2), (2, 2), (3, 2)]
    final = torch.load(out / "deeppt.pt", weights_only=True)["state_dict"]
    for k, v in ck["model"].items():
        assert torch.equal(final[k], v) != k.startswith("detector."), k  # only the detector head trained


def test_kitti_root_mixes_real_flow(tmp_path):
    root = write_kitti_fixture(tmp_path / "kitti")
    out = tmp_path / "run"
    main(["--out", str(out), "--steps", "1,1,1", "--batch-pairs", "2", "--points", "8", "--size", "96",
          "--workers", "0", "--channels", "8", "--out-channels", "16", "--kitti-root", str(root),
          "--kitti-share", "1.0"])
    assert (out / "deeppt.pt").exists()


@pytest.mark.parametrize("shuffle", [False, True])
def test_point_logits_equal_window_correlation(shuffle):
    """The dense training correlation equals gathering each 37x37 window and correlating it."""
    torch.manual_seed(0)
    batch = SyntheticPairs(batch_pairs=3, points=24, size=96, seed=1).batch(0)
    model = DeepPT(8, 16).eval()
    logits, query, offset, _ = point_logits(model, batch, torch.device("cpu"), shuffle_windows=shuffle)
    with torch.no_grad():
        ft, ft1 = model.tower(normalize(batch.frame_t)), model.tower(normalize(batch.frame_t1))
    b, k, _ = batch.query.shape
    fq = batch.query.reshape(-1, 2) - HALF_RF
    bidx = torch.arange(b).repeat_interleave(k)
    windows, _ = gather_windows(ft1, (bidx + 1) % b if shuffle else bidx, fq)
    expected = correlate(ft[bidx, :, fq[:, 1], fq[:, 0]], windows)
    torch.testing.assert_close(logits, expected, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(offset, (batch.truth - batch.query.float()).reshape(-1, 2))


def test_amp_logits_stay_close_to_float32():
    torch.manual_seed(0)
    batch = SyntheticPairs(batch_pairs=2, points=16, size=96, seed=4).batch(0)
    model = DeepPT(8, 16).eval()
    with torch.no_grad():
        full, _, _, _ = point_logits(model, batch, torch.device("cpu"))
        half, _, _, _ = point_logits(model, batch, torch.device("cpu"), amp=True)
    assert half.dtype == torch.float32
    assert (half - full).abs().max() <= 0.05 * full.abs().max()


@pytest.mark.filterwarnings("ignore:--amp on .* without native bfloat16:RuntimeWarning")  # (where bf16 is emulated)
def test_init_fine_tunes_from_a_weights_file(tmp_path):
    base = ["--batch-pairs", "2", "--points", "8", "--size", "96", "--workers", "0",
            "--channels", "8", "--out-channels", "16"]
    main(["--out", str(tmp_path / "a"), "--steps", "1,1,1"] + base)
    start = tmp_path / "a" / "deeppt.pt"
    main(["--out", str(tmp_path / "b"), "--steps", "1,1,1", "--lr", "0,0,0", "--amp", "--init", str(start),
          "--strong-share", "0.5", "--leaves", "2"] + base)
    a = torch.load(start, weights_only=True)["state_dict"]
    b = torch.load(tmp_path / "b" / "deeppt.pt", weights_only=True)["state_dict"]
    # with a zero learning rate only batch-norm statistics move: every learned tensor is the start's
    learned = [k for k in a if not k.endswith(("running_mean", "running_var", "num_batches_tracked"))]
    assert learned and all(torch.equal(a[k], b[k]) for k in learned)
    summary = json.loads(open(tmp_path / "b" / "summary.json").read())
    assert summary["config"]["init"] == str(start) and summary["config"]["amp"] is True
    assert summary["config"]["leaves"] == 2


def test_init_with_another_architecture_names_the_argument(tmp_path, capsys):
    main(["--out", str(tmp_path / "a"), "--steps", "1,1,1", "--batch-pairs", "2", "--points", "8", "--size", "96",
          "--workers", "0", "--channels", "8", "--out-channels", "16"])
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "b"), "--steps", "1,1,1", "--init", str(tmp_path / "a" / "deeppt.pt"),
              "--channels", "16", "--out-channels", "16", "--workers", "0"])
    assert "argument --init: " in capsys.readouterr().err and not (tmp_path / "b").exists()


TINY = ["--batch-pairs", "2", "--points", "8", "--size", "96", "--workers", "0", "--channels", "8",
        "--out-channels", "16"]


def test_a_run_that_cannot_start_names_the_flag_and_makes_no_folder(tmp_path, capsys, monkeypatch):
    afile = tmp_path / "afile"
    afile.write_text("x")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not weights")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for args, says in ((["--out", str(afile)], "argument --out: "), (["--out", ""], "argument --out: "),
                       (["--device", "cuda"], "argument --device: 'cuda', but torch.cuda.is_available() is False"),
                       (["--init", str(tmp_path / "missing.pt")], "argument --init: "),
                       (["--init", str(junk)], "argument --init: "),
                       (["--kitti-root", str(tmp_path / "nokitti")], "argument --kitti-root: "),
                       (["--seed", str(2 ** 70)], f"argument --seed: expected an integer from 0 to {2 ** 64 - 1}")):
        out = [] if "--out" in args else ["--out", str(tmp_path / "r")]
        with pytest.raises(SystemExit) as exc:
            main(out + args + ["--steps", "1,1,1"] + TINY)
        assert exc.value.code == 2, args
        err = capsys.readouterr().err
        assert says in err and "Traceback" not in err, (args, err)
    assert not (tmp_path / "r").exists() and afile.read_text() == "x"


def test_ctrl_c_keeps_the_steps_done_and_a_resume_asks_for_the_same_options(tmp_path, capsys, monkeypatch):
    import cvdeeppt.train.loop as loop

    out = tmp_path / "run"
    args = ["--out", str(out), "--steps", "6,1,1"] + TINY
    step, calls = loop._stage_step, []

    def ctrl_c_at_step_4(stage, *a, **k):
        calls.append(stage)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return step(stage, *a, **k)

    monkeypatch.setattr(loop, "_stage_step", ctrl_c_at_step_4)
    with pytest.raises(SystemExit) as exc:
        main(args)
    assert exc.value.code == 130 and "checkpoint.pt holds the steps done" in capsys.readouterr().err
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ck["state"]["stage"] == 1 and ck["state"]["step"] == 3 and ck["optimizer"] is not None
    monkeypatch.setattr(loop, "_stage_step", step)
    for other, says in ((["--seed", "7"], "--seed 0 there, 7 now"), (["--lr", "0,0,0"], "--lr ")):
        with pytest.raises(SystemExit):
            main(args + other)
        err = capsys.readouterr().err
        assert "argument --out: " in err and "holds the checkpoint of a run with other options" in err and says in err
    main(args + ["--minutes", "30,30,30"])  # a budget may change on resume
    log = [json.loads(line) for line in open(out / "train.log")]
    assert [(r["stage"], r["steps"]) for r in log if r.get("done")] == [(1, 6), (2, 1), (3, 1)]
    assert any(r.get("interrupted") for r in log)


@pytest.mark.parametrize("native", [False, True])
def test_amp_without_native_bf16_warns_and_logs(tmp_path, monkeypatch, native):
    import warnings

    import cvdeeppt.train.loop as loop

    monkeypatch.setattr(loop, "_native_bf16", lambda device: native)
    args = ["--out", str(tmp_path / "r"), "--steps", "1,1,1", "--batch-pairs", "2", "--points", "8", "--size", "96",
            "--workers", "0", "--channels", "8", "--out-channels", "16", "--amp"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        main(args)
    said = [w for w in caught if issubclass(w.category, RuntimeWarning) and "--amp" in str(w.message)]
    logged = [json.loads(line) for line in open(tmp_path / "r" / "train.log")]
    assert len(said) == (0 if native else 1)
    assert sum("warning" in rec for rec in logged) == (0 if native else 1)
    if not native:
        assert "without native bfloat16" in str(said[0].message)
        assert (tmp_path / "r" / "deeppt.pt").exists()  # run as asked


@pytest.mark.parametrize("option, value", [("--layer-warp", "-1"), ("--layer-warp", "nan"), ("--layer-warp", "inf"),
                                           ("--layer-share", "1.5"), ("--strong-share", "x"),
                                           ("--boundary-share", "-0.1")])
def test_bad_shares_and_warp_name_the_option(tmp_path, capsys, option, value):
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "r"), option, value])
    err = capsys.readouterr().err
    assert f"argument {option}" in err and repr(value) in err
    assert not (tmp_path / "r").exists()  # refused before anything ran


@pytest.mark.parametrize("option, value, says", [
    ("--points", "0", "an integer at least 1"), ("--sigma", "0", "from 0.1 to 18"), ("--sigma", "nan", "finite"),
    ("--size", "54", "at least 55"), ("--channels", "0", "at least 1"), ("--out-channels", "-2", "at least 1"),
    ("--batch-pairs", "1", "at least 2"), ("--workers", "-1", "at least 0"), ("--threads", "-1", "at least 0"),
    ("--seed", "-3", "at least 0"), ("--leaves", "-1", "at least 0"), ("--minutes", "nan,1,1", "finite"),
    ("--minutes", "1,-1,1", "at least 0"), ("--lr", "-1e-3,1e-3,1e-3", "at least 0"),
    ("--lr", "1e-3,inf,1e-3", "finite"), ("--steps", "1,-1,1", "at least 0")])
def test_bad_sizes_counts_and_rates_name_the_option(tmp_path, capsys, option, value, says):
    """Values the training cannot use (a zero sigma or no points gave NaN weights) are refused up front."""
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "r"), f"{option}={value}"])
    err = capsys.readouterr().err
    assert f"argument {option}: expected" in err and says in err
    assert not (tmp_path / "r").exists()


def test_config_refuses_bad_values_through_the_api():
    from cvdeeppt.train import TrainConfig

    for kwargs, says in [(dict(points=0), "points:"), (dict(steps=(1, 2)), "steps: expected three"),
                         (dict(layer_share=2.0), "layer_share:"), (dict(device="tpu"), "device:"),
                         (dict(size=80.5), "size:"), (dict(amp=True, checkpoint_minutes=0), "checkpoint_minutes:")]:
        with pytest.raises(ValueError, match=says):
            TrainConfig(**kwargs)
    assert TrainConfig(size=55, batch_pairs=2, sigma=0.1).size == 55  # the smallest that works
