"""The sweep files in ``examples/sweeps`` are the commands a cluster user runs, so they must
stay valid as the library changes: every one loads, expands to the trial count the README
states, and every trial's command parses and resolves to a valid agent configuration.
Nothing is trained here (the sweep engine itself is tested in ``test_sweep.py``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from distalign.cli import build_parser
from distalign.envs.atari import GAMES_55
from distalign.experiments.sweep import expand, load_grid

EXAMPLES = Path(__file__).resolve().parents[2] / "examples" / "sweeps"

# README: Table A.1's c / beta grids (pqr 4 betas, p-DLTV and DLTV 8 c's each, QR-DQN 1) x 3
# seeds; MinAtar 4 algorithms x 5 games x 5 seeds; Atari 3 algorithms x 55 games x 3 seeds.
EXPECTED_TRIALS = {"lunarlander_table_a1.json": (4 + 8 + 8 + 1) * 3,
                   "minatar_5m.json": 4 * 5 * 5,
                   "atari55_noops.json": 3 * 55 * 3,
                   "atari55_sticky.json": 3 * 55 * 3}


def test_every_example_is_covered():
    assert sorted(p.name for p in EXAMPLES.glob("*.json")) == sorted(EXPECTED_TRIALS)


@pytest.mark.parametrize("name", sorted(EXPECTED_TRIALS))
def test_example_expands_to_valid_train_commands(name, tmp_path):
    trials = expand(load_grid(EXAMPLES / name), tmp_path)
    assert len(trials) == EXPECTED_TRIALS[name]
    parser = build_parser()
    for t in trials:
        args = parser.parse_args(t.argv)
        assert (args.command, args.algo, args.env) == ("train", t.algo, t.env)
        t.expected_record()  # builds the AgentConfig: hyperparameters in range


@pytest.mark.parametrize("protocol", ["noops", "sticky"])
def test_atari_examples_are_the_55_games_at_50m_frames(protocol):
    # load_grid has already resolved every game to an ale-py ROM (envs.make.check_env_id)
    grid = load_grid(EXAMPLES / f"atari55_{protocol}.json")
    games = [e.split(":")[1] for e in grid.envs]
    assert sorted(games) == sorted(GAMES_55)
    assert all(e.split(":")[2] == protocol for e in grid.envs)
    assert grid.steps * 4 == 50_000_000  # agent steps x frame skip 4
    # 12.5M steps do not fit a cluster job's lifetime: trials must checkpoint (without the
    # 8 GB replay) so a preempted trial resumes
    assert grid.train_args["checkpoint_interval"] <= 250_000
    assert grid.train_args["no_checkpoint_replay"] is True
