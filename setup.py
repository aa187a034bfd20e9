"""cvdeeppt: the Deep-PT sparse point tracker as an OpenCV drop-in (setuptools)."""
import os
import site
import sys
import sysconfig
from importlib import metadata

from setuptools import find_packages, setup

OPENCV_DISTRIBUTIONS = ("opencv-python", "opencv-contrib-python", "opencv-python-headless",
                        "opencv-contrib-python-headless")


def _target_site_dirs() -> list[str]:
    """The site-packages of the interpreter that runs this file, and its user site where there is one (not
    in a virtual environment, which does not see it).

    pip builds in an isolated environment by default: this interpreter, with its own site-packages taken off
    ``sys.path``, so ``importlib.metadata`` alone would never see what is installed where the wheel goes.
    """
    dirs = [sysconfig.get_paths()[k] for k in ("purelib", "platlib")]
    if sys.prefix == sys.base_prefix:  # the user site counts outside a virtual environment only
        try:
            dirs.append(site.getusersitepackages())
        except AttributeError:  # (a virtualenv's own site module may lack it)
            pass
    return [d for d in dict.fromkeys(dirs) if d and os.path.isdir(d)]


def _opencv_requirement() -> list[str]:
    """opencv-contrib-python-headless, unless another OpenCV wheel already provides ``cv2``.

    Two OpenCV distributions in one environment overwrite each other's ``cv2`` package, so an
    existing one is kept: found on ``sys.path`` or in the target environment's site directories.
    """
    dirs = _target_site_dirs()
    for dist in OPENCV_DISTRIBUTIONS:
        try:
            metadata.version(dist)
        except metadata.PackageNotFoundError:
            if not any(True for _ in metadata.distributions(name=dist, path=dirs)):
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
    install_requires=["numpy>=1.22", "torch>=2.1,<3", "kornia>=0.7", "tqdm>=4.60"] + _opencv_requirement(),
    extras_require={
        "train": ["scikit-image>=0.20", "tqdm>=4.60"],
        "compare": ["tqdm>=4.60", "matplotlib>=3.5"],
        "test": ["pytest>=7", "hypothesis>=6", "scikit-image>=0.20", "tqdm>=4.60", "matplotlib>=3.5",
                 "build", "wheel"],
    },
)
