"""Performance benchmarks of the QR-DQN family learner (N-Chain study and friends).

Sections (``--only`` picks some, repeatable; default all):

* ``loss``     one ``QuantileAgent.update()`` (sample, target, loss, backward, Adam step) with
               the pairwise ``naive`` loss vs the fast ``auto`` one, at Table A.1's N-Chain
               setting (tabular Discrete(5) path and a Box(5) path that evaluates the network
               per sample) and at the LunarLander setting; plus the loss + backward alone.
               Floor: fast >= 10x faster than naive at both settings.
* ``cartpole`` single-seed QR-DQN on CartPole-v1, distalign vs ``sb3_contrib.QRDQN`` with the
               same settings: agent steps/s (floor 2x, goal 5x) and greedy evaluation return.
* ``overhead`` PQR's per-step cost over QR-DQN's on N-Chain, R = 1 and R = 32 (floor < 5 %).
* ``streams``  the CPU cost of drawing run by run (per-run random streams, docs/seeds.md)
               instead of one batch-wide draw of the same shape: the learner's draws of one
               N-Chain step (replay indices, epsilon-greedy, PQR's Dirichlet chunk) and the
               N-Chain rewards, per step, at R = 1 and R = 32, beside a training step's cost.
* ``memory``   peak RSS of a LunarLander-setting training run in a fresh process (floor 1 GiB).
* ``study``    wall time of the ``quick`` Table 3.1 study (floor 900 s, goal 300 s); with
               ``--quick`` the ``smoke`` preset instead.
* ``profile``  where the study's time goes: ms per run and update of the default N-Chain
               learner (MLP [256, 256], N = 200) in batches of R = 4 (``quick``'s jobs), 10
               (``paper``'s) and 16 runs, and at R = 4 the share of the top operators
               (``torch.profiler``).

Every figure is printed on its own line with the machine (CPU count, torch version, torch
threads) and the peak RSS so far, and all figures go to a JSON file (``--out``). Timings on a
shared 2-core machine are noisy: medians and interleaved repetitions reduce, not remove, that.

    .venv/bin/python benchmarks/bench_nchain.py --quick            # smoke check, ~2 minutes
    .venv/bin/python benchmarks/bench_nchain.py --only loss --only overhead
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

SECTIONS = ("loss", "cartpole", "overhead", "streams", "memory", "study", "profile")
DEFAULT_OUT = Path("benchmarks/results/bench_nchain.json")
GIB = 1024**3


# --------------------------------------------------------------------------------- reporting
def peak_rss_bytes(who: int = resource.RUSAGE_SELF) -> int:
    """Peak resident set size (ru_maxrss is KiB on Linux, bytes on macOS)."""
    r = resource.getrusage(who).ru_maxrss
    return int(r if sys.platform == "darwin" else r * 1024)


def own_peak_rss_bytes() -> int:
    """Peak RSS of this process's own address space (VmHWM on Linux).

    ``ru_maxrss`` of a freshly exec'd child is *not* its own peak on Linux: fork copies the
    parent's resident pages into the child's accounting and execve keeps the old address
    space's high-water mark, so a child of a 700 MiB parent reports >= 700 MiB. VmHWM belongs
    to the current address space only. Elsewhere fall back to ru_maxrss.
    """
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return peak_rss_bytes()


def set_threads(n: int | None) -> None:
    """Torch intra-op threads and numba's parallel threads (the loss kernel uses prange);
    ``None`` or 0 leaves both at their defaults."""
    if not n:
        return
    torch.set_num_threads(n)
    try:
        import numba

        numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    except ImportError:  # pragma: no cover
        pass


def numba_threads() -> int | None:
    try:
        import numba

        return int(numba.get_num_threads())
    except ImportError:  # pragma: no cover
        return None


def cpu_busy_pct(seconds: float = 1.0) -> float | None:
    """Share of all CPUs busy over ``seconds`` (from /proc/stat), a noise indicator."""
    def snap():
        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        return sum(v), v[3] + v[4]  # total, idle + iowait

    try:
        t0, i0 = snap()
        time.sleep(seconds)
        t1, i1 = snap()
    except (OSError, ValueError, IndexError):
        return None
    return round(100.0 * (1 - (i1 - i0) / max(1, t1 - t0)), 1)


def machine() -> dict:
    info = {"cpu_count": os.cpu_count(), "torch": torch.__version__,
            "torch_threads": torch.get_num_threads(), "numba_threads": numba_threads(),
            "numpy": np.__version__, "python": platform.python_version(),
            "platform": platform.platform(),
            "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY"),
            "cpu_busy_pct_before": cpu_busy_pct()}
    try:
        info["loadavg_1m"] = round(os.getloadavg()[0], 2)
    except OSError:  # pragma: no cover
        pass
    from distalign.io import git_commit

    info["git_commit"] = git_commit()
    try:  # src edits not yet committed: the figures measure the working tree
        st = subprocess.run(["git", "status", "--porcelain", "--", "src"], capture_output=True,
                            text=True, timeout=10, cwd=Path(__file__).resolve().parent)
        info["src_uncommitted"] = [ln[3:] for ln in st.stdout.splitlines()]
    except (OSError, subprocess.SubprocessError):
        info["src_uncommitted"] = None
    return info


class Report:
    """Collects figures, prints each on its own table line, writes them all to JSON."""

    HEAD = (f"{'section':<9} {'figure':<48} {'value':>11} {'unit':<8} {'check':<34} "
            f"{'cpus':>4} {'torch':<12} {'thr':>3} {'peak RSS':>9}")

    def __init__(self) -> None:
        self.figures: list[dict] = []
        self.errors: dict[str, str] = {}
        self.notes: list[str] = []

    def header(self, title: str) -> None:
        print(f"\n== {title}", flush=True)
        print(self.HEAD)
        print("-" * len(self.HEAD), flush=True)

    def note(self, section: str, text: str) -> None:
        self.notes.append(f"[{section}] {text}")
        print(f"   note: {text}", flush=True)

    def add(self, section: str, name: str, value: float | None, unit: str, *,
            floor: str | None = None, ok: bool | None = None, goal: str | None = None,
            goal_ok: bool | None = None, **extra) -> dict:
        rss = peak_rss_bytes()
        check = ""
        if floor is not None:
            check = f"{floor} {'PASS' if ok else 'FAIL'}"
        if goal is not None:
            check += f"{'; ' if check else ''}goal {goal} {'met' if goal_ok else 'not met'}"
        fig = {"section": section, "figure": name, "value": value, "unit": unit,
               "floor": floor, "pass": ok, "goal": goal, "goal_met": goal_ok,
               "cpu_count": os.cpu_count(), "torch": torch.__version__,
               "torch_threads": torch.get_num_threads(), "numba_threads": numba_threads(),
               "peak_rss_mib": round(rss / 2**20, 1), **extra}
        self.figures.append(fig)
        shown = "n/a" if value is None else (f"{value:.4g}" if abs(value) < 1e4 else
                                             f"{value:,.0f}")
        print(f"{section:<9} {name:<48} {shown:>11} {unit:<8} {check:<34} "
              f"{os.cpu_count():>4} {torch.__version__:<12} {torch.get_num_threads():>3} "
              f"{rss / 2**20:>6.0f}MiB", flush=True)
        return fig

    def error(self, section: str, exc: BaseException) -> None:
        tb = traceback.format_exc()
        self.errors[section] = tb
        print(f"!! section {section} failed: {type(exc).__name__}: {exc}", flush=True)
        print(tb, file=sys.stderr, flush=True)


def interleaved(fns: dict[str, Callable[[], object]], n: int, warmup: int) -> dict[str, list]:
    """Time each callable ``n`` times, alternating them so they see the same machine load."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list] = {k: [] for k in fns}
    for _ in range(n):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t0)
    return times


