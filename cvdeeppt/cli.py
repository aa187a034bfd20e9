"""``python -m cvdeeppt track INPUT``: track points through a video, draw them, export them.

INPUT is a video file, a folder of images (sorted by name, numbers compared as numbers) or a camera
index (``0``). The annotated video draws each live track's recent path (green, as lk_track.py) and
the points lost in that frame (red); the CSV has one row per live track per frame:
``frame,track,x,y,score`` ((x, y) pixels, (0, 0) the centre of the top-left pixel).

Exit status: 0 all input processed (a video that ends before the frame count its header gives gets a
warning: a truncated file, or a header that over-counts); 1 stopped early on an unreadable image of a
folder, or a frame of another size than the first (the outputs written so far are complete and valid); 2
unusable input or arguments (no frame written; existing outputs left as they were); 130 interrupted
(Ctrl-C; the outputs written so far are complete and valid). With --scale, the CSV's coordinates are
those of the resized frames.
"""
from __future__ import annotations

import argparse
import csv
import os
import re
import sys
from pathlib import Path

import cv2
import numpy as np

__all__ = ["main"]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".pgm", ".ppm")
#: the highest --fps taken (the same bound as for a source's own frame rate; FFmpeg's writers refuse far higher)
_MAX_FPS = 1000.0
_FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "XVID"}


class InputUnusable(Exception):
    """INPUT or an output path cannot be used: the message says which and why (exit status 2)."""


class InputEndedEarly(Exception):
    """A frame after the first could not be read (exit status 1, outputs kept)."""


def _natural_key(path: Path):
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", path.name)]


class _Source:
    """Frames from a video file, an image folder or a camera: BGR or grey uint8 arrays."""

    def __init__(self, spec: str) -> None:
        self.spec = spec
        self.fps = None
        self.count = None
        self._cap = None
        self._files: list[Path] | None = None
        path = Path(spec)
        if spec.isdigit() and not path.exists():
            self.kind = f"camera {spec}"
            self._cap = cv2.VideoCapture(int(spec))
            if not self._cap.isOpened():
                raise InputUnusable(f"cannot open camera {spec} (INPUT {spec!r} is not a file or folder either)")
        elif not path.exists():
            raise InputUnusable(f"cannot read INPUT '{spec}': no such file or folder")
        elif path.is_dir():
            self.kind = f"folder '{spec}'"
            self._files = sorted((p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()),
                                 key=_natural_key)
            if not self._files:
                raise InputUnusable(f"cannot read INPUT '{spec}': the folder has no images "
                                    f"({', '.join(IMAGE_SUFFIXES)})")
            self.count = len(self._files)
        else:
            self.kind = f"video '{spec}'"
            if not os.access(path, os.R_OK):
                raise InputUnusable(f"cannot read INPUT '{spec}': permission denied")
            self._cap = cv2.VideoCapture(str(path))
            if not self._cap.isOpened():
                raise InputUnusable(f"cannot read INPUT '{spec}': not a video OpenCV can open "
                                    f"(nor an image folder or a camera index)")
            n = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self.count = n if n > 0 else None
        if self._cap is not None:
            fps = self._cap.get(cv2.CAP_PROP_FPS)
            self.fps = fps if fps and np.isfinite(fps) and 0 < fps < _MAX_FPS else None

    def frames(self):
        """Yield frames; raises :class:`InputEndedEarly` for an unreadable image in a folder."""
        if self._files is not None:
            for f in self._files:
                img = cv2.imread(str(f), cv2.IMREAD_COLOR)
                if img is None:
                    raise InputEndedEarly(f"cannot read image '{f}'")
                yield img
        else:
            read = 0
            while True:
                ok, img = self._cap.read()
                if not ok or img is None:
                    if self.count is not None and read < self.count:
                        # a truncated or damaged file, or a header that over-counts (OpenCV's frame count is
                        # an estimate for some files): said, not an error
                        print(f"cvdeeppt track: warning: the {self.kind} ended after {read} frames, and its "
                              f"header gives {self.count} (a truncated or damaged file, or a header that "
                              f"over-counts)", file=sys.stderr)
                    return
                read += 1
                yield img

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()


