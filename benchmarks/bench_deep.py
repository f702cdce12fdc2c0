"""Throughput of the deep chapter-3 learners: LunarLander, MinAtar, Atari (the scale issue).

Sections (``--only`` picks some, repeatable; default all):

* ``lunar``    agent steps/s of QR-DQN and PQR on LunarLander-v3 at Table A.1's LunarLander
               setting (N = 170, batch 128, MLP [256, 256], one update per step, target copy
               every step) against ``sb3_contrib.QRDQN`` with the same settings. Floor: both
               distalign learners faster than sb3; PQR's overhead over QR-DQN under 5 %.
* ``minatar``  the same on MinAtar Breakout with the MinAtar torso (conv 16 3x3, fc 128) in
               both libraries (sb3 gets an equivalent features extractor) at the ``minatar``
               preset's learning settings.
* ``lunar-profile``  where a step of ``reproduce lunarlander --preset paper`` goes: its 5
               seeds batched in one learner at Table A.1's LunarLander setting; ms per batched
               step and update, the operators' shares of an update (``torch.profiler``), and
               the GFLOP/s of the layer products at the study's shapes. No floor.
* ``atari``    Pong under the no-ops protocol: environment frames/s alone (random actions), and
               environment + learner frames/s of QR-DQN with the Nature CNN at the ``atari``
               preset (one update per 4 agent steps = 16 frames), on CPU, and on CUDA when a
               GPU is present.

Each run is a fresh subprocess after an untimed warm-up; steps/s = steps / wall time of the
timed run, which starts learning after ``--start`` random steps (the same in both libraries).
All figures go to ``benchmarks/results/bench_deep.json``. Compare figures from one invocation
only: the machine's load changes between invocations.

    .venv/bin/python benchmarks/bench_deep.py                 # ~10 minutes on 2 cores
    .venv/bin/python benchmarks/bench_deep.py --only lunar --steps 3000
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_nchain import (  # noqa: E402
    Report,
    _warm_numba,
    add_shares,
    interleaved,
    machine,
    own_peak_rss_bytes,
    profile_updates,
    set_threads,
)

SECTIONS = ("lunar", "lunar-profile", "minatar", "atari")
DEFAULT_OUT = Path("benchmarks/results/bench_deep.json")


# ------------------------------------------------------------------------------ one run
def _agent_config(preset: str, algo: str, start: int, steps: int, device: str = "cpu"):
    from distalign.distributional.config import PRESETS, AgentConfig

    return AgentConfig(algo=algo, **{**PRESETS[preset], "start_steps": start,
                                     "memory_size": steps, "device": device})


def run_distalign(env_id: str, preset: str, algo: str, steps: int, start: int, seed: int,
                  device: str = "cpu") -> dict:
    from distalign.distributional.trainer import train

    cfg = _agent_config(preset, algo, start, steps, device)
    t0 = time.perf_counter()
    agent, log = train([cfg], env_id, [seed], steps, progress=False)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "steps_per_s": steps / wall, "updates": agent.updates}


def _minatar_extractor():
    """sb3 features extractor equal to distalign's MinAtar torso (conv 16 3x3 s1, fc 128)."""
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
    from torch import nn

    class MinAtarTorso(BaseFeaturesExtractor):
        def __init__(self, space):
            super().__init__(space, features_dim=128)
            c, h, w = space.shape
            self.net = nn.Sequential(nn.Conv2d(c, 16, 3, 1), nn.ReLU(), nn.Flatten(),
                                     nn.Linear(16 * (h - 2) * (w - 2), 128), nn.ReLU())

        def forward(self, x):
            return self.net(x.float())

    return MinAtarTorso


def run_sb3(env_id: str, preset: str, steps: int, start: int, seed: int) -> dict:
    from sb3_contrib import QRDQN

    cfg = _agent_config(preset, "qrdqn", start, steps)
    if env_id.startswith("minatar:"):
        from distalign.envs.minatar import make_minatar

        env = make_minatar(env_id.split(":", 1)[1], seed)
        policy = "CnnPolicy"
        extra = dict(features_extractor_class=_minatar_extractor(), normalize_images=False,
                     net_arch=[])
    else:
        import gymnasium as gym

        from distalign.envs.make import LUNAR_PROTOCOL

        env = gym.make("LunarLander-v3", **LUNAR_PROTOCOL)
        policy = "MlpPolicy"
        extra = dict(net_arch=list(cfg.hidden))
    t0 = time.perf_counter()
    model = QRDQN(policy, env, learning_rate=cfg.lr, buffer_size=steps,
                  learning_starts=start, batch_size=cfg.batch_size, gamma=cfg.gamma,
                  train_freq=cfg.update_interval, gradient_steps=1,
                  target_update_interval=cfg.target_update_interval,
                  exploration_fraction=min(1.0, cfg.eps_decay_steps / steps),
                  exploration_initial_eps=cfg.eps_start, exploration_final_eps=cfg.eps_end,
                  policy_kwargs=dict(n_quantiles=cfg.n_quantiles,
                                     optimizer_class=torch.optim.Adam,
                                     optimizer_kwargs=dict(eps=cfg.adam_eps), **extra),
                  seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=steps, progress_bar=False)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "steps_per_s": steps / wall}


