"""Positive controls: ``reproduce controls``, our QR-DQN against a published result.

Before a baseline's number is compared with anything, it has to reach a published result
under the published protocol. The reference is rl-baselines3-zoo (DLR-RM/rl-baselines3-zoo):
``benchmark.md``, rows ``qrdqn | CartPole-v1 | 500.000 | 0.000 | 50k | 150000 | 300`` and
``qrdqn | LunarLander-v2 | 70.236 | 225.491 | 100k | 149957 | 522`` (one trained agent each,
evaluated with the deterministic policy for ~150k steps; mean and std over the evaluation
episodes), trained with ``hyperparams/qrdqn.yml`` (sb3-contrib's QR-DQN).

The zoo's settings map onto :class:`~distalign.distributional.config.AgentConfig` as follows
(Stable-Baselines3's ``OffPolicyAlgorithm.learn`` / ``collect_rollouts`` and sb3-contrib's
``QRDQN._on_step`` / ``train``):

- ``train_freq`` n, ``gradient_steps`` g: after every n env steps, once ``num_timesteps >
  learning_starts``, g gradient steps (``-1``: g = n) -> ``update_interval`` n,
  ``gradient_steps`` g. The first block comes at the first multiple of n above
  ``learning_starts``, as ours (``t > start_steps and t % update_interval == 0``).
- ``learning_starts``: uniform random actions before it -> ``start_steps``.
- ``target_update_interval`` k: a hard copy (tau = 1) when ``num_timesteps % k == 0``, checked
  after every env step. The network only changes in the blocks, so with k < n every block
  bootstraps from the network after the previous block; our copy at ``t % k == 0`` after the
  step's updates gives the same targets.
- ``exploration_fraction`` f, ``exploration_final_eps``: epsilon linear from 1.0 over the
  first f * n_timesteps steps, counted from step 0 -> ``eps_decay_steps`` = f * steps.
- ``learning_rate: lin_x``: x * progress_remaining, set before each block ->
  ``lr_decay_steps`` = steps.
- Adam with eps = 0.01 / batch_size (sb3-contrib's QRDQN default), PyTorch's default
  initialisation, ReLU MLP ``net_arch``; quantile Huber loss with kappa = 1, summed over the
  predicted quantiles and averaged over targets and batch (ours: Sec. 3.1.2's convention, the
  same).
- evaluation: the deterministic policy -> ``eps_eval`` = 0.

LunarLander-v3 is gymnasium 1.x's name for the zoo's LunarLander-v2 (the same task; the v2 id
was removed with a Box2D fix; ``distalign.envs.make``). Evaluation episodes are counted rather
than the zoo's ~150k steps (``final_episodes`` per seed; the zoo's came to 522 and 300).

A control *passes* only at the reference's budget and when the mean over seeds lies within
the reference's spread (mean +- std over its evaluation episodes); results.json and table.md
say so per environment.

MinAtar (``--preset minatar``, and ``minatar-paper`` for the full 5M frames): QR-DQN under
Young & Tian's (2019) DQN protocol (``examples/dqn.py`` of kenjyoung/MinAtar: batch 32,
replay 1e5, one update per frame after 5,000 random frames, target copy every 1,000, epsilon
1 -> 0.1 over 1e5 frames, sticky actions 0.1 and difficulty ramping, the 6-action set) with the
quantile head and Adam of the ``minatar`` agent preset, against the DQN learning curves of
their Fig. (``img/learning_curves.gif`` in the MinAtar repository; 30 runs, "moving average of
returns over 100 episodes" of *training* episodes, epsilon = 0.1). The paper prints no table, so
the reference values are read off that figure at the budget, with the reading's precision; the
statistic here is the same: the mean return of the last 100 training episodes that ended by
the budget. A MinAtar control passes when that mean, over seeds, is at least the reading minus
its precision (QR-DQN is expected to do at least as well as DQN).

Pong (``--preset pong``): QR-DQN under the fast DQN-Pong recipe of Lapan (2018), *Deep
Reinforcement Learning Hands-On*, ch. 6 (``Chapter06/02_dqn_pong.py`` of
PacktPublishing/Deep-Reinforcement-Learning-Hands-On: batch 32, replay 10k, learning from
10k transitions on, one update per agent step, target copy every 1k steps, Adam lr 1e-4,
gamma 0.99, epsilon 1 -> 0.02 over the first 1e5 steps from step 0), on ``atari:Pong:noops``
(Nature CNN, quantile head). The recipe trains until the mean of the last 100 training
episodes exceeds 19.5 and prints no budget, so the control asks what the issue of this study
asks: that mean rising from -21 to above 0 within the preset's 500k agent steps. Unlike that
script, the no-ops protocol starts episodes with 1-30 no-ops and does not press FIRE at reset
(Pong serves without it). The table and the figure set the run beside Lapan's own published
log of the same recipe with a 100k replay (:data:`PONG_LOG`), whose mean first exceeds 0 at
468k agent steps: the 500k criterion sits at the edge of that curve.

The study writes results.json after every finished seed, so a run that stops early still
reports the seeds it finished; rerunning the command resumes it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from distalign.experiments.common import (
    Job,
    check_preset,
    load_job_part,
    plan_jobs,
    run_jobs,
    set_aside,
)
from distalign.experiments.figures import kilo_ticks, pyplot
from distalign.io import save_figure, write_config, write_csv, write_json, write_text

BENCHMARK = ("DLR-RM/rl-baselines3-zoo, benchmark.md (python -m rl_zoo3.benchmark; one trained "
             "agent, deterministic policy)")
HYPERPARAMS = "DLR-RM/rl-baselines3-zoo, hyperparams/qrdqn.yml"

# The zoo's QR-DQN rows: its hyperparameters (qrdqn.yml) and its benchmark.md numbers.
ZOO: dict[str, dict] = {
    "CartPole-v1": {
        "zoo_env": "CartPole-v1",
        "n_timesteps": 50_000,
        "hyperparams": dict(learning_rate=2.3e-3, lr_schedule="constant", batch_size=64,
                            buffer_size=100_000, learning_starts=1_000, gamma=0.99,
                            target_update_interval=10, train_freq=256, gradient_steps=128,
                            exploration_fraction=0.16, exploration_final_eps=0.04,
                            net_arch=[256, 256], n_quantiles=10),
        "reference": {"mean_reward": 500.0, "std_reward": 0.0, "n_timesteps": 50_000,
                      "eval_timesteps": 150_000, "eval_episodes": 300},
    },
    "LunarLander-v3": {
        "zoo_env": "LunarLander-v2",
        "n_timesteps": 100_000,
        "hyperparams": dict(learning_rate=1.5e-3, lr_schedule="linear", batch_size=128,
                            buffer_size=100_000, learning_starts=10_000, gamma=0.995,
                            target_update_interval=1, train_freq=256, gradient_steps=-1,
                            exploration_fraction=0.24, exploration_final_eps=0.18,
                            net_arch=[256, 256], n_quantiles=170),
        "reference": {"mean_reward": 70.236, "std_reward": 225.491, "n_timesteps": 100_000,
                      "eval_timesteps": 149_957, "eval_episodes": 522},
    },
}

MINATAR_SOURCE = ("Young & Tian (2019), MinAtar, arXiv:1903.03176: DQN learning curves "
                  "(kenjyoung/MinAtar, img/learning_curves.gif; 30 runs, moving average of "
                  "training returns over 100 episodes, epsilon 0.1), read off the figure")

# DQN's moving average at 1M and 5M frames as read off the figure, +- the reading's precision
MINATAR: dict[str, dict] = {
    "minatar:breakout": {"curve": {1_000_000: 9.0, 5_000_000: 10.0}, "precision": 1.0},
    "minatar:space_invaders": {"curve": {1_000_000: 32.0, 5_000_000: 43.0}, "precision": 3.0},
}

PONG_SOURCE = ("Lapan (2018), Deep Reinforcement Learning Hands-On, ch. 6: "
               "Chapter06/02_dqn_pong.py in PacktPublishing/Deep-Reinforcement-Learning-Hands-On "
               "(DQN on PongNoFrameskip-v4, one update per agent step; trains until the mean of "
               "the last 100 episodes exceeds 19.5; no budget printed)")
# Atari controls held to a threshold of the last-100 training mean within the budget
ATARI_CONTROLS: dict[str, dict] = {"atari:Pong:noops": {"threshold": 0.0}}

PONG_LOG_SOURCE = ("Lapan's own training log of the same recipe with a 100k replay: "
                   "Chapter07/res/log-01_dqn_basic.py.txt (PacktPublishing/Deep-Reinforcement-"
                   "Learning-Hands-On, commit 8284151, basic DQN, stop at 18; agent steps, mean "
                   "of the last 100 training episodes)")
#: That log's lines nearest each 50k agent steps (step: mean of the last 100 episodes), and the
#: first step at which the mean exceeds 0: the published curve the Pong control is read against
PONG_LOG = {49_937: -20.245, 100_182: -19.184, 149_122: -18.09, 201_250: -16.75,
            248_445: -14.69, 300_067: -11.73, 351_361: -8.92, 399_839: -5.26,
            448_580: -1.71, 499_462: 3.06}
PONG_LOG_ABOVE_ZERO = 467_912

ENVS = tuple(ZOO)
MINATAR_ENVS = tuple(MINATAR)
LAST_EPISODES = 100  # Young & Tian's moving-average window

#: The returns an episode can give, where bounded (CartPole: 0 to its 500-step limit); the
#: figure's reference span is cut to it.
RETURN_RANGE: dict[str, tuple[float, float]] = {"CartPole-v1": (0.0, 500.0)}

# smoke: seconds, tiny learners (a pipeline check); quick: CartPole at the zoo budget, 3
# seeds, and one LunarLander seed; paper: the zoo budget, 3 seeds of each.
PRESETS = {
    "smoke": {"envs": list(ENVS), "seeds": 1, "steps": {e: 400 for e in ENVS},
              "eval_every": 200, "eval_episodes": 1, "final_episodes": 2,
              "agent": {"hidden": [16], "n_quantiles": 8, "start_steps": 100,
                        "update_interval": 50, "gradient_steps": 4, "memory_size": 1_000}},
    "quick": {"envs": list(ENVS), "seeds": {"CartPole-v1": 3, "LunarLander-v3": 1},
              "steps": {}, "eval_every": {"CartPole-v1": 5_000, "LunarLander-v3": 10_000},
              "eval_episodes": 5, "final_episodes": 20, "agent": {}},
    "paper": {"envs": list(ENVS), "seeds": 3, "steps": {},
              "eval_every": {"CartPole-v1": 5_000, "LunarLander-v3": 10_000},
              "eval_episodes": 5, "final_episodes": 100, "agent": {}},
    # MinAtar: 1M frames (the first reading of the curve), one seed per game: ~1 h a game
    # on one CPU core; minatar-paper: the figure's 5M frames, 3 seeds
    "minatar": {"envs": list(MINATAR_ENVS), "seeds": 1, "steps": 1_000_000,
                "eval_every": 100_000, "eval_episodes": 10, "final_episodes": 20, "agent": {}},
    "minatar-paper": {"envs": list(MINATAR_ENVS), "seeds": 3, "steps": 5_000_000,
                      "eval_every": 250_000, "eval_episodes": 10, "final_episodes": 100,
                      "agent": {}},
    "minatar-smoke": {"envs": ["minatar:breakout"], "seeds": 1, "steps": 300,
                      "eval_every": 150, "eval_episodes": 1, "final_episodes": 2,
                      "agent": {"n_quantiles": 8, "start_steps": 100, "memory_size": 1_000,
                                "batch_size": 8}},
}

PRESETS.update({
    # Pong: 500k agent steps (2M frames) of the one-update-per-step recipe, one seed; about
    # 10 core-hours per 1M steps on a 2-core CPU (one Nature-CNN update < 38 ms): for a GPU or
    # a run kept over several sittings. pong-smoke: the suite's pipeline check
    "pong": {"envs": list(ATARI_CONTROLS), "seeds": 1, "steps": 500_000,
             "eval_every": 50_000, "eval_episodes": 2, "final_episodes": 5, "agent": {}},
    "pong-smoke": {"envs": list(ATARI_CONTROLS), "seeds": 1, "steps": 1_200,
                   "eval_every": 600, "eval_episodes": 1, "final_episodes": 1,
                   "agent": {"n_quantiles": 8, "start_steps": 100, "memory_size": 1_000,
                             "batch_size": 4, "update_interval": 4}},
})

CHECKPOINT_EVERY = 25_000


def zoo_config(env_id: str, steps: int | None = None, **overrides) -> dict:
    """AgentConfig fields of the zoo's QR-DQN for ``env_id`` trained ``steps`` agent steps
    (default: the zoo's n_timesteps); schedules given as fractions of training scale with it.

    Every field the learner reads is set here, so the control does not move when
    AgentConfig's defaults (Table A.1's N-Chain column) do."""
    z = ZOO[env_id]
    h = z["hyperparams"]
    steps = int(steps or z["n_timesteps"])
    g = h["train_freq"] if h["gradient_steps"] < 0 else h["gradient_steps"]
    values = dict(algo="qrdqn", n_quantiles=h["n_quantiles"], hidden=tuple(h["net_arch"]),
                  init="torch", torso="mlp", batch_size=h["batch_size"],
                  lr=h["learning_rate"], adam_eps=0.01 / h["batch_size"], gamma=h["gamma"],
                  kappa=1.0, memory_size=h["buffer_size"], start_steps=h["learning_starts"],
                  update_interval=h["train_freq"], gradient_steps=g,
                  target_update_interval=h["target_update_interval"], eps_start=1.0,
                  eps_end=h["exploration_final_eps"],
                  eps_decay_steps=max(1, round(h["exploration_fraction"] * steps)),
                  eps_eval=0.0,
                  lr_decay_steps=steps if h["lr_schedule"] == "linear" else 0)
    values.update(overrides)
    if "hidden" in values:
        values["hidden"] = tuple(values["hidden"])
    return values


def minatar_config(**overrides) -> dict:
    """AgentConfig fields of the MinAtar control: the ``minatar`` agent preset (Young & Tian's
    protocol with a quantile head and Adam) with their final epsilon of 0.1, since the
    reference statistic is over training episodes; every field the learner reads is set."""
    from distalign.distributional.config import PRESETS as AGENT_PRESETS

    values = dict(algo="qrdqn", init="torch", kappa=1.0, eps_start=1.0, eps_end=0.1,
                  eps_eval=0.0, gradient_steps=1, lr_decay_steps=0,
                  adam_eps=0.01 / 32, **AGENT_PRESETS["minatar"])
    values.pop("delta0", None)  # PQR's; the control is QR-DQN
    values["hidden"] = (128,)  # unused: the MinAtar torso ends in its own fc 128
    values.update(overrides)
    values["hidden"] = tuple(values["hidden"])
    return values


def pong_config(**overrides) -> dict:
    """AgentConfig fields of the Pong control: the constants of Lapan's DQN-Pong script
    (module docstring) with QR-DQN's quantile head (N = 200, kappa = 1, Adam eps 0.01 / 32);
    every field the learner reads is set."""
    values = dict(algo="qrdqn", init="torch", kappa=1.0, n_quantiles=200, torso="nature",
                  batch_size=32, memory_size=10_000, start_steps=10_000, lr=1e-4,
                  adam_eps=0.01 / 32, gamma=0.99, update_interval=1, gradient_steps=1,
                  target_update_interval=1_000, eps_start=1.0, eps_end=0.02,
                  eps_decay_steps=100_000, eps_anneal="from-start", eps_eval=0.0,
                  lr_decay_steps=0, hidden=(512,))  # hidden unused: the torso ends in fc 512
    values.update(overrides)
    values["hidden"] = tuple(values["hidden"])
    return values


def reference(env_id: str, steps: int) -> dict:
    """The published result an environment's control is held against (module docstring)."""
    if env_id in ZOO:
        return {**ZOO[env_id]["reference"], "env": ZOO[env_id]["zoo_env"], "algo": "qrdqn",
                "source": BENCHMARK, "kind": "zoo"}
    if env_id in ATARI_CONTROLS:
        return {"kind": "threshold", "algo": "dqn", "source": PONG_SOURCE, "n_timesteps": steps,
                "value": ATARI_CONTROLS[env_id]["threshold"],
                "statistic": f"mean return of the last {LAST_EPISODES} training episodes",
                "published_curve": {"source": PONG_LOG_SOURCE,
                                    "steps": list(PONG_LOG), "values": list(PONG_LOG.values()),
                                    "first_above_zero": PONG_LOG_ABOVE_ZERO}}
    m = MINATAR[env_id]
    at = min(m["curve"], key=lambda b: abs(b - steps))
    return {"kind": "curve", "algo": "dqn", "source": MINATAR_SOURCE, "n_timesteps": at,
            "value": m["curve"][at], "precision": m["precision"],
            "statistic": f"mean return of the last {LAST_EPISODES} training episodes"}


