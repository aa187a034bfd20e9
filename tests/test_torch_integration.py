"""cvdeeppt inside a PyTorch application: the caller's torch state and modules are theirs.

Each test fails on the code before the fix it names: weights changed after a first call were ignored,
an enclosing autocast crashed or moved points, a float64 default dtype broke every later call, the
caller's random generator moved, the caller's module was put in eval mode, trackers did not pickle,
NaN weights loaded.
"""
import copy
import pickle

import cv2
import numpy as np
import pytest
import torch

import cvdeeppt
from cvdeeppt import WeightsError, calcOpticalFlowDeep, goodFeaturesToTrackDeep
from tests.conftest import textured_image

MODEL = "deeppt_fast"  # the lighter model: what is checked here does not depend on the weights


@pytest.fixture(scope="module")
def pair():
    img = textured_image(120, 160, seed=1)
    nxt = cv2.warpAffine(img, np.float32([[1, 0, 2.5], [0, 1, -1.5]]), (160, 120), borderMode=cv2.BORDER_REFLECT)
    return img, nxt, np.float32([[60, 60], [80, 50], [100, 70], [40, 40]])


@pytest.fixture(scope="module")
def reference(pair):
    a, b, p = pair
    return calcOpticalFlowDeep(a, b, p, None, model=MODEL)


def test_an_instance_whose_weights_change_is_tracked_with_the_new_weights(pair):
    a, b, p = pair
    net = cvdeeppt.load_pretrained(MODEL)
    before = calcOpticalFlowDeep(a, b, p, None, model=net)
    assert before[1].all()
    with torch.no_grad():  # a training step, or load_state_dict, changes the weights in place
        for w in net.tower.parameters():
            w.mul_(0.0)
    after = calcOpticalFlowDeep(a, b, p, None, model=net)
    assert not after[1].any()  # a zeroed tower matches nothing (the first weights' tower kept tracking)
    assert goodFeaturesToTrackDeep(a, 10, 0.01, 5, model=net) is None
    net.load_state_dict(cvdeeppt.load_pretrained(MODEL).state_dict())
    again = calcOpticalFlowDeep(a, b, p, None, model=net)
    np.testing.assert_array_equal(again[0], before[0])


@pytest.mark.parametrize("change", ["fused adam", "through .data", "numpy view"])
def test_changes_that_leave_no_version_behind_are_seen_too(pair, change):
    # (a first check of tensors' in-place versions missed these: the tracker kept the old weights)
    a, b, p = pair
    net = cvdeeppt.load_pretrained(MODEL)
    before = calcOpticalFlowDeep(a, b, p, None, model=net)
    if change == "fused adam":
        net.train()
        opt = torch.optim.Adam(net.parameters(), lr=0.5, fused=True)
        for w in net.parameters():
            w.grad = torch.ones_like(w)
        opt.step()
    elif change == "through .data":
        for w in net.tower.parameters():
            w.data.mul_(0.0)
    else:
        for w in net.tower.parameters():
            w.detach().numpy()[...] = 0
    after = calcOpticalFlowDeep(a, b, p, None, model=net)
    fresh = cvdeeppt.DeepTracker(net).track(a, b, p)
    np.testing.assert_array_equal(after[0].reshape(-1, 2), fresh.points)
    assert not np.array_equal(after[0], before[0]) or not np.array_equal(after[1], before[1])


def test_an_unchanged_instance_keeps_its_tracker_and_cache(pair):
    a, b, p = pair
    net = cvdeeppt.load_pretrained(MODEL)
    calcOpticalFlowDeep(a, b, p, None, model=net)
    tracker = cvdeeppt.api.get_tracker(net)
    goodFeaturesToTrackDeep(a, 10, 0.01, 5, model=net)
    calcOpticalFlowDeep(b, a, p, None, model=net)
    assert cvdeeppt.api.get_tracker(net) is tracker and len(tracker._cache) == 2


class _Locked:
    """A forward hook's owner holding a lock: a deep copy of the module fails on it."""

    def __init__(self):
        import threading

        self.lock = threading.Lock()

    def hook(self, *args):
        return None


def test_a_module_with_hooks_or_graph_attributes_is_taken(pair, reference):
    a, b, p = pair
    net = cvdeeppt.load_pretrained(MODEL)
    owner = _Locked()
    net.register_forward_hook(owner.hook)
    net.last = net.tower(torch.zeros(1, 1, 24, 24))  # a non-leaf tensor: no deep copy of it
    out = calcOpticalFlowDeep(a, b, p, None, model=net)
    np.testing.assert_array_equal(out[0], reference[0])  # the packaged weights: tracks as the name does


def test_the_callers_module_keeps_its_mode_dtype_and_device(pair):
    a, b, p = pair
    net = cvdeeppt.load_pretrained(MODEL).train()
    calcOpticalFlowDeep(a, b, p, None, model=net)
    cvdeeppt.DeepTracker(net)
    assert net.training  # (it was put in eval mode: batch norm then stopped using batch statistics)
    double = cvdeeppt.load_pretrained(MODEL).double()
    out = calcOpticalFlowDeep(a, b, p, None, model=double)  # (a raw dtype RuntimeError from torch)
    assert out[1].any() and next(double.parameters()).dtype == torch.float64


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_an_enclosing_autocast_changes_nothing(pair, reference, dtype):
    a, b, p = pair
    tracker = cvdeeppt.DeepTracker(MODEL)
    detected = tracker.trackability(a)
    tracker.clear_cache()
    with torch.autocast("cpu", dtype=dtype):  # (bf16: an index-put dtype RuntimeError; float16: points moved)
        out = calcOpticalFlowDeep(a, b, p, None, model=MODEL)
        built = cvdeeppt.DeepTracker(MODEL, match_tile=0)  # (built under bf16 autocast, its fused tower failed
        fresh = built.track(a, b, p)  # its self-check: the slow path for the life of the tracker)
        prob = tracker.trackability(a)
    assert built.tower.fused == tracker.tower.fused
    for o, r in zip(out, reference):
        np.testing.assert_array_equal(o, r)
    np.testing.assert_array_equal(prob, detected)
    np.testing.assert_array_equal(fresh.points, cvdeeppt.DeepTracker(MODEL, match_tile=0).track(a, b, p).points)


