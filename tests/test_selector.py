"""The learned deep-vs-DIS selector (dis_select): packaged per model, checked, fitted, applied."""
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from cvdeeppt import DeepTracker, InputError, WeightsError, load_pretrained
from cvdeeppt.selector import FEATURES, FINE_SELECTORS, SELECTORS, DisSelector, load_selector, read_selector
from cvdeeppt.train.selector import collect, fit, main
from cvdeeppt.weights import MODEL_CARDS, WEIGHTS
from tests.conftest import textured_image

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def pair():
    img = textured_image(240, 900)
    m = np.float32([[1.01, 0.0, 3.5], [0.0, 1.01, -2.0]])  # zoom and shift: motion up to ~12 px
    return img, cv2.warpAffine(img, m, (900, 240), borderMode=cv2.BORDER_REFLECT)


def _constant(z: float) -> DisSelector:
    """A selector whose probability is sigmoid(z) for every point."""
    n = len(FEATURES)
    return DisSelector(np.zeros(n), np.ones(n), np.zeros(n), z)


@pytest.mark.parametrize("fine", [False, True])
@pytest.mark.parametrize("name", sorted(WEIGHTS))
def test_every_packaged_model_has_a_checked_selector_fitted_for_it(name, fine):
    sel = load_selector(name, fine=fine)
    assert isinstance(sel, DisSelector) and sel.coef.shape == (len(FEATURES),)
    file, sha256 = (FINE_SELECTORS if fine else SELECTORS)[name]
    assert sel.provenance.get("finest_scale") == (0 if fine else None)
    data = (ROOT / "cvdeeppt" / "weights" / file).read_bytes()
    assert hashlib.sha256(data).hexdigest() == sha256
    # fitted on that model's own results, at seeds other than the embedded benchmark's (0)
    assert sel.provenance["model"] == name and sel.provenance["model_sha256"] == WEIGHTS[name][1]
    assert sel.provenance["seed"] != 0 and sel.provenance["command"].startswith("python -m cvdeeppt.train.selector")
    card = (ROOT / "cvdeeppt" / "weights" / MODEL_CARDS[name]).read_text()
    assert sha256 in card and f"`{file}`" in card
    tracker = DeepTracker(name)
    assert (tracker.fine_selector if fine else tracker.selector).to_json() == sel.to_json()
    instance = DeepTracker(load_pretrained(name))  # the packaged weights as an instance: the same choices
    assert (instance.fine_selector if fine else instance.selector).to_json() == sel.to_json()
    other = load_pretrained(name)
    with torch.no_grad():
        next(other.parameters()).mul_(1.01)
    tuned = DeepTracker(other)
    assert tuned.selector is None and tuned.fine_selector is None  # other weights: no packaged choice


def test_altered_or_foreign_selector_files_fail_clearly(monkeypatch, tmp_path):
    file, sha256 = SELECTORS["deeppt"]
    monkeypatch.setitem(SELECTORS, "deeppt", (file, "0" * 64))
    with pytest.raises(WeightsError, match="selector 'deeppt': sha256 of .* expected 0000"):
        load_selector("deeppt")
    with pytest.raises(WeightsError, match="selector 'deeppt': sha256"):
        DeepTracker("deeppt")
    monkeypatch.setitem(SELECTORS, "deeppt", ("missing.json", sha256))
    with pytest.raises(WeightsError, match="cannot read"):
        load_selector("deeppt")
    good = json.loads(_constant(0.0).to_json())
    for change, match in (({"features": ["x"]}, "features"), ({"coef": [1.0]}, "must hold"),
                          ({"scale": [0.0] * len(FEATURES)}, "scales positive"),
                          ({"intercept": float("nan")}, "finite")):
        with pytest.raises(WeightsError, match=f"mine: not a DIS selector file: .*{match}"):
            DisSelector.from_json(json.dumps({**good, **change}), "mine")
    with pytest.raises(WeightsError, match="not a DIS selector file"):
        DisSelector.from_json("{", "mine")
    assert load_selector("no such model") is None


def test_selector_round_trips_through_json():
    rng = np.random.default_rng(0)
    n = len(FEATURES)
    sel = DisSelector(rng.normal(size=n), rng.uniform(0.5, 2, n), rng.normal(size=n), 0.3, {"seed": 3})
    back = DisSelector.from_json(sel.to_json())
    X = rng.normal(size=(50, n))
    np.testing.assert_array_equal(back.probability(X), sel.probability(X))
    assert back.provenance == {"seed": 3}
    assert np.all((sel.probability(X * 1e6) >= 0) & (sel.probability(X * 1e6) <= 1))  # no overflow