def med_ms(ts: list[float]) -> float:
    return 1e3 * statistics.median(ts)


def iqr_ms(ts: list[float]) -> list[float]:
    q = np.percentile(ts, [25, 75]) * 1e3
    return [round(float(q[0]), 4), round(float(q[1]), 4)]


# --------------------------------------------------------------------------------- 1. loss
def _filled_agent(cfg, obs_space, n_actions: int, capacity: int, seed: int = 0):
    """A one-run QuantileAgent whose replay holds ``capacity`` random transitions."""
    from gymnasium import spaces

    from distalign.distributional.agent import QuantileAgent

    agent = QuantileAgent([cfg], obs_space, n_actions, [seed], capacity=capacity)
    rng = np.random.default_rng(seed)
    for _ in range(capacity):
        if isinstance(obs_space, spaces.Discrete):
            o, o2 = rng.integers(0, obs_space.n, (2, 1))
            odt = torch.int64
        else:
            o, o2 = rng.standard_normal((2, 1, *obs_space.shape)).astype(np.float32)
            odt = torch.float32
        agent.replay.add(torch.as_tensor(o, dtype=odt),
                         torch.as_tensor(rng.integers(0, n_actions, 1)),
                         torch.as_tensor(rng.standard_normal(1), dtype=torch.float32),
                         torch.as_tensor(o2, dtype=odt),
                         torch.as_tensor(rng.random(1) < 0.05, dtype=torch.float32))
    return agent