def last_training_mean(ends: np.ndarray, returns: np.ndarray, budget: int,
                       n: int = LAST_EPISODES) -> float:
    """Young & Tian's statistic: the mean return of the last ``n`` training episodes that
    ended by step ``budget`` (NaN when none did)."""
    r = np.asarray(returns, np.float64)[np.asarray(ends) <= budget]
    return float(r[-n:].mean()) if r.size else float("nan")


def control_run(env_id: str, agent: dict, seed: int, steps: int, eval_every: int,
                eval_episodes: int, final_episodes: int, checkpoint: str,
                checkpoint_every: int) -> dict[str, np.ndarray]:
    """One seed of one control: train (resumable from ``checkpoint``), then the zoo's final
    evaluation, ``final_episodes`` deterministic episodes, each return kept."""
    from distalign.distributional.config import AgentConfig
    from distalign.distributional.trainer import eval_seed, evaluate_episodes, train
    from distalign.integrity import CorruptFile

    cfg = AgentConfig(**{**agent, "hidden": tuple(agent["hidden"])})

    def run():
        return train([cfg], env_id, [seed], steps, eval_interval=eval_every,
                     eval_episodes=eval_episodes, progress=False, checkpoint=Path(checkpoint),
                     checkpoint_interval=checkpoint_every)

    try:
        learner, log = run()
    except CorruptFile as e:  # a cache of progress, not the user's file: recompute
        set_aside(Path(checkpoint), e, f"{env_id} seed {seed}")
        learner, log = run()
    # greedy (eps_eval = 0): the evaluation draws no random numbers, only the environment's
    final = evaluate_episodes(learner, env_id, [eval_seed(seed)], None, final_episodes)[0]
    Path(checkpoint).unlink(missing_ok=True)
    ends = np.array(log.episodes[0], dtype=np.float64).reshape(-1, 2)
    return {"eval_steps": np.array([s for s, _ in log.evals], dtype=np.int64),
            "eval_returns": np.array([v[0] for _, v in log.evals], dtype=np.float64),
            "final_returns": final, "train_episode_ends": ends[:, 0],
            "train_returns": ends[:, 1], "seconds": np.array(log.seconds)}