def test_selector_decides_the_dis_move_and_keeps_the_input(pair):
    """Where the packaged selector applies, its probability alone decides (the NCC rule's margin does not);
    dis_select 0 and a model without one go back to the rule."""
    prev, nxt = pair
    rng = np.random.default_rng(1)
    p = rng.uniform((40, 40), (860, 200), (300, 2))
    truth = p * 1.01 + (3.5, -2.0)
    est = truth.copy()
    est[::2] += (6.0, -4.0)
    before = est.copy()
    found, score = np.ones(len(p), bool), np.full(len(p), 0.9, np.float32)
    tracker = DeepTracker(dis_margin=2.0, dis_agree=0.0, dis_fine=0.0)  # the rule moves nothing (one selector)
    np.testing.assert_array_equal(tracker._dis_hypothesis(prev, nxt, p, est, (21, 21)), est)  # (no status: rule)
    tracker.selector = _constant(30.0)  # always DIS
    out = tracker._dis_hypothesis(prev, nxt, p, est, (21, 21), found, score)
    assert np.mean(np.abs(out - truth).max(1) < 0.5) > 0.95  # every point at DIS's (right) position
    tracker.selector = _constant(-30.0)  # never
    np.testing.assert_array_equal(tracker._dis_hypothesis(prev, nxt, p, est, (21, 21), found, score), est)
    # the packaged one moves the misplaced points and leaves the right ones
    packaged = DeepTracker(dis_margin=2.0, dis_agree=0.0, dis_fine=0.0)._dis_hypothesis(prev, nxt, p, est, (21, 21),
                                                                                         found, score)
    err = np.abs(packaged - truth).max(1)
    assert np.mean(err[::2] < 0.5) > 0.9 and np.mean(err[1::2] < 0.1) > 0.95
    off = DeepTracker(dis_margin=2.0, dis_agree=0.0, dis_select=0.0)
    np.testing.assert_array_equal(off._dis_hypothesis(prev, nxt, p, est, (21, 21), found, score), est)
    np.testing.assert_array_equal(est, before)
    for bad in (-0.1, 1.5, float("nan"), True):
        with pytest.raises(InputError, match="option dis_select"):
            DeepTracker(dis_select=bad)


def test_fine_dis_candidate_stands_where_its_selector_is_the_likelier(pair):
    """dis_fine: DIS at finest scale 0 is a second candidate, judged by the second selector against the
    tracker's result; it stands where its probability exceeds dis_fine and the first selector's."""
    prev, nxt = pair
    rng = np.random.default_rng(4)
    p = rng.uniform((40, 40), (860, 200), (200, 2))
    est = p * 1.01 + (3.5, -2.0)
    est[::2] += (6.0, -4.0)
    found, score = np.ones(len(p), bool), np.full(len(p), 0.9, np.float32)
    tracker = DeepTracker(dis_fine=0.7)
    q1, _, sel1 = tracker._dis_candidates(prev, nxt, p, est, (21, 21))
    q2, _, sel2 = tracker._dis_candidates(prev, nxt, p, est, (21, 21), finest=0)
    assert len(sel1) > 150 and np.array_equal(sel1, sel2) and np.abs(q1 - q2).max() > 0  # (two candidates)
    for z1, z2, want in ((30.0, -30.0, q1), (-30.0, 30.0, q2), (5.0, 30.0, q2), (30.0, 30.0, q1)):
        tracker.selector, tracker.fine_selector = _constant(z1), _constant(z2)
        out = tracker._dis_hypothesis(prev, nxt, p, est, (21, 21), found, score)
        np.testing.assert_array_equal(out[sel1], want[sel1].astype(out.dtype))
    tracker.selector, tracker.fine_selector = _constant(-30.0), _constant(0.0)  # 0.5: under dis_fine
    np.testing.assert_array_equal(tracker._dis_hypothesis(prev, nxt, p, est, (21, 21), found, score), est)
    # the packaged pair (the defaults) moves the misplaced points near the truth and keeps the right ones there
    truth = p * 1.01 + (3.5, -2.0)
    err = np.abs(DeepTracker()._dis_hypothesis(prev, nxt, p, est, (21, 21), found, score) - truth).max(1)
    assert np.mean(err[::2] < 0.5) > 0.9 and np.mean(err[1::2] < 0.5) > 0.95
    off = DeepTracker(dis_fine=0.0)
    off.selector, off.fine_selector = _constant(-30.0), _constant(30.0)
    np.testing.assert_array_equal(off._dis_hypothesis(prev, nxt, p, est, (21, 21), found, score), est)
    with pytest.raises(InputError, match="option dis_fine"):
        DeepTracker(dis_fine=2.0)


