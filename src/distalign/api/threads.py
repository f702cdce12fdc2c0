"""torch's thread count while the API trains.

The networks of this library are small (an MLP of a few hundred units, a tabular logit table):
one gradient step is microseconds of arithmetic, and torch's extra intra-op threads mostly
spin-wait for each other. On a busy 2-core machine a CartPole QR-DQN run took ten times longer
with torch's default of 2 threads than with 1, so ``learn`` and ``fit`` run with 1 thread by
default (as ``distalign train --threads`` does) and restore the caller's setting after.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from distalign.errors import require


@contextlib.contextmanager
def torch_threads(n: int | None) -> Iterator[None]:
    """torch's intra-op thread count set to ``n`` inside the block, restored after."""
    import torch

    if n is None:
        yield
        return
    require(isinstance(n, int) and n >= 1, f"threads must be an integer >= 1, got {n!r}")
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)
