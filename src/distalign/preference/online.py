"""Online PPL (§5.3.4, App. C.4.5, Table C.2): policy-labeled preference learning from scratch.

Online, every segment's behaviour policy is the actor that rolled it out, so PPL's policy
labels cost nothing. The loop repeats rollouts (storing the actor's mean as the exact label),
queries (the recent policy against one of the 25 before it, its segments over-sampled 3x and
ranked by regret) and an update (the PPL loss over all queries so far). The choices where the
text is silent (ranking end, look-ahead, epochs, candidate windows), each a config field:
docs/algorithms/preference.md#online-ppl-app-c45-table-c2.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from distalign import stopping
from distalign.errors import require
from distalign.preference import losses as L
from distalign.preference.gaussian import GaussianPolicy
from distalign.preference.teacher import TeacherAnswers, TeacherConfig, teacher_answers
from distalign.validation import check_config, check_seed

RANKS = ("high-regret", "low-regret", "none")


@dataclass(frozen=True)
class OnlinePPLConfig:
    """Hyperparameters; defaults from Table C.2 and App. C.4.5 (where they are silent:
    docs/algorithms/preference.md#online-ppl-app-c45-table-c2)."""

    hidden: tuple[int, ...] = (256, 256)
    log_std: float = -1.0
    lr: float = 3e-4
    alpha: float = 0.1
    lam: float = 1.0
    lookahead: int = 10
    boundary: str = "zero"
    segment: int = 32
    rollout_steps: int = 1000
    queries: int = 10
    max_feedback: int = 10_000
    history: int = 25
    oversample: int = 3
    rank: str = "high-regret"
    epochs: int = 5
    batch: int = 64
    total_steps: int = 1_000_000
    eval_every: int = 10_000
    scorer: str = "advantage"
    checkpoint_every: int = 50_000

    def __post_init__(self) -> None:
        from distalign.envs.metaworld import EPISODE_LENGTH, ORACLE_SCORERS

        check_config(self)
        require(self.lr > 0 and self.alpha > 0, "lr and alpha must be > 0")
        require(self.lam >= 0, f"lam must be >= 0, got {self.lam}")
        require(self.lookahead >= 0, f"lookahead L must be >= 0, got {self.lookahead}")
        require(2 <= self.segment <= EPISODE_LENGTH,
                f"segment must be in [2, {EPISODE_LENGTH}], got {self.segment}")
        require(self.lookahead < self.segment,
                f"a look-ahead L = {self.lookahead} needs segments longer than L "
                f"(segment = {self.segment})")
        require(self.rollout_steps >= EPISODE_LENGTH and self.rollout_steps % EPISODE_LENGTH == 0,
                f"rollout_steps must be a positive multiple of the {EPISODE_LENGTH}-step "
                f"episode, got {self.rollout_steps}")
        require(self.queries >= 1 and self.max_feedback >= 0,
                "queries per phase must be >= 1 and max_feedback >= 0")
        require(self.history >= 1 and self.oversample >= 1, "history and oversample must be >= 1")
        require(self.rank in RANKS, f"rank must be one of {', '.join(RANKS)}, got {self.rank!r}")
        require(self.epochs >= 0 and self.batch >= 1, "epochs >= 0 and batch >= 1")
        require(self.total_steps >= self.rollout_steps,
                f"total_steps must be >= rollout_steps ({self.rollout_steps})")
        require(self.eval_every >= 1 and self.checkpoint_every >= 1,
                "eval_every and checkpoint_every must be >= 1")
        require(self.scorer in ORACLE_SCORERS,
                f"oracle scorer must be one of {', '.join(ORACLE_SCORERS)}, got {self.scorer!r}")
        require(len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden),
                "hidden sizes must be >= 1")

    def replace(self, **kw) -> OnlinePPLConfig:
        return dataclasses.replace(self, **kw)


# ------------------------------------------------------------------------------ pure pieces


def ppl_scores(policy: GaussianPolicy, obs: torch.Tensor, act: torch.Tensor,
               label_mean: torch.Tensor, cfg: OnlinePPLConfig) -> torch.Tensor:
    """Each segment's PPL score S = alpha sum_t [log pi_psi(a_t|s_t) - w_t KL(pi_label ||
    pi_psi; s_t)] (the negative regret of Eq. 5.3 with the look-ahead of §5.2.3), (B,).

    ``ppl_logits(first, second)`` is S(first) - lam S(second); this is one side of it."""
    mu = policy.mean(obs)
    lp = policy.log_prob_at(mu, act)
    kl = L.gaussian_kl(label_mean, policy.log_std, mu, policy.log_std)
    w = L.lookahead_weights(lp.shape[-1], cfg.lookahead, cfg.boundary, dtype=lp.dtype)
    return cfg.alpha * (lp.sum(-1) - (kl * w).sum(-1))