def test_features_are_finite_and_named(pair):
    prev, nxt = pair
    tracker = DeepTracker(dis_check=0.0)
    p = np.random.default_rng(2).uniform((10, 10), (890, 230), (200, 2)).astype(np.float32)
    r = tracker.track(prev, nxt, p)
    q, back, sel = tracker._dis_candidates(prev, nxt, p.astype(np.float64), r.points.astype(np.float64), (21, 21))
    X = tracker._dis_features(prev, nxt, p.astype(np.float64), r.points.astype(np.float64), q, back, r.found,
                              r.score, (21, 21), sel)
    assert X.shape == (len(sel), len(FEATURES)) and np.isfinite(X).all() and len(sel) > 150
    # the tracker's side, computed once for both DIS candidates over more points, gives the same features
    own = tracker._own_terms(prev, nxt, p.astype(np.float64), r.points.astype(np.float64), r.found, (21, 21),
                             np.arange(len(p)))
    np.testing.assert_array_equal(X, tracker._dis_features(prev, nxt, p.astype(np.float64),
                                                           r.points.astype(np.float64), q, back, r.found, r.score,
                                                           (21, 21), sel, own))
    assert set(np.unique(X[:, FEATURES.index("found")])) <= {0.0, 1.0}
    gain = X[:, FEATURES.index("ncc_gain")]
    assert np.all(np.abs(gain) <= 2) and np.all(np.abs(X[:, FEATURES.index("ncc_dis")]) <= 1)


def test_fit_learns_which_answer_is_nearer():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(4000, len(FEATURES)))
    dis_better = X[:, 0] + 0.3 * rng.normal(size=len(X)) > 0.5
    e_track = np.where(dis_better, 3.0, 0.2)
    e_dis = np.where(dis_better, 0.2, 3.0)
    sel = fit(X, e_track, e_dis)
    pr = sel.probability(X)
    assert np.mean((pr > 0.5) == dis_better) > 0.9
    assert sel.coef[0] > 0 and np.argmax(np.abs(sel.coef)) == 0
    with pytest.raises(ValueError, match="no points"):
        fit(X[:0], e_track[:0], e_dis[:0])


def test_fit_command_writes_a_selector_the_tracker_reads(tmp_path, capsys, monkeypatch):
    with pytest.raises(ValueError, match="dis_check=0"):
        collect(DeepTracker("deeppt_fast"), 1, 5, 50, progress=False)
    out = tmp_path / "sel.json"
    main(["--model", "deeppt_fast", "--out", str(out), "--pairs", "1", "--points", "80", "--seed", "5",
          "--no-progress"])
    text = out.read_text()
    assert hashlib.sha256(text.encode()).hexdigest() in capsys.readouterr().out
    sel = DisSelector.from_json(text)
    assert sel.provenance["model"] == "deeppt_fast" and sel.provenance["pairs"] == 1 and sel.provenance["seed"] == 5
    assert 10 < sel.provenance["points"] <= 80
    for args, match in ((["--pairs", "0"], "--pairs"), (["--l2", "-1"], "--l2")):
        with pytest.raises(SystemExit):
            main(["--out", str(out), *args])
        assert match in capsys.readouterr().err
    # refused before any tracking: a cap of 0 (NaN coefficients with --floor 0), a negative seed, an --out
    # that is a folder or under a file
    monkeypatch.setattr("cvdeeppt.train.selector.collect", lambda *a, **k: pytest.fail("tracked before refusing"))
    for args, match in ((["--cap", "0", "--floor", "0"], "argument --cap: expected a number > 0"),
                        (["--seed", "-1"], "argument --seed: expected an int >= 0"),
                        (["--out", str(tmp_path)], "argument --out: expected a file name"),
                        (["--out", str(out / "x.json")], "argument --out: cannot make the folder")):
        with pytest.raises(SystemExit):
            main((["--out", str(tmp_path / "s2.json")] if "--out" not in args else []) + args)
        assert match in capsys.readouterr().err, args