def _per_env(p: dict, key: str, env_id: str):
    v = p[key]
    return v.get(env_id) if isinstance(v, dict) else v


def _jobs(p: dict, out: Path) -> list[tuple[str, int, Job]]:
    jobs = []
    for env_id in p["envs"]:
        if env_id in ZOO:
            steps = int(_per_env(p, "steps", env_id) or ZOO[env_id]["n_timesteps"])
            agent = zoo_config(env_id, steps, **p["agent"])
        else:
            steps = int(_per_env(p, "steps", env_id))
            agent = (pong_config if env_id in ATARI_CONTROLS else minatar_config)(**p["agent"])
        agent["hidden"] = list(agent["hidden"])
        for seed in range(int(_per_env(p, "seeds", env_id))):
            key = f"{env_id}__seed{seed}"
            jobs.append((env_id, seed, Job(key, control_run, dict(
                env_id=env_id, agent=agent, seed=seed, steps=steps,
                eval_every=int(_per_env(p, "eval_every", env_id)),
                eval_episodes=int(p["eval_episodes"]),
                final_episodes=int(p["final_episodes"]),
                checkpoint=str(out / "checkpoints" / f"{key}.pt"),
                checkpoint_every=min(CHECKPOINT_EVERY, steps)), files=("checkpoint",))))
    return jobs