def choose_recent(scores: np.ndarray, n: int, oversample: int, rank: str,
                  rng: np.random.Generator) -> np.ndarray:
    """App. C.4.5's selection among the recent policy's K windows: draw ``min(oversample n, K)``
    without replacement, rank them by regret = -``scores`` (``scores`` are PPL scores, higher
    = less regret) and keep ``n`` (``rank="high-regret"``: the highest regret;
    ``"low-regret"``: the lowest; ``"none"``: as drawn). With fewer than ``n`` windows every
    window is used and the rest is drawn with replacement."""
    K = len(scores)
    require(K >= 1 and n >= 1, "need at least one window and one query")
    draw = rng.choice(K, size=min(oversample * n, K), replace=False)
    if rank != "none":
        regret = -np.asarray(scores, dtype=np.float64)[draw]
        order = np.argsort(-regret if rank == "high-regret" else regret, kind="stable")
        draw = draw[order]
    keep = draw[:n]
    if len(keep) < n:
        keep = np.concatenate([keep, rng.choice(K, size=n - len(keep), replace=True)])
    return keep


def choose_other(K: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """The comparison policy's windows: uniform without replacement (with, if K < n)."""
    return rng.choice(K, size=n, replace=K < n)


class QueryStore:
    """All answered queries so far: both segments' obs, actions, policy-label means and the
    teacher's label y = P(first preferred). Arrays grow by doubling (amortised O(1) per
    query), so a 1M-step run does not copy the whole store at every phase."""

    KEYS = ("obs", "actions", "label_mean")

    def __init__(self) -> None:
        self._buf: dict[str, np.ndarray] = {}
        self._n = 0

    def __len__(self) -> int:
        return self._n

    @property
    def data(self) -> dict[str, np.ndarray]:
        """The stored queries (views of the first ``len(self)`` rows)."""
        return {k: v[:self._n] for k, v in self._buf.items()}

    @data.setter
    def data(self, arrays: dict[str, np.ndarray]) -> None:
        self._buf = {k: np.array(v) for k, v in arrays.items()}
        self._n = len(self._buf["label"]) if self._buf else 0

    def add(self, first: dict[str, np.ndarray], second: dict[str, np.ndarray],
            label: np.ndarray) -> None:
        new = {k: np.stack([first[k], second[k]], axis=1) for k in self.KEYS}
        new["label"] = np.asarray(label, np.float32)
        m = len(new["label"])
        if not self._buf:
            self._buf = {k: np.empty((max(m, 1) * 2,) + v.shape[1:], v.dtype)
                         for k, v in new.items()}
        need = self._n + m
        if need > len(self._buf["label"]):
            size = max(need, 2 * len(self._buf["label"]))
            for k, v in self._buf.items():
                grown = np.empty((size,) + v.shape[1:], v.dtype)
                grown[:self._n] = v[:self._n]
                self._buf[k] = grown
        for k, v in new.items():
            self._buf[k][self._n:need] = v
        self._n = need

    def tensors(self, idx: np.ndarray | slice) -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(np.ascontiguousarray(v[:self._n][idx]))
                for k, v in self._buf.items()}


def pair_logits(policy: GaussianPolicy, batch: dict[str, torch.Tensor], cfg: OnlinePPLConfig,
                reverse: bool = False) -> torch.Tensor:
    """PPL(lambda) logits (App. C.3, :func:`losses.ppl_logits`) of a batch of stored queries,
    with the exact Gaussian KL of each segment's recorded policy label; ``reverse`` swaps the
    two sides (S(second) - lam S(first), for CPL's biased cross-entropy)."""
    mu = policy.mean(batch["obs"])  # (B, 2, T, D)
    lp = policy.log_prob_at(mu, batch["actions"])
    kl = L.gaussian_kl(batch["label_mean"], policy.log_std, mu, policy.log_std)
    a, b = (1, 0) if reverse else (0, 1)
    return L.ppl_logits(lp[:, a], lp[:, b], kl[:, a], kl[:, b], lam=cfg.lam, L=cfg.lookahead,
                        alpha=cfg.alpha, boundary=cfg.boundary)


