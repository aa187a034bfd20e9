"""Helpers for the compare tests: tiny datasets written in their real on-disk formats."""
from pathlib import Path

import cv2
import numpy as np

from compare.datasets.io import write_flo, write_kitti_flow

#: ../shared/data relative to the repository root (absent on machines without it).
SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def textured(seed: int, h: int = 96, w: int = 128) -> np.ndarray:
    """A smooth random BGR uint8 texture that KLT can track."""
    rng = np.random.default_rng(seed)
    g = cv2.GaussianBlur(rng.uniform(0, 255, (h, w)).astype(np.float32), (0, 0), 2.0)
    g = cv2.normalize(g, None, 0, 255, cv2.NORM_MINMAX)
    return cv2.cvtColor(g.astype(np.uint8), cv2.COLOR_GRAY2BGR)


def shifted(img: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """``img`` moved by (dx, dy): pixel (x, y) of img is at (x + dx, y + dy) in the result."""
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    return cv2.warpAffine(img, M, (img.shape[1], img.shape[0]), borderMode=cv2.BORDER_REFLECT)


def write_kitti_fixture(root: Path, folder: str = "image_2", n: int = 1, shift=(3.0, -2.0)) -> Path:
    base = root / "training"
    for d in (folder, "flow_occ", "flow_noc"):
        (base / d).mkdir(parents=True, exist_ok=True)
    for i in range(n):
        a = textured(i)
        cv2.imwrite(str(base / folder / f"{i:06d}_10.png"), a)
        cv2.imwrite(str(base / folder / f"{i:06d}_11.png"), shifted(a, *shift))
        flow = np.zeros(a.shape[:2] + (2,), np.float32) + np.float32(shift)
        valid = np.ones(a.shape[:2], bool)
        valid[:10] = False
        write_kitti_flow(base / "flow_occ" / f"{i:06d}_10.png", flow, valid)
        valid[:, :10] = False
        write_kitti_flow(base / "flow_noc" / f"{i:06d}_10.png", flow, valid)
    return root


def write_chairs_fixture(root: Path) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for stem, (s1, s2, sf), shift in (("00001", ("_img1.ppm", "_img2.ppm", "_flow.flo"), (2.0, 1.0)),
                                      ("0000000", ("-img0.ppm", "-img1.ppm", "-gt.flo"), (-1.5, 2.5))):
        a = textured(len(stem))
        cv2.imwrite(str(root / (stem + s1)), a)
        cv2.imwrite(str(root / (stem + s2)), shifted(a, *shift))
        write_flo(root / (stem + sf), np.zeros(a.shape[:2] + (2,), np.float32) + np.float32(shift))
    return root
