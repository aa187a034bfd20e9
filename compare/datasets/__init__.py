"""Dataset readers (KITTI, MIS, Sintel, FlyingChairs, HPatches, rectified stereo) and the embedded default generator."""
from .base import Dataset, FlowPair, FlowSample, HomographyPair, HomographySample, MisSequence, Tracks
from .chairs import read_chairs
from .hpatches import read_hpatches
from .io import DatasetError, read_flo, read_kitti_flow, write_flo, write_kitti_flow
from .kitti import read_kitti
from .mis import read_homographies_txt, read_mis, read_tracks_csv, write_homographies_txt, write_tracks_csv
from .sintel import read_sintel
from .stereo import read_calibration, read_stereo, read_stereo_sets
from .synthetic import write_default, write_kitti_like, write_mis_like

__all__ = [
    "Dataset", "FlowPair", "FlowSample", "HomographyPair", "HomographySample", "MisSequence", "Tracks",
    "DatasetError", "read_flo", "write_flo", "read_kitti_flow", "write_kitti_flow",
    "read_kitti", "read_mis", "read_sintel", "read_chairs", "read_hpatches", "read_stereo", "read_stereo_sets",
    "read_calibration",
    "read_homographies_txt", "write_homographies_txt", "read_tracks_csv", "write_tracks_csv",
    "write_default", "write_kitti_like", "write_mis_like",
]