def run_controls(preset: str, out: Path, quiet: bool = False, workers: int | None = None,
                 overrides: dict | None = None) -> dict:
    """Train and evaluate every (environment, seed) of the preset, one job each, in order;
    results.json, table.md, metrics.csv and the curves are rewritten after each wave.

    ``workers`` jobs run at a time, one process each (default 1: one after another, so that
    each finished seed is reported before the next starts; the MinAtar control's two games
    take about 2 CPU-hours each, so ``--workers 2`` halves its wall time on two cores)."""
    p = check_preset(preset, PRESETS)
    p.update({k: v for k, v in (overrides or {}).items() if v is not None})
    out = Path(out)
    jobs = _jobs(p, out)
    write_config(out, {"study": "controls", "preset": preset, **p,
                       "reference": BENCHMARK, "hyperparams": HYPERPARAMS})
    results: dict = {}
    k = max(1, int(workers or 1))
    waves = [[j for _, _, j in jobs[i:i + k]] for i in range(0, len(jobs), k)]
    plan_jobs(out, [j for _, _, j in jobs])  # the waves run one run_jobs each
    for i in range(len(waves) + 1):
        if i:
            wave = waves[i - 1]
            run_jobs(wave, out, len(wave), not quiet,
                     f"controls {', '.join(j.key for j in wave)}")
        done = {}
        for env_id, seed, job in jobs:
            data = load_job_part(out, job)
            if data is not None:
                done[(env_id, seed)] = (job, data)
        results = _summarise(preset, p, jobs, done)
        _write(results, out)
        if len(done) == len(jobs):
            break
    return results


