"""The per-run streams themselves (distalign.streams) and their checkpoint states."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces

from distalign.distributional.agent import QuantileAgent
from distalign.distributional.config import AgentConfig
from distalign.distributional.replay import RunReplay
from distalign.errors import UserError
from distalign.streams import EVAL, TRAIN, RunGenerators, seed_sequence, torch_generator


def test_stream_keys_are_numpy_spawn_keys():
    root = np.random.SeedSequence(42)
    train, ev = root.spawn(2)
    assert (seed_sequence(42, TRAIN).generate_state(4) == train.generate_state(4)).all()
    at_7 = ev.spawn(8)[7]
    assert (seed_sequence(42, EVAL, 7).generate_state(4) == at_7.generate_state(4)).all()
    words = {int(seed_sequence(42, *k).generate_state(1)[0]) for k in [(0,), (1,), (1, 7)]}
    words.add(int(root.generate_state(1)[0]))
    assert len(words) == 4  # root, TRAIN, EVAL and EVAL at t = 7 are four different streams
    with pytest.raises(UserError):
        seed_sequence(2**32, TRAIN)
    with pytest.raises(UserError):
        seed_sequence(1, -1)


def test_a_run_draws_what_its_seed_draws_alone():
    batch = RunGenerators([5, 3, 9], TRAIN)
    alone = RunGenerators([3], TRAIN)
    for draw in (lambda g: g.rand((4,)), lambda g: g.randint(6, (2, 3)),
                 lambda g: g.each(lambda gen: torch.randn(5, generator=gen), dim=0)):
        b, a = draw(batch), draw(alone)
        assert torch.equal(b[1], a[0]) and not torch.equal(b[0], b[1])
    assert torch.equal(torch_generator(3, TRAIN).get_state(), RunGenerators([3], TRAIN)[0]
                       .get_state())


def test_states_round_trip_and_refuse_a_batch_wide_state():
    gens = RunGenerators([1, 2], TRAIN)
    state = gens.get_state()
    x = gens.rand((3,))
    gens.set_state(state)
    assert torch.equal(gens.rand((3,)), x)
    for bad in (state[0], state[:1], torch.Generator().get_state()):
        with pytest.raises(UserError, match="per-run generator states"):
            gens.set_state(bad)


def test_agent_checkpoint_from_before_per_run_streams_is_refused():
    cfg = AgentConfig(n_quantiles=4, hidden=(4,), batch_size=2)
    agent = QuantileAgent([cfg] * 2, spaces.Discrete(3), 2, [0, 1], capacity=8)
    sd = agent.state_dict()
    agent.load_state_dict(sd)  # its own state: fine
    sd["gen"] = torch.Generator().get_state()  # one generator for the batch (old format)
    with pytest.raises(UserError, match="before per-run random streams"):
        agent.load_state_dict(sd)


def test_replay_indices_of_a_run_do_not_depend_on_the_batch():
    big = RunReplay(3, 50, (), True)
    one = RunReplay(1, 50, (), True)
    for t in range(50):
        big.add(torch.tensor([t, t, t]), torch.zeros(3, dtype=torch.int64), torch.zeros(3),
                torch.tensor([t, t, t]), torch.zeros(3))
        one.add(torch.tensor([t]), torch.zeros(1, dtype=torch.int64), torch.zeros(1),
                torch.tensor([t]), torch.zeros(1))
    obs_b = big.sample(16, RunGenerators([8, 4, 6], TRAIN))[0]
    obs_1 = one.sample(16, RunGenerators([4], TRAIN))[0]
    assert torch.equal(obs_b[1], obs_1[0]) and not torch.equal(obs_b[0], obs_b[1])
