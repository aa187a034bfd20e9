"""cvdeeppt: the Deep-PT sparse point tracker as an OpenCV drop-in (setuptools)."""
from importlib import metadata

from setuptools import find_packages, setup


def _opencv_requirement() -> list[str]:
    """opencv-contrib-python-headless, unless another OpenCV wheel already provides ``cv2``.

    Two OpenCV distributions in one environment overwrite each other's ``cv2`` package, so an
    existing one is kept.
    """
    for dist in ("opencv-python", "opencv-contrib-python", "opencv-python-headless",
                 "opencv-contrib-python-headless"):
        try:
            metadata.version(dist)
        except metadata.PackageNotFoundError:
            continue
        return [f"{dist}>=4.5"]
    return ["opencv-contrib-python-headless>=4.5"]


setup(
    name="cvdeeppt",
    version="0.1.0",
    description="Deep-PT (Parchami & Sayed) deep sparse point tracker as an OpenCV drop-in",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    license="MIT",
    python_requires=">=3.9",
    packages=find_packages(include=["cvdeeppt", "cvdeeppt.*", "compare", "compare.*"]),
    package_data={"cvdeeppt": ["weights/*.pt", "weights/*.json", "weights/MODEL_CARD*.md"]},
    include_package_data=True,
    install_requires=["numpy>=1.22", "torch>=2.0,<3", "kornia>=0.7", "tqdm>=4.60"] + _opencv_requirement(),
    extras_require={
        "train": ["scikit-image>=0.20", "tqdm>=4.60"],
        "compare": ["tqdm>=4.60", "matplotlib>=3.5"],
        "test": ["pytest>=7", "hypothesis>=6", "scikit-image>=0.20", "tqdm>=4.60", "matplotlib>=3.5",
                 "build", "wheel"],
    },
)