def passes(measured_mean: float, steps: int, reference: dict) -> bool:
    """The control's criterion: the reference's budget, and the mean over seeds within the
    reference's mean +- std (its spread over evaluation episodes); for a curve read off a
    figure, at least the reading minus its precision; for a threshold, above it."""
    if steps != reference["n_timesteps"] or not np.isfinite(measured_mean):
        return False
    if reference.get("kind") == "curve":
        return measured_mean >= reference["value"] - reference["precision"]
    if reference.get("kind") == "threshold":
        return measured_mean > reference["value"]
    return abs(measured_mean - reference["mean_reward"]) <= reference["std_reward"]


def _summarise(preset: str, p: dict, jobs: list, done: dict) -> dict:
    results: dict = {"study": "controls", "preset": preset, "reference": BENCHMARK,
                     "hyperparams": HYPERPARAMS,
                     "statistics": "per seed: mean +- std over its final deterministic "
                                   "evaluation episodes (the zoo's statistic) or, on MinAtar "
                                   "and Pong, the mean return of its last 100 training episodes "
                                   "(Young & Tian's, Lapan's); over seeds: mean +- std of the "
                                   "per-seed values",
                     "eval_epsilon": 0.0, "complete": len(done) == len(jobs),
                     "pending": [j.key for e, s, j in jobs if (e, s) not in done], "envs": {}}
    for env_id in p["envs"]:
        env_jobs = [(s, j) for e, s, j in jobs if e == env_id]
        steps = int(env_jobs[0][1].kwargs["steps"])
        ref = reference(env_id, steps)
        seeds = {}
        for s, _ in env_jobs:
            if (env_id, s) not in done:
                continue
            d = done[(env_id, s)][1]
            fin = d["final_returns"]
            seeds[str(s)] = {"final_mean": float(fin.mean()), "final_std": float(fin.std()),
                             "final_episodes": int(fin.size),
                             "train_last_mean": last_training_mean(
                                 d["train_episode_ends"], d["train_returns"], steps),
                             "train_last_curve": [last_training_mean(
                                 d["train_episode_ends"], d["train_returns"], int(t))
                                 for t in d["eval_steps"]],
                             "eval_steps": d["eval_steps"].tolist(),
                             "eval_returns": d["eval_returns"].tolist(),
                             "train_episodes": int(d["train_returns"].size),
                             "seconds": float(d["seconds"])}
        cell = {"env": env_id, "steps": steps, "seeds_planned": len(env_jobs),
                "seeds_done": len(seeds), "reference": ref,
                "statistic": ("final_mean" if ref["kind"] == "zoo" else "train_last_mean"),
                "agent": env_jobs[0][1].kwargs["agent"], "per_seed": seeds}
        if seeds:
            means = np.array([v[cell["statistic"]] for v in seeds.values()])
            cell.update(mean=float(means.mean()), std_over_seeds=float(means.std()),
                        passes=passes(float(means.mean()), steps, ref)
                        and len(seeds) == len(env_jobs))
        results["envs"][env_id] = cell
    results["table_md"] = _table(results)
    return results