def run_atari_env(steps: int, seed: int) -> dict:
    from distalign.envs.make import make_run_envs

    env = make_run_envs("atari:Pong:noops", [seed])
    env.reset(seed=[seed])
    rng = np.random.default_rng(seed)
    n = env.single_action_space.n
    t0 = time.perf_counter()
    for _ in range(steps):
        env.step(rng.integers(0, n, 1))
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "steps_per_s": steps / wall, "frames_per_s": 4 * steps / wall}


def _child(spec: dict) -> dict:
    set_threads(spec.get("threads", 1))
    _warm_numba()
    kind = spec["kind"]
    if kind == "atari-env":
        run_atari_env(100, spec["seed"])
        out = run_atari_env(spec["steps"], spec["seed"])
    else:
        fn = run_sb3 if kind == "sb3" else run_distalign
        args = {"env_id": spec["env_id"], "preset": spec["preset"], "seed": spec["seed"]}
        if kind != "sb3":
            args |= {"algo": spec["algo"], "device": spec.get("device", "cpu")}
        fn(steps=spec["start"] + 50, start=spec["start"], **args)  # warm-up, untimed
        out = fn(steps=spec["steps"], start=spec["start"], **args)
    out["peak_rss_bytes"] = own_peak_rss_bytes()
    return out


def _spawn(spec: dict) -> dict:
    cmd = [sys.executable, os.path.abspath(__file__), "--child", json.dumps(spec)]
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{spec} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


# ------------------------------------------------------------------------------ sections
def bench_learners(rep: Report, section: str, env_id: str, preset: str, steps: int,
                   start: int, repeats: int) -> None:
    rep.note(section, f"{env_id}, preset {preset!r} with start_steps={start}, {steps:,} steps "
             "(one update per step after the start), replay = steps, 1 torch thread, cpu; sb3 "
             "QRDQN with the same network, quantiles, batch, lr, Adam eps, target interval; "
             f"distalign QR-DQN and PQR alternate {repeats}x (median), sb3 runs once")
    speed = {}
    runs: dict[str, list[dict]] = {"distalign-qrdqn": [], "distalign-pqr": []}
    for _ in range(repeats):
        for algo in ("qrdqn", "pqr"):
            runs[f"distalign-{algo}"].append(_spawn(
                {"kind": "distalign", "algo": algo, "env_id": env_id, "preset": preset,
                 "steps": steps, "start": start, "seed": 0}))
    for name, rs in runs.items():
        speed[name] = float(np.median([r["steps_per_s"] for r in rs]))
        rep.add(section, f"{name.replace('-', ' ')} steps/s", speed[name], "steps/s",
                all_steps_per_s=[r["steps_per_s"] for r in rs])
    try:
        import sb3_contrib  # noqa: F401

        r = _spawn({"kind": "sb3", "algo": "qrdqn", "env_id": env_id, "preset": preset,
                    "steps": steps, "start": start, "seed": 0})
        speed["sb3-qrdqn"] = r["steps_per_s"]
        rep.add(section, "sb3 qrdqn steps/s", r["steps_per_s"], "steps/s", **r)
    except ImportError:
        rep.note(section, "sb3-contrib not installed (pip install 'distalign[bench]'): sb3 "
                 "skipped")
    if "sb3-qrdqn" in speed:
        for name in ("distalign-qrdqn", "distalign-pqr"):
            ratio = speed[name] / speed["sb3-qrdqn"]
            rep.add(section, f"{name} / sb3 QRDQN", ratio, "x", floor="> 1", ok=ratio > 1)
    over = speed["distalign-qrdqn"] / speed["distalign-pqr"] - 1
    rep.add(section, "PQR overhead over QR-DQN", 100 * over, "%", floor="< 5 %", ok=over < 0.05)


