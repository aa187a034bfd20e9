"""setup.py's OpenCV requirement: an OpenCV distribution already in the target environment is kept."""
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def setup_py(monkeypatch):
    """setup.py's namespace, run without setup() itself (its arguments are evaluated: README.md is read)."""
    import setuptools

    monkeypatch.setattr(setuptools, "setup", lambda **kwargs: None)
    monkeypatch.chdir(ROOT)
    ns = {"__name__": "setup_py_under_test", "__file__": str(ROOT / "setup.py")}
    exec(compile((ROOT / "setup.py").read_text(encoding="utf-8"), str(ROOT / "setup.py"), "exec"), ns)
    return ns


def _fake_dist(folder: Path, name: str, version: str = "4.10.0.84") -> None:
    info = folder / f"{name.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n")


def _isolated(ns, monkeypatch, site_dirs):
    """As under pip's build isolation: nothing on sys.path, the target environment's site dirs given."""
    def nowhere(dist):
        raise ns["metadata"].PackageNotFoundError(dist)

    monkeypatch.setattr(ns["metadata"], "version", nowhere)
    ns["_target_site_dirs"] = lambda: [str(d) for d in site_dirs]


@pytest.mark.parametrize("dist", ["opencv-python", "opencv-python-headless", "opencv-contrib-python"])
def test_an_opencv_in_the_target_environment_is_kept_under_build_isolation(setup_py, monkeypatch, tmp_path, dist):
    # pip builds with this interpreter and its site-packages off sys.path: the check must look there itself
    _fake_dist(tmp_path, dist)
    _isolated(setup_py, monkeypatch, [tmp_path])
    assert setup_py["_opencv_requirement"]() == [f"{dist}>=4.5"]


def test_without_any_opencv_it_requires_contrib_headless(setup_py, monkeypatch, tmp_path):
    _fake_dist(tmp_path, "opencv-tools-unrelated")
    _isolated(setup_py, monkeypatch, [tmp_path])
    assert setup_py["_opencv_requirement"]() == ["opencv-contrib-python-headless>=4.5"]


def test_the_target_site_dirs_are_this_interpreters(setup_py):
    import sysconfig

    dirs = setup_py["_target_site_dirs"]()
    assert sysconfig.get_paths()["purelib"] in dirs and all(Path(d).is_dir() for d in dirs)


def test_the_user_site_counts_outside_a_virtual_environment_only(setup_py, monkeypatch, tmp_path):
    import site
    import sys

    monkeypatch.setattr(site, "getusersitepackages", lambda: str(tmp_path))
    monkeypatch.setattr(sys, "base_prefix", sys.prefix)  # a plain interpreter
    assert str(tmp_path) in setup_py["_target_site_dirs"]()
    monkeypatch.setattr(sys, "base_prefix", sys.prefix + "-base")  # a virtual environment: its own site only
    assert str(tmp_path) not in setup_py["_target_site_dirs"]()
