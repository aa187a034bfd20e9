"""``python -m compare.speed``: its inputs, its growth fit, a quick run end to end, the memory child."""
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
    for mode in ("video", "cold"):
        assert set(result["headline"][mode]) == {"deep", "deep_fast", "klt_fb", "dis"}
        assert all(t > 0 for t in result["headline"][mode].values())
    assert (tmp_path / "speed.md").read_text().strip() == text.split("\nwritten:")[0].strip()


def test_memory_child_reports_peak_rss():
    r = speed._memory((320, 240), 50, "deeppt_fast", "auto")
    assert r["peak_mb"] >= r["baseline_mb"] > 0 and r["seconds"] > 0