def test_selectors_fitted_for_your_own_weights_are_checked_and_used(tmp_path, capsys, pair):
    """``--weights``: selectors for weights of your own, which DeepTracker(selectors=...) takes only for
    those weights and in their own roles."""
    model = load_pretrained("deeppt_fast")
    with torch.no_grad():
        next(model.parameters()).mul_(1.01)  # weights of your own
    weights = tmp_path / "mine.pt"
    torch.save({"config": model.config, "state_dict": model.state_dict()}, weights)
    first, fine = tmp_path / "first.json", tmp_path / "fine.json"
    for out, extra in ((first, []), (fine, ["--finest-scale", "0"])):
        main(["--weights", str(weights), "--out", str(out), "--pairs", "1", "--points", "60", "--seed", "5",
              "--no-progress", *extra])
        assert "selectors=(FIRST, FINE)" in capsys.readouterr().out
    prov = json.loads(first.read_text())["provenance"]
    assert prov["weights"] == str(weights) and prov["model"] is None
    assert prov["model_sha256"] == hashlib.sha256(weights.read_bytes()).hexdigest()
    mine = load_pretrained(path=weights)
    tracker = DeepTracker(mine, selectors=(str(first), fine))
    assert tracker.selector.to_json() == first.read_text() and tracker.fine_selector.to_json() == fine.read_text()
    assert DeepTracker(mine, selectors=first).fine_selector is None  # one file: the first candidate alone
    assert DeepTracker(mine).selector is None  # none given: the rules, as before
    prev, nxt = pair
    p = np.random.default_rng(3).uniform((20, 20), (880, 220), (100, 2)).astype(np.float32)
    p_in = p.copy()
    # the files decide as the same selectors set on a tracker by hand do
    by_hand = DeepTracker(mine)
    by_hand.selector, by_hand.fine_selector = read_selector(first), read_selector(fine)
    a = tracker.track(prev, nxt, p)
    np.testing.assert_array_equal(p, p_in)
    np.testing.assert_array_equal(a.points, by_hand.track(prev, nxt, p).points)
    assert (a.points != DeepTracker(mine).track(prev, nxt, p).points).any()  # not the rules' answer
    # the packaged weights (a name or an instance), or the roles swapped: refused, naming the argument
    for model_, sels, match in (("deeppt_fast", (first,), r"selectors\[0\]: .* fitted for other weights"),
                                (mine, (fine, first), r"selectors\[0\]: .* finest scale 0; it is given as the fir"),
                                (mine, (first, first), r"selectors\[1\]: .* scale None; it is given as the sec")):
        with pytest.raises(WeightsError, match=match):
            DeepTracker(model_, selectors=sels)
    # a packaged selector is taken for its own model only
    packaged = load_selector("deeppt_fast")
    assert DeepTracker("deeppt_fast", selectors=packaged).selector is packaged
    with pytest.raises(WeightsError, match="fitted for packaged model 'deeppt_fast', not for this model"):
        DeepTracker(mine, selectors=packaged)
    for bad, match in ((3, r"selectors: expected a selector file"), ((), "selectors: expected"),
                       ((first, fine, fine), "selectors: expected"), ((first, 7), r"selectors\[1\]: expected"),
                       ((None, fine), "selectors: expected")):
        with pytest.raises(InputError, match=match):
            DeepTracker(mine, selectors=bad)
    with pytest.raises(WeightsError, match="cannot read"):
        DeepTracker(mine, selectors=tmp_path / "missing.json")
    # a file that does not say which weights it was fitted for, or whose provenance is not readable
    blob = json.loads(first.read_text())
    for provenance, match in (({}, "does not record the weights"), (None, "no readable provenance"),
                              ({"weights_fingerprint": 7}, "no readable provenance")):
        odd = tmp_path / "odd.json"
        odd.write_text(json.dumps({**blob, "provenance": provenance}))
        with pytest.raises(WeightsError, match=match):
            DeepTracker(mine, selectors=odd)
    with pytest.raises(SystemExit):
        main(["--weights", str(tmp_path / "missing.pt"), "--out", str(first)])
    assert "--weights" in capsys.readouterr().err
