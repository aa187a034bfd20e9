"""The training command: all three stages run, checkpoint, resume, and produce loadable weights."""
import json

import pytest
import torch

from cvdeeppt.train.__main__ import main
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


def test_kitti_root_mixes_real_flow(tmp_path):
    root = write_kitti_fixture(tmp_path / "kitti")
    out = tmp_path / "run"
    main(["--out", str(out), "--steps", "1,1,1", "--batch-pairs", "2", "--points", "8", "--size", "96",
          "--workers", "0", "--channels", "8", "--out-channels", "16", "--kitti-root", str(root),
          "--kitti-share", "1.0"])
    assert (out / "deeppt.pt").exists()
