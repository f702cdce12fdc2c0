"""The agent/environment loop for R synchronous runs (the runner of a Dopamine-style split).

It owns stepping, episode bookkeeping, periodic evaluation, progress display and
checkpointing; the learning rule lives entirely in :class:`QuantileAgent`.
"""

from __future__ import annotations

import io
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from distalign.distributional.agent import QuantileAgent
from distalign.distributional.config import AgentConfig
from distalign.envs.make import final_observations, make_run_envs
from distalign.errors import require
from distalign.io import write_bytes
from distalign.progress import Progress


@dataclass
class TrainLog:
    """What a batch of runs did, step by step."""

    actions: np.ndarray  # (steps, R) int16: behaviour action at each agent step
    states: np.ndarray | None  # (steps, R) int16 state index (discrete observations only)
    episodes: list[list[tuple[int, float]]]  # per run: (step at episode end, return)
    losses: list[tuple[int, float]] = field(default_factory=list)  # (step, mean loss)
    evals: list[tuple[int, list[float]]] = field(default_factory=list)  # (step, per-run mean)
    seconds: float = 0.0


TRIM_EVERY = 5000


def trim_heap() -> None:
    """Return freed heap pages to the OS (glibc ``malloc_trim``; a no-op elsewhere).

    The per-step mix of small numpy and torch temporaries fragments glibc's heap: a
    LunarLander-setting run grew ~10 MiB per 1,000 steps without a leak, and ``malloc_trim``
    brought most of it back, so long runs trim periodically.
    """
    try:
        import ctypes

        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _reset_seeds(env, seeds: Sequence[int], offset: int):
    """Per-run seeds for gymnasium's vectorisers; our own vector envs were seeded at creation."""
    if isinstance(env, gym.vector.SyncVectorEnv):
        return [int(s) + offset for s in seeds]
    return None


def evaluate(agent: QuantileAgent, env_id: str, seeds: Sequence[int],
             env_kwargs: Sequence[dict] | None, episodes: int) -> np.ndarray:
    """Mean undiscounted return of ``episodes`` evaluation episodes per run (epsilon_eval).

    The environments are built in ``eval`` mode: Atari scores are the raw game score, not the
    clipped rewards the learner sees (Table A.2 reports raw scores)."""
    env = make_run_envs(env_id, seeds, env_kwargs, mode="eval")
    obs, _ = env.reset(seed=_reset_seeds(env, seeds, 0))
    r = len(seeds)
    done = np.zeros(r, dtype=int)
    ret = np.zeros(r)
    total = np.zeros(r)
    while (done < episodes).any():
        a = agent.act_eval(obs)
        obs, rew, term, trunc, _ = env.step(a)
        ret += np.where(done < episodes, rew, 0.0)
        ended = np.logical_or(term, trunc)
        for i in np.flatnonzero(ended):
            if done[i] < episodes:
                total[i] += ret[i]
                done[i] += 1
            ret[i] = 0.0
    env.close()
    return total / episodes


