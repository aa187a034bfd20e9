"""cvdeeppt: the Deep-PT sparse point tracker as an OpenCV drop-in."""
from .api import InputError, calcOpticalFlowDeep, goodFeaturesToTrackDeep
from .model import DeepPT
from .pipeline import PointTracker, Tracks
from .plugin import SparseDeepOpticalFlow, install, installed, uninstall
from .tracker import DEFAULTS, MODEL_DEFAULTS, DeepTracker
from .weights import WeightsError, load_pretrained

__version__ = "0.1.0"

__all__ = [
    "DEFAULTS",
    "DeepPT",
    "DeepTracker",
    "InputError",
    "MODEL_DEFAULTS",
    "PointTracker",
    "SparseDeepOpticalFlow",
    "Tracks",
    "WeightsError",
    "calcOpticalFlowDeep",
    "goodFeaturesToTrackDeep",
    "install",
    "installed",
    "load_pretrained",
    "uninstall",
]
