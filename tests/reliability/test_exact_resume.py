"""A run resumed from a checkpoint is the run that was never interrupted (issue 17, section 7).

N-Chain's state (chain positions, step counters, every chain's generator) and the loop's
episodes and loss average in progress are saved with the agent, so resuming gives the same
actions, episode returns, losses and evaluations, bit for bit: both runs execute the same ops
on the same shapes in the same kind of process, so equality is exact, not approximate.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from distalign.distributional.config import AgentConfig
from distalign.distributional.trainer import _restore_loop, train
from distalign.envs.nchain import NChainSpec, NChainVectorEnv
from distalign.errors import UserError

pytestmark = pytest.mark.usefixtures("single_thread")  # small nets

SMALL = dict(n_quantiles=8, hidden=(16,), batch_size=16, start_steps=50, lr=1e-3,
             eps_decay_steps=150, target_update_interval=20, update_interval=2)


def _same_logs(a, b) -> None:
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_array_equal(a.states, b.states)
    assert a.episodes == b.episodes
    assert a.losses == b.losses
    assert a.evals == b.evals


class Killed(Exception):
    pass


@pytest.mark.parametrize("algo", ["qrdqn", "pqr"])
def test_resume_after_a_kill_equals_the_uninterrupted_run(tmp_path, algo):
    """Stopped at t = 250, after the t = 200 checkpoint (so 50 steps of work are lost), then
    resumed to 300: every log equals the uninterrupted run's. PQR also carries its chunk of
    Dirichlet draws; QR-DQN its epsilon-greedy draws; both, episodes cut by the checkpoint
    (N-Chain episodes last up to 10 steps, and some are in progress at t = 200)."""
    cfg = AgentConfig(algo=algo, **SMALL)
    kw = dict(progress=False, checkpoint_interval=100, log_every=50, eval_interval=50,
              eval_episodes=1)
    # seeds whose runs (of either algorithm) are away from s2 at the checkpoint (asserted)
    runs, seeds = [cfg] * 2, [1, 5]
    _, ref = train(runs, "nchain", seeds, 300, checkpoint=tmp_path / "ref.pt", **kw)

    def kill_at_250(t, scores):
        if t == 250:
            raise Killed

    ck = tmp_path / "run.pt"
    with pytest.raises(Killed):
        train(runs, "nchain", seeds, 300, checkpoint=ck, on_eval=kill_at_250, **kw)
    agent, resumed = train(runs, "nchain", seeds, 300, checkpoint=ck, **kw)
    assert agent.t == 300
    assert len(ref.losses) >= 4 and sum(map(len, ref.episodes)) >= 10
    assert (ref.states[200] != 2).any()  # an episode was in progress at the checkpoint
    _same_logs(ref, resumed)


def test_nchain_state_round_trip_continues_the_same_trajectory():
    specs = [NChainSpec(), NChainSpec(right_modes=(5.0, 13.0), max_steps=7)]
    rng = np.random.default_rng(3)
    actions = rng.integers(0, 6, size=(200, 2))
    a = NChainVectorEnv(specs, seed=11)
    a.reset()
    for act in actions[:37]:
        a.step(act)
    state = a.get_state()
    json.dumps(state)  # builtins only: nothing a checkpoint would have to pickle
    b = NChainVectorEnv(specs, seed=999)  # another seed: set_state must replace it all
    b.reset()
    b.set_state(state)
    for act in actions[37:]:
        ra, rb = a.step(act), b.step(act)
        for x, y in zip(ra[:4], rb[:4], strict=True):
            np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("bad, match", [
    (lambda s: {**s, "states": [2]}, "2 integers"),
    (lambda s: {**s, "states": [2, 9]}, r"states must lie in \[0, 5\)"),
    (lambda s: {**s, "steps": [0, -1]}, "step counters"),
    (lambda s: {**s, "steps": [0, 10**6]}, "step counters"),
    (lambda s: {**s, "rng": {"bit_generator": "MT19937"}}, "PCG64"),
    (lambda s: {**s, "rng": {**s["rng"], "state": "x"}}, "generator state"),
    (lambda s: {k: v for k, v in s.items() if k != "rng"}, "states, steps and rng"),
    (lambda s: [1, 2], "must be a dict"),
])
def test_nchain_set_state_refuses_impossible_states(bad, match):
    env = NChainVectorEnv([NChainSpec()] * 2, seed=0)
    env.reset()
    good = env.get_state()
    with pytest.raises(UserError, match=match):
        env.set_state(bad(good))
    assert env.get_state() == good  # a refused state changes nothing


def test_a_bad_loop_state_is_one_line_naming_the_checkpoint(tmp_path):
    env = NChainVectorEnv([NChainSpec()] * 2, seed=0)
    env.reset()
    loop = {"loss_sum": torch.tensor(1.5, dtype=torch.float64), "loss_count": torch.tensor(3),
            "env": env.get_state(), "obs": torch.tensor([2, 7]),
            "episode_returns": torch.zeros(2, dtype=torch.float64)}
    path = tmp_path / "run.pt"
    with pytest.raises(UserError, match="run.pt does not fit this run: .*observations") as e:
        _restore_loop(path, loop, env, 2)
    assert "\n" not in str(e.value)
    obs, ret, s, n = _restore_loop(path, {**loop, "obs": torch.tensor([2, 3])}, env, 2)
    assert obs.tolist() == [2, 3] and ret.tolist() == [0.0, 0.0] and (s, n) == (1.5, 3)
    with pytest.raises(UserError, match="loss accumulator"):
        _restore_loop(path, {**loop, "loss_count": torch.tensor(-1)}, env, 2)


def test_envs_without_saved_state_keep_the_fresh_episode_resume(tmp_path):
    """CartPole (a gymnasium SyncVectorEnv) has no exact state: resuming still works, with a
    fresh episode, as documented."""
    cfg = AgentConfig(algo="qrdqn", **{**SMALL, "start_steps": 10})
    ck = tmp_path / "cp.pt"
    _, first = train([cfg], "CartPole-v1", [0], 40, progress=False, checkpoint=ck,
                     checkpoint_interval=20)
    agent, log = train([cfg], "CartPole-v1", [0], 60, progress=False, checkpoint=ck,
                       checkpoint_interval=20)
    assert agent.t == 60
    np.testing.assert_array_equal(log.actions[:40], first.actions)


# ------------------------------------------------------------------ a real SIGKILL of the CLI

# 950 steps after the first checkpoint (about a second): the kill must land before the end,
# on a loaded machine too
CLI_ARGS = ["train", "--algo", "pqr", "--env", "nchain", "--steps", "1000",
            "--checkpoint-interval", "50", "--eval-interval", "100", "--eval-episodes", "1",
            "--quiet", "--n-quantiles", "8", "--hidden", "16", "--batch-size", "16",
            "--start-steps", "50", "--update-interval", "2", "--lr", "1e-3"]


def _env() -> dict:
    src = Path(__file__).resolve().parents[2] / "src"
    return {**os.environ, "PYTHONPATH": os.pathsep.join(
        [str(src), *filter(None, [os.environ.get("PYTHONPATH")])])}


def _cli(out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "distalign.cli", *CLI_ARGS, "--out",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=_env())


def _finish(proc: subprocess.Popen) -> str:
    out, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, out
    return out


def test_sigkilled_train_resumes_to_the_uninterrupted_metrics(tmp_path):
    """``distalign train --checkpoint-interval`` SIGKILLed as soon as its first checkpoint is
    on disk, then rerun with the same command: metrics.csv (losses, episode returns,
    evaluations by step) is byte-equal to the uninterrupted run's."""
    ref = _cli(tmp_path / "ref")
    killed = tmp_path / "killed"
    proc = _cli(killed)
    try:
        deadline = time.monotonic() + 300
        while not (killed / "checkpoint.pt").exists():
            assert proc.poll() is None, proc.communicate()[0]
            assert time.monotonic() < deadline, "no checkpoint appeared"
            time.sleep(0.02)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (killed / "results.json").exists()  # it really stopped part way
    _finish(ref)
    _finish(_cli(killed))
    assert (killed / "metrics.csv").read_text() == (tmp_path / "ref" / "metrics.csv").read_text()
    a, b = (json.loads((d / "results.json").read_text()) for d in (killed, tmp_path / "ref"))
    timing = {"wall_seconds", "agent_steps_per_second"}
    assert {k: v for k, v in a.items() if k not in timing} == \
        {k: v for k, v in b.items() if k not in timing}
