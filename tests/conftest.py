"""Test-session settings and shared fixtures. pytest-xdist runs one worker per core, so each
worker gets one compute thread: with two torch or numba threads per worker on two cores, the
threads of different workers wait on each other (a tiny training step took 4.6 s instead of
0.08 s)."""

import os

import pytest

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

from _ros_helpers import ros_master_fixture  # noqa: E402, F401  (the one `ros_master` fixture)

torch.set_num_threads(1)


@pytest.fixture
def isolated_minari_home(tmp_path, monkeypatch):
    """A fake home without MINARI_DATASETS_PATH: any fallback to ~/.minari lands there and
    fails the test."""
    home = tmp_path / "home"
    home.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.delenv("MINARI_DATASETS_PATH", raising=False)
    yield
    assert not (home / ".minari").exists()
