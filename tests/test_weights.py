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
from cvdeeppt.selector import SELECTORS
from cvdeeppt.weights import MODEL_CARDS, WEIGHTS, WeightsError, load_pretrained, weights_path

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", sorted(WEIGHTS))
def test_packaged_weights_match_registered_sha256_and_their_card(name):
    data = weights_path(name).read_bytes()
    assert hashlib.sha256(data).hexdigest() == WEIGHTS[name][1]
    assert len(data) < 8 * 2 ** 20
    card = (ROOT / "cvdeeppt" / "weights" / MODEL_CARDS[name]).read_text()
    assert WEIGHTS[name][1] in card and f"`{WEIGHTS[name][0]}`" in card
    model = load_pretrained(name)
    assert f"channels={model.config['channels']}, out_channels={model.config['out_channels']}" in card


def test_the_fast_model_is_lighter():
    full, fast = load_pretrained("deeppt"), load_pretrained("deeppt_fast")
    count = lambda m: sum(p.numel() for p in m.tower.parameters())  # noqa: E731
    assert count(fast) * 3 < count(full) and fast.config["out_channels"] < full.config["out_channels"]


def test_altered_truncated_and_foreign_files_fail_clearly(tmp_path):
    good = weights_path("deeppt").read_bytes()
    altered = tmp_path / "altered.pt"
    altered.write_bytes(good[:-1] + bytes([good[-1] ^ 1]))
    with pytest.raises(WeightsError, match="sha256 of the file is .* expected .*; not the file that digest names"):
        load_pretrained(path=altered, sha256=WEIGHTS["deeppt"][1])
    with pytest.raises(WeightsError, match="; not the file that digest names"):  # the packaged file, another digest
        load_pretrained("deeppt", sha256=WEIGHTS["deeppt_fast"][1])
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
    with pytest.raises(ValueError, match="name: expected one of"):
        load_pretrained("nope")


class _Foreign:
    pass


def test_refused_pickles_bad_paths_and_digests_say_so_in_our_words(tmp_path):
    # torch's own message for a refused pickle advises loading with weights_only=False: not passed on
    other = tmp_path / "other.pt"
    torch.save({"config": {}, "state_dict": {}, "extra": _Foreign()}, other)
    not_torch = tmp_path / "clip.mp4"
    not_torch.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(64))
    for path in (other, not_torch):
        with pytest.raises(WeightsError, match="torch.load\\(weights_only=True\\) refuses it") as exc:
            load_pretrained(path=path)
        assert "weights_only=False" not in str(exc.value) and str(path) in str(exc.value)
    with pytest.raises(cvdeeppt.InputError, match="path: expected a path .*, got int 3"):
        load_pretrained(path=3)
    for bad in (5, "abc", "0" * 63):
        with pytest.raises(cvdeeppt.InputError, match="sha256: expected a hex digest of 64 characters"):
            load_pretrained(sha256=bad)
    assert load_pretrained(path=str(weights_path("deeppt")).encode(), sha256=WEIGHTS["deeppt"][1].upper()) is not None


def test_no_network_at_import_or_run_time(monkeypatch):
    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket, "socket", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)
    model = load_pretrained("deeppt")
    tracker = cvdeeppt.DeepTracker(model)
    img = np.random.default_rng(0).integers(0, 255, (64, 64), dtype=np.uint8)
    assert tracker.track(img, img, np.array([[32.0, 32.0]])).points.shape == (1, 2)


def test_built_wheel_contains_the_weights_and_selectors(tmp_path):
    pytest.importorskip("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True)
    wheel = next(tmp_path.glob("cvdeeppt-*.whl"))
    names = zipfile.ZipFile(wheel).namelist()
    for name in WEIGHTS:
        assert f"cvdeeppt/weights/{WEIGHTS[name][0]}" in names and f"cvdeeppt/weights/{MODEL_CARDS[name]}" in names
        assert f"cvdeeppt/weights/{SELECTORS[name][0]}" in names  # the learned DIS choice
