"""The public surface: a name that disappears breaks users, so this test lists them."""
import subprocess
import sys

import cvdeeppt


def test_public_names():
    expected = {"DEFAULTS", "MODEL_DEFAULTS", "DeepPT", "DeepTracker", "InputError", "WeightsError",
                "calcOpticalFlowDeep", "goodFeaturesToTrackDeep", "load_pretrained",
                "PointTracker", "SparseDeepOpticalFlow", "Tracks", "install", "installed", "uninstall"}
    assert expected <= set(cvdeeppt.__all__)
    for name in cvdeeppt.__all__:
        assert hasattr(cvdeeppt, name), name


def test_import_pulls_in_neither_training_nor_benchmark():
    code = ("import sys, cvdeeppt; print(sorted(m for m in sys.modules "
            "if m.split('.')[0] in ('compare', 'skimage', 'matplotlib') or m.startswith('cvdeeppt.train')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_readme_lists_every_option_with_its_default():
    """The README's options table has one row per :data:`cvdeeppt.DEFAULTS` key with its default (and a
    packaged model's own value, :data:`cvdeeppt.MODEL_DEFAULTS`, where it has one)."""
    import ast
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = readme[readme.index("### Tracker defaults"):readme.index("## Robustness")]
    rows = re.findall(r"^\| `([a-z_]+)` \| ([^|]+) \|", section, re.M)
    assert sorted(k for k, _ in rows) == sorted(cvdeeppt.DEFAULTS)
    for key, cell in rows:
        value, _, own = cell.strip().partition(" (")
        assert ast.literal_eval(value.strip("`")) == cvdeeppt.DEFAULTS[key], key
        models = {m: o[key] for m, o in cvdeeppt.MODEL_DEFAULTS.items() if key in o}
        assert own == "".join(f"`{m}`: {v})" for m, v in models.items()), key