def test_a_float64_default_dtype_or_a_device_context_does_not_leak_in(pair, reference):
    a, b, p = pair
    saved = dict(cvdeeppt.api._trackers)
    cvdeeppt.api._trackers.clear()  # so that the shared tracker is built under the caller's default
    torch.set_default_dtype(torch.float64)
    try:
        net = cvdeeppt.load_pretrained(MODEL)
        assert next(net.parameters()).dtype == torch.float32  # (float64, and then torch's raw errors)
        out = calcOpticalFlowDeep(a, b, p, None, model=MODEL)
        assert goodFeaturesToTrackDeep(a, 10, 0.01, 5, model=MODEL) is not None
    finally:
        torch.set_default_dtype(torch.float32)
        cvdeeppt.api._trackers.clear()
        cvdeeppt.api._trackers.update(saved)
    for o, r in zip(out, reference):
        np.testing.assert_array_equal(o, r)
    with torch.device("meta"):
        net = cvdeeppt.load_pretrained(MODEL)  # (a weightless meta model)
        tracker = cvdeeppt.DeepTracker(MODEL)  # (torch's set_data RuntimeError from the tower's self-check)
    assert next(net.parameters()).device.type == "cpu"
    np.testing.assert_array_equal(tracker.track(a, b, p).points, reference[0])


def test_the_callers_random_generator_is_left_alone():
    torch.manual_seed(0)
    want = torch.rand(3)
    torch.manual_seed(0)
    cvdeeppt.load_pretrained(MODEL)
    cvdeeppt.DeepTracker(MODEL)
    cvdeeppt.DeepTracker(cvdeeppt.load_pretrained(MODEL))
    assert torch.equal(torch.rand(3), want)  # (the random initialisations, then overwritten, drew from it)


def test_no_random_initialisation_runs_at_all(monkeypatch):
    # (drawn and then put back, as torch.random.fork_rng does, rewinds the numbers of threads drawing meanwhile)
    def refuse(tensor, *args, **kwargs):  # (on the meta device there is nothing to draw)
        assert tensor.is_meta, f"a random initialisation of a {tensor.device} tensor ran"
        return tensor

    for name in ("kaiming_uniform_", "uniform_", "normal_"):
        monkeypatch.setattr(torch.nn.init, name, refuse)
    cvdeeppt.load_pretrained(MODEL)
    cvdeeppt.DeepTracker(MODEL)
    cvdeeppt.DeepTracker(cvdeeppt.load_pretrained(MODEL))


def test_a_tracker_pickles_and_copies(pair):
    a, b, p = pair
    tracker = cvdeeppt.DeepTracker(MODEL, dis_fine=0)
    want = tracker.track(a, b, p)  # (a used one holds locks and cached pyramids: TypeError before)
    for other in (pickle.loads(pickle.dumps(tracker)), copy.deepcopy(tracker)):
        assert repr(other) == repr(tracker)
        got = other.track(a, b, p)
        np.testing.assert_array_equal(got.points, want.points)
        np.testing.assert_array_equal(got.found, want.found)


def test_weights_with_nan_are_refused(tmp_path):
    blob = torch.load(cvdeeppt.weights.weights_path(MODEL), weights_only=True)
    key = next(k for k, v in blob["state_dict"].items() if v.is_floating_point())
    blob["state_dict"][key] = torch.full_like(blob["state_dict"][key], float("nan"))
    path = tmp_path / "nan.pt"
    torch.save(blob, path)
    with pytest.raises(WeightsError, match="NaN or infinite"):
        cvdeeppt.load_pretrained(path=path)


def test_a_parametrized_or_extended_module_is_read_by_its_weights(pair, reference):
    # (its state dict's keys differ: loading it into a fresh DeepPT was torch's own RuntimeError)
    a, b, p = pair
    net = cvdeeppt.load_pretrained(MODEL)
    net.register_buffer("extra", torch.zeros(3))
    out = calcOpticalFlowDeep(a, b, p, None, model=net)
    assert out[1].all()
    normed = cvdeeppt.load_pretrained(MODEL)
    torch.nn.utils.parametrizations.weight_norm(normed.tower.net[0])  # the same weight, reparametrized (its
    out = calcOpticalFlowDeep(a, b, p, None, model=normed)  # rounding makes it other weights: DEFAULTS, DIS rules)
    assert out[1].all()
    np.testing.assert_allclose(out[0], reference[0], atol=0.5)
    zeroed = cvdeeppt.load_pretrained(MODEL)
    torch.nn.utils.parametrizations.weight_norm(zeroed.tower.net[0])
    with torch.no_grad():
        zeroed.tower.net[0].parametrizations.weight.original1.zero_()  # the weight it computes is zero
    assert not calcOpticalFlowDeep(a, b, p, None, model=zeroed)[1].any()


def test_a_model_without_values_is_refused(pair):
    a, b, p = pair
    with torch.device("meta"):
        empty = cvdeeppt.DeepPT(**cvdeeppt.load_pretrained(MODEL).config)
    with pytest.raises(cvdeeppt.InputError, match="model: expected a DeepPT holding its weights, got one on the meta"):
        calcOpticalFlowDeep(a, b, p, None, model=empty)
