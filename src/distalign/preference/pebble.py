"""PEBBLE (Lee, Smith & Abbeel 2021), the online preference-RL baseline of §5.3.4 / App. C.4.5.

PEBBLE learns a reward model from a scripted teacher's preferences between pairs of segments
of its own experience and runs SAC on that learned reward, as in B-Pref's code. This module
holds the configuration (B-Pref's MetaWorld defaults) and the loop (:class:`Pebble`,
:func:`train_pebble`); its parts live in :mod:`~distalign.preference.sac` (the learner),
:mod:`~distalign.preference.reward_model` (k-NN state entropy, reward ensemble, query
selection) and :mod:`~distalign.preference.buffers`, and are re-exported here. The schedule,
the defaults and every deliberate deviation from B-Pref: docs/algorithms/preference.md#pebble.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from distalign import stopping
from distalign.envs.metaworld import (
    ACTION_DIM,
    EPISODE_LENGTH,
    ExpertPolicy,
    make_env,
    record_episode,
    resolve_task,
)
from distalign.errors import require
from distalign.integrity import (
    CorruptFile,
    config_hash,
    config_identity,
    load_checked,
    save_checked,
    unfit,
)
from distalign.preference.buffers import LabelBuffer, ReplayBuffer
from distalign.preference.reward_model import (
    QUERY_KINDS,
    RewardEnsemble,
    RunningMeanStd,
    knn_state_entropy,
    select_queries,
)
from distalign.preference.sac import (  # noqa: F401 (re-exported)
    SAC,
    DeterministicPolicy,
    DoubleQCritic,
    SquashedGaussianActor,
)
from distalign.preference.teacher import TeacherConfig, teacher_answers
from distalign.validation import check_config, check_device, check_seed, is_int

SCORERS = ("advantage", "reward")
# What SAC learns from: "learned" (PEBBLE: the reward model fit to the teacher's preferences)
# or "true" (B-Pref's upper bound, scripts/<task>/run_sac.sh: SAC on the task's own reward,
# no teacher, no unsupervised phase). The positive control below every PEBBLE comparison.
REWARDS = ("learned", "true")
# Fields added after PEBBLE checkpoints were first written, at the value that reproduces them
# (``PebbleConfig.identity``): such checkpoints and run folders still resume.
LATER_FIELDS: dict[str, object] = {"reward": "learned"}
CHECKPOINT_VERSION = 1
CHECKPOINT_KIND = "PEBBLE checkpoint"
_RESUMABLE_FIELDS = ("total_steps", "checkpoint_every", "device")
"""Config fields a resumed run may change (the rest must match the checkpoint)."""


# --------------------------------------------------------------------------------- config


def _int_at_least(value: object, name: str, low: int) -> None:
    require(is_int(value) and value >= low,
            f"{name} must be an integer >= {low}, got {value!r}")


def _episodes(value: object, name: str, low: int) -> None:
    """A schedule length: a multiple of the episode (updates run at episode boundaries)."""
    require(is_int(value) and value >= low and value % EPISODE_LENGTH == 0,
            f"{name} must be a multiple of the episode length {EPISODE_LENGTH}, >= {low} "
            f"(PEBBLE's schedule runs at episode boundaries here), got {value!r}")


def _positive(value: object, name: str) -> None:
    require(isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value) and value > 0, f"{name} must be finite and > 0, "
                                                    f"got {value!r}")


@dataclass(frozen=True)
class PebbleConfig:
    """PEBBLE's hyperparameters; defaults are B-Pref's MetaWorld PEBBLE runs.

    SAC: ``hidden`` x ``depth`` ReLU layers for the actor and each Q network; the rest as in
    B-Pref's ``sac.yaml`` with the MetaWorld overrides. Reward model: ``reward_hidden`` x
    ``reward_depth`` LeakyReLU layers, tanh output. ``max_feedback`` counts *asked* queries
    (skipped ones too, B-Pref's ``total_feedback``). ``query`` is B-Pref's ``feed_type``
    0/1/2. ``query_episodes`` is B-Pref's ``max_size`` (recent episodes queries come from).
    The replay capacity is ``total_steps`` (B-Pref: ``replay_buffer_capacity =
    num_train_steps``). Schedule lengths are multiples of the 250-step episode.
    """

    hidden: int = 256
    depth: int = 3
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 1e-4
    init_temperature: float = 0.1
    learnable_temperature: bool = True
    batch: int = 512
    discount: float = 0.99
    critic_tau: float = 0.005
    critic_target_update_freq: int = 2
    actor_update_freq: int = 1
    log_std_bounds: tuple[float, float] = (-5.0, 2.0)
    num_seed_steps: int = 1000
    num_unsup_steps: int = 9000
    topk: int = 5
    num_interact: int = 5000
    reward_batch: int = 50
    max_feedback: int = 10_000
    segment: int = 50
    ensemble_size: int = 3
    reward_hidden: int = 256
    reward_depth: int = 3
    reward_lr: float = 3e-4
    reward_update: int = 10
    reward_train_batch: int = 128
    reward_stop_accuracy: float = 0.97
    large_batch: int = 10
    query: str = "disagreement"
    query_episodes: int = 100
    reset_update: int = 100
    total_steps: int = 1_000_000
    eval_every: int = 10_000
    checkpoint_every: int = 50_000
    scorer: str = "advantage"
    reward: str = "learned"
    bpref_running_mean: bool = False
    entropy_chunk: int = 10_000
    device: str = "cpu"

    def __post_init__(self) -> None:
        check_config(self)
        require(self.query in QUERY_KINDS, f"unknown query selection {self.query!r}; "
                                           f"choose one of {', '.join(QUERY_KINDS)}")
        require(self.scorer in SCORERS, f"unknown oracle scorer {self.scorer!r}; "
                                        f"choose one of {', '.join(SCORERS)}")
        require(self.reward in REWARDS, f"unknown reward {self.reward!r}; "
                                        f"choose one of {', '.join(REWARDS)}")
        for name in ("hidden", "depth", "reward_hidden", "reward_depth", "topk",
                     "reward_update", "reward_train_batch", "large_batch", "query_episodes",
                     "critic_target_update_freq", "actor_update_freq", "entropy_chunk"):
            _int_at_least(getattr(self, name), name, 1)
        _int_at_least(self.batch, "batch", 2)  # the running std needs two samples
        _int_at_least(self.reward_batch, "reward_batch (queries per session)", 1)
        _int_at_least(self.max_feedback, "max_feedback (the query budget)", 1)
        _int_at_least(self.reset_update, "reset_update", 0)
        _int_at_least(self.ensemble_size, "ensemble_size", 1)
        require(self.query != "disagreement" or self.ensemble_size >= 2,
                "disagreement sampling needs an ensemble of at least 2 members")
        _int_at_least(self.segment, "segment", 1)
        require(self.segment <= EPISODE_LENGTH,
                f"segment must be <= the episode length {EPISODE_LENGTH}, got {self.segment}")
        for name in ("actor_lr", "critic_lr", "alpha_lr", "reward_lr", "init_temperature"):
            _positive(getattr(self, name), name)
        require(isinstance(self.discount, int | float) and 0 <= self.discount < 1,
                f"discount must be in [0, 1), got {self.discount!r}")
        require(isinstance(self.critic_tau, int | float) and 0 < self.critic_tau <= 1,
                f"critic_tau must be in (0, 1], got {self.critic_tau!r}")
        require(isinstance(self.reward_stop_accuracy, int | float)
                and 0 < self.reward_stop_accuracy <= 1,
                f"reward_stop_accuracy must be in (0, 1], got {self.reward_stop_accuracy!r}")
        for name in ("learnable_temperature", "bpref_running_mean"):
            require(isinstance(getattr(self, name), bool),
                    f"{name} must be True or False, got {getattr(self, name)!r}")
        bounds = self.log_std_bounds
        require(isinstance(bounds, tuple | list) and len(bounds) == 2
                and all(isinstance(b, int | float) and math.isfinite(b) for b in bounds)
                and bounds[0] < bounds[1],
                f"log_std_bounds must be two finite numbers (low, high), low < high, "
                f"got {bounds!r}")
        _episodes(self.num_seed_steps, "num_seed_steps", 0)
        _episodes(self.num_unsup_steps, "num_unsup_steps", 0)
        require(self.num_seed_steps + self.num_unsup_steps >= EPISODE_LENGTH,
                "num_seed_steps + num_unsup_steps must cover at least one episode: the first "
                "feedback session queries the episodes collected before it")
        _episodes(self.num_interact, "num_interact", EPISODE_LENGTH)
        _episodes(self.total_steps, "total_steps", EPISODE_LENGTH)
        _episodes(self.eval_every, "eval_every", EPISODE_LENGTH)
        _episodes(self.checkpoint_every, "checkpoint_every", EPISODE_LENGTH)
        require(isinstance(self.device, str), f"device must be a string, got {self.device!r}")
        check_device(self.device)  # parsable, and present on this machine

    def replace(self, **kw: Any) -> PebbleConfig:
        return dataclasses.replace(self, **kw)

    def identity(self) -> dict[str, Any]:
        """The fields a run's hash covers (:func:`distalign.integrity.config_identity` with
        :data:`LATER_FIELDS`)."""
        return config_identity(self, LATER_FIELDS)

    @property
    def feedback_start(self) -> int:
        """The env step of the first feedback session (end of seed + unsupervised steps)."""
        return self.num_seed_steps + self.num_unsup_steps


# ----------------------------------------------------------------- unsupervised exploration


# ------------------------------------------------------------------------ the learner


class Pebble:
    """One PEBBLE run's whole state and its steps; :func:`train_pebble` drives it.

    ``advance()`` runs one episode boundary to the next: a feedback session if one is due,
    one episode, then the episode's 250 updates. ``step`` counts env steps.
    """

    def __init__(self, task: str, cfg: PebbleConfig, teacher: TeacherConfig, seed: int
                 ) -> None:
        require(isinstance(cfg, PebbleConfig), "cfg must be a PebbleConfig")
        require(isinstance(teacher, TeacherConfig), "teacher_cfg must be a TeacherConfig")
        require(is_int(seed), f"seed must be an integer, got {seed!r}")
        self.device = torch.device(cfg.device)
        require(self.device.type != "cuda" or torch.cuda.is_available(),
                f"device {cfg.device!r} asked for but CUDA is not available")
        self.task, self.cfg, self.teacher, self.seed = resolve_task(task), cfg, teacher, int(seed)
        torch.manual_seed(self.seed)
        self.rng = np.random.default_rng(self.seed)
        self.env = make_env(self.task, self.seed)
        self.scratch, self.expert = None, None
        if cfg.scorer == "advantage" and cfg.reward == "learned":
            # the oracle's V* rollouts run in a separate env (no teacher, no oracle: "true")
            self.scratch = make_env(self.task, self.seed + 1_000_003)
            self.expert = ExpertPolicy(self.task)
        obs_dim = int(self.env.observation_space.shape[0])
        self.obs_dim = obs_dim
        self.sac = SAC(obs_dim, ACTION_DIM, cfg, self.device)
        self.reward_model = RewardEnsemble(obs_dim, ACTION_DIM, cfg.ensemble_size,
                                           cfg.reward_hidden, cfg.reward_depth, cfg.reward_lr,
                                           self.device)
        self.replay = ReplayBuffer(obs_dim, ACTION_DIM, cfg.total_steps, self.device)
        self.labels = LabelBuffer(cfg.max_feedback, cfg.segment, obs_dim + ACTION_DIM,
                                  self.device)
        self.windows: deque[tuple[torch.Tensor, np.ndarray]] = deque(maxlen=cfg.query_episodes)
        self.recent_scores: deque[float] = deque(maxlen=10)
        self.ent_stats = RunningMeanStd(bpref_typo=cfg.bpref_running_mean)
        self.step = 0
        self.total_feedback = 0
        self.labeled_feedback = 0
        self.seconds = 0.0
        self.history: dict[str, list] = {k: [] for k in (
            "eval_steps", "eval_success", "feedback", "session_steps", "session_asked",
            "session_kept", "label_accuracy", "train_accuracy", "reward_epochs")}
        self.on_session: Callable[[dict[str, Any]], None] | None = None

    # ------------------------------------------------------------------ schedule
    def session_due(self) -> bool:
        """B-Pref's rule at the current step: the first session at the end of pre-training,
        then every ``num_interact`` steps while fewer than ``max_feedback`` queries were
        asked."""
        s0, step = self.cfg.feedback_start, self.step
        if self.cfg.reward == "true" or step < s0:
            return False
        if step == s0:
            return True
        return ((step - s0) % self.cfg.num_interact == 0
                and self.total_feedback < self.cfg.max_feedback)

    def advance(self) -> None:
        """Session (if due), one episode, then its ``EPISODE_LENGTH`` updates."""
        if self.session_due():
            self.feedback_session(first=self.step == self.cfg.feedback_start)
        self.collect_episode()
        start = self.step
        self.step += EPISODE_LENGTH
        for s in range(start, start + EPISODE_LENGTH):
            self._update(s)

    # ------------------------------------------------------------------ experience
    def collect_episode(self) -> None:
        """One episode with the current actor (random actions during the seed steps); its
        transitions go to the replay with the current r_hat, its windows to the query pool."""
        cfg = self.cfg
        if self.step < cfg.num_seed_steps:
            def act(obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
                return rng.uniform(-1.0, 1.0, ACTION_DIM), np.zeros(ACTION_DIM)
        else:
            act = self.sac.act
        ep = record_episode(self.env, act, self.rng, cfg.segment,
                            "reward" if cfg.reward == "true" else cfg.scorer,
                            self.scratch, self.expert)
        dev = self.device
        obs = torch.as_tensor(ep["obs"], device=dev)
        actions = torch.as_tensor(ep["actions"], device=dev)
        next_obs = torch.as_tensor(ep["next_obs"], device=dev)
        if cfg.reward == "true":
            reward = torch.as_tensor(ep["rewards"], dtype=torch.float32, device=dev)
        else:
            reward = self.reward_model.mean_reward(obs, actions)
        self.replay.add(obs, actions, reward, next_obs)
        idx = torch.as_tensor(ep["starts"][:, None] + np.arange(cfg.segment)[None, :],
                              device=dev)
        self.windows.append((torch.cat([obs, actions], dim=-1)[idx],
                             np.asarray(ep["terms"], dtype=np.float64)))
        self.recent_scores.append(float(np.asarray(ep["terms"]).sum(1).mean()))

    def _batch(self) -> tuple[torch.Tensor, ...]:
        return self.replay.sample(self.rng.integers(0, self.replay.n, size=self.cfg.batch))

    def _update(self, s: int) -> None:
        """The gradient update B-Pref makes at env step ``s``."""
        cfg = self.cfg
        if cfg.reward == "true":  # B-Pref's train_SAC: one update per step after the seed
            if s > cfg.num_seed_steps:
                self.sac.update(*self._batch(), step=s)
            return
        if s == cfg.feedback_start:
            return  # the reset updates of the first session stand in for this step's update
        if s > cfg.feedback_start:
            self.sac.update(*self._batch(), step=s)
        elif s > cfg.num_seed_steps:
            obs, act, _, next_obs = self._batch()
            ent = knn_state_entropy(obs, self.replay.obs[:self.replay.n], cfg.topk,
                                    chunk=cfg.entropy_chunk)
            self.ent_stats.update(ent)
            self.sac.update(obs, act, ent / self.ent_stats.std, next_obs, step=s)

    # ------------------------------------------------------------------ feedback
    def feedback_session(self, first: bool = False) -> dict[str, Any]:
        """Ask the teacher, train the ensemble, relabel the replay (B-Pref ``learn_reward`` +
        ``relabel_with_predictor``); after the first session also reset the critic and run
        ``reset_update`` updates. Returns (and passes to ``on_session``) a summary."""
        cfg = self.cfg
        asked = min(cfg.reward_batch, cfg.max_feedback - self.total_feedback)
        require(asked >= 1, "the feedback budget is spent")
        require(len(self.windows) > 0, "no episodes to query yet")
        sa = torch.cat([w[0] for w in self.windows])
        terms = np.concatenate([w[1] for w in self.windows])
        n_windows = sa.shape[0]
        require(n_windows >= 2, "a feedback session needs at least two windows to compare "
                                "(use a shorter segment or more steps before feedback)")
        kind = "uniform" if first else cfg.query
        pool = asked if kind == "uniform" else asked * cfg.large_batch
        i = self.rng.integers(0, n_windows, size=pool)
        j = (i + 1 + self.rng.integers(0, n_windows - 1, size=pool)) % n_windows
        if kind != "uniform":
            probs = self.reward_model.preference_probs(sa[i], sa[j])
            chosen = select_queries(kind, probs, asked, self.rng)
            i, j = i[chosen], j[chosen]
        # B-Pref's margin: mean return of the last 10 episodes x T / 250, from the oracle score
        scale = abs(float(np.mean(self.recent_scores))) if self.recent_scores else 0.0
        answers = teacher_answers(self.teacher, terms[i], terms[j], self.rng, scale=scale,
                                  telescoped=cfg.scorer == "advantage")
        self.total_feedback += asked
        kept = np.flatnonzero(answers.kept)
        y = answers.label[kept]
        accuracy = math.nan
        if kept.size:
            first_sa, second_sa = sa[i[kept]], sa[j[kept]]
            p = self.reward_model.preference_probs(first_sa, second_sa).mean(0)
            hard = y != 0.5
            if hard.any():
                accuracy = float(np.mean((p[hard] > 0.5) == (y[hard] > 0.5)))
            self.labels.add(first_sa, second_sa,
                            torch.as_tensor(y, dtype=torch.float32, device=self.device))
        self.labeled_feedback += int(kept.size)
        train_acc: list[float] = []
        if self.labels.n > 0:
            train_acc = self.reward_model.train_epochs(
                *self.labels.data(), epochs=cfg.reward_update, batch=cfg.reward_train_batch,
                rng=self.rng, stop_accuracy=cfg.reward_stop_accuracy)
        self.replay.relabel(self.reward_model)
        if first:
            self.sac.reset_critic()
            for index in range(cfg.reset_update):  # B-Pref update_after_reset
                obs, act, rew, next_obs = self._batch()
                self.sac.update_critic(obs, act, rew, next_obs)
                if index % cfg.actor_update_freq == 0:
                    self.sac.update_actor_and_alpha(obs)
                if index % cfg.critic_target_update_freq == 0:
                    self.sac.soft_update()
        info = {"step": self.step, "asked": asked, "kept": int(kept.size),
                "label_accuracy": accuracy,
                "train_accuracy": train_acc[-1] if train_acc else math.nan,
                "reward_epochs": len(train_acc), "total_feedback": self.total_feedback,
                "labeled_feedback": self.labeled_feedback, "query": kind}
        h = self.history
        h["session_steps"].append(self.step)
        h["session_asked"].append(asked)
        h["session_kept"].append(int(kept.size))
        h["label_accuracy"].append(accuracy)
        h["train_accuracy"].append(info["train_accuracy"])
        h["reward_epochs"].append(len(train_acc))
        if self.on_session is not None:
            self.on_session(info)
        return info

    # ------------------------------------------------------------------ evaluation, results
    def evaluate(self, on_eval: Callable[[int, DeterministicPolicy], Any] | None) -> None:
        value = on_eval(self.step, self.sac.policy()) if on_eval is not None else None
        self.history["eval_steps"].append(self.step)
        self.history["eval_success"].append(math.nan if value is None else float(value))
        self.history["feedback"].append(self.total_feedback)

    def n_parameters(self) -> dict[str, int]:
        """Everything PEBBLE trains or keeps: actor, critic, target critic, temperature and
        the reward ensemble."""
        parts = self.sac.n_parameters()
        if self.cfg.reward == "learned":
            parts["reward_ensemble"] = self.reward_model.n_parameters()
        return parts

    def results(self) -> dict[str, Any]:
        h = self.history
        parts = self.n_parameters()
        return {
            "eval_steps": np.asarray(h["eval_steps"], dtype=np.int64),
            "eval_success": np.asarray(h["eval_success"], dtype=np.float64),
            "feedback": np.asarray(h["feedback"], dtype=np.int64),
            "session_steps": np.asarray(h["session_steps"], dtype=np.int64),
            "session_asked": np.asarray(h["session_asked"], dtype=np.int64),
            "session_kept": np.asarray(h["session_kept"], dtype=np.int64),
            "label_accuracy": np.asarray(h["label_accuracy"], dtype=np.float64),
            "train_accuracy": np.asarray(h["train_accuracy"], dtype=np.float64),
            "reward_epochs": np.asarray(h["reward_epochs"], dtype=np.int64),
            "total_feedback": self.total_feedback,
            "labeled_feedback": self.labeled_feedback,
            "n_parameters": int(sum(parts.values())),
            "n_parameters_parts": parts,
            "seconds": float(self.seconds),
            "env_steps": self.step,
        }

    # ------------------------------------------------------------------ checkpoints
    def _meta(self) -> dict[str, Any]:
        cfg = {k: v for k, v in self.cfg.identity().items() if k not in _RESUMABLE_FIELDS}
        cfg["log_std_bounds"] = [float(b) for b in self.cfg.log_std_bounds]
        return {"task": self.task, "seed": self.seed, "config": cfg,
                "teacher": dataclasses.asdict(self.teacher)}

    def state_dict(self) -> dict[str, Any]:
        windows = None
        if self.windows:
            windows = {"sa": torch.stack([w[0] for w in self.windows]).cpu(),
                       "terms": torch.from_numpy(np.stack([w[1] for w in self.windows]))}
        state = {
            "version": CHECKPOINT_VERSION, "meta": self._meta(),
            # total_steps is for `distalign status` (a resume may change it; not in meta)
            "step": self.step, "total_steps": int(self.cfg.total_steps),
            "total_feedback": self.total_feedback,
            "labeled_feedback": self.labeled_feedback, "seconds": float(self.seconds),
            "sac": self.sac.state_dict(),
            "reward_model": self.reward_model.state_dict(),
            "reward_opt": self.reward_model.opt.state_dict(),
            "ent_stats": self.ent_stats.state_dict(),
            "replay": self.replay.state_dict(), "labels": self.labels.state_dict(),
            "windows": windows, "recent_scores": list(self.recent_scores),
            "history": {k: list(v) for k, v in self.history.items()},
            "rng": self.rng.bit_generator.state,
            "env_rng": self.env.unwrapped.np_random.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
        }
        if self.device.type == "cuda":
            state["cuda_rng"] = torch.cuda.get_rng_state(self.device)
        return state

    def check_state(self, state: dict[str, Any]) -> None:
        """Refuse, in one line saying what differs, a checkpoint of another run or one whose
        counters are out of range."""
        require(state.get("version") == CHECKPOINT_VERSION,
                f"checkpoint version {state.get('version')!r} is not {CHECKPOINT_VERSION}")
        saved, current = state["meta"], self._meta()
        for key in ("task", "seed", "teacher"):
            require(saved[key] == current[key],
                    f"checkpoint was written for {key} {saved[key]!r}, not {current[key]!r}")
        differ = sorted(k for k in set(saved["config"]) | set(current["config"])
                        if saved["config"].get(k) != current["config"].get(k))
        require(not differ, "checkpoint was written with a different PEBBLE config ("
                + ", ".join(f"{k}: {saved['config'].get(k)!r} vs {current['config'].get(k)!r}"
                            for k in differ) + ")")
        require(int(state["step"]) <= self.cfg.total_steps,
                f"checkpoint is at env step {state['step']}, beyond total_steps "
                f"{self.cfg.total_steps}")
        for name in ("step", "total_feedback", "labeled_feedback"):
            require(int(state[name]) >= 0, f"checkpoint counter {name} is {state[name]}, "
                    "below 0")

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.check_state(state)
        self.step = int(state["step"])
        self.total_feedback = int(state["total_feedback"])
        self.labeled_feedback = int(state["labeled_feedback"])
        self.seconds = float(state["seconds"])
        self.sac.load_state_dict(state["sac"])
        self.reward_model.load_state_dict(state["reward_model"])
        self.reward_model.opt.load_state_dict(state["reward_opt"])
        self.ent_stats.load_state_dict(state["ent_stats"])
        self.replay.load_state_dict(state["replay"])
        self.labels.load_state_dict(state["labels"])
        self.windows.clear()
        if state["windows"] is not None:
            for sa, terms in zip(state["windows"]["sa"], state["windows"]["terms"],
                                 strict=True):
                self.windows.append((sa.to(self.device), terms.numpy().copy()))
        self.recent_scores.clear()
        self.recent_scores.extend(float(x) for x in state["recent_scores"])
        self.history = {k: list(v) for k, v in state["history"].items()}
        self.rng.bit_generator.state = state["rng"]
        self.env.unwrapped.np_random.bit_generator.state = state["env_rng"]
        torch.set_rng_state(state["torch_rng"])
        if "cuda_rng" in state and self.device.type == "cuda":
            torch.cuda.set_rng_state(state["cuda_rng"], self.device)


def train_pebble(task: str, cfg: PebbleConfig, teacher_cfg: TeacherConfig, seed: int,
                 on_eval: Callable[[int, DeterministicPolicy], Any] | None = None,
                 checkpoint: str | os.PathLike | None = None,
                 on_session: Callable[[dict[str, Any]], None] | None = None
                 ) -> dict[str, Any]:
    """Run PEBBLE on a MetaWorld ``task`` for ``cfg.total_steps`` env steps.

    Seeding: torch and the run's NumPy generator from ``seed``, the training env from
    ``make_env(task, seed)`` (and the advantage oracle's scratch env from ``seed +
    1_000_003``); evaluate on other seeds (e.g. ``10_000 + seed``).

    ``on_eval(env_step, policy)`` is called every ``cfg.eval_every`` env steps (after that
    step's updates) with a :class:`DeterministicPolicy` (``policy.act(obs)`` = tanh(mean));
    its return value (e.g. a success rate) is recorded as ``eval_success`` (NaN for None).
    ``on_session(info)`` receives each feedback session's summary.

    ``checkpoint``: a file path. The whole state is saved atomically every
    ``cfg.checkpoint_every`` env steps and at the end; if the file exists the run resumes
    from it (with ``total_steps``/``checkpoint_every``/``device`` free to differ, every other
    setting checked) and continues exactly as an uninterrupted run would.

    Returns:
        ``eval_steps``, ``eval_success``, ``feedback`` (queries asked by each evaluation),
        ``session_steps``/``session_asked``/``session_kept``, ``label_accuracy`` (the
        ensemble's accuracy on each session's new hard labels *before* training on them),
        ``train_accuracy`` and ``reward_epochs`` per session (arrays), ``total_feedback``,
        ``labeled_feedback``, ``n_parameters`` (actor + critic + target critic + temperature +
        reward ensemble) with ``n_parameters_parts``, ``seconds`` (wall time, summed over
        resumed calls) and ``env_steps``.
    """
    check_seed(seed)
    started = time.perf_counter()
    run = Pebble(task, cfg, teacher_cfg, seed)
    run.on_session = on_session
    path = None if checkpoint is None else Path(checkpoint)
    ckpt_hash = config_hash(run._meta())
    if path is not None and path.exists():
        state = load_checked(path, CHECKPOINT_KIND, ckpt_hash, map_location="cpu",
                             explain=run.check_state)
        try:
            run.load_state_dict(state)
        except CorruptFile:
            raise
        except (KeyError, RuntimeError, ValueError, TypeError, IndexError,
                AttributeError) as e:  # ValueError covers the UserErrors of the checks
            raise unfit(path, CHECKPOINT_KIND, e) from None
    previous = run.seconds
    since = [run.step, run.seconds]  # where the next checkpoint's stretch began (status)

    def elapsed() -> float:
        return previous + time.perf_counter() - started

    # a stop request (SIGINT / SIGTERM, distalign.stopping) is answered at the next episode
    # boundary with a checkpoint there
    with stopping.deferred() if path is not None else contextlib.nullcontext():
        while run.step < cfg.total_steps:
            run.advance()
            if run.step % cfg.eval_every == 0:
                run.evaluate(on_eval)
            stop = path is not None and stopping.pending() is not None
            if path is not None and (run.step % cfg.checkpoint_every == 0
                                     or run.step == cfg.total_steps or stop):
                run.seconds = elapsed()
                save_checked(path, {**run.state_dict(), "since": since}, CHECKPOINT_KIND,
                             ckpt_hash)
                since = [run.step, run.seconds]
            if stop:
                stopping.stop_now(f"{path} at step {run.step:,} of {cfg.total_steps:,}")
    run.seconds = elapsed()
    return run.results()
