"""What a seed means: the random streams of one run, derived from its seed alone.

A run's numbers must not depend on which other runs share its batch: ``train --seed 3`` has
to reproduce run 3 of a study. So every random draw a run makes comes from streams derived
from its own seed, never from a stream shared with its batch-mates:

* stream ``key`` of the run with seed ``s`` is ``numpy.random.SeedSequence(s, spawn_key=key)``,
  which is ``SeedSequence(s).spawn(k + 1)[k]`` for ``key = (k,)`` (and its child ``(k, j)``
  for a two-part key). Spawned sequences are the mechanism numpy provides for independent
  parallel streams: their entropy pools differ in the spawn key, and the root
  ``SeedSequence(s)`` (which gymnasium's ``np_random(s)`` and the N-Chain environment use) is
  never the same pool as any child;
* a torch stream is a CPU ``torch.Generator`` seeded with the first 64-bit word of that
  sequence's state, a numpy stream is ``numpy.random.default_rng(sequence)``.

The keys used by the library (``docs/seeds.md`` has the whole table): the quantile learners
draw their training randomness from ``(TRAIN,)`` and evaluation at agent step t from
``(EVAL, t)``; chapter-5's batched tabular learners draw minibatches from ``(TABULAR,)``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch

from distalign.errors import require
from distalign.validation import check_seed

#: Spawn keys (first component) of the streams the library derives from a run's seed.
TRAIN = 0  # quantile learners: behaviour, exploration, PQR/p-DLTV draws, replay minibatches
EVAL = 1  # quantile learners' evaluation (followed by the agent step of the evaluation)
TABULAR = 2  # chapter-5 tabular preference learners: minibatches of pairs


def seed_sequence(seed: int, *key: int) -> np.random.SeedSequence:
    """Stream ``key`` of the run with seed ``seed`` (module docstring)."""
    require(all(isinstance(k, int | np.integer) and int(k) >= 0 for k in key),
            f"a stream key is a tuple of integers >= 0, got {key!r}")
    return np.random.SeedSequence(check_seed(seed), spawn_key=tuple(int(k) for k in key))


def torch_generator(seed: int, *key: int) -> torch.Generator:
    """A CPU torch generator for stream ``key`` of seed ``seed`` (draws on the CPU, so they
    do not depend on the device a run computes on)."""
    word = int(seed_sequence(seed, *key).generate_state(1, dtype=np.uint64)[0])
    return torch.Generator().manual_seed(word)


def numpy_generator(seed: int, *key: int) -> np.random.Generator:
    """A numpy generator (PCG64) for stream ``key`` of seed ``seed``."""
    return np.random.default_rng(seed_sequence(seed, *key))


class RunGenerators:
    """One torch generator per run of a batch; every draw is made run by run.

    ``rand((K,))`` returns shape (R, K) whose row r is exactly what run r's generator gives
    for ``torch.rand((K,))`` alone: a run's draws depend on its own seed and the sequence of
    draws it makes, never on R or its position in the batch. The loop over runs costs a few
    microseconds per run and draw (measured in docs/seeds.md)."""

    def __init__(self, seeds: Sequence[int], *key: int) -> None:
        require(len(seeds) >= 1, "need one seed per run")
        self.key = tuple(key)
        self.gens = [torch_generator(int(s), *key) for s in seeds]

    def __len__(self) -> int:
        return len(self.gens)

    def __iter__(self):
        return iter(self.gens)

    def __getitem__(self, r: int) -> torch.Generator:
        return self.gens[r]

    def each(self, draw: Callable[[torch.Generator], torch.Tensor], dim: int = 0
             ) -> torch.Tensor:
        """``draw(g)`` for every run's generator, stacked along ``dim`` (the run axis)."""
        return torch.stack([draw(g) for g in self.gens], dim=dim)

    def rand(self, shape: tuple[int, ...] = (), dtype: torch.dtype = torch.float32
             ) -> torch.Tensor:
        """U[0, 1) draws of shape (R, *shape)."""
        return self.each(lambda g: torch.rand(shape, generator=g, dtype=dtype))

    def randint(self, high: int, shape: tuple[int, ...] = ()) -> torch.Tensor:
        """Uniform integers in [0, high), shape (R, *shape), int64."""
        return self.each(lambda g: torch.randint(0, high, shape, generator=g))

    def get_state(self) -> torch.Tensor:
        """Every run's generator state, (R, L) uint8 (one row per run: a checkpoint)."""
        return torch.stack([g.get_state() for g in self.gens])

    def set_state(self, state: torch.Tensor) -> None:
        """Restore :meth:`get_state`'s output; another number of runs (or a single state, as
        checkpoints from before per-run streams hold) is a UserError."""
        want = (len(self.gens), int(self.gens[0].get_state().numel()))
        require(isinstance(state, torch.Tensor) and tuple(state.shape) == want
                and state.dtype == torch.uint8,
                f"its random state is not {want[0]} per-run generator states of {want[1]} "
                "bytes (a checkpoint from before per-run random streams cannot be resumed)")
        for g, s in zip(self.gens, state, strict=True):
            g.set_state(s.clone())  # a row of its own (set_state reads from offset 0)
