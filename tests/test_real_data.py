"""The core issue's bar on real data (../shared/data; skipped when absent).

Same protocol as ``python -m compare``: points at Harris corners and SIFT keypoints moved by up to
2 px, kept where the ground truth is valid; forward-backward KLT with lk_track's check, and DIS.
"""
import cv2
import numpy as np
import pytest

from compare.benchmark import evaluate, load_methods
from compare.methods import LK_PARAMS, to_gray
from compare.datasets.io import read_flo, read_mask
from compare.datasets.kitti import read_kitti
from compare.datasets.sintel import read_sintel

from cvdeeppt import DeepTracker, calcOpticalFlowDeep, goodFeaturesToTrackDeep


# each packaged model in both precisions that precision="auto" picks on some CPU: "bf16" (native on CPUs with
# AVX512-BF16 or AMX, emulated elsewhere) and "mixed" (the fp32 tower; CPUs without native bf16). A target is
# met where it holds in both: a result one CPU's rounding puts on the bar and another's under it is not met.
MODELS = {"deep": "deeppt", "deep_fast": "deeppt_fast"}
PRECISIONS = ("bf16", "mixed")


def _method(model, precision):
    """A benchmark method (``compare``'s ``deep`` protocol and lk_track's parameters) for ``model`` in
    ``precision``."""
    tracker = DeepTracker(model, precision=precision)

    def track(prev, next, pts):
        r = tracker.track(to_gray(prev), to_gray(next), pts.reshape(-1, 2), None, LK_PARAMS["maxLevel"],
                          LK_PARAMS["winSize"], LK_PARAMS["criteria"])
        return r.points, r.found, 0.0
    return track


@pytest.fixture(scope="module")
def results(shared_data):
    datasets = [read_kitti(shared_data / "kitti2015")] + read_sintel(shared_data / "sintel")
    methods, unavailable = load_methods(["klt_fb", "dis"])
    assert not unavailable, unavailable
    methods.update({f"{m}/{p}": _method(model, p) for m, model in MODELS.items() for p in PRECISIONS})
    out, failed = evaluate(datasets, methods, points=1000, seed=0, progress=False)
    assert not failed, failed
    return {r.name: r.metrics["all"] for r in out}


DATASETS = ["kitti2015_occ", "sintel_clean", "sintel_final"]


def _xfail(reasons):
    """Parametrise over MODELS x DATASETS; pairs in ``reasons`` are expected failures with their measured gap."""
    return pytest.mark.parametrize("method,name", [
        pytest.param(m, n, marks=pytest.mark.xfail(strict=True, reason=reasons[m, n])) if (m, n) in reasons
        else (m, n) for m in MODELS for n in DATASETS])


def _acc(results, name):
    """% within 1 / 2 / 3 px per method; for a model, the lower of its two precisions' at each."""
    r = results[name]
    acc = {m: [100 * r[m][f"acc{k}"] for k in (1, 2, 3)] for m in ("klt_fb", "dis")}
    acc.update({m: [min(100 * r[f"{m}/{p}"][f"acc{k}"] for p in PRECISIONS) for k in (1, 2, 3)] for m in MODELS})
    return acc


@_xfail({
    ("deep", "sintel_final"):
        "measured deep 79.2/90.9 % (bf16, emulated on an AVX2 CPU), 79.3/90.9 % (mixed; at 3 px 1868 of 2055 "
        "points in both, the bar 1869; 1 px met) vs KLT-FB 66.7/80.9 % at 1/3 px, target KLT-FB + 10",
})
def test_beats_forward_backward_klt_by_10_points(results, method, name):
    a = _acc(results, name)
    assert a[method][0] >= a["klt_fb"][0] + 10 and a[method][2] >= a["klt_fb"][2] + 10, a


@_xfail({})
def test_beats_dis(results, method, name):
    a = _acc(results, name)
    assert all(d > s for d, s in zip(a[method], a["dis"])), a


@_xfail({})
def test_kept_points_are_right(results, method, name):
    for p in PRECISIONS:
        m = results[name][f"{method}/{p}"]
        assert m["kept"] > 0.3 and m["acc3_kept"] >= 0.95, (p, m)


@pytest.mark.parametrize("model", ["deeppt", "deeppt_fast"])
def test_deep_detector_beats_good_features_to_track(shared_data, model):
    """Points of goodFeaturesToTrackDeep are tracked within 1 px more often than cv2's corners (both
    tracked by the same model)."""
    root = shared_data / "sintel" / "training"
    rates = {"deep": [], "cv2": []}
    for flo in sorted((root / "flow").glob("*/frame_*.flo")):
        scene, frame = flo.parent.name, flo.stem
        nxt = f"frame_{int(frame.split('_')[1]) + 1:04d}.png"
        a = cv2.imread(str(root / "clean" / scene / f"{frame}.png"), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(str(root / "clean" / scene / nxt), cv2.IMREAD_GRAYSCALE)
        flow = read_flo(flo)
        occ = read_mask(root / "occlusions" / scene / f"{frame}.png")
        for name, pts in (("deep", goodFeaturesToTrackDeep(a, 500, 0.01, 7, model=model)),
                          ("cv2", cv2.goodFeaturesToTrack(a, 500, 0.01, 7))):
            p = pts.reshape(-1, 2)
            xi, yi = np.rint(p[:, 0]).astype(int), np.rint(p[:, 1]).astype(int)
            truth = p + flow[yi, xi]
            out, _, _ = calcOpticalFlowDeep(a, b, p.reshape(-1, 1, 2).copy(), None, model=model)
            err = np.linalg.norm(out.reshape(-1, 2) - truth, axis=1)
            rates[name].append((err <= 1)[~occ[yi, xi]].mean())
    assert np.mean(rates["deep"]) > np.mean(rates["cv2"]), rates
