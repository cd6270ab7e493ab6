"""Test-wide settings: one torch thread (the kernels here are small, two threads on a shared
two-core machine only contend) and offscreen pygame for rendering."""

import os

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import torch  # noqa: E402

torch.set_num_threads(1)