def _draw(frame: np.ndarray, tracks, paths, lost, frame_index: int) -> np.ndarray:
    """lk_track.py's picture: recent paths and current points in green, lost points in red."""
    vis = cv2.cvtColor(frame, cv2.COLOR_GRAY2BGR) if frame.ndim == 2 else frame.copy()
    cv2.polylines(vis, [np.int32(np.rint(p)) for p in paths if len(p) > 1], False, (0, 255, 0), 1, cv2.LINE_AA)
    for x, y in np.rint(tracks.points).astype(int):
        cv2.circle(vis, (int(x), int(y)), 2, (0, 255, 0), -1)
    for x, y in np.rint(lost.points).astype(int):
        cv2.circle(vis, (int(x), int(y)), 2, (0, 0, 255), -1)
    text = f"frame {frame_index}  tracks {len(tracks)}  lost {len(lost)}"
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_PLAIN, 1.0, 1)
    box = vis[4:4 + th + base + 6, 4:4 + tw + 8]
    box[...] = box // 3  # darken behind the label so it reads on any background
    cv2.putText(vis, text, (8, 7 + th), cv2.FONT_HERSHEY_PLAIN, 1.0, (255, 255, 255), 1, cv2.LINE_AA)
    return vis


def _progress(total, enabled: bool):
    try:
        from tqdm import tqdm
    except ImportError:  # tqdm is optional: no bar then
        return None
    return tqdm(total=total, unit="frame", disable=not enabled, dynamic_ncols=True, file=sys.stderr)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m cvdeeppt", description="Deep-PT point tracking on videos.")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("track", help="track points through a video; write an annotated video and/or a CSV",
                       description=__doc__.replace("``", ""), formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("input", metavar="INPUT", help="video file, folder of images, or camera index (0)")
    p.add_argument("--out", metavar="VIDEO", help="annotated video to write (.mp4, .avi, .mkv)")
    p.add_argument("--csv", metavar="CSV", help="tracks to write: frame,track,x,y,score")
    p.add_argument("--max-points", type=int, default=500, metavar="N", help="most live points (default 500)")
    p.add_argument("--min-points", type=int, default=None, metavar="N",
                   help="detect again below this many live points (default 200, or --max-points where fewer)")
    p.add_argument("--method", choices=("deep", "klt"), default="deep", help="tracker (default deep)")
    p.add_argument("--fb-check", action="store_true", help="drop points that fail the forward-backward check")
    p.add_argument("--min-distance", type=float, default=7.0, metavar="PX", help="between points (default 7)")
    p.add_argument("--quality-level", type=float, default=0.01, metavar="Q",
                   help="detector threshold relative to the best response (default 0.01)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="stop after N frames")
    p.add_argument("--scale", type=float, default=1.0, metavar="S",
                   help="resize frames by S before tracking (output at that size too; default 1)")
    p.add_argument("--trail", type=int, default=10, metavar="N", help="positions drawn per path (default 10)")
    p.add_argument("--fps", type=float, default=None,
                   help="output frame rate, > 0 and at most 1000 (default: the input's, or 25)")
    p.add_argument("--model", default="deeppt",
                   help="packaged weights for --method deep: deeppt (default) or the lighter deeppt_fast")
    p.add_argument("--device", default=None, help="cpu, cuda or auto (default cpu)")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="CPU threads for the network (torch.set_num_threads; default: torch's)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv=None) -> int:
    """Entry point of ``python -m cvdeeppt``; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "track":
        return track(args)
    parser.error(f"unknown command {args.command}")  # pragma: no cover (argparse rejects it first)
    return 2


def _fail(message: str, status: int) -> int:
    print(f"cvdeeppt track: error: {message}", file=sys.stderr)
    return status


def track(args: argparse.Namespace) -> int:
    """Run the ``track`` command (see the module docstring for the exit statuses)."""
    from .api import InputError, get_tracker
    from .pipeline import PointTracker
    from .weights import WEIGHTS, WeightsError

    if args.model not in WEIGHTS:  # checked here: the library's message also offers DeepPT and DeepTracker instances
        return _fail(f"--model: expected one of {sorted(WEIGHTS)}, got {args.model!r}", 2)

    if not 0 < args.scale < float("inf"):
        return _fail(f"--scale: expected a finite number > 0, got {args.scale}", 2)
    if args.fps is not None and not 0 < args.fps <= _MAX_FPS:  # (nan fails both)
        return _fail(f"--fps: expected a frame rate > 0 and at most {_MAX_FPS:g}, got {args.fps}", 2)
    for flag, value in (("--max-frames", args.max_frames), ("--trail", args.trail), ("--threads", args.threads)):
        if value is not None and value < 1:
            return _fail(f"{flag}: expected an integer >= 1, got {value}", 2)
    if args.threads is not None:  # an application setting: the command owns its process
        import torch

        torch.set_num_threads(args.threads)
    try:
        tracker = PointTracker(max_points=args.max_points, min_points=args.min_points,
                               min_distance=args.min_distance, quality_level=args.quality_level,
                               fb_check=args.fb_check, history=args.trail, method=args.method, model=args.model,
                               device=args.device)
    except InputError as exc:  # the message names the parameter: max_points is --max-points
        name = str(exc).split(":")[0]
        return _fail(f"--{name.replace('_', '-')}{str(exc)[len(name):]}", 2)
    try:
        source = _Source(args.input)
    except InputUnusable as exc:
        return _fail(str(exc), 2)
    if not args.out and not args.csv:
        print("cvdeeppt track: note: neither --out nor --csv given; tracking without writing anything",
              file=sys.stderr)

    writer = csv_file = bar = None
    status, frame_index, started, lifetimes = 0, -1, set(), []
    first_ids: set = set()
    try:
        frames = source.frames()
        try:
            first = next(frames)
        except StopIteration:
            return _fail(f"cannot read INPUT '{args.input}': no frame could be decoded from the {source.kind}", 2)
        except InputEndedEarly as exc:
            return _fail(f"cannot read INPUT '{args.input}': {exc}", 2)
        try:
            first = _resize(first, args.scale)
        except (cv2.error, MemoryError, OverflowError) as exc:
            h, w = first.shape[:2]
            return _fail(f"--scale: {args.scale:g} would make the {w}x{h} frames {w * args.scale:.4g}x"
                         f"{h * args.scale:.4g} px, which OpenCV cannot resize them to ({type(exc).__name__}: "
                         f"{str(exc).strip().splitlines()[-1][:200]})", 2)
        # every output is checked before any is opened (opening empties a file): an exit 2 leaves them as they were
        if args.out and args.csv and _same_file(args.out, args.csv):
            return _fail(f"--out and --csv: expected two files, got '{args.out}' and '{args.csv}', the same file", 2)
        if args.method == "deep":  # the weights now, not at the first frame: after the outputs were emptied
            try:
                get_tracker(args.model, args.device)
            except WeightsError as exc:
                return _fail(f"cannot load the Deep-PT weights: {exc}", 2)
        if args.out and not Path(args.out).parent.is_dir():
            return _fail(f"cannot write --out '{args.out}': no folder '{Path(args.out).parent}'", 2)
        if args.csv:
            why = _unwritable(Path(args.csv))
            if why:
                return _fail(f"cannot write --csv '{args.csv}': {why}", 2)
        if args.out:
            suffix = Path(args.out).suffix.lower()
            fourcc = cv2.VideoWriter_fourcc(*_FOURCC.get(suffix, "mp4v"))
            fps = args.fps or source.fps or 25.0
            h, w = first.shape[:2]
            if Path(args.out).is_dir():
                return _fail(f"cannot write --out '{args.out}': that is a folder", 2)
            writer = cv2.VideoWriter(args.out, fourcc, fps, (w, h), True)
            if not writer.isOpened():
                return _fail(f"cannot write --out '{args.out}': OpenCV has no writer for '{suffix or args.out}' "
                             f"at {w}x{h} px and {fps:g} fps here (try .avi or .mp4)", 2)
        if args.csv:
            try:
                csv_file = open(args.csv, "w", newline="", encoding="utf-8")
            except OSError as exc:  # (checked above: a race with another process)
                return _fail(f"cannot write --csv '{args.csv}': {exc.strerror or exc}", 2)
            rows = csv.writer(csv_file)
            rows.writerow(["frame", "track", "x", "y", "score"])
        total = source.count if args.max_frames is None else min(source.count or args.max_frames, args.max_frames)
        bar = _progress(total, not args.no_progress)
        frame = first
        shape = first.shape
        while True:
            if frame.shape != shape:
                raise InputEndedEarly(f"frame {frame_index + 1} has shape {frame.shape}, the first had {shape}")
            tracks = tracker.update(frame)
            frame_index = tracker.frame_index
            if frame_index == 0:
                first_ids = set(tracks.ids.tolist())
            started.update(tracks.ids.tolist())
            lifetimes.extend(tracker.lost.ages.tolist())
            if csv_file is not None:
                rows.writerows([frame_index, int(i), f"{x:.3f}", f"{y:.3f}", f"{s:.4f}"]
                               for i, (x, y), s in zip(tracks.ids, tracks.points, tracks.scores))
            if writer is not None:
                writer.write(_draw(frame, tracks, tracker.paths(args.trail), tracker.lost, frame_index))
            if bar is not None:
                bar.update(1)
                bar.set_postfix(tracks=len(tracks), refresh=False)
            if args.max_frames is not None and frame_index + 1 >= args.max_frames:
                break
            try:
                frame = _resize(next(frames), args.scale)
            except StopIteration:
                break
    except InputEndedEarly as exc:
        status = _fail(f"stopped after frame {frame_index}: {exc}; the outputs hold frames 0..{frame_index}", 1)
    except KeyboardInterrupt:
        status = _fail(f"interrupted after frame {frame_index}; the outputs hold frames 0..{frame_index}", 130)
    except WeightsError as exc:
        status = _fail(f"cannot load the Deep-PT weights: {exc}", 2)
    finally:
        if bar is not None:
            bar.close()
        if writer is not None:
            writer.release()
        if csv_file is not None:
            csv_file.close()
        source.close()
    if frame_index >= 0:
        live = tracker.tracks
        lifetimes.extend(live.ages.tolist())
        survived = len(first_ids & set(live.ids.tolist()))
        print(f"{frame_index + 1} frames from the {source.kind}: {len(started)} tracks started, "
              f"{len(live)} alive at the end, {survived}/{len(first_ids)} of the first frame's points survived; "
              f"median track age {np.median(lifetimes) if lifetimes else 0:.0f} frames")
        for name, path in (("video", args.out), ("tracks", args.csv)):
            if path:
                print(f"wrote {name} {path}")
    return status


def _same_file(a: str, b: str) -> bool:
    """``a`` and ``b`` name one file (by path, or, where both exist, as the file system sees it: hard links,
    case-insensitive names)."""
    if os.path.realpath(a) == os.path.realpath(b):
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one does not exist yet
        return False


def _unwritable(path: Path) -> str | None:
    """Why ``path`` cannot be written as a new or replaced file (None where it can), without opening it."""
    if path.is_dir():
        return "that is a folder"
    if not path.parent.is_dir():
        return f"no folder '{path.parent}'"
    if path.exists() and not os.access(path, os.W_OK):
        return "permission denied"
    if not path.exists() and not os.access(path.parent, os.W_OK | os.X_OK):
        return f"permission denied in '{path.parent}'"
    return None


def _resize(frame: np.ndarray, scale: float) -> np.ndarray:
    if scale == 1.0:
        return frame
    h, w = frame.shape[:2]
    size = (max(1, int(round(w * scale))), max(1, int(round(h * scale))))
    return cv2.resize(frame, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
