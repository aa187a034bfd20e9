"""``python -m cvdeeppt track``: inputs (folder, video, camera), outputs (annotated video, CSV),
clear errors for unusable input, and valid partial output when the input ends early or on Ctrl-C."""
from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from cvdeeppt import api as cli_api
from cvdeeppt import cli
from cvdeeppt.pipeline import PointTracker
from tests.sequence import make_sequence

REPO = Path(__file__).resolve().parents[1]
SMALL = ["--max-points", "40", "--min-points", "20", "--no-progress"]


@pytest.fixture(scope="module")
def frames():
    seq = make_sequence(6, 96, 128, seed=5, highlights=0)
    return [cv2.cvtColor(f, cv2.COLOR_GRAY2BGR) for f in seq.frames]


@pytest.fixture
def folder(tmp_path, frames):
    d = tmp_path / "frames"
    d.mkdir()
    for i, f in enumerate(frames):
        cv2.imwrite(str(d / f"img_{i}.png"), f)  # img_10 would sort after img_9: natural order
    return d


def _read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    assert rows[0] == ["frame", "track", "x", "y", "score"]
    body = [(int(r[0]), int(r[1]), float(r[2]), float(r[3]), float(r[4])) for r in rows[1:]]
    return body


def _video_frames(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        out.append(img)
    cap.release()
    return out


def test_folder_to_annotated_video_and_csv(folder, tmp_path, capsys):
    out, table = tmp_path / "annotated.avi", tmp_path / "tracks.csv"
    rc = cli.main(["track", str(folder), "--out", str(out), "--csv", str(table)] + SMALL)
    assert rc == 0
    rows = _read_csv(table)
    assert sorted({r[0] for r in rows}) == list(range(6))
    assert all(0 <= r[2] <= 127 and 0 <= r[3] <= 95 and 0 <= r[4] <= 1 for r in rows)
    per_frame = [sum(1 for r in rows if r[0] == t) for t in range(6)]
    assert max(per_frame) <= 40
    video = _video_frames(out)
    assert len(video) == 6 and video[0].shape == (96, 128, 3)
    summary = capsys.readouterr().out
    assert "6 frames" in summary and str(out) in summary


def test_the_fast_model(folder, tmp_path, monkeypatch):
    import cvdeeppt.api

    table, models = tmp_path / "tracks.csv", set()
    calc = cvdeeppt.api.calcOpticalFlowDeep
    monkeypatch.setattr(cvdeeppt.api, "calcOpticalFlowDeep", lambda *a, **k: models.add(k["model"]) or calc(*a, **k))
    assert cli.main(["track", str(folder), "--model", "deeppt_fast", "--csv", str(table)] + SMALL) == 0
    assert sorted({r[0] for r in _read_csv(table)}) == list(range(6))
    assert models == {"deeppt_fast"}


def test_video_file_input_with_klt(frames, tmp_path):
    src = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(src), cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
    for f in frames:
        writer.write(f)
    writer.release()
    table, out = tmp_path / "t.csv", tmp_path / "o.mp4"
    rc = cli.main(["track", str(src), "--method", "klt", "--csv", str(table), "--out", str(out)] + SMALL)
    assert rc == 0
    assert sorted({r[0] for r in _read_csv(table)}) == list(range(6))
    assert len(_video_frames(out)) == 6


def test_a_video_shorter_than_its_header_says_gets_a_warning(frames, tmp_path, capsys):
    # (its unreadable frames were taken for the end of the file without a word; an exit status would
    # fail complete files whose header over-counts, which OpenCV's estimated frame counts do)
    src = tmp_path / "clip.avi"
    writer = cv2.VideoWriter(str(src), cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
    for f in frames:
        writer.write(f)
    writer.release()
    cap = cv2.VideoCapture(str(src))
    assert int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) == len(frames)  # the header the check relies on
    cap.release()

    real = cv2.VideoCapture

    class Truncated:  # the file's header, and its first 3 frames only (a wrapper: a subclass of OpenCV's
        def __init__(self, *args):  # class corrupted the heap, a segmentation fault in later tests)
            self.cap, self.left = real(*args), 3

        def isOpened(self):
            return self.cap.isOpened()

        def get(self, prop):
            return self.cap.get(prop)

        def read(self):
            self.left -= 1
            return self.cap.read() if self.left >= 0 else (False, None)

        def release(self):
            self.cap.release()

    table = tmp_path / "t.csv"
    with pytest.MonkeyPatch.context() as m:
        m.setattr(cli.cv2, "VideoCapture", Truncated)
        assert cli.main(["track", str(src), "--method", "klt", "--csv", str(table)] + SMALL) == 0
    err = capsys.readouterr().err
    assert f"warning: the video '{src}' ended after 3 frames, and its header gives {len(frames)}" in err, err
    assert sorted({r[0] for r in _read_csv(table)}) == [0, 1, 2]
    # the whole file, and a run stopped by --max-frames, say nothing of the kind
    assert cli.main(["track", str(src), "--method", "klt", "--csv", str(table)] + SMALL) == 0
    assert cli.main(["track", str(src), "--method", "klt", "--max-frames", "2"] + SMALL) == 0
    assert "warning" not in capsys.readouterr().err


def test_outputs_are_left_as_they_were_when_one_cannot_be_written(folder, tmp_path, capsys):
    # (the --csv was emptied before OpenCV turned the --out down; one path for both wrote over one of them)
    kept = tmp_path / "mine.csv"
    kept.write_text("my data\n")
    (tmp_path / "adir").mkdir()
    for out, says in ((tmp_path / "notes.txt", "OpenCV has no writer for '.txt'"), (tmp_path / "adir", "a folder"),
                      (tmp_path / "noext", "OpenCV has no writer")):
        assert cli.main(["track", str(folder), "--method", "klt", "--csv", str(kept), "--out", str(out)] + SMALL) == 2
        err = capsys.readouterr().err
        assert f"cannot write --out '{out}'" in err and says in err, err
        assert kept.read_text() == "my data\n"
    video = tmp_path / "mine.avi"
    video.write_bytes(b"my video")
    for csv_path, says in ((tmp_path / "adir", "that is a folder"), (tmp_path / "no" / "t.csv", "no folder")):
        assert cli.main(["track", str(folder), "--method", "klt", "--csv", str(csv_path), "--out", str(video)]
                        + SMALL) == 2
        assert f"cannot write --csv '{csv_path}': {says}" in capsys.readouterr().err
        assert video.read_bytes() == b"my video"
    assert cli.main(["track", str(folder), "--method", "klt", "--csv", str(video), "--out", str(video)] + SMALL) == 2
    assert "--out and --csv: expected two files" in capsys.readouterr().err
    link = tmp_path / "link.csv"
    os.link(video, link)  # one file under two names
    assert cli.main(["track", str(folder), "--method", "klt", "--csv", str(link), "--out", str(video)] + SMALL) == 2
    assert "the same file" in capsys.readouterr().err
    assert video.read_bytes() == b"my video"


def test_weights_that_cannot_load_leave_the_outputs_as_they_were(folder, tmp_path, capsys, monkeypatch):
    # (the weights loaded at the first frame, after both outputs had been emptied)
    from cvdeeppt import WeightsError

    def refuse(*args, **kwargs):
        raise WeightsError("altered")

    monkeypatch.setattr(cli_api, "get_tracker", refuse)
    kept, video = tmp_path / "mine.csv", tmp_path / "mine.avi"
    kept.write_text("my data\n")
    video.write_bytes(b"my video")
    assert cli.main(["track", str(folder), "--csv", str(kept), "--out", str(video)] + SMALL) == 2
    assert "cannot load the Deep-PT weights: altered" in capsys.readouterr().err
    assert kept.read_text() == "my data\n" and video.read_bytes() == b"my video"


def test_camera_index_input(monkeypatch, frames, tmp_path):
    class FakeCamera:
        def __init__(self, index):
            self.index, self.left = index, list(frames[:3])

        def isOpened(self):
            return self.index == 0

        def get(self, prop):
            return 0.0

        def read(self):
            return (True, self.left.pop(0)) if self.left else (False, None)

        def release(self):
            pass

    monkeypatch.setattr(cli.cv2, "VideoCapture", FakeCamera)
    monkeypatch.chdir(tmp_path)  # so that "0" is not a file here
    table = tmp_path / "cam.csv"
    assert cli.main(["track", "0", "--csv", str(table), "--method", "klt"] + SMALL) == 0
    assert sorted({r[0] for r in _read_csv(table)}) == [0, 1, 2]
    assert cli.main(["track", "3", "--csv", str(table)] + SMALL) == 2


@pytest.mark.parametrize("make, match", [
    (lambda d: d / "missing.mp4", "no such file or folder"),
    (lambda d: (d / "empty").mkdir() or d / "empty", "the folder has no images"),
    (lambda d: (d / "notes.mp4").write_text("not a video") and d / "notes.mp4", "not a video OpenCV can open"),
])
def test_unusable_input_exits_2_naming_the_path(tmp_path, capsys, make, match):
    path = make(tmp_path)
    table = tmp_path / "never.csv"
    assert cli.main(["track", str(path), "--csv", str(table)] + SMALL) == 2
    err = capsys.readouterr().err
    assert str(path) in err and match in err
    assert not table.exists()


def test_unwritable_output_and_bad_arguments(folder, tmp_path, capsys):
    assert cli.main(["track", str(folder), "--out", str(tmp_path / "no" / "dir" / "a.mp4")] + SMALL) == 2
    err = capsys.readouterr().err
    assert "a.mp4" in err and f"no folder '{tmp_path / 'no' / 'dir'}'" in err, err
    kept = tmp_path / "mine.csv"  # an existing --csv is not emptied by a run that cannot write its --out
    kept.write_text("my data\n")
    assert cli.main(["track", str(folder), "--csv", str(kept), "--out", str(tmp_path / "no" / "a.mp4")] + SMALL) == 2
    assert kept.read_text() == "my data\n"
    capsys.readouterr()
    assert cli.main(["track", str(folder), "--csv", str(tmp_path / "no" / "t.csv")] + SMALL) == 2
    assert "t.csv" in capsys.readouterr().err
    assert cli.main(["track", str(folder), "--max-points", "0", "--no-progress"]) == 2
    assert "--max-points" in capsys.readouterr().err
    assert cli.main(["track", str(folder), "--scale", "0"] + SMALL) == 2
    assert cli.main(["track", str(folder), "--model", "nope"] + SMALL) == 2
    assert "--model: expected one of ['deeppt', 'deeppt_fast'], got 'nope'\n" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        cli.main(["track", str(folder), "--method", "sift"])
    assert exc.value.code == 2


@pytest.mark.parametrize("flag,value", [("--fps", "inf"), ("--fps", "0"), ("--fps", "nan"), ("--fps", "-5"),
                                        ("--fps", "1e9"), ("--scale", "inf"), ("--scale", "nan"), ("--scale", "1e6"),
                                        ("--scale", "1e300")])
def test_unusable_frame_rate_or_scale_exits_2_naming_the_flag(folder, tmp_path, capsys, flag, value):
    # --fps inf used to hang in OpenCV's FFmpeg writer, --scale inf / 1e6 to end in a traceback
    out = tmp_path / "a.mp4"
    assert cli.main(["track", str(folder), "--out", str(out), flag, value, "--method", "klt"] + SMALL) == 2
    err = capsys.readouterr().err
    assert f"error: {flag}: " in err and "Traceback" not in err, err
    assert not out.exists()


def test_interrupt_leaves_valid_partial_output(folder, tmp_path, monkeypatch, capsys):
    update = PointTracker.update
    calls = []

    def interrupted(self, frame):
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return update(self, frame)

    monkeypatch.setattr(PointTracker, "update", interrupted)
    out, table = tmp_path / "part.mp4", tmp_path / "part.csv"
    rc = cli.main(["track", str(folder), "--out", str(out), "--csv", str(table), "--method", "klt"] + SMALL)
    assert rc == 130
    assert "interrupted after frame 2" in capsys.readouterr().err
    assert sorted({r[0] for r in _read_csv(table)}) == [0, 1, 2]
    assert len(_video_frames(out)) == 3


def test_unreadable_frame_stops_with_valid_partial_output(folder, tmp_path, capsys):
    (folder / "img_3.png").write_bytes(b"\x89PNG broken")
    out, table = tmp_path / "p.avi", tmp_path / "p.csv"
    rc = cli.main(["track", str(folder), "--out", str(out), "--csv", str(table), "--method", "klt"] + SMALL)
    assert rc == 1
    assert "img_3.png" in capsys.readouterr().err
    assert sorted({r[0] for r in _read_csv(table)}) == [0, 1, 2]
    assert len(_video_frames(out)) == 3


def test_max_frames_and_scale(folder, tmp_path):
    out, table = tmp_path / "s.avi", tmp_path / "s.csv"
    rc = cli.main(["track", str(folder), "--out", str(out), "--csv", str(table), "--max-frames", "3",
                   "--scale", "0.5", "--method", "klt"] + SMALL)
    assert rc == 0
    assert sorted({r[0] for r in _read_csv(table)}) == [0, 1, 2]
    video = _video_frames(out)
    assert len(video) == 3 and video[0].shape == (48, 64, 3)


def test_a_small_max_points_needs_no_min_points(folder, tmp_path):
    table = tmp_path / "t.csv"
    assert cli.main(["track", str(folder), "--csv", str(table), "--max-points", "30", "--method", "klt",
                     "--no-progress"]) == 0
    assert 0 < max(sum(r[0] == f for r in _read_csv(table)) for f in range(3)) <= 30


def test_module_entry_point(tmp_path):
    missing = tmp_path / "nothing_here.mp4"
    res = subprocess.run([sys.executable, "-m", "cvdeeppt", "track", str(missing)], capture_output=True,
                         text=True, cwd=REPO, timeout=300)
    assert res.returncode == 2
    assert str(missing) in res.stderr and "Traceback" not in res.stderr
