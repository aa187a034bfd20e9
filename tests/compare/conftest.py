"""Fixtures for the compare tests: tiny datasets written in their real on-disk formats."""
import pytest

from .helpers import write_chairs_fixture, write_kitti_fixture


@pytest.fixture
def kitti_root(tmp_path):
    return write_kitti_fixture(tmp_path / "kitti")


@pytest.fixture
def chairs_root(tmp_path):
    return write_chairs_fixture(tmp_path / "chairs")