def _reference_cell(ref: dict) -> str:
    if ref["kind"] == "zoo":
        return (f"{ref['mean_reward']:.3f} ± {ref['std_reward']:.3f} (zoo qrdqn, one agent; "
                f"{ref['env']}, {ref['n_timesteps']:,} steps, {ref['eval_episodes']} episodes)")
    if ref["kind"] == "threshold":
        text = (f"above {ref['value']:g} by {ref['n_timesteps']:,} agent steps under Lapan's "
                f"DQN-Pong recipe ({ref['statistic']})")
        log = ref.get("published_curve")
        if log:
            step, value = min(zip(log["steps"], log["values"], strict=True),
                              key=lambda sv: abs(sv[0] - ref["n_timesteps"]))
            near = abs(step - ref["n_timesteps"]) <= 0.1 * ref["n_timesteps"]
            text += ("; Lapan's DQN log: " + (f"{value:+.1f} at {step:,}, " if near else "")
                     + f"first above 0 at {log['first_above_zero']:,}")
        return text
    return (f"DQN ≈ {ref['value']:g} ± {ref['precision']:g} read off Young & Tian's curve at "
            f"{ref['n_timesteps']:,} frames ({ref['statistic']})")


def _table(results: dict) -> str:
    lines = [f"# Positive controls: QR-DQN against published results (preset "
             f"{results['preset']})", "",
             "zoo rows: final deterministic evaluation, per seed mean ± std over its episodes; "
             "MinAtar and Pong rows: mean return of the last 100 training episodes (Young & "
             "Tian's and Lapan's statistic), the final deterministic evaluation in brackets; "
             "over seeds: mean ± std of the per-seed values", "",
             "| environment | steps | seeds | per seed | over seeds | reference | passes |",
             "|---|---|---|---|---|---|---|"]
    for env_id, c in results["envs"].items():
        ref = c["reference"]
        if ref["kind"] == "zoo":
            per = "; ".join(f"{v['final_mean']:.1f} ± {v['final_std']:.1f}"
                            for v in c["per_seed"].values())
        else:
            per = "; ".join(f"{v['train_last_mean']:.1f} ({v['final_mean']:.1f})"
                            for v in c["per_seed"].values())
        over = f"{c['mean']:.1f} ± {c['std_over_seeds']:.1f}" if c["per_seed"] else "-"
        verdict = ("-" if not c["per_seed"] else "yes" if c["passes"] else
                   "no" if c["seeds_done"] == c["seeds_planned"] else "pending")
        lines.append(f"| {env_id} | {c['steps']:,} | {c['seeds_done']}/{c['seeds_planned']} | "
                     f"{per or '-'} | {over} | {_reference_cell(ref)} | {verdict} |")
    sources = {c["reference"]["kind"] for c in results["envs"].values()}
    if "zoo" in sources:
        lines += ["", f"reference: {BENCHMARK}; hyperparameters: {HYPERPARAMS}"]
    if "curve" in sources:
        lines += ["", f"reference: {MINATAR_SOURCE}"]
    if "threshold" in sources:
        lines += ["", f"recipe: {PONG_SOURCE}", "", f"published curve: {PONG_LOG_SOURCE}"]
    if results["pending"]:
        lines.append(f"not finished yet: {', '.join(results['pending'])} (rerun the command "
                     "to resume)")
    return "\n".join(lines) + "\n"