def bench_lunar_profile(rep: Report, steps: int, start: int, seeds: int = 5) -> None:
    """The paper study's cell: ``seeds`` runs batched, as ``deep_pqr.train_cell`` trains them."""
    import statistics

    from distalign.distributional.trainer import train

    cfg = _agent_config("lunarlander", "pqr", start, steps)
    t0 = time.perf_counter()
    train([cfg] * seeds, "LunarLander-v3", list(range(seeds)), steps, progress=False)
    wall = time.perf_counter() - t0
    rep.add("lunar-profile", f"PQR, {seeds} seeds batched: agent steps/s (all seeds step "
            "together)", steps / wall, "steps/s", wall_s=wall, steps=steps, start=start)
    first, last = 1, max(2, (steps - start) // 2)
    rows, span = profile_updates(lambda: train([cfg] * seeds, "LunarLander-v3",
                                               list(range(seeds)), start + last + 1,
                                               progress=False), first, last)
    rep.add("lunar-profile", "ms per batched update (profiled window)",
            1e3 * span / (last - first), "ms", updates=last - first)
    add_shares(rep, "lunar-profile", f"share of an update ({seeds} seeds)", rows,
               last - first, top=8)
    b, hid, obs, out = cfg.batch_size, cfg.hidden, 8, 4 * cfg.n_quantiles
    dims = [obs, *hid, out]
    flop = 0.0
    for i, o in zip(dims[:-1], dims[1:], strict=False):
        x, w, bias = torch.randn(seeds, b, i), torch.randn(seeds, i, o), torch.randn(seeds, 1, o)
        ts = interleaved({"fwd": lambda x=x, w=w, bias=bias: torch.baddbmm(bias, x, w)}, 100, 10)
        sec = statistics.median(ts["fwd"])
        flop += 2 * seeds * b * i * o
        rep.add("lunar-profile", f"layer product {seeds} x {b} x {i} @ {i} x {o}",
                2 * seeds * b * i * o / sec / 1e9, "GFLOP/s", ms=sec * 1e3)
    sq = torch.randn(1024, 1024)
    sec = statistics.median(interleaved({"sq": lambda: sq @ sq}, 20, 3)["sq"])
    rep.add("lunar-profile", "reference: 1024 x 1024 @ 1024 x 1024", 2 * 1024**3 / sec / 1e9,
            "GFLOP/s", ms=sec * 1e3)
    # forward on the batch (online, with grad) and on the next states (target), and the
    # backward's two products per layer (input and weight gradients)
    rep.add("lunar-profile", "layer products per update (2 forwards + backward)",
            4 * flop / 1e9, "GFLOP")


def bench_atari(rep: Report, steps: int, start: int) -> None:
    r = _spawn({"kind": "atari-env", "steps": steps * 2, "seed": 0})
    rep.add("atari", "Pong noops env alone (random actions)", r["frames_per_s"], "frames/s", **r)
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    for dev in devices:
        r = _spawn({"kind": "distalign", "algo": "qrdqn", "env_id": "atari:Pong:noops",
                    "preset": "atari", "steps": steps, "start": start, "seed": 0,
                    "device": dev})
        rep.add("atari", f"Pong QR-DQN env+learner ({dev})", 4 * r["steps_per_s"], "frames/s",
                **r)
    rep.note("atari", f"atari preset (Nature CNN, N=200, batch 32, update every 4 steps) with "
             f"start_steps={start}, {steps:,} agent steps ({(steps - start) // 4:,} updates); "
             "frames = 4 x agent steps; the env-alone figure uses 2x the agent steps")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", action="append", choices=SECTIONS)
    ap.add_argument("--steps", type=int, default=6000, help="agent steps per timed run")
    ap.add_argument("--start", type=int, default=1000, help="random steps before learning")
    ap.add_argument("--repeats", type=int, default=3,
                    help="alternating distalign QR-DQN / PQR runs per section (median)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child is not None:
        print(json.dumps(_child(json.loads(args.child))))
        return 0
    set_threads(1)
    rep = Report()
    info = machine()
    print("machine: " + ", ".join(f"{k}={v}" for k, v in info.items()))
    runners = {
        "lunar": lambda: bench_learners(rep, "lunar", "LunarLander-v3", "lunarlander",
                                        args.steps, args.start, args.repeats),
        "lunar-profile": lambda: bench_lunar_profile(rep, args.steps, args.start),
        "minatar": lambda: bench_learners(rep, "minatar", "minatar:breakout", "minatar",
                                          args.steps, args.start, args.repeats),
        "atari": lambda: bench_atari(rep, args.start + max(500, args.steps // 3), args.start),
    }
    for name in [s for s in SECTIONS if args.only is None or s in args.only]:
        rep.header(name)
        t0 = time.perf_counter()
        try:
            runners[name]()
        except Exception as e:  # noqa: BLE001 - report and go on with the next section
            rep.error(name, e)
        print(f"   ({name}: {time.perf_counter() - t0:.1f} s)", flush=True)
    from distalign.io import write_json

    write_json(args.out, {"machine": info, "figures": rep.figures, "notes": rep.notes,
                          "errors": rep.errors})
    print(f"\nwrote {args.out}")
    return 1 if rep.errors else 0


if __name__ == "__main__":
    sys.exit(main())
