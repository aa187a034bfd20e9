"""Weights: packaged, checked by sha256, loaded with weights_only and strict, never downloaded."""
import hashlib
import socket
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

import cvdeeppt
from cvdeeppt.weights import WEIGHTS, WeightsError, load_pretrained, weights_path

ROOT = Path(__file__).resolve().parents[1]


def test_packaged_weights_match_registered_sha256():
    data = weights_path("deeppt").read_bytes()
    assert hashlib.sha256(data).hexdigest() == WEIGHTS["deeppt"][1]
    assert len(data) < 8 * 2 ** 20
    card = (ROOT / "cvdeeppt" / "weights" / "MODEL_CARD.md").read_text()
    assert WEIGHTS["deeppt"][1] in card


def test_altered_truncated_and_foreign_files_fail_clearly(tmp_path):
    good = weights_path("deeppt").read_bytes()
    altered = tmp_path / "altered.pt"
    altered.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(WeightsError, match="sha256 of .* expected"):
        load_pretrained(path=altered, sha256=WEIGHTS["deeppt"][1])
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(good[: len(good) // 2])
    with pytest.raises(WeightsError, match="not a Deep-PT weights file"):
        load_pretrained(path=truncated)
    foreign = tmp_path / "foreign.pt"
    torch.save({"config": {"channels": 32, "out_channels": 64}, "state_dict": {"x": torch.zeros(1)}}, foreign)
    with pytest.raises(WeightsError, match="not a Deep-PT weights file"):
        load_pretrained(path=foreign)
    with pytest.raises(WeightsError, match="cannot read"):
        load_pretrained(path=tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="model: expected one of"):
        load_pretrained("nope")


def test_no_network_at_import_or_run_time(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket, "socket", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    model = load_pretrained("deeppt")
    tracker = cvdeeppt.DeepTracker(model)
    img = np.random.default_rng(0).integers(0, 255, (64, 64), dtype=np.uint8)
    assert tracker.track(img, img, np.array([[32.0, 32.0]])).points.shape == (1, 2)


def test_built_wheel_contains_the_weights(tmp_path):
    pytest.importorskip("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True)
    wheel = next(tmp_path.glob("cvdeeppt-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    assert "cvdeeppt/weights/deeppt.pt" in names and "cvdeeppt/weights/MODEL_CARD.md" in names
