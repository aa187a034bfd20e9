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