def bench_loss(rep: Report, quick: bool) -> None:
    from gymnasium import spaces

    from distalign.distributional.config import PRESETS, AgentConfig
    from distalign.distributional.losses import midpoint_taus, quantile_huber_loss
    from distalign.envs.nchain import N_ACTIONS, N_STATES

    n_upd, warm = (10, 3) if quick else (60, 5)
    capacity = 2_000 if quick else 10_000
    nchain = AgentConfig()  # Table A.1, N-Chain column
    lunar = AgentConfig(**PRESETS["lunarlander"])
    settings = [
        (f"nchain Discrete({N_STATES}) tabular", nchain, spaces.Discrete(N_STATES), N_ACTIONS),
        ("nchain Box(5) per-sample", nchain, spaces.Box(-1.0, 1.0, (5,), np.float32), N_ACTIONS),
        ("lunarlander Box(8)", lunar, spaces.Box(-1.0, 1.0, (8,), np.float32), 4),
    ]
    rep.note("loss", f"median of {n_upd} interleaved updates after {warm} warm-up updates "
             f"(numba compiles there); replay filled with {capacity:,} random transitions")
    for label, cfg, space, n_act in settings:
        agents = {be: _filled_agent(cfg.replace(loss_backend=be), space, n_act, capacity)
                  for be in ("naive", "auto")}
        ts = interleaved({be: ag.update for be, ag in agents.items()}, n_upd, warm)
        m = {be: med_ms(t) for be, t in ts.items()}
        shape = dict(n_quantiles=cfg.n_quantiles, batch=cfg.batch_size, hidden=list(cfg.hidden),
                     n_actions=n_act, obs=str(space), tabular=agents["auto"]._eye is not None)
        for be in ("naive", "auto"):
            rep.add("loss", f"update {label} [{be}]", m[be], "ms", iqr_ms=iqr_ms(ts[be]),
                    backend=be, **shape)
        ratio = m["naive"] / m["auto"]
        rep.add("loss", f"update {label} speedup", ratio, "x", floor=">= 10x", ok=ratio >= 10,
                **shape)
        del agents

    # loss + backward alone, same (M, N) shapes, no network
    for label, cfg in (("nchain", nchain), ("lunarlander", lunar)):
        m_, n_ = cfg.batch_size, cfg.n_quantiles
        g = torch.Generator().manual_seed(0)
        taus = midpoint_taus(n_)
        pred = torch.randn(m_, n_, generator=g).requires_grad_(True)
        target = torch.randn(m_, n_, generator=g) * 2.0 + 0.3

        def step(be, pred=pred, target=target, taus=taus, kappa=cfg.kappa):
            pred.grad = None
            quantile_huber_loss(pred, target, taus, kappa, be).backward()

        fns = {be: (lambda be=be: step(be)) for be in ("naive", "auto", "torch")}
        ts = interleaved(fns, n_upd * 3, warm)
        m = {be: med_ms(t) for be, t in ts.items()}
        for be in fns:
            rep.add("loss", f"loss+backward {label} M={m_} N={n_} [{be}]", m[be], "ms",
                    iqr_ms=iqr_ms(ts[be]), backend=be, batch=m_, n_quantiles=n_)
        rep.add("loss", f"loss+backward {label} speedup auto/naive", m["naive"] / m["auto"], "x",
                batch=m_, n_quantiles=n_)


# ------------------------------------------------------------------------------ 2. cartpole
CARTPOLE = dict(n_quantiles=50, hidden=(64, 64), batch_size=64, lr=1e-3, adam_eps=0.01 / 32,
                gamma=0.99, kappa=1.0, memory_size=100_000, start_steps=1000, update_interval=1,
                target_update_interval=100, eps_start=1.0, eps_end=0.01, exploration_fraction=0.1)


def _warm_numba() -> None:
    """Compile (or load from cache) the loss kernel so no run pays for it."""
    from distalign.distributional.losses import midpoint_taus, quantile_huber_loss

    p = torch.randn(4, 8, requires_grad=True)
    quantile_huber_loss(p, torch.randn(4, 8), midpoint_taus(8), 1.0, "auto").backward()


def _run_distalign_cartpole(steps: int, seed: int) -> dict:
    from distalign.distributional.config import AgentConfig
    from distalign.distributional.trainer import evaluate, train

    s = CARTPOLE
    cfg = AgentConfig(algo="qrdqn", n_quantiles=s["n_quantiles"], hidden=s["hidden"],
                      batch_size=s["batch_size"], lr=s["lr"], adam_eps=s["adam_eps"],
                      gamma=s["gamma"], kappa=s["kappa"], memory_size=s["memory_size"],
                      start_steps=s["start_steps"], update_interval=s["update_interval"],
                      target_update_interval=s["target_update_interval"],
                      eps_start=s["eps_start"], eps_end=s["eps_end"],
                      eps_decay_steps=max(1, int(s["exploration_fraction"] * steps)))
    t0 = time.perf_counter()
    agent, log = train([cfg], "CartPole-v1", [seed], steps, progress=False)
    wall = time.perf_counter() - t0
    ret = float(evaluate(agent, "CartPole-v1", [seed + 100], None, 10)[0])
    return {"wall_s": wall, "loop_s": log.seconds, "steps_per_s": steps / wall,
            "eval_return": ret, "updates": agent.updates}


def _run_sb3_cartpole(steps: int, seed: int) -> dict:
    import gymnasium as gym
    from sb3_contrib import QRDQN
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    s = CARTPOLE
    t0 = time.perf_counter()
    model = QRDQN("MlpPolicy", gym.make("CartPole-v1"), learning_rate=s["lr"],
                  buffer_size=s["memory_size"], learning_starts=s["start_steps"],
                  batch_size=s["batch_size"], gamma=s["gamma"], train_freq=s["update_interval"],
                  gradient_steps=1, target_update_interval=s["target_update_interval"],
                  exploration_fraction=s["exploration_fraction"],
                  exploration_initial_eps=s["eps_start"], exploration_final_eps=s["eps_end"],
                  policy_kwargs=dict(net_arch=list(s["hidden"]), n_quantiles=s["n_quantiles"],
                                     optimizer_class=torch.optim.Adam,
                                     optimizer_kwargs=dict(eps=s["adam_eps"])),
                  seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=steps, progress_bar=False)
    wall = time.perf_counter() - t0
    env = DummyVecEnv([lambda: Monitor(gym.make("CartPole-v1"))])
    env.seed(seed + 100)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=10, deterministic=True)
    env.close()
    return {"wall_s": wall, "steps_per_s": steps / wall, "eval_return": float(mean)}