def pair_loss(policy: GaussianPolicy, batch: dict[str, torch.Tensor], cfg: OnlinePPLConfig
              ) -> torch.Tensor:
    """The preference loss of a batch of queries: Bradley-Terry cross-entropy on
    :func:`pair_logits`, with CPL's biased form (lam on each term's less-preferred side) when
    lam != 1 and some label is below 1 (an "equal" answer is 1/2)."""
    y = batch["label"]
    reverse = (pair_logits(policy, batch, cfg, reverse=True)
               if cfg.lam != 1.0 and bool((y < 1).any()) else None)
    return L.preference_loss(pair_logits(policy, batch, cfg), y, reverse_logits=reverse)


def query_accuracy(policy: GaussianPolicy, store: QueryStore, idx: np.ndarray,
                   cfg: OnlinePPLConfig) -> float:
    """Fraction of the strict queries ``idx`` whose preferred side has the larger PPL logit
    (NaN when none is strict)."""
    with torch.no_grad():
        b = store.tensors(idx)
        logit = pair_logits(policy, b, cfg).numpy()
    y = b["label"].numpy()
    strict = y != 0.5
    if not strict.any():
        return float("nan")
    return float(np.mean((logit[strict] > 0) == (y[strict] > 0.5)))


# ------------------------------------------------------------------------------ the loop


def _windows(ep: dict[str, np.ndarray], T: int) -> dict[str, np.ndarray]:
    """An episode's candidate query windows. ``pose`` (per step) and ``placement`` (per
    episode, repeated per window) come along when the episode recorded them, only so that a
    label source can render the segments for people: the loop never reads them, so they
    change nothing of the learning."""
    idx = ep["starts"][:, None] + np.arange(T)[None, :]
    out = {"obs": ep["obs"][idx], "actions": ep["actions"][idx],
           "label_mean": ep["label_mean"][idx], "terms": ep["terms"]}
    if "pose" in ep:
        out["pose"] = ep["pose"][idx]
    if "placement" in ep:
        out["placement"] = np.repeat(np.asarray(ep["placement"])[None], len(ep["starts"]), 0)
    return out