def train(configs: Sequence[AgentConfig], env_id: str, seeds: Sequence[int], steps: int,
          env_kwargs: Sequence[dict] | None = None, *, eval_interval: int = 0,
          eval_episodes: int = 10, progress: bool = True, label: str = "train",
          log_every: int = 100, checkpoint: Path | None = None,
          checkpoint_interval: int = 0,
          on_eval: Callable[[int, np.ndarray], None] | None = None,
          checkpoint_replay: bool = True,
          ) -> tuple[QuantileAgent, TrainLog]:
    """Train R = len(seeds) independent runs for ``steps`` agent steps each.

    With ``checkpoint`` set, the agent state and the logs are saved every
    ``checkpoint_interval`` steps and, if the file exists, training resumes from it. The
    environments restart with a fresh episode on resume (their internal state is not saved).
    ``checkpoint_replay=False`` leaves the replay buffer out of the checkpoint; a run resumed
    from such a checkpoint says so on stderr, starts with an empty buffer and waits
    ``max(start_steps, batch_size)`` steps (acting with its learned policy) before learning.
    """
    require(steps >= 1, f"steps must be >= 1, got {steps}")
    require(len(seeds) == len(configs), "one seed per config")
    env = make_run_envs(env_id, seeds, env_kwargs)
    agent = QuantileAgent(list(configs), env.single_observation_space,
                          int(env.single_action_space.n), list(seeds), capacity=steps)
    r = len(seeds)
    log = TrainLog(actions=np.zeros((steps, r), dtype=np.int16),
                   states=np.zeros((steps, r), dtype=np.int16) if agent.discrete_obs else None,
                   episodes=[[] for _ in range(r)])
    if checkpoint is not None and Path(checkpoint).exists():
        _load(checkpoint, agent, log)
        if not agent.replay_restored:
            print(f"distalign: {checkpoint} holds no replay buffer: resuming at step {agent.t} "
                  f"with an empty buffer; learning resumes at step {agent.learn_from}",
                  file=sys.stderr)
    obs, _ = env.reset(seed=_reset_seeds(env, seeds, agent.t))
    ep_ret = np.zeros(r)
    start = time.perf_counter() - log.seconds
    bar = Progress(steps, label, enabled=progress, done=agent.t)
    loss_acc, loss_n = 0.0, 0
    while agent.t < steps:
        k = agent.t
        actions = agent.act(obs)
        log.actions[k] = actions
        if log.states is not None:
            log.states[k] = obs
        next_obs, rew, term, trunc, info = env.step(actions)
        ended = np.logical_or(term, trunc)
        agent.observe(obs, actions, rew, final_observations(next_obs, ended, info), term)
        if agent.updates and agent.t > agent.cfg.start_steps:
            loss_acc += agent.last_loss
            loss_n += 1
        ep_ret += rew
        for i in np.flatnonzero(ended):
            log.episodes[i].append((agent.t, float(ep_ret[i])))
            ep_ret[i] = 0.0
        obs = next_obs
        t = agent.t
        if loss_n and t % log_every == 0:
            log.losses.append((t, loss_acc / loss_n))
            loss_acc, loss_n = 0.0, 0
        if eval_interval and (t % eval_interval == 0 or t == steps):
            scores = evaluate(agent, env_id, [s + 10_000 for s in seeds], env_kwargs,
                              eval_episodes)
            log.evals.append((t, scores.tolist()))
            if on_eval is not None:
                on_eval(t, scores)
        if checkpoint is not None and checkpoint_interval and t % checkpoint_interval == 0:
            log.seconds = time.perf_counter() - start
            _save(checkpoint, agent, log, checkpoint_replay)
        if t % TRIM_EVERY == 0:
            trim_heap()
        bar.update(t)
    bar.close()
    env.close()
    log.seconds = time.perf_counter() - start
    return agent, log


def _save(path: Path, agent: QuantileAgent, log: TrainLog, replay: bool = True) -> None:
    eps = [torch.tensor(e, dtype=torch.float64).reshape(-1, 2) for e in log.episodes]
    evals = torch.tensor([[s, *v] for s, v in log.evals], dtype=torch.float64)
    payload = {"agent": agent.state_dict(include_replay=replay),
               "actions": torch.from_numpy(log.actions), "evals": evals,
               "states": torch.from_numpy(log.states) if log.states is not None else None,
               "episodes": eps, "losses": torch.tensor(log.losses, dtype=torch.float64),
               "seconds": torch.tensor(log.seconds)}
    buf = io.BytesIO()
    torch.save(payload, buf)
    write_bytes(Path(path), buf.getvalue())


def _load(path: Path, agent: QuantileAgent, log: TrainLog) -> None:
    payload = torch.load(path, weights_only=True, map_location=agent.device)
    agent.load_state_dict(payload["agent"])
    saved = payload["actions"].shape[0]
    require(agent.t <= log.actions.shape[0], f"the checkpoint is at step {agent.t}, beyond the "
            f"{log.actions.shape[0]} steps asked for")
    n = min(saved, log.actions.shape[0])
    log.actions[:n] = payload["actions"].numpy()[:n]
    if log.states is not None and payload["states"] is not None:
        log.states[:n] = payload["states"].numpy()[:n]
    log.episodes = [[(int(a), float(b)) for a, b in e.tolist()] for e in payload["episodes"]]
    log.losses = [(int(a), float(b)) for a, b in payload["losses"].reshape(-1, 2).tolist()]
    if "evals" in payload:
        log.evals = [(int(row[0]), row[1:]) for row in payload["evals"].tolist()]
    log.seconds = float(payload["seconds"])