PROBE_STEPS = 3_000
LIBS = {"distalign": _run_distalign_cartpole, "sb3": _run_sb3_cartpole}


def _cartpole_child(spec: dict) -> dict:
    """One timed run in a fresh interpreter, after an untimed warm-up run (numba's kernel,
    and torch._dynamo, which the first torch optimizer imports: ~3 s)."""
    set_threads(spec["threads"])
    _warm_numba()
    fn = LIBS[spec["lib"]]
    fn(CARTPOLE["start_steps"] + 100, spec["seed"])
    out = fn(spec["steps"], spec["seed"])
    out["peak_rss_bytes"] = own_peak_rss_bytes()
    return out


def bench_cartpole(rep: Report, quick: bool, thread_counts: list[int], full_all: bool = False,
                   seed: int = 0) -> None:
    """Both libraries at each thread count; the ratio compares each library's best.

    Every run is a fresh subprocess. At full size each thread count first gets a 3,000-step
    probe run per library; the first count (1) always runs the full length, the others only
    where their probe was faster (``--cartpole-all``: every count does). Runs at the other
    counts are stopped once they take 1.5x the first count's time (+60 s): on a loaded
    2-core machine a 2-thread run can be ten times slower than a 1-thread run.
    """
    steps = PROBE_STEPS if quick else 30_000
    s = CARTPOLE
    rep.note("cartpole", f"{steps:,} steps, seed {seed}, both libraries: MLP {list(s['hidden'])}, "
             f"{s['n_quantiles']} quantiles, batch {s['batch_size']}, Adam lr {s['lr']} "
             f"eps {s['adam_eps']:.6g}, gamma {s['gamma']}, kappa 1, replay {s['memory_size']:,}, "
             f"start/learning_starts {s['start_steps']}, 1 update per step, target copy every "
             f"{s['target_update_interval']} steps, epsilon {s['eps_start']} -> {s['eps_end']} "
             f"linearly over {s['exploration_fraction']:.0%} of the steps; device cpu; "
             "steps/s = steps / wall time of construction + training (each run in a fresh "
             "process after an untimed warm-up run); eval = mean of 10 episodes (distalign "
             "epsilon_eval 1e-3, sb3 deterministic) on seed+100")
    libs = ["distalign"]
    try:
        import sb3_contrib  # noqa: F401

        libs.append("sb3")
    except ImportError:
        rep.note("cartpole", "sb3-contrib is NOT installed (pip install sb3-contrib): sb3 runs "
                 "and the ratio are SKIPPED")
    base = thread_counts[0]

    def run(lib: str, threads: int, n_steps: int, budget: float | None, label: str):
        r = _spawn({"kind": "cartpole", "lib": lib, "steps": n_steps, "seed": seed,
                    "threads": threads}, timeout=budget)
        set_threads(threads)
        if r is None:
            rep.add("cartpole", f"{lib} {label}steps/s ({n_steps} st, {threads} thr)", None,
                    "steps/s", lib=lib, threads=threads, timed_out=True, timeout_s=budget)
            rep.note("cartpole", f"{lib} at {threads} threads stopped after {budget:.0f} s: "
                     f"slower than at {base} thread(s)")
        else:
            rep.add("cartpole", f"{lib} {label}steps/s ({n_steps} st, {threads} thr)",
                    r["steps_per_s"], "steps/s", lib=lib, threads=threads, **r)
        set_threads(old)
        return r

    old = torch.get_num_threads()
    full_counts = {lib: list(thread_counts) for lib in libs}
    if not quick and not full_all and len(thread_counts) > 1:
        rep.note("cartpole", f"probe runs of {PROBE_STEPS:,} steps: {base} thread(s) always runs "
                 "the full length, other counts only where faster")
        for lib in libs:
            pb = run(lib, base, PROBE_STEPS, None, "probe ")
            speed = {base: pb["steps_per_s"]}
            for threads in thread_counts[1:]:
                r = run(lib, threads, PROBE_STEPS, 3 * pb["wall_s"] + 60, "probe ")
                speed[threads] = 0.0 if r is None else r["steps_per_s"]
            full_counts[lib] = [c for c in thread_counts if c == base or speed[c] > speed[base]]
    res: dict[str, dict[int, dict]] = {lib: {} for lib in libs}
    for threads in thread_counts:
        for lib in libs:
            if threads not in full_counts[lib]:
                continue
            budget = None if threads == base else 1.5 * res[lib][base]["wall_s"] + 60
            r = run(lib, threads, steps, budget, "")
            if r is not None:
                res[lib][threads] = r
    best = {lib: max(d.items(), key=lambda kv: kv[1]["steps_per_s"]) for lib, d in res.items()
            if d}
    for lib, (threads, r) in best.items():
        set_threads(threads)
        rep.add("cartpole", f"{lib} best steps/s (at {threads} thr)", r["steps_per_s"], "steps/s",
                lib=lib, threads=threads)
        rep.add("cartpole", f"{lib} eval return (10 episodes)", r["eval_return"], "return",
                lib=lib, threads=threads)
    for threads in thread_counts:
        if threads in res.get("distalign", {}) and threads in res.get("sb3", {}):
            set_threads(threads)
            ratio = res["distalign"][threads]["steps_per_s"] / res["sb3"][threads]["steps_per_s"]
            rep.add("cartpole", f"speed ratio distalign/sb3 (both {threads} thr)", ratio, "x",
                    threads=threads)
    set_threads(old)
    if "sb3" in best and "distalign" in best:
        ratio = best["distalign"][1]["steps_per_s"] / best["sb3"][1]["steps_per_s"]
        rep.add("cartpole", f"speed ratio distalign/sb3 ({best['distalign'][0]} vs "
                f"{best['sb3'][0]} thr)", ratio, "x", floor=">= 2x", ok=ratio >= 2,
                goal=">= 5x", goal_ok=ratio >= 5, distalign_threads=best["distalign"][0],
                sb3_threads=best["sb3"][0])


