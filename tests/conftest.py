"""Test-session settings. pytest-xdist runs one worker per core, so each worker gets one
compute thread: with two torch or numba threads per worker on two cores, the threads of
different workers wait on each other (a tiny training step took 4.6 s instead of 0.08 s)."""

import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import torch  # noqa: E402

torch.set_num_threads(1)