def _write(results: dict, out: Path) -> None:
    rows = [{"env": env_id, "seed": int(s), "step": st, "eval_return": v}
            for env_id, c in results["envs"].items() for s, d in c["per_seed"].items()
            for st, v in zip(d["eval_steps"], d["eval_returns"], strict=True)]
    write_csv(out / "metrics.csv", rows, ["env", "seed", "step", "eval_return"])
    write_text(out / "table.md", results["table_md"])
    _curves(results, out)
    write_json(out / "results.json", results)


def _curves(results: dict, out: Path) -> None:
    """controls_curves.png: every seed's evaluation curve beside the zoo's reference.

    Seeds are drawn one by one, not as a band: a control has 1-3 seeds and the question is
    whether each reaches the reference. The grey span is the zoo's own mean +- std over its
    evaluation episodes (its statistic, one agent), cut to the returns this environment can
    give, and the legend says so; the title carries the preset and seeds done / planned."""
    plt = pyplot()
    envs = list(results["envs"])
    fig, axes = plt.subplots(1, len(envs), figsize=(4.5 * len(envs), 3.2), squeeze=False,
                             layout="constrained")
    for ax, env_id in zip(axes[0], envs, strict=True):
        c = results["envs"][env_id]
        ref = c["reference"]
        if ref["kind"] in ("curve", "threshold"):
            _curve_panel(ax, c, ref, env_id)
            continue
        for s, d in c["per_seed"].items():
            ax.plot(d["eval_steps"], d["eval_returns"], alpha=0.8, label=f"seed {s}")
        lo, hi = RETURN_RANGE.get(env_id, (-np.inf, np.inf))
        ax.axhline(ref["mean_reward"], color="k", ls="--", lw=1,
                   label=f"zoo {ref['mean_reward']:.0f} ± {ref['std_reward']:.0f}")
        ax.axhspan(max(lo, ref["mean_reward"] - ref["std_reward"]),
                   min(hi, ref["mean_reward"] + ref["std_reward"]), color="k", alpha=0.07,
                   label="zoo mean ± std over its episodes")
        ax.set_title(f"QR-DQN, {env_id}: {c['seeds_done']}/{c['seeds_planned']} seeds",
                     fontsize=9)
        ax.set_xlabel("agent steps")
        kilo_ticks(ax, "x")
        ax.legend(fontsize=6)
    axes[0][0].set_ylabel("return")
    fig.suptitle(f"Positive controls against published results; preset {results['preset']}",
                 fontsize=10)
    save_figure(fig, out / "controls_curves.png")