# ------------------------------------------------------------------------------ 3. overhead
def bench_overhead(rep: Report, quick: bool) -> None:
    from distalign.distributional.config import AgentConfig
    from distalign.distributional.trainer import train

    steps = 1_000 if quick else 3_000
    reps = {1: 1, 32: 1} if quick else {1: 5, 32: 3}
    rep.note("overhead", f"N-Chain, Table A.1 config, {steps:,} steps incl. 500 start steps, "
             f"{reps[1]} (R=1) / {reps[32]} (R=32) interleaved repetitions; steps/s = agent "
             "steps / median training-loop time; the floor is judged on the medians, the "
             "min-based figure is the least load-sensitive estimate")
    rep.note("overhead", "steps per CPU-second: agent steps / CPU time of the whole train() "
             "call (construction included; one torch thread, so CPU time is compute time), "
             "less sensitive than wall time to other processes on a shared machine")
    _warm_numba()
    for r_runs, n_rep in reps.items():
        secs: dict[str, list[float]] = {"qrdqn": [], "pqr": []}
        cpu: dict[str, list[float]] = {"qrdqn": [], "pqr": []}
        for i in range(n_rep):
            for algo in secs:
                cfg = AgentConfig(algo=algo)
                seeds = [100 * i + k for k in range(r_runs)]
                c0 = time.process_time()
                _, log = train([cfg] * r_runs, "nchain", seeds, steps, progress=False)
                cpu[algo].append(time.process_time() - c0)
                secs[algo].append(log.seconds)
        med = {a: statistics.median(v) for a, v in secs.items()}
        for algo in secs:
            rep.add("overhead", f"{algo} R={r_runs} agent steps/s", steps / med[algo], "steps/s",
                    algo=algo, runs=r_runs, steps=steps, seconds=secs[algo])
            rep.add("overhead", f"{algo} R={r_runs} agent steps per CPU-second",
                    steps / statistics.median(cpu[algo]), "steps/s", algo=algo, runs=r_runs,
                    steps=steps, cpu_seconds=cpu[algo])
        over = 100.0 * (med["pqr"] / med["qrdqn"] - 1.0)
        rep.add("overhead", f"PQR per-step overhead over QR-DQN R={r_runs}", over, "%",
                floor="< 5%", ok=over < 5.0, runs=r_runs, steps=steps, estimator="median")
        if n_rep > 1:
            over_min = 100.0 * (min(secs["pqr"]) / min(secs["qrdqn"]) - 1.0)
            rep.add("overhead", f"PQR overhead R={r_runs} (min of repetitions)", over_min, "%",
                    runs=r_runs, steps=steps, estimator="min")


# ----------------------------------------------------------------------------- 3b. streams
def _cpu_us(fn: Callable[[], object], n: int, reps: int = 5) -> float:
    """Least CPU time per call over ``reps`` batches of ``n`` calls, in microseconds (CPU
    time and the minimum: the figures least disturbed by other processes)."""
    best = float("inf")
    for _ in range(reps):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        best = min(best, (time.process_time() - t0) / n)
    return 1e6 * best


