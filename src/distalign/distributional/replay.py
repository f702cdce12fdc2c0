"""Uniform replay memory for R synchronous runs, preallocated as tensors.

All runs add one transition per agent step, so they share one write pointer and one size;
each run samples its own minibatch indices (from its own generator, see
:func:`sample_indices`). Discrete observations are stored as int64 state
indices (one-hot expansion happens in the learner), byte images (Atari, MinAtar) as uint8,
others as float32 arrays.

:class:`FrameStackReplay` has the same interface for stacked byte frames (Atari's (4, 84, 84)
observations): consecutive stacks share all but one frame, so it stores each distinct frame
about once (about 1.1 frames per transition instead of RunReplay's 8) and rebuilds the stacks
bit for bit on sampling.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch

from distalign.errors import require


def sample_indices(size: int, n_runs: int, batch_size: int,
                   generator: torch.Generator | Sequence[torch.Generator]) -> torch.Tensor:
    """Uniform slot indices (R, B) in [0, size). With one generator per run (a sequence, e.g.
    the agent's :class:`~distalign.streams.RunGenerators`) run r's row is
    ``randint(0, size, (B,))`` from its own generator, so it does not depend on the other
    runs; a single generator draws the whole (R, B) block from one stream."""
    if isinstance(generator, torch.Generator):
        return torch.randint(0, size, (n_runs, batch_size), generator=generator)
    require(len(generator) == n_runs, f"need one generator per run: got {len(generator)} "
            f"for {n_runs} runs")
    return torch.stack([torch.randint(0, size, (batch_size,), generator=g) for g in generator])


class RunReplay:
    def __init__(self, n_runs: int, capacity: int, obs_shape: tuple[int, ...], discrete_obs: bool,
                 device: torch.device | str = "cpu", obs_dtype: torch.dtype | None = None):
        """``obs_dtype`` defaults to int64 (state indices) or float32; image observations
        pass uint8 and take a quarter of the memory (Atari frames are bytes)."""
        self.n_runs = n_runs
        self.capacity = capacity
        if obs_dtype is None:
            obs_dtype = torch.int64 if discrete_obs else torch.float32
        shape = (n_runs, capacity) if discrete_obs else (n_runs, capacity, *obs_shape)
        self.obs = torch.zeros(shape, dtype=obs_dtype, device=device)
        self.next_obs = torch.zeros(shape, dtype=obs_dtype, device=device)
        self.actions = torch.zeros((n_runs, capacity), dtype=torch.int64, device=device)
        self.rewards = torch.zeros((n_runs, capacity), dtype=torch.float32, device=device)
        self.terminated = torch.zeros((n_runs, capacity), dtype=torch.float32, device=device)
        self.pos = 0
        self.size = 0

    @staticmethod
    def estimate_bytes(n_runs: int, capacity: int, obs_shape: tuple[int, ...], discrete_obs: bool,
               obs_dtype: torch.dtype | None = None) -> int:
        """Bytes the buffer ``RunReplay(n_runs, capacity, ...)`` allocates, without allocating:
        obs and next_obs, then int64 actions and float32 rewards and flags."""
        if obs_dtype is None:
            obs_dtype = torch.int64 if discrete_obs else torch.float32
        per_obs = obs_dtype.itemsize * (1 if discrete_obs else math.prod(obs_shape))
        return n_runs * capacity * (2 * per_obs + 8 + 4 + 4)

    def add(self, obs, actions, rewards, next_obs, terminated) -> None:
        """Add one transition per run. ``terminated`` excludes truncation: a time-limit end
        still bootstraps from ``next_obs`` (the true final observation)."""
        p = self.pos
        self.obs[:, p] = obs
        self.next_obs[:, p] = next_obs
        self.actions[:, p] = actions
        self.rewards[:, p] = rewards
        self.terminated[:, p] = terminated
        self.pos = (p + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size: int,
               generator: torch.Generator | Sequence[torch.Generator]):
        """Uniform indices per run (:func:`sample_indices`): returns tensors shaped
        (R, B, ...)."""
        idx = sample_indices(self.size, self.n_runs, batch_size, generator)
        idx = idx.to(self.actions.device)

        def take(x: torch.Tensor) -> torch.Tensor:
            if x.dim() == 2:
                return x.gather(1, idx)
            flat = idx.view(*idx.shape, *([1] * (x.dim() - 2))).expand(-1, -1, *x.shape[2:])
            return x.gather(1, flat)

        return (take(self.obs), take(self.actions), take(self.rewards), take(self.next_obs),
                take(self.terminated))

    def state_dict(self) -> dict:
        return {k: getattr(self, k) for k in
                ("obs", "next_obs", "actions", "rewards", "terminated")} | {
            "pos": torch.tensor(self.pos), "size": torch.tensor(self.size)}

    def load_state_dict(self, sd: dict) -> None:
        """Restore, possibly into a larger buffer (a resumed run asked for more steps): the
        saved transitions go to the same slots, which is exact while the saved buffer had not
        wrapped around."""
        old_cap, pos, size = _resume_layout(sd, self.capacity)
        for k in ("obs", "next_obs", "actions", "rewards", "terminated"):
            getattr(self, k)[:, :old_cap].copy_(sd[k])
        self.size = size
        self.pos = size % self.capacity if old_cap != self.capacity else pos


class FrameStackReplay:
    """Uniform replay of frame-stacked uint8 observations, each frame stored about once.

    Same interface and semantics as ``RunReplay(n_runs, capacity, obs_shape, False, device,
    torch.uint8)`` for ``obs_shape = (S, H, W)`` (stack axis first): ``sample`` draws exactly
    the same indices from the same generator(s) (:func:`sample_indices`) and returns the
    same tensors bit for bit, for *any* sequence of added stacks. Nothing is assumed about
    padding, episodes or autoreset; sharing is found by exact comparison, so a pathological
    sequence only costs memory, never exactness.

    Storage, per run: a ring of frames ``frames[r, g % F]`` addressed by a global frame id
    ``g`` (the number of frames the run had stored before it), and per slot the 2S ids of
    its obs and next_obs stacks (``refs``, int64). On ``add`` each incoming frame is compared
    with the frames it is likely to repeat: obs frame j with the previous add's next_obs
    frames j and j+1 and obs frame j+1 (an unbroken episode, a resumed life), and with obs
    frame j-1 (padding); next_obs frame j with obs frames j+1 and j and next_obs frame j-1.
    An equal frame is referenced, any other one stored. A normal step thus stores one frame
    (next_obs's newest), an episode start the distinct frames of its reset stack.

    Why nothing read is ever overwritten: a stored frame is only reused while its id is at
    least ``alloc_start - window`` (``alloc_start``: the run's frame count when the slot was
    written; an older equal frame is stored again, which bounds how far back any slot
    reaches). Slots' ``alloc_start`` grows with their age, so every frame a live slot uses
    has an id >= ``alloc_start[oldest live slot] - window``, and the ring is grown (never
    silently wrapped) whenever it could not hold all ids from there to the newest. The ring
    starts at ``frame_reserve`` frames per transition plus a few; data with many short
    episodes or unrelated stacks makes it grow by 1.25x steps (a brief 2x peak while copying).

    Sampling distribution: uniform over the ``size`` stored transitions, identical to
    RunReplay's, since every stored transition can be rebuilt exactly (no index is excluded).
    """

    obs_dtype = torch.uint8
    #: Factor by which the frame ring grows when it must (at least to what is needed).
    growth = 1.25

    def __init__(self, n_runs: int, capacity: int, obs_shape: tuple[int, ...],
                 device: torch.device | str = "cpu", *, frame_reserve: float = 1.1):
        """``frame_reserve``: initial ring frames per transition; one stored frame per step
        plus an episode start's two or so keeps Atari games (episodes of hundreds of steps)
        well under 1.1."""
        require(len(obs_shape) == 3, f"FrameStackReplay needs (stack, H, W) observations, "
                f"got shape {tuple(obs_shape)}")
        require(capacity >= 1 and n_runs >= 1, "capacity and n_runs must be >= 1")
        require(frame_reserve > 0, f"frame_reserve must be > 0, got {frame_reserve}")
        s, h, w = (int(d) for d in obs_shape)
        self.n_runs = n_runs
        self.capacity = capacity
        self.obs_shape = (s, h, w)
        self.stack = s
        self.device = torch.device(device)
        # How far back (in stored frames) a slot may reference: 4S never triggers a re-store
        # on an ordinary episode, whose frames leave the stack after S steps.
        self.window = 4 * s
        n_frames = math.ceil(capacity * frame_reserve) + self.window + 2 * s
        self.frames = torch.zeros((n_runs, n_frames, h, w), dtype=torch.uint8,
                                  device=self.device)
        self.refs = torch.zeros((n_runs, capacity, 2 * s), dtype=torch.int64, device=self.device)
        self.alloc_start = torch.zeros((n_runs, capacity), dtype=torch.int64)  # CPU: read by add
        self.actions = torch.zeros((n_runs, capacity), dtype=torch.int64, device=self.device)
        self.rewards = torch.zeros((n_runs, capacity), dtype=torch.float32, device=self.device)
        self.terminated = torch.zeros((n_runs, capacity), dtype=torch.float32,
                                      device=self.device)
        self.allocated = [0] * n_runs
        self.pos = 0
        self.size = 0
        self._prev: torch.Tensor | None = None  # the last add's (R, 2S, H, W) obs ++ next_obs
        self._prev_ids: list[list[int]] = []
        self._build_candidates()

    @staticmethod
    def estimate_bytes(n_runs: int, capacity: int, obs_shape: tuple[int, ...],
               frame_reserve: float = 1.1) -> int:
        """Bytes ``FrameStackReplay(n_runs, capacity, obs_shape)`` allocates at first (the ring
        grows beyond this only for data with many short episodes), without allocating."""
        s, h, w = (int(d) for d in obs_shape)
        n_frames = math.ceil(capacity * frame_reserve) + 4 * s + 2 * s
        per_slot = 2 * s * 8 + 8 + 8 + 4 + 4  # refs, alloc_start, action, reward, flag
        return n_runs * (n_frames * h * w + capacity * per_slot)

    # ------------------------------------------------------------------------------ layout
    def _build_candidates(self) -> None:
        """Which frames each incoming frame is compared with. Positions index
        ``cat(current obs, current next_obs, previous obs, previous next_obs)`` (4S frames);
        each group compares targets t0.. with sources u0.. over n frames, i.e. two slices.
        ``_cands[k]`` lists (column of the comparison result, source position) for current
        position k; positions resolve in order 0..2S-1, so own-stack sources come first."""
        s = self.stack
        now = [(1, 0, s - 1),  # obs j == own obs j-1 (padding)
               (s, 1, s - 1),  # next_obs j == obs j+1 (the usual shift)
               (s, 0, s),  # next_obs j == obs j (nothing moved)
               (s + 1, s, s - 1)]  # next_obs j == own next_obs j-1
        prev = [(0, 3 * s, s),  # obs j == previous next_obs j (an unbroken episode)
                (0, 3 * s + 1, s - 1),  # == previous next_obs j+1
                (0, 2 * s + 1, s - 1)]  # == previous obs j+1
        self._groups = {False: [g for g in now if g[2] > 0],
                        True: [g for g in now + prev if g[2] > 0]}
        self._cands = {}
        for flag, groups in self._groups.items():
            cands: list[list[tuple[int, int]]] = [[] for _ in range(2 * s)]
            col = 0
            for t0, u0, n in groups:
                for i in range(n):
                    cands[t0 + i].append((col, u0 + i))
                    col += 1
            self._cands[flag] = cands

    def _words(self, x: torch.Tensor) -> torch.Tensor:
        """(R, n, H, W) uint8 -> (R, n, words): comparing 8-byte words is ~5x faster than
        comparing bytes (and exactly as exact)."""
        flat = x.reshape(x.shape[0], x.shape[1], -1)
        for dtype, size in ((torch.int64, 8), (torch.int32, 4), (torch.int16, 2)):
            if flat.shape[-1] % size == 0:
                return flat.view(dtype)
        return flat

    # ---------------------------------------------------------------------------- add
    def add(self, obs: torch.Tensor, actions: torch.Tensor, rewards: torch.Tensor,
            next_obs: torch.Tensor, terminated: torch.Tensor) -> None:
        """Add one transition per run (shapes as RunReplay's; stacks are cast to uint8 by
        the same assignment RunReplay uses). ``terminated`` excludes truncation."""
        r_n, s = self.n_runs, self.stack
        cur = torch.empty((r_n, 2 * s, *self.obs_shape[1:]), dtype=torch.uint8,
                          device=self.device)
        cur[:, :s] = obs
        cur[:, s:] = next_obs
        has_prev = self._prev is not None
        words = self._words(cur)
        prev_words = self._words(self._prev) if self._prev is not None else words

        def frames_at(u0: int, n: int) -> torch.Tensor:
            return words[:, u0:u0 + n] if u0 < 2 * s else prev_words[:, u0 - 2 * s:u0 - 2 * s + n]

        equal = torch.cat([(words[:, t0:t0 + n] == frames_at(u0, n)).all(2)
                           for t0, u0, n in self._groups[has_prev]], 1).tolist()  # one sync

        p = self.pos
        start = list(self.allocated)
        cands = self._cands[has_prev]
        rows: list[int] = []
        new_ids: list[int] = []
        sources: list[int] = []
        all_ids: list[list[int]] = []
        for r in range(r_n):
            eq_r, prev_ids = equal[r], (self._prev_ids[r] if has_prev else [])
            floor = start[r] - self.window
            nxt = start[r]
            ids: list[int] = []
            for k in range(2 * s):
                best = -1
                for col, u in cands[k]:
                    if eq_r[col]:
                        g = ids[u] if u < 2 * s else prev_ids[u - 2 * s]
                        if g >= floor and g > best:
                            best = g
                if best < 0:
                    best = nxt
                    nxt += 1
                    rows.append(r)
                    new_ids.append(best)
                    sources.append(k)
                ids.append(best)
            all_ids.append(ids)
            self.allocated[r] = nxt

        # The oldest slot that survives this add bounds the ids still in use from below (its
        # frames, and every later slot's, are >= its alloc_start - window); the ring must
        # hold everything from there to the newest id.
        if self.size < self.capacity:
            oldest = 0 if self.size > 0 else None
        else:
            oldest = (p + 1) % self.capacity if self.capacity > 1 else None
        first = self.alloc_start[:, oldest].tolist() if oldest is not None else start
        need = max(end - max(0, f - self.window)
                   for end, f in zip(self.allocated, first, strict=True))
        if need > self.frames.shape[1]:
            self._grow(max(need, math.ceil(self.frames.shape[1] * self.growth)), counts=start)
        if rows:
            rt = torch.tensor(rows, device=self.device)
            cells = torch.tensor(new_ids, device=self.device) % self.frames.shape[1]
            self.frames[rt, cells] = cur[rt, torch.tensor(sources, device=self.device)]
        self.refs[:, p] = torch.tensor(all_ids, device=self.device)
        self.alloc_start[:, p] = torch.tensor(start)
        self.actions[:, p] = actions
        self.rewards[:, p] = rewards
        self.terminated[:, p] = terminated
        self._prev, self._prev_ids = cur, all_ids
        self.pos = (p + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def _grow(self, n_frames: int, old: torch.Tensor | None = None,
              counts: list[int] | None = None) -> None:
        """Re-ring ``old`` (default: the current ring) into ``n_frames`` frames. A ring that
        has stored ``counts[r]`` frames (default: ``allocated``) holds ids
        ``counts[r] - F_old .. counts[r] - 1``, so those are exactly the ones copied."""
        old = self.frames if old is None else old
        counts = self.allocated if counts is None else counts
        f_old = old.shape[1]
        new = torch.zeros((self.n_runs, n_frames, *self.obs_shape[1:]), dtype=torch.uint8,
                          device=self.device)
        for r, a in enumerate(counts):
            ids = torch.arange(max(0, a - f_old), a)  # `old` may be a checkpoint on the CPU
            new[r, (ids % n_frames).to(self.device)] = old[r, (ids % f_old).to(old.device)].to(
                self.device)
        self.frames = new

    # ------------------------------------------------------------------------- sample
    def sample(self, batch_size: int, generator: torch.Generator | Sequence[torch.Generator]
               ) -> tuple[torch.Tensor, ...]:
        """Uniform indices per run, drawn exactly as RunReplay draws them
        (:func:`sample_indices`): returns (obs, actions, rewards, next_obs, terminated)
        shaped (R, B, ...)."""
        return self.gather(sample_indices(self.size, self.n_runs, batch_size, generator))

    def gather(self, idx: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The transitions at slots ``idx`` (R, B), as ``sample`` returns them: one gather
        of frame ids, then one row gather of frames per stack (the cost is reading 2 R B S
        scattered frames; two selects came out a little faster on CPU than one of both)."""
        idx = idx.to(self.device)
        r_n, b = idx.shape
        s, h, w = self.obs_shape
        ids = self.refs.gather(1, idx.unsqueeze(-1).expand(-1, -1, 2 * s))
        n_frames = self.frames.shape[1]
        offset = torch.arange(r_n, device=self.device).view(r_n, 1, 1) * n_frames
        flat = ids % n_frames + offset
        frames = self.frames.view(-1, h, w)
        obs = frames.index_select(0, flat[..., :s].reshape(-1)).view(r_n, b, s, h, w)
        next_obs = frames.index_select(0, flat[..., s:].reshape(-1)).view(r_n, b, s, h, w)
        return (obs, self.actions.gather(1, idx), self.rewards.gather(1, idx), next_obs,
                self.terminated.gather(1, idx))

    def nbytes(self) -> int:
        """Bytes held by the stored tensors (what a capacity-sized buffer costs)."""
        return sum(t.numel() * t.element_size() for t in (
            self.frames, self.refs, self.alloc_start, self.actions, self.rewards,
            self.terminated))

    # ---------------------------------------------------------------------- checkpoint
    def state_dict(self) -> dict:
        """Tensors only, so ``torch.load(weights_only=True)`` reads it back."""
        return {"frames": self.frames, "refs": self.refs, "alloc_start": self.alloc_start,
                "actions": self.actions, "rewards": self.rewards, "terminated": self.terminated,
                "allocated": torch.tensor(self.allocated, dtype=torch.int64),
                "window": torch.tensor(self.window), "pos": torch.tensor(self.pos),
                "size": torch.tensor(self.size)}

    def load_state_dict(self, sd: dict) -> None:
        """Restore, possibly into a larger buffer, with RunReplay's rules: the saved
        transitions go to the same slots, which is exact while the saved buffer had not
        wrapped around. The previous add is rebuilt from the last slot, so frames keep being
        shared across the resume."""
        old_cap, pos, size = _resume_layout(sd, self.capacity)
        saved = sd["frames"]
        require(tuple(saved.shape[0:1]) + tuple(saved.shape[2:]) == (self.n_runs,
                *self.obs_shape[1:]) and sd["refs"].shape[2] == 2 * self.stack,
                f"checkpoint replay holds frames {tuple(saved.shape)} and stacks of "
                f"{sd['refs'].shape[2] // 2}, not this run's {self.obs_shape}")
        for k in ("refs", "alloc_start", "actions", "rewards", "terminated"):
            getattr(self, k)[:, :old_cap].copy_(sd[k])
        self.allocated = [int(a) for a in sd["allocated"]]
        # A wider saved window means its slots may reach further back: keep protecting them.
        self.window = max(self.window, int(sd["window"]))
        self._grow(max(self.frames.shape[1], saved.shape[1]), old=saved)
        self.size = size
        self.pos = size % self.capacity if old_cap != self.capacity else pos
        self._prev, self._prev_ids = None, []
        if size > 0:
            last = torch.full((self.n_runs, 1), (pos - 1) % old_cap, dtype=torch.int64)
            obs, _, _, next_obs, _ = self.gather(last)
            self._prev = torch.cat([obs[:, 0], next_obs[:, 0]], 1)
            self._prev_ids = self.refs[:, int(last[0, 0])].tolist()


def _resume_layout(sd: dict, capacity: int) -> tuple[int, int, int]:
    """(saved capacity, pos, size) of a saved replay, checked against ``capacity``: a buffer
    can be restored into a larger one only while it had not wrapped around (its transitions
    then keep their slots)."""
    old_cap = sd["actions"].shape[1]
    pos, size = int(sd["pos"]), int(sd["size"])
    require(old_cap <= capacity, f"checkpoint replay holds {old_cap} slots, more than "
            f"this run's capacity {capacity}")
    require(old_cap == capacity or size < old_cap or pos == 0,
            "cannot grow a replay buffer that has wrapped around; resume with the same steps")
    return old_cap, pos, size
