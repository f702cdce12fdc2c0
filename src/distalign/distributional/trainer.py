"""The agent/environment loop for R synchronous runs (the runner of a Dopamine-style split).

It owns stepping, episode bookkeeping, periodic evaluation, progress display and
checkpointing; the learning rule lives entirely in :class:`QuantileAgent`.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

from distalign import integrity, stopping
from distalign.distributional.agent import QuantileAgent, memory_estimate
from distalign.distributional.config import AgentConfig
from distalign.envs.make import (
    final_observations,
    game_scores,
    make_run_envs,
    reports_game_scores,
)
from distalign.errors import require
from distalign.progress import Progress
from distalign.validation import MAX_SEED, check_memory, check_seeds, is_int


@dataclass
class TrainLog:
    """What a batch of runs did, step by step."""

    actions: np.ndarray  # (steps, R) int16: behaviour action at each agent step
    states: np.ndarray | None  # (steps, R) int16 state index (discrete observations only)
    # per run: (step at episode end, return); for Atari (``make.reports_game_scores``) each
    # whole game's raw score, not the clipped per-life returns learning sees
    episodes: list[list[tuple[int, float]]]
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
    """Per-run seeds for gymnasium's vectorisers (sub-env r from ``seeds[r] + offset``); our
    own vector envs (N-Chain, MinAtar, Atari) seeded each run from its own seed at
    creation."""
    if isinstance(env, gym.vector.SyncVectorEnv):
        return [int(s) + offset for s in seeds]
    return None


def evaluate(agent: QuantileAgent, env_id: str, seeds: Sequence[int],
             env_kwargs: Sequence[dict] | None, episodes: int) -> np.ndarray:
    """Mean undiscounted return of ``episodes`` evaluation episodes per run (epsilon_eval);
    the episodes themselves: :func:`evaluate_episodes`."""
    returns = evaluate_episodes(agent, env_id, seeds, env_kwargs, episodes)
    total = np.zeros(len(returns))
    for k in range(episodes):  # in episode order, as the scores were always summed
        total += returns[:, k]
    return total / episodes


def evaluate_episodes(agent: QuantileAgent, env_id: str, seeds: Sequence[int],
                      env_kwargs: Sequence[dict] | None, episodes: int) -> np.ndarray:
    """Undiscounted returns (R, episodes) of ``episodes`` evaluation episodes per run.

    The environments are built in ``eval`` mode: Atari scores are the raw game score, not the
    clipped rewards the learner sees (Table A.2 reports raw scores). Run r's environment is
    seeded by ``seeds[r]`` and its epsilon_eval draws restart at its own stream (EVAL, t)
    (:meth:`QuantileAgent.reset_eval_streams`), so each run's scores depend on its own
    network and seeds only, not on its batch-mates."""
    agent.reset_eval_streams()
    env = make_run_envs(env_id, seeds, env_kwargs, mode="eval")
    obs, _ = env.reset(seed=_reset_seeds(env, seeds, 0))
    r = len(seeds)
    done = np.zeros(r, dtype=int)
    ret = np.zeros(r)
    returns = np.zeros((r, episodes))
    while (done < episodes).any():
        a = agent.act_eval(obs)
        obs, rew, term, trunc, _ = env.step(a)
        ret += np.where(done < episodes, rew, 0.0)
        ended = np.logical_or(term, trunc)
        for i in np.flatnonzero(ended):
            if done[i] < episodes:
                returns[i, done[i]] = ret[i]
                done[i] += 1
            ret[i] = 0.0
    env.close()
    return returns


EVAL_SEED_OFFSET = 10_000


def eval_seed(seed: int) -> int:
    """The seed of a run's evaluation environments: its own + 10,000, wrapped into
    0..2^32-1 so that every seed a run may have gives one that MinAtar and the ALE accept."""
    return (int(seed) + EVAL_SEED_OFFSET) % (MAX_SEED + 1)


def estimate_train_bytes(configs: Sequence[AgentConfig], obs_space: gym.Space, n_actions: int,
                         steps: int, *, checkpoint: bool = False,
                         checkpoint_replay: bool = True) -> dict[str, int]:
    """Bytes a :func:`train` call will allocate, by part, before it allocates anything: the
    agent's replay (capacity min(memory_size, steps)) and network, the per-step logs of
    :class:`TrainLog` (int16 actions, and states for discrete observations) and, with
    checkpoints, the two copies of logs (and replay) a save makes while serialising."""
    parts = memory_estimate(list(configs), obs_space, n_actions, steps)
    discrete = isinstance(obs_space, gym.spaces.Discrete)
    parts["logs"] = steps * len(configs) * 2 * (2 if discrete else 1)
    if checkpoint:
        parts["checkpoint"] = 2 * (parts["logs"] + (parts["replay"] if checkpoint_replay
                                                    else 0))
    return parts


def check_train_resources(configs: Sequence[AgentConfig], seeds: Sequence[int], steps: int,
                          obs_space: gym.Space, n_actions: int, *, checkpoint: bool = False,
                          checkpoint_replay: bool = True) -> None:
    """Refuse, in one line each, what a run could never do: seeds outside 0..2^32-1, a
    minibatch larger than the whole replay memory (every update would then draw mostly
    repeats, at a cost that grows with the batch: ``--batch-size 100000`` looked like a hang),
    and a run whose memory estimate exceeds what this machine has left."""
    require(len(configs) >= 1 and len(seeds) == len(configs), "one seed per config")
    check_seeds(seeds)
    require(is_int(steps) and steps >= 1,
            f"steps must be an integer >= 1, got {steps!r}")
    base = configs[0]
    cap = max(1, min(base.memory_size, steps))
    require(steps <= base.start_steps or base.batch_size <= cap,
            f"batch_size {base.batch_size} is larger than the replay memory this run will "
            f"have, min(memory_size {base.memory_size}, steps {steps}) = {cap}; lower "
            "batch_size (or train longer)")
    parts = estimate_train_bytes(configs, obs_space, n_actions, steps, checkpoint=checkpoint,
                                 checkpoint_replay=checkpoint_replay)
    what = f"this run ({len(configs)} x {steps} steps)"
    if base.device == "cpu":
        check_memory(sum(parts.values()), what, parts)
        return
    on_device = {k: parts.pop(k) for k in ("replay", "network", "update")}
    check_memory(sum(on_device.values()), what, on_device, device=base.device)
    check_memory(sum(parts.values()), what, parts)


def preflight_train(configs: Sequence[AgentConfig], env_id: str, seeds: Sequence[int],
                    steps: int, env_kwargs: Sequence[dict] | None = None, *,
                    checkpoint: bool = False, checkpoint_replay: bool = True) -> None:
    """:func:`check_train_resources` for a run not started yet (the environment is built to
    learn its spaces, then closed), so a command can refuse before it creates any output."""
    check_seeds(seeds)
    env = make_run_envs(env_id, seeds, env_kwargs)
    try:
        check_train_resources(configs, seeds, steps, env.single_observation_space,
                              int(env.single_action_space.n), checkpoint=checkpoint,
                              checkpoint_replay=checkpoint_replay)
    finally:
        env.close()


def run_identity(configs: Sequence[AgentConfig], env_id: str, seeds: Sequence[int],
                 env_kwargs: Sequence[dict] | None = None) -> str:
    """The hash a training checkpoint carries: the configs' identities, the environment and
    its options, the seeds, and any environment default changed since release that the run
    takes (``envs.make.later_env_defaults``; absent when there is none, so such hashes are
    what they were before)."""
    from distalign.envs.make import later_env_defaults

    record = {"configs": [c.identity() for c in configs], "env": env_id,
              "env_kwargs": env_kwargs, "seeds": [int(s) for s in seeds]}
    later = later_env_defaults(env_id, env_kwargs)
    if later:
        record["env_defaults"] = later
    return integrity.config_hash(record)


def train(configs: Sequence[AgentConfig], env_id: str, seeds: Sequence[int], steps: int,
          env_kwargs: Sequence[dict] | None = None, *, eval_interval: int = 0,
          eval_episodes: int = 10, progress: bool = True, label: str = "train",
          log_every: int = 100, checkpoint: Path | None = None,
          checkpoint_interval: int = 0,
          on_eval: Callable[[int, np.ndarray], None] | None = None,
          checkpoint_replay: bool = True,
          config_hash: str | None = None,
          ) -> tuple[QuantileAgent, TrainLog]:
    """Train R = len(seeds) independent runs for ``steps`` agent steps each.

    Run r depends only on ``configs[r]``, ``seeds[r]`` and ``env_kwargs[r]``: its network,
    its random streams and its environment all come from its own seed (``docs/seeds.md``),
    so it is the run ``train([configs[r]], env_id, [seeds[r]], ...)`` gives: the same random
    draws, hence the same actions, rewards and evaluations unless float rounding flips a
    decision, and parameters equal to float rounding (batched kernels may round differently).

    With ``checkpoint`` set, the agent state and the logs are saved every
    ``checkpoint_interval`` steps and, if the file exists, training resumes from it.
    Environments whose state can be saved exactly (those with ``get_state``/``set_state``:
    N-Chain) are saved too, with the episodes in progress, so a resumed run gives the same
    actions, returns and losses as one never interrupted. Others restart with a fresh episode
    on resume (their internal state is not saved).
    ``checkpoint_replay=False`` leaves the replay buffer out of the checkpoint; a run resumed
    from such a checkpoint says so on stderr, starts with an empty buffer and waits
    ``max(start_steps, batch_size)`` steps (acting with its learned policy) before learning.

    Checkpoints carry ``config_hash`` (:func:`distalign.integrity.config_hash` of the run's
    record; by default of the configs, environment, its arguments and the seeds) and a content
    digest: resuming from a damaged checkpoint, or from another run's, is a one-line
    :class:`~distalign.errors.UserError` naming the file.
    """
    require(steps >= 1, f"steps must be >= 1, got {steps}")
    require(len(seeds) == len(configs), "one seed per config")
    check_seeds(seeds)
    if config_hash is None:
        config_hash = run_identity(configs, env_id, seeds, env_kwargs)
    env = make_run_envs(env_id, seeds, env_kwargs)
    try:  # before anything big is allocated
        check_train_resources(configs, seeds, steps, env.single_observation_space,
                              int(env.single_action_space.n),
                              checkpoint=checkpoint is not None and checkpoint_interval > 0,
                              checkpoint_replay=checkpoint_replay)
    except BaseException:
        env.close()
        raise
    agent = QuantileAgent(list(configs), env.single_observation_space,
                          int(env.single_action_space.n), list(seeds), capacity=steps)
    r = len(seeds)
    log = TrainLog(actions=np.zeros((steps, r), dtype=np.int16),
                   states=np.zeros((steps, r), dtype=np.int16) if agent.discrete_obs else None,
                   episodes=[[] for _ in range(r)])
    loop = None
    if checkpoint is not None and Path(checkpoint).exists():
        loop = _load(checkpoint, agent, log, config_hash=config_hash)
        if not agent.replay_restored:
            integrity.warn(f"{checkpoint} holds no replay buffer: resuming at step {agent.t} "
                           f"with an empty buffer; learning resumes at step {agent.learn_from}")
    obs, ep_ret, loss_acc, loss_n = _restore_loop(checkpoint, loop, env, r, agent)
    if obs is None:  # a fresh episode
        obs, _ = env.reset(seed=_reset_seeds(env, seeds, agent.t))
    start = time.perf_counter() - log.seconds
    since = (agent.t, log.seconds)  # where the rate of the next checkpoint's window starts
    by_game = reports_game_scores(env_id)
    bar = Progress(steps, label, enabled=progress, done=agent.t)
    # A stop request (SIGINT / SIGTERM, distalign.stopping) is answered at the end of a step
    # with a checkpoint there; a resume goes on from it as from a periodic one.
    saving = checkpoint is not None and checkpoint_interval > 0
    with stopping.deferred() if saving else contextlib.nullcontext():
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
            games = game_scores(ended, info) if by_game else None
            for i in np.flatnonzero(ended):
                if games is None:
                    log.episodes[i].append((agent.t, float(ep_ret[i])))
                elif i in games:
                    log.episodes[i].append((agent.t, games[i]))
                ep_ret[i] = 0.0
            obs = next_obs
            t = agent.t
            if loss_n and t % log_every == 0:
                log.losses.append((t, loss_acc / loss_n))
                loss_acc, loss_n = 0.0, 0
            if eval_interval and (t % eval_interval == 0 or t == steps):
                scores = evaluate(agent, env_id, [eval_seed(s) for s in seeds], env_kwargs,
                                  eval_episodes)
                log.evals.append((t, scores.tolist()))
                if on_eval is not None:
                    on_eval(t, scores)
            stop = saving and stopping.pending() is not None
            if saving and (t % checkpoint_interval == 0 or stop):
                log.seconds = time.perf_counter() - start
                _save(checkpoint, agent, log, checkpoint_replay, config_hash=config_hash,
                      loop=_loop_state(env, agent, obs, ep_ret, loss_acc, loss_n),
                      since=since)
                since = (t, log.seconds)
            if stop:
                env.close()
                stopping.stop_now(f"{checkpoint} at step {t:,} of {steps:,}")
            if t % TRIM_EVERY == 0:
                trim_heap()
            bar.update(t)
    bar.close()
    env.close()
    log.seconds = time.perf_counter() - start
    return agent, log


CHECKPOINT_KIND = "train checkpoint"


def _loop_state(env, agent: QuantileAgent, obs: np.ndarray, ep_ret: np.ndarray,
                loss_acc: float, loss_n: int) -> dict:
    """The loop's own state at a checkpoint: the loss average in progress (with the agent's
    last loss, which the loop adds on steps without an update too) and, where the environment
    can save its state exactly (``get_state``), the episodes in progress (the environment, the
    observations in hand and the returns so far)."""
    loop: dict = {"loss_sum": torch.tensor(float(loss_acc), dtype=torch.float64),
                  "loss_count": torch.tensor(int(loss_n), dtype=torch.int64),
                  "last_loss": torch.tensor(float(agent.last_loss), dtype=torch.float64)}
    if callable(getattr(env, "get_state", None)):
        loop.update(env=env.get_state(), obs=torch.from_numpy(np.array(obs)),
                    episode_returns=torch.from_numpy(np.array(ep_ret, dtype=np.float64)))
    return loop


def _restore_loop(path: Path | None, loop: dict | None, env, r: int,
                  agent: QuantileAgent | None = None
                  ) -> tuple[np.ndarray | None, np.ndarray, float, int]:
    """(observations, returns so far, loss sum, loss count) to go on with; observations are
    None where the run starts a fresh episode: no checkpoint, one from before the loop state
    was saved, or an environment whose state cannot be restored (``set_state``)."""
    if loop is None:
        return None, np.zeros(r), 0.0, 0
    try:
        loss_acc, loss_n = float(loop["loss_sum"]), int(loop["loss_count"])
        require(loss_n >= 0 and np.isfinite(loss_acc),
                f"its loss accumulator ({loss_acc}, {loss_n} steps) is impossible")
        if agent is not None and "last_loss" in loop:
            agent.last_loss = float(loop["last_loss"])
        if "env" not in loop or not callable(getattr(env, "set_state", None)):
            return None, np.zeros(r), loss_acc, loss_n
        obs = loop["obs"].cpu().numpy()
        ep_ret = loop["episode_returns"].cpu().numpy()
        require(ep_ret.shape == (r,) and ep_ret.dtype == np.float64
                and bool(np.isfinite(ep_ret).all()),
                f"its episode returns in progress are not {r} finite numbers")
        require(len(obs) == r and all(env.single_observation_space.contains(o) for o in obs),
                "its observations in progress do not belong to this environment")
        env.set_state(loop["env"])
        return obs, ep_ret.copy(), loss_acc, loss_n
    except integrity.CorruptFile:
        raise
    except (KeyError, RuntimeError, ValueError, TypeError, IndexError, AttributeError) as e:
        raise integrity.unfit(Path(path), CHECKPOINT_KIND, e) from None


def _save(path: Path, agent: QuantileAgent, log: TrainLog, replay: bool = True, *,
          config_hash: str | None = None, loop: dict | None = None,
          since: tuple[int, float] | None = None) -> None:
    """``since``: the (step, seconds of work) at the previous checkpoint or at the resume, so
    that ``distalign status`` can give the rate of the latest stretch. The average over the
    whole run misleads after a slow spell or a pause (SIGSTOP time counts as work)."""
    eps = [torch.tensor(e, dtype=torch.float64).reshape(-1, 2) for e in log.episodes]
    evals = torch.tensor([[s, *v] for s, v in log.evals], dtype=torch.float64)
    payload = {"agent": agent.state_dict(include_replay=replay),
               "actions": torch.from_numpy(log.actions), "evals": evals,
               "states": torch.from_numpy(log.states) if log.states is not None else None,
               "episodes": eps, "losses": torch.tensor(log.losses, dtype=torch.float64),
               "seconds": torch.tensor(log.seconds)}
    if since is not None:
        payload["since"] = torch.tensor(since, dtype=torch.float64)
    if loop is not None:
        payload["loop"] = loop
    integrity.save_checked(Path(path), payload, CHECKPOINT_KIND, config_hash)


def _load(path: Path, agent: QuantileAgent, log: TrainLog, *,
          config_hash: str | None = None) -> dict | None:
    """Resume ``agent`` and ``log`` from ``path``. The file is verified first (content digest,
    run's config hash), then its values: a counter outside [0, steps asked for], a missing
    entry or a tensor of another shape is one line naming the file, never a traceback."""
    path = Path(path)
    payload = integrity.load_checked(path, CHECKPOINT_KIND, config_hash,
                                     map_location=agent.device)
    steps = log.actions.shape[0]
    try:
        sd = payload["agent"]
        for name in ("t", "updates", "learn_from", "dirichlet_pos"):
            if name in sd:
                v = int(sd[name])
                require(v >= 0, f"its counter {name} is {v}, below 0")
        require(int(sd["t"]) <= steps, f"it is at step {int(sd['t'])}, beyond the {steps} "
                "steps asked for")
        agent.load_state_dict(sd)
        saved = payload["actions"].shape[0]
        n = min(saved, steps)
        log.actions[:n] = payload["actions"].numpy()[:n]
        if log.states is not None and payload["states"] is not None:
            log.states[:n] = payload["states"].numpy()[:n]
        episodes = [[(int(a), float(b)) for a, b in e.tolist()] for e in payload["episodes"]]
        require(len(episodes) == len(log.episodes), f"it holds {len(episodes)} runs, this "
                f"run has {len(log.episodes)}")
        log.episodes = episodes
        log.losses = [(int(a), float(b)) for a, b in payload["losses"].reshape(-1, 2).tolist()]
        if "evals" in payload:
            log.evals = [(int(row[0]), row[1:]) for row in payload["evals"].tolist()]
        log.seconds = float(payload["seconds"])
        return payload.get("loop")  # checked by _restore_loop
    except integrity.CorruptFile:
        raise
    except (KeyError, RuntimeError, ValueError, TypeError, IndexError, AttributeError) as e:
        raise integrity.unfit(path, CHECKPOINT_KIND, e) from None