def _stream_draws(r_runs: int, cfg) -> tuple[dict, dict]:
    """One N-Chain step's draws for R runs: run by run from R generators (what the learner
    and the environment do) and as one batch-wide call of the same shape (what they did)."""
    from distalign.distributional import criteria as C
    from distalign.distributional.agent import DIRICHLET_CHUNK
    from distalign.distributional.replay import sample_indices
    from distalign.envs.nchain import _draw_end_rewards
    from distalign.streams import TRAIN, RunGenerators

    gens = RunGenerators(list(range(r_runs)), TRAIN)
    g = torch.Generator().manual_seed(0)
    rngs = [np.random.default_rng(k) for k in range(r_runs)]
    one = np.random.default_rng(0)
    states = np.full(r_runs, 4)  # every chain acting in s4: the most draws a step can make
    left, mode_a, mode_b = np.full(r_runs, 10.0), np.full(r_runs, 5.0), np.full(r_runs, 13.0)
    std = np.full(r_runs, 0.1)
    b, n = cfg.batch_size, cfg.n_quantiles

    def env_shared():
        u, z = one.random(r_runs), one.standard_normal(r_runs)
        return np.where(states == 0, left, np.where(u < 0.5, mode_a, mode_b)) + std * z

    per_run = {
        "replay indices": lambda: sample_indices(5000, r_runs, b, gens),
        "epsilon-greedy": lambda: (gens.rand(), gens.randint(6)),
        "dirichlet chunk": lambda: gens.each(
            lambda x: C.sample_dirichlet(x, cfg.beta, n, (DIRICHLET_CHUNK,)), dim=1),
        "nchain rewards": lambda: _draw_end_rewards(rngs, states, left, mode_a, mode_b, std),
    }
    shared = {
        "replay indices": lambda: torch.randint(0, 5000, (r_runs, b), generator=g),
        "epsilon-greedy": lambda: (torch.rand(r_runs, generator=g),
                                   torch.randint(0, 6, (r_runs,), generator=g)),
        "dirichlet chunk": lambda: C.sample_dirichlet(g, cfg.beta, n,
                                                      (DIRICHLET_CHUNK, r_runs)),
        "nchain rewards": env_shared,
    }
    return per_run, shared


