"""Huge inputs (``--runslow``): 100 000 points, a 4000x3000 pair. Each runs in a fresh process so
its peak resident memory (VmHWM) can be read; results must stay correct and memory bounded."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import json, sys
import cv2, numpy as np
from cvdeeppt import calcOpticalFlowDeep
from tests.conftest import textured_image

h, w, n = (int(v) for v in sys.argv[1:4])
# texture at a fixed pixel scale: a mosaic of 500x500 textured tiles, each seeded
tiles = [[textured_image(500, 500, seed=i * 16 + j) for j in range(-(-w // 500))] for i in range(-(-h // 500))]
img = np.ascontiguousarray(np.block(tiles)[:h, :w])
shift = np.float32([[1, 0, 4.3], [0, 1, -2.6]])
nxt = cv2.warpAffine(img, shift, (w, h), borderMode=cv2.BORDER_REFLECT)
rng = np.random.default_rng(0)
pts = rng.uniform((40, 40), (w - 41, h - 41), (n, 1, 2)).astype(np.float32)
out, st, err = calcOpticalFlowDeep(img, nxt, pts, None, winSize=(21, 21), maxLevel=3)
e = np.linalg.norm(out.reshape(-1, 2) - (pts.reshape(-1, 2) + [4.3, -2.6]), axis=1)
hwm = [int(l.split()[1]) / 1024 for l in open("/proc/self/status") if l.startswith("VmHWM")][0]
print(json.dumps({"median": float(np.median(e)), "acc1": float((e < 1).mean()),
                  "status": float(st.mean()), "shape": list(out.shape), "peak_mb": hwm}))
"""


def _run(h, w, n):
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(h), str(w), str(n)], cwd=REPO, capture_output=True,
                       text=True, timeout=1800, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    print(f"{w}x{h}, {n} points: {out}")  # shown with pytest -s
    return out


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads VmHWM from /proc")
def test_100k_points():
    r = _run(375, 1242, 100_000)
    assert r["shape"] == [100_000, 1, 2]
    assert r["median"] < 0.3 and r["acc1"] > 0.9 and r["status"] > 0.8, r
    assert r["peak_mb"] < 3000, r


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads VmHWM from /proc")
def test_4000x3000_pair_in_blocks():
    """Its feature pyramids would take about 4 GB in bf16 (8 GB fp32): tracked in blocks on crops."""
    r = _run(3000, 4000, 5000)
    assert r["median"] < 0.3 and r["acc1"] > 0.9 and r["status"] > 0.8, r
    assert r["peak_mb"] < 4000, r