def _cat(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _take(w: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, np.ndarray]:
    return {k: v[idx] for k, v in w.items()}


def n_parameters(module: torch.nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def train_online_ppl(task: str, cfg: OnlinePPLConfig, teacher: TeacherConfig, seed: int,
                     on_eval: Callable[[int, GaussianPolicy], None] | None = None,
                     checkpoint: Path | None = None,
                     labels: Callable[..., TeacherAnswers] | None = None) -> dict:
    """Run online PPL on a MetaWorld task from scratch; returns curves and counters.

    ``on_eval(env_step, policy)`` is called every ``eval_every`` environment steps (at phase
    ends; ``policy.act(obs)`` is the mean action); a number it returns (a success rate, say)
    is kept in the loop state, and so in the checkpoint, as ``eval_success`` (NaN where it
    returns None), so a resumed run still reports the evaluations made before the resume.
    With ``checkpoint`` the whole state is saved atomically every ``checkpoint_every`` steps
    and a rerun continues from it.
    ``labels(terms_first, terms_second, rng, scale=, telescoped=)`` replaces the in-process
    teacher (default ``teacher_answers(teacher, ...)``), e.g. by
    :class:`distalign.label.client.ServerLabels`, which asks the label server. A ``labels``
    with the attribute ``wants_windows = True`` also gets ``windows=(first, second)``: each
    side's windows (``obs``, ``actions``, ``label_mean``, ``terms``, and ``pose`` /
    ``placement`` where recorded), from which it can render clips for people.

    Returns ``env_steps``, ``eval_steps``, ``feedback`` (queries asked by each evaluation),
    ``eval_success`` (what ``on_eval`` returned at each evaluation),
    ``heldout_accuracy`` (per phase: accuracy of the policy's PPL logits on that phase's new
    queries *before* it trains on them), ``seconds``, ``n_parameters``, and the objects
    ``policy``, ``store`` (every answered query) and ``bank`` (the last ``history`` + 1 phases:
    their windows and the actor parameters that rolled them out).
    """
    check_seed(seed)
    from distalign.envs.metaworld import ExpertPolicy, make_env, record_episode

    torch.manual_seed(seed)
    rng = np.random.default_rng([seed, 7])
    env = make_env(task, seed)
    scratch = make_env(task, seed + 500_000)
    expert = ExpertPolicy(task) if cfg.scorer == "advantage" else None
    obs_dim = env.observation_space.shape[0]
    policy = GaussianPolicy(obs_dim, 4, cfg.hidden, cfg.log_std)
    opt = torch.optim.Adam(policy.parameters(), lr=cfg.lr)
    store = QueryStore()
    bank: deque = deque(maxlen=cfg.history + 1)  # the recent phase and `history` before it
    st = {"step": 0, "feedback": 0, "eval_steps": [], "feedback_at_eval": [],
          "eval_success": [], "heldout_accuracy": [], "train_success": [], "seconds": 0.0}
    ckpt_hash = run_hash(task, cfg, teacher, seed)
    if checkpoint is not None and Path(checkpoint).exists():
        _load(Path(checkpoint), policy, opt, store, bank, st, rng, env, ckpt_hash,
              cfg.total_steps)
    t0 = time.perf_counter() - st["seconds"]
    since = [st["step"], st["seconds"]]  # where the next checkpoint's stretch began (status)
    std = math.exp(cfg.log_std)

    def act(o: np.ndarray, r: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        with torch.no_grad():
            mu = policy.mean(torch.from_numpy(o)).numpy()
        return mu + std * r.standard_normal(mu.shape).astype(np.float32), mu

    episodes_per_phase = cfg.rollout_steps // env.episode_length
    # a stop request (SIGINT / SIGTERM, distalign.stopping) is answered after the phase in
    # progress, with a checkpoint there
    with stopping.deferred() if checkpoint is not None else contextlib.nullcontext():
        while st["step"] < cfg.total_steps:
            # (i) rollouts with the current actor; its parameters are the policy label
            eps = [record_episode(env, act, rng, cfg.segment, cfg.scorer, scratch, expert)
                   for _ in range(episodes_per_phase)]
            st["step"] += cfg.rollout_steps
            st["train_success"].append(float(np.mean([e["success"].any() for e in eps])))
            windows = _cat([_windows(e, cfg.segment) for e in eps])
            snapshot = {k: v.detach().clone() for k, v in policy.state_dict().items()}
            bank.append({"windows": windows, "actor": snapshot})
            # (ii) queries: recent policy vs one of the `history` before it, teacher labels
            n = min(cfg.queries, cfg.max_feedback - st["feedback"])
            if n > 0:
                other = bank[int(rng.integers(len(bank) - 1))] if len(bank) > 1 else bank[-1]
                with torch.no_grad():
                    scores = ppl_scores(policy, *(torch.from_numpy(windows[k]) for k in
                                                  ("obs", "actions", "label_mean")), cfg).numpy()
                first = _take(windows, choose_recent(scores, n, cfg.oversample, cfg.rank, rng))
                second = _take(other["windows"], choose_other(len(other["windows"]["terms"]), n,
                                                              rng))
                scale = float(np.abs(windows["terms"].sum(1)).mean())
                ask = labels or functools.partial(teacher_answers, teacher)
                extra = ({"windows": (first, second)} if getattr(ask, "wants_windows", False)
                         else {})  # teacher_answers and older label sources take no windows
                ans = ask(first["terms"], second["terms"], rng, scale=scale,
                          telescoped=cfg.scorer == "advantage", **extra)
                st["feedback"] += n
                if ans.kept.any():
                    before = len(store)
                    store.add(_take(first, ans.kept), _take(second, ans.kept), ans.label[ans.kept])
                    st["heldout_accuracy"].append(
                        query_accuracy(policy, store, np.arange(before, len(store)), cfg))
            # (iii) policy update over every query so far
            if len(store):
                for _ in range(cfg.epochs):
                    perm = rng.permutation(len(store))
                    for i in range(0, len(perm), cfg.batch):
                        b = store.tensors(perm[i:i + cfg.batch])
                        loss = pair_loss(policy, b, cfg)
                        opt.zero_grad()
                        loss.backward()
                        opt.step()
            if st["step"] % cfg.eval_every == 0 or st["step"] >= cfg.total_steps:
                st["eval_steps"].append(st["step"])
                st["feedback_at_eval"].append(st["feedback"])
                value = on_eval(st["step"], policy) if on_eval is not None else None
                st["eval_success"].append(math.nan if value is None else float(value))
            st["seconds"] = time.perf_counter() - t0
            stop = checkpoint is not None and stopping.pending() is not None
            if checkpoint is not None and (st["step"] % cfg.checkpoint_every == 0
                                           or st["step"] >= cfg.total_steps or stop):
                _save(Path(checkpoint), policy, opt, store, bank, st, rng, env, cfg.total_steps,
                      ckpt_hash, since)
                since = [st["step"], st["seconds"]]
            if stop:
                stopping.stop_now(f"{checkpoint} at step {st['step']:,} of {cfg.total_steps:,}")
    return {"env_steps": st["step"], "eval_steps": np.array(st["eval_steps"]),
            "feedback": np.array(st["feedback_at_eval"]),
            "eval_success": np.array(st["eval_success"], dtype=np.float64),
            "heldout_accuracy": np.array(st["heldout_accuracy"], dtype=np.float64),
            "train_success": np.array(st["train_success"]), "seconds": st["seconds"],
            "n_parameters": n_parameters(policy), "policy": policy, "store": store,
            "bank": list(bank)}


# ------------------------------------------------------------------------------ checkpoints


CHECKPOINT_KIND = "online PPL checkpoint"
_RESUMABLE = ("total_steps", "checkpoint_every")  # a resumed run may change these


def run_hash(task: str, cfg: OnlinePPLConfig, teacher: TeacherConfig, seed: int) -> str:
    """The config hash online PPL checkpoints carry: everything that decides the run except
    what a resume may change (``total_steps``, ``checkpoint_every``)."""
    from distalign.integrity import config_hash

    config = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in _RESUMABLE}
    return config_hash({"task": task, "seed": int(seed), "config": config,
                        "teacher": dataclasses.asdict(teacher)})


def _save(path: Path, policy, opt, store: QueryStore, bank: deque, st: dict,
          rng: np.random.Generator, env, total_steps: int,
          config_hash: str | None = None, since: list | None = None) -> None:
    """Everything the loop needs to continue bit-for-bit, as tensors and plain Python values
    (loadable with ``weights_only=True``), with the run's config hash and a content digest,
    written to a temp file and renamed into place. ``total_steps`` is recorded for
    ``distalign status`` only: a resume may change it, so it is not part of the hash."""
    from distalign.integrity import save_checked

    state = {
        "policy": policy.state_dict(), "opt": opt.state_dict(),
        "store": {k: torch.from_numpy(v) for k, v in store.data.items()},
        "bank": [{"windows": {k: torch.from_numpy(v) for k, v in b["windows"].items()},
                  "actor": b["actor"]} for b in bank],
        "st": st, "rng": rng.bit_generator.state,
        "env_rng": env.unwrapped.np_random.bit_generator.state,
        "total_steps": int(total_steps),
    }
    if since is not None:  # (step, seconds) where this stretch began: status's latest rate
        state["since"] = since
    save_checked(path, state, CHECKPOINT_KIND, config_hash)


def _load(path: Path, policy, opt, store: QueryStore, bank: deque, st: dict,
          rng: np.random.Generator, env, config_hash: str | None = None,
          total_steps: int | None = None) -> None:
    """Restore the loop from ``path``: verified (digest, config hash), then its values checked
    (counters in range, every entry present, tensors of this policy's shapes); any problem is
    one line naming the file."""
    from distalign.integrity import CorruptFile, load_checked, unfit

    state = load_checked(path, CHECKPOINT_KIND, config_hash, map_location="cpu")
    try:
        saved = state["st"]
        if isinstance(saved, dict) and "eval_success" not in saved:
            # written before evaluations were kept: what they measured is not known
            saved["eval_success"] = [math.nan] * len(saved.get("eval_steps", []))
        require(isinstance(saved, dict) and set(st) <= set(saved),
                f"its loop state lacks {sorted(set(st) - set(saved or {}))}")
        for name in ("step", "feedback"):
            v = saved[name]
            require(isinstance(v, int) and v >= 0, f"its counter {name} is {v!r}, not >= 0")
        require(total_steps is None or saved["step"] <= total_steps,
                f"it is at env step {saved['step']}, beyond total_steps {total_steps}")
        policy.load_state_dict(state["policy"])
        opt.load_state_dict(state["opt"])
        data = {k: v.numpy() for k, v in state["store"].items()}
        windows = [({k: v.numpy() for k, v in b["windows"].items()}, b["actor"])
                   for b in state["bank"]]
        rng_state, env_rng = state["rng"], state["env_rng"]
        rng.bit_generator.state = rng_state
        env.unwrapped.np_random.bit_generator.state = env_rng
    except CorruptFile:
        raise
    except (KeyError, RuntimeError, ValueError, TypeError, IndexError, AttributeError) as e:
        raise unfit(path, CHECKPOINT_KIND, e) from None
    store.data = data
    bank.clear()
    for w, actor in windows:
        bank.append({"windows": w, "actor": actor})
    st.update(saved)