def bench_streams(rep: Report, quick: bool) -> None:
    """What per-run streams cost per agent step: the same draws, run by run from R generators
    (``distalign.streams.RunGenerators``) vs one batch-wide call of the same shape from one
    generator, at Table A.1's N-Chain setting (batch 64, N = 200, 6 actions; the Dirichlet
    chunk, drawn every 256 steps, amortised per step) and the N-Chain rewards (every chain in
    an end state, drawn chain by chain vs vectorised). A QR-DQN training step (CPU time) is
    the scale; the extra cost is the sum over the draws of one step, an upper bound (a step
    makes either the epsilon-greedy or the PQR draws, and rewards only at episode ends)."""
    from distalign.distributional.agent import DIRICHLET_CHUNK
    from distalign.distributional.config import AgentConfig
    from distalign.distributional.trainer import train

    cfg = AgentConfig()
    n = 200 if quick else 1000
    rep.note("streams", f"least CPU time per call of {n} calls (5 batches; the Dirichlet "
             "chunk: n / 50 calls, divided by 256 steps); 'one stream' is one batch-wide draw "
             "of the same shape")
    for r_runs in (1, 32):
        per_run, shared = _stream_draws(r_runs, cfg)
        extra = 0.0
        for what in per_run:
            chunk = what.startswith("dirichlet")
            calls, scale = (max(1, n // 50), 1.0 / DIRICHLET_CHUNK) if chunk else (n, 1.0)
            a = _cpu_us(per_run[what], calls) * scale
            b = _cpu_us(shared[what], calls) * scale
            extra += a - b
            rep.add("streams", f"R={r_runs} {what}: per-run", a, "us/step", runs=r_runs)
            rep.add("streams", f"R={r_runs} {what}: one stream", b, "us/step", runs=r_runs)
        steps = 300 if quick else 1000
        t0 = time.process_time()
        train([cfg.replace(start_steps=50)] * r_runs, "nchain", list(range(r_runs)), steps,
              progress=False)
        step_us = 1e6 * (time.process_time() - t0) / steps
        rep.add("streams", f"R={r_runs} QR-DQN training step (CPU)", step_us, "us/step",
                runs=r_runs, steps=steps)
        rep.add("streams", f"R={r_runs} per-run streams' extra cost per step", extra,
                "us/step", runs=r_runs, share_of_step_pct=round(100 * extra / step_us, 2))


# -------------------------------------------------------------------------------- 4. memory
_STANDIN_ID = "distalign_bench/Box8StandIn-v0"


def _register_standin() -> None:
    import gymnasium as gym
    from gymnasium import spaces

    class Box8StandIn(gym.Env):
        """LunarLander-shaped stand-in: Box(8) observations, 4 actions, 200-step episodes."""

        observation_space = spaces.Box(-1.0, 1.0, (8,), np.float32)
        action_space = spaces.Discrete(4)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            self._t = 0
            return self.np_random.uniform(-1, 1, 8).astype(np.float32), {}

        def step(self, action):
            self._t += 1
            obs = self.np_random.uniform(-1, 1, 8).astype(np.float32)
            return obs, float(self.np_random.normal()), False, self._t >= 200, {}

    if _STANDIN_ID not in gym.registry:
        gym.register(_STANDIN_ID, entry_point=Box8StandIn)


def _memory_child(spec: dict) -> dict:
    """Runs in a fresh interpreter; returns its own peak RSS."""
    set_threads(spec.get("threads"))
    env_id = spec["env_id"]
    if env_id == _STANDIN_ID:
        _register_standin()
    from distalign.distributional.config import PRESETS, AgentConfig
    from distalign.distributional.trainer import train

    out = {"env_id": env_id}
    if spec["steps"] > 0:
        cfg = AgentConfig(**PRESETS["lunarlander"]).replace(start_steps=spec["start_steps"])
        t0 = time.perf_counter()
        agent, _ = train([cfg], env_id, [0], spec["steps"], progress=False)
        out.update(seconds=time.perf_counter() - t0, updates=agent.updates)
    else:  # baseline: imports and the environment only
        import gymnasium as gym

        gym.make(env_id).reset(seed=0)
    out["peak_rss_bytes"] = own_peak_rss_bytes()
    out["ru_maxrss_bytes"] = peak_rss_bytes()  # inflated by the parent's pages, see above
    return out


def _lunar_env_id(rep: Report) -> str:
    try:
        import gymnasium as gym

        gym.make("LunarLander-v3").close()
        return "LunarLander-v3"
    except Exception as e:  # noqa: BLE001 - box2d missing or broken: use the stand-in
        rep.note("memory", f"LunarLander-v3 unavailable ({type(e).__name__}: {e}); using a "
                 "Box(8)-observation, 4-action stand-in env (pip install 'gymnasium[box2d]')")
        return _STANDIN_ID


def _spawn(spec: dict, timeout: float | None = None) -> dict | None:
    """Run ``spec`` (see ``_child``) in a fresh interpreter; None if it ran past ``timeout``."""
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None
    if proc.returncode != 0:
        raise RuntimeError(f"{spec['kind']} child failed ({proc.returncode}):\n"
                           f"{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _child(spec: dict) -> dict:
    return {"memory": _memory_child, "cartpole": _cartpole_child}[spec["kind"]](spec)


def bench_memory(rep: Report, quick: bool) -> None:
    start, updates = (500, 1_000) if quick else (1_000, 20_000)
    env_id = _lunar_env_id(rep)
    threads = torch.get_num_threads()
    rep.note("memory", f"{env_id}, AgentConfig(**PRESETS['lunarlander']) with start_steps="
             f"{start} and {start + updates:,} steps ({updates:,} updates), each figure in a "
             "fresh subprocess (its own VmHWM; ru_maxrss of a child also counts the parent's "
             "pages at fork time)")
    base = _spawn({"kind": "memory", "env_id": env_id, "steps": 0, "threads": threads})
    rep.add("memory", f"peak RSS, imports + env only ({env_id})", base["peak_rss_bytes"] / 2**20,
            "MiB", **base)
    run = _spawn({"kind": "memory", "env_id": env_id, "steps": start + updates,
                  "start_steps": start,
                  "threads": threads})
    gib = run["peak_rss_bytes"] / GIB
    rep.add("memory", f"peak RSS, lunarlander training ({updates:,} updates)",
            run["peak_rss_bytes"] / 2**20, "MiB", floor="< 1024 MiB", ok=gib < 1.0, **run)


# --------------------------------------------------------------------------------- 5. study
def bench_study(rep: Report, quick: bool, study_out: Path | None) -> None:
    from distalign.experiments.nchain import run_nchain

    preset = "smoke" if quick else "quick"
    with tempfile.TemporaryDirectory(prefix="bench_nchain_") as tmp:
        out = Path(study_out) if study_out is not None else Path(tmp) / preset
        if (out / "parts").exists() and any((out / "parts").iterdir()):
            rep.note("study", f"{out}/parts already holds finished jobs: they are reloaded, "
                     "so the wall time below is not a full run")
        t0 = time.perf_counter()
        run_nchain(preset, out, quiet=True)
        wall = time.perf_counter() - t0
    kids = peak_rss_bytes(resource.RUSAGE_CHILDREN) / 2**20
    if preset == "quick":
        rep.add("study", "Table 3.1 'quick' study wall time", wall, "s", floor="< 900 s",
                ok=wall < 900, goal="< 300 s", goal_ok=wall < 300, preset=preset,
                children_peak_rss_mib=round(kids, 1))
    else:
        rep.add("study", "Table 3.1 'smoke' study wall time (no floor)", wall, "s", preset=preset,
                children_peak_rss_mib=round(kids, 1))


def bench_profile(rep: Report, quick: bool) -> None:
    """ms per run-update of the study's learner by batch size, then an operator profile."""
    from distalign.experiments.nchain import train_nchain_batch

    steps, timed = (700, 200) if quick else (2000, 1500)  # 500 random start steps first
    train_nchain_batch("qrdqn", {}, 600, [0], [[5.0, 13.0]])  # warm-up: imports, numba
    for r in (4, 10, 16):
        t0 = time.perf_counter()
        train_nchain_batch("qrdqn", {}, steps, list(range(r)), [[5.0, 13.0]] * r)
        ms = (time.perf_counter() - t0) / (r * timed) * 1e3
        rep.add("profile", f"ms per run-update, R = {r}", ms, "ms", runs=r, steps=steps)

    first, last = (100, 200) if quick else (1000, 1300)
    rows, _ = profile_updates(lambda: train_nchain_batch(
        "qrdqn", {}, 500 + last + 10, list(range(4)), [[5.0, 13.0]] * 4), first, last)
    # the head's product on the 5 states, and a plain copy of the same weights: whether the
    # matmuls are held back by memory or by arithmetic at this shape
    h, w, b = torch.randn(4, 5, 256), torch.randn(4, 256, 1200), torch.randn(4, 1, 1200)
    ts = interleaved({"fwd": lambda: torch.baddbmm(b, h, w), "copy": w.clone}, 200, 20)
    fwd, cpy = statistics.median(ts["fwd"]), statistics.median(ts["copy"])
    rep.add("profile", "head forward (4 runs, 5 x 256 @ 256 x 1200)", 2 * h.numel() * 1200
            / fwd / 1e9, "GFLOP/s", ms=fwd * 1e3)
    rep.add("profile", "copy of the head's weights (4 runs, 4.9 MB)", 2 * w.numel() * 4
            / cpy / 1e9, "GB/s", ms=cpy * 1e3)
    add_shares(rep, "profile", "share of an update (R = 4)", rows, last - first)


def profile_updates(run: Callable[[], object], first: int, last: int) -> tuple[list, float]:
    """Operator rows of ``torch.profiler`` over the learner's updates ``first``..``last`` of
    ``run()``, most self time first, and the window's wall seconds. Only whole updates are
    inside the window, so the shares are those of an update, not of acting or the env."""
    from torch.profiler import ProfilerActivity, profile

    import distalign.distributional.agent as agent_mod

    update, seen, prof = agent_mod.QuantileAgent.update, [0], profile(
        activities=[ProfilerActivity.CPU])
    span = [0.0]

    def profiled(self):
        seen[0] += 1
        if seen[0] == first:
            prof.__enter__()
            span[0] = time.perf_counter()
        out = update(self)
        if seen[0] == last:
            span[0] = time.perf_counter() - span[0]
            prof.__exit__(None, None, None)
        return out

    agent_mod.QuantileAgent.update = profiled
    try:
        run()
    finally:
        agent_mod.QuantileAgent.update = update
    if seen[0] < last:
        raise RuntimeError(f"the run made {seen[0]} updates, fewer than the window's {last}")
    rows = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
    return rows, span[0]


def add_shares(rep: Report, section: str, label: str, rows: list, updates: int,
               top: int = 6) -> None:
    """The ``top`` operators' shares of the profiled self time, with calls per update."""
    total = sum(e.self_cpu_time_total for e in rows)
    for e in rows[:top]:
        rep.add(section, f"{label}: {e.key}", 100.0 * e.self_cpu_time_total / total, "%",
                calls_per_update=e.count / updates)


# ---------------------------------------------------------------------------------- driver
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", action="append", choices=SECTIONS,
                    help="run only this section (repeatable); default: all")
    ap.add_argument("--quick", action="store_true",
                    help="shortened runs for a smoke check (study: the 'smoke' preset)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"JSON file ({DEFAULT_OUT})")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch/numba threads for loss, overhead, memory and study (default 1; "
                    "0 = torch's default, the core count). See README: on a loaded 2-core "
                    "machine 2 OpenMP threads make every small op milliseconds slower")
    ap.add_argument("--cartpole-threads", type=lambda v: [int(x) for x in v.split(",")],
                    default=[1, 2], help="thread counts tried for both libraries (default 1,2)")
    ap.add_argument("--cartpole-all", action="store_true",
                    help="full-length cartpole runs at every thread count (default: short probe "
                    "runs pick one count per library)")
    ap.add_argument("--study-out", type=Path, default=None,
                    help="keep the study's outputs here instead of a temporary directory")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)

    if args.child is not None:
        print(json.dumps(_child(json.loads(args.child))))
        return 0

    set_threads(args.threads)
    sections = [s for s in SECTIONS if args.only is None or s in args.only]
    rep = Report()
    info = machine()
    print("machine: " + ", ".join(f"{k}={v}" for k, v in info.items()))
    print("note: timings on a shared machine are noisy; compare figures from the same invocation")
    t_all = time.perf_counter()
    runners = {"loss": lambda: bench_loss(rep, args.quick),
               "cartpole": lambda: bench_cartpole(rep, args.quick, args.cartpole_threads,
                                                  args.cartpole_all),
               "overhead": lambda: bench_overhead(rep, args.quick),
               "streams": lambda: bench_streams(rep, args.quick),
               "memory": lambda: bench_memory(rep, args.quick),
               "study": lambda: bench_study(rep, args.quick, args.study_out),
               "profile": lambda: bench_profile(rep, args.quick)}
    for name in sections:
        rep.header(name)
        t0 = time.perf_counter()
        try:
            runners[name]()
        except Exception as e:  # noqa: BLE001 - report and go on with the next section
            rep.error(name, e)
        finally:
            set_threads(args.threads)
        print(f"   ({name}: {time.perf_counter() - t0:.1f} s)", flush=True)

    from distalign.io import write_json

    payload = {"machine": info, "args": {"only": sections, "quick": args.quick,
                                         "threads": args.threads},
               "total_seconds": time.perf_counter() - t_all, "figures": rep.figures,
               "notes": rep.notes, "errors": rep.errors,
               "peak_rss_mib": round(peak_rss_bytes() / 2**20, 1)}
    write_json(args.out, payload)
    fails = [f["figure"] for f in rep.figures if f["pass"] is False]
    print(f"\nwrote {args.out}; {len(rep.figures)} figures, {len(fails)} below floor"
          + (f" ({'; '.join(fails)})" if fails else "")
          + (f", failed sections: {', '.join(rep.errors)}" if rep.errors else ""))
    return 1 if rep.errors else 0


if __name__ == "__main__":
    sys.exit(main())
