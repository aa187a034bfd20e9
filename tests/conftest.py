"""Shared fixtures: the real-data folder (tests skip without it), --runslow, a device fixture."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def pytest_addoption(parser):
    parser.addoption("--runslow", action="store_true", default=False, help="also run tests marked slow")


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: long-running; needs --runslow")


def pytest_collection_modifyitems(config, items):
    if config.getoption("--runslow"):
        return
    skip = pytest.mark.skip(reason="slow: run with --runslow")
    for item in items:
        if "slow" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data`` next to the repository; the test is skipped when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture(params=["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    "not __import__('torch').cuda.is_available()", reason="no CUDA device"))])
def device(request) -> str:
    return request.param


def textured_image(h: int = 240, w: int = 320, seed: int = 0) -> np.ndarray:
    """A seeded, richly textured grey uint8 test image (multi-scale noise plus shapes)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for octave in range(2, 8):
        n = 2 ** octave
        img += cv2.resize(rng.standard_normal((n, n)).astype(np.float32), (w, h),
                          interpolation=cv2.INTER_CUBIC) / octave ** 0.6
    img = cv2.normalize(img, None, 20, 235, cv2.NORM_MINMAX)
    for _ in range(30):
        p = rng.integers(0, (w, h))
        cv2.circle(img, (int(p[0]), int(p[1])), int(rng.integers(3, 15)), float(rng.uniform(0, 255)), -1)
    return np.clip(img, 0, 255).astype(np.uint8)
