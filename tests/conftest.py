"""Suite-wide settings.

Under pytest-xdist (``-n N``) each worker is one process on one of the machine's cores, so
each keeps torch to one intra-op thread: N workers with the default thread count each would
oversubscribe the cores and run slower than one worker alone."""

from __future__ import annotations

import os

import torch

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)
