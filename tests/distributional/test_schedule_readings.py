"""PQR's Delta_t >= 1 phase (Alg. 1) and the DLTV readings (Sec. 3.1.2) as options."""

from __future__ import annotations

import pytest
import torch

from distalign.distributional import criteria as C
from distalign.distributional.config import AgentConfig, pqr_schedule_warning
from distalign.errors import UserError


def test_unit_step_is_where_delta_falls_to_one():
    for d0 in (500.0, 5e4, 1e6):
        t = C.pqr_unit_step(d0, 1e-3)
        assert float(C.pqr_delta(torch.tensor(t), d0, "power", 1e-3)) == pytest.approx(1.0)


def test_effective_levels_few_while_delta_is_large_all_when_zero():
    g = torch.Generator().manual_seed(0)
    big = C.pqr_effective_levels(1e3, 200, 0.05, 400, g)
    none = C.pqr_effective_levels(0.0, 200, 0.05, 10, g)
    small = C.pqr_effective_levels(0.05, 200, 0.05, 400, g)
    assert big["nonzero"] < 50 and big["effective"] < 20  # a few random levels
    assert none["nonzero"] == 200 and none["effective"] == pytest.approx(200.0)
    assert big["effective"] < small["effective"] < 200
    rows = C.pqr_schedule_table(500.0, 50, [1, 10_000], draws=50)
    assert rows[0]["delta"] > 1 > rows[1]["delta"] and rows[0]["effective"] < rows[1]["effective"]


def test_schedule_warning_only_for_short_pqr_runs():
    cfg = AgentConfig(algo="pqr", delta0=5e4)
    msg = pqr_schedule_warning(cfg, 60_000)
    assert msg is not None and "\n" not in msg and "49,462" in msg
    assert pqr_schedule_warning(cfg, 10**6) is None
    assert pqr_schedule_warning(AgentConfig(algo="qrdqn", delta0=5e4), 10) is None
    assert pqr_schedule_warning(AgentConfig(algo="pqr-fixed", delta0=5e4), 10) is None


def test_dltv_clock_readings():
    t = torch.tensor([600.0, 700.0])
    assert C.dltv_clock("steps", t, 5, 64).tolist() == [600.0, 700.0]
    assert C.dltv_clock("updates", t, 99, 64).tolist() == [99.0, 99.0]
    assert C.dltv_clock("samples", t, 99, 64).tolist() == [99.0 * 64] * 2
    assert C.dltv_clock("updates", t, 0, 64).tolist() == [1.0, 1.0]  # log 1 = 0: no bonus
    with pytest.raises(UserError):
        C.dltv_clock("episodes", t, 0, 64)


def test_dltv_spread_readings():
    q = torch.tensor([[0.0, 0.0, 1.0, 3.0]])
    var = C.left_truncated_variance(q)
    assert torch.allclose(C.dltv_spread(q, "std"), var.sqrt())
    assert torch.allclose(C.dltv_spread(q, "var"), var)


def test_reading_options_are_validated_and_change_the_criterion():
    with pytest.raises(UserError):
        AgentConfig(dltv_clock="frames")
    with pytest.raises(UserError):
        AgentConfig(init="xavier")
    from gymnasium import spaces

    from distalign.distributional.agent import QuantileAgent

    def bonus(**kw):
        cfg = AgentConfig(algo="dltv", n_quantiles=4, hidden=(4,), start_steps=0, **kw)
        ag = QuantileAgent([cfg], spaces.Discrete(3), 2, [0], capacity=10)
        ag.updates = 10
        return float(ag.draw(1000)["coef"][0])

    base = bonus()
    assert base == pytest.approx(50 * (torch.log(torch.tensor(1000.0)) / 1000).sqrt().item())
    assert bonus(dltv_clock="samples") < bonus(dltv_clock="updates") != base


def test_init_option_reaches_the_network():
    from gymnasium import spaces

    from distalign.distributional.agent import QuantileAgent

    def biases(init):
        cfg = AgentConfig(n_quantiles=4, hidden=(8,), init=init)
        ag = QuantileAgent([cfg], spaces.Discrete(3), 2, [0], capacity=10)
        return torch.cat([b.detach().flatten() for b in ag.net.biases])

    assert (biases("dopamine") == 0).all() and (biases("torch") != 0).any()