def _curve_panel(ax, c: dict, ref: dict, env_id: str) -> None:
    """A MinAtar or Pong panel: per seed the reference's statistic (mean of the last 100
    training episodes, solid) and the deterministic evaluation (dashed), with DQN's reading at
    the budget as a point with its reading precision, or the threshold as a line."""
    for s, d in c["per_seed"].items():
        line, = ax.plot(d["eval_steps"], d["train_last_curve"], alpha=0.9,
                        label=f"seed {s}: last 100 training episodes")
        ax.plot(d["eval_steps"], d["eval_returns"], ls="--", alpha=0.6, color=line.get_color(),
                label=f"seed {s}: deterministic evaluation")
    if ref["kind"] == "threshold":
        ax.axhline(ref["value"], color="k", ls=":", lw=1, label=f"threshold {ref['value']:g}")
        log = ref.get("published_curve")
        shown = [(st, v) for st, v in zip(log["steps"], log["values"], strict=True)
                 if st <= 1.05 * c["steps"]] if log else []
        if shown:  # the log within this run's budget
            ax.plot(*zip(*shown, strict=True), "k.-", lw=1, ms=4,
                    label="Lapan's DQN log (replay 100k): last 100 training episodes")
    else:
        ax.errorbar([ref["n_timesteps"]], [ref["value"]], yerr=[ref["precision"]], fmt="ks",
                    ms=4, capsize=3, label="DQN (Young & Tian), read off the figure")
    ax.set_title(f"QR-DQN, {env_id}: {c['seeds_done']}/{c['seeds_planned']} seeds", fontsize=9)
    # MinAtar has no frame skip (Young & Tian's frames are agent steps); Atari skips 4
    ax.set_xlabel("agent steps (4 frames each)" if env_id.startswith("atari:")
                  else "frames (agent steps)")
    kilo_ticks(ax, "x")
    ax.legend(fontsize=6)
