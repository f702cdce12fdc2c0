"""FrameStackReplay against RunReplay(obs_dtype=uint8) fed the same transitions.

The streams come from a real frame-stacking process (a stack shifts by one frame per step)
with same-step autoreset (``next_obs`` is the true final stack, the next ``obs`` a fresh
one), several kinds of episode start (zero padding as gymnasium's
``FrameStackObservation(padding_type="zero")``, the first frame repeated, unrelated non-zero
frames, and a resumed life whose stack continues), frames drawn partly from a small palette
so that accidental equalities are common, and occasional glitches (an unrelated obs or
next_obs stack): exactness must never depend on the data being well behaved. Both buffers
must agree on every stored slot after every add and on ``sample`` for the same generator.
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Iterator

import numpy as np
import pytest
import torch

from distalign.distributional.replay import FrameStackReplay, RunReplay
from distalign.errors import UserError

Step = tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]



def _stream(n_steps: int, n_runs: int, shape: tuple[int, int, int], seed: int, *,
            glitch: float = 0.03, fresh: float = 0.5, mean_len: float = 6.0,
            starts: tuple[str, ...] = ("zero", "repeat", "garbage", "resume")) -> Iterator[Step]:
    """R frame-stacking environments stepped together with same-step autoreset; run r's
    episodes last about ``mean_len * (r + 1)`` steps, so the runs reset at different times."""
    s, h, w = shape
    rng = np.random.default_rng(seed)
    palette = rng.integers(0, 256, (4, h, w), dtype=np.uint8)
    palette[0] = 0

    def frame() -> np.ndarray:
        if rng.random() < fresh:
            return rng.integers(0, 256, (h, w), dtype=np.uint8)
        return palette[rng.integers(len(palette))].copy()

    def random_stack() -> np.ndarray:
        return np.stack([frame() for _ in range(s)])

    def reset_stack(kind: str) -> np.ndarray:
        first = frame()
        if kind == "zero":
            pad = [np.zeros((h, w), np.uint8)] * (s - 1)
        elif kind == "repeat":
            pad = [first] * (s - 1)
        else:  # "garbage": a start that is not zero padded
            pad = [frame() for _ in range(s - 1)]
        return np.stack([*pad, first])

    def length(r: int) -> int:
        return 1 + int(rng.geometric(1.0 / (mean_len * (r + 1))))

    cur = [reset_stack("zero") for _ in range(n_runs)]
    left = [length(r) for r in range(n_runs)]
    for _ in range(n_steps):
        obs = np.stack(cur)
        nxt, term = [], []
        for r in range(n_runs):
            n = np.concatenate([cur[r][1:], frame()[None]])
            if rng.random() < glitch:
                n = random_stack()
            nxt.append(n)
            left[r] -= 1
            ended = left[r] <= 0
            term.append(float(ended and rng.random() < 0.7))  # else a truncation
            if ended:
                kind = str(rng.choice(starts))
                cur[r] = n.copy() if kind == "resume" else reset_stack(kind)
                left[r] = length(r)
            else:
                cur[r] = n
            if rng.random() < glitch:
                cur[r] = random_stack()
        yield (torch.from_numpy(obs), torch.from_numpy(rng.integers(0, 6, n_runs)),
               torch.from_numpy(rng.normal(size=n_runs).astype(np.float32)),
               torch.from_numpy(np.stack(nxt)), torch.tensor(term))


def _pair(n_runs: int, capacity: int, shape: tuple[int, int, int], **kw
          ) -> tuple[FrameStackReplay, RunReplay]:
    return (FrameStackReplay(n_runs, capacity, shape, **kw),
            RunReplay(n_runs, capacity, shape, False, obs_dtype=torch.uint8))


def _assert_invariants(fs: FrameStackReplay) -> None:
    """What exactness rests on, whatever the frames' content: every live slot's frame ids
    are still in the ring (the newest F ids) and within the reuse window of its write."""
    n = fs.size
    refs = fs.refs[:, :n]
    newest = torch.tensor(fs.allocated).view(-1, 1, 1)
    assert bool((refs < newest).all())
    assert bool((refs >= newest - fs.frames.shape[1]).all())
    assert bool((refs >= fs.alloc_start[:, :n, None] - fs.window).all())


def _assert_same(fs: FrameStackReplay, rr: RunReplay, seed: int = 0, batch: int = 7) -> None:
    """Every stored slot rebuilt exactly, and ``sample`` identical for one generator state."""
    assert (fs.size, fs.pos) == (rr.size, rr.pos)
    _assert_invariants(fs)
    idx = torch.arange(fs.size).expand(fs.n_runs, -1)
    obs, actions, rewards, next_obs, terminated = fs.gather(idx)
    n = fs.size
    assert torch.equal(obs, rr.obs[:, :n]) and torch.equal(next_obs, rr.next_obs[:, :n])
    assert torch.equal(actions, rr.actions[:, :n]) and torch.equal(rewards, rr.rewards[:, :n])
    assert torch.equal(terminated, rr.terminated[:, :n])
    g1, g2 = torch.Generator().manual_seed(seed), torch.Generator().manual_seed(seed)
    for x, y in zip(fs.sample(batch, g1), rr.sample(batch, g2), strict=True):
        assert x.dtype == y.dtype and x.shape == y.shape and x.is_contiguous()
        assert torch.equal(x, y)
    assert torch.equal(g1.get_state(), g2.get_state())


def _feed(bufs: tuple[FrameStackReplay | RunReplay, ...], steps: Iterable[Step]) -> None:
    for step in steps:
        for b in bufs:
            b.add(*step)


# (5, 7), (3, 6), (2, 6), (4, 6): frames of 35, 18, 12, 24 bytes, i.e. byte, int16, int32
# and int64 words in the comparisons.
@pytest.mark.parametrize(("shape", "capacity", "seed"), [
    ((4, 5, 7), 23, 0), ((4, 4, 6), 17, 1), ((2, 3, 6), 11, 2), ((1, 2, 6), 9, 3),
    ((4, 4, 6), 1, 4), ((3, 5, 7), 40, 5)])
def test_matches_run_replay_after_every_add(shape, capacity, seed):
    fs, rr = _pair(2, capacity, shape)
    for t, step in enumerate(_stream(260, 2, shape, seed)):
        fs.add(*step)
        rr.add(*step)
        _assert_same(fs, rr, seed=t)
    assert fs.pos == 260 % capacity  # wrapped around several times


def test_clean_stream_stores_one_frame_per_step():
    """Zero-padded episodes of 10 steps with distinct frames: a step stores next_obs's newest
    frame only, an episode start also its zero frame and first frame."""
    shape, n_steps = (4, 4, 6), 200
    fs, rr = _pair(1, 50, shape)
    rng = np.random.default_rng(7)
    stack = np.zeros(shape, np.uint8)
    stack[-1] = rng.integers(1, 256, shape[1:])
    starts = 1
    for t in range(n_steps):
        nxt = np.concatenate([stack[1:], rng.integers(1, 256, (1, *shape[1:]), np.uint8)])
        step = (torch.from_numpy(stack[None]), torch.zeros(1, dtype=torch.int64),
                torch.zeros(1), torch.from_numpy(nxt[None]), torch.tensor([float(t % 10 == 9)]))
        fs.add(*step)
        rr.add(*step)
        if t % 10 == 9 and t + 1 < n_steps:
            stack = np.zeros(shape, np.uint8)
            stack[-1] = rng.integers(1, 256, shape[1:])
            starts += 1
        else:
            stack = nxt
    _assert_same(fs, rr)
    assert fs.allocated == [n_steps + 2 * starts]


def test_static_screen_stores_one_frame():
    shape = (4, 3, 6)
    fs, rr = _pair(2, 8, shape)
    z = torch.zeros((2, *shape), dtype=torch.uint8)
    step = (z, torch.zeros(2, dtype=torch.int64), torch.zeros(2), z, torch.zeros(2))
    _feed((fs, rr), [step] * 30)
    _assert_same(fs, rr)
    assert fs.allocated == [1, 1]


def _keep_stream(n_steps: int, shape: tuple[int, int, int], seed: int, *,
                 break_prob: float = 0.0) -> Iterator[Step]:
    """One frame, ``keep``, held in stack position 0 forever while positions 1.. shift by one
    new frame a step (not a frame stack, but allowed): ``keep`` stays in use for ever longer
    while every step stores a frame. With ``break_prob``, a step's next_obs is unrelated
    (2S new frames) and the chain restarts."""
    s, h, w = shape
    rng = np.random.default_rng(seed)
    keep = rng.integers(0, 256, (1, h, w), np.uint8)

    def fresh(n: int) -> np.ndarray:
        return rng.integers(0, 256, (n, h, w), np.uint8)

    obs = np.concatenate([keep, fresh(s - 1)])
    zero = (torch.zeros(1, dtype=torch.int64), torch.zeros(1), torch.zeros(1))
    for _ in range(n_steps):
        if rng.random() < break_prob:
            nxt = fresh(s)
        else:
            nxt = np.concatenate([keep, obs[2:], fresh(1)]) if s > 1 else keep.copy()
        yield (torch.from_numpy(obs[None]), zero[0], zero[1], torch.from_numpy(nxt[None]),
               zero[2])
        obs = nxt if nxt[0].tobytes() == keep.tobytes() else np.concatenate([keep, nxt[1:]])


def test_long_lived_frame_is_stored_again_not_overwritten():
    """Reuse is bounded by the window: ``keep`` is stored again once it is ``window`` frames
    old, so the ring stays at its size; referencing its first copy forever would need a ring
    as long as the whole stream."""
    shape, capacity, n_steps = (4, 2, 6), 12, 300
    fs, rr = _pair(1, capacity, shape)
    n_frames = fs.frames.shape[1]
    for t, step in enumerate(_keep_stream(n_steps, shape, 3)):
        fs.add(*step)
        rr.add(*step)
        _assert_same(fs, rr, seed=t)
    assert fs.frames.shape[1] == n_frames
    # The first obs stores its 4 frames, then each next_obs 1 new frame; on top, `keep`
    # about every window steps (a re-store itself advances the count by one more).
    restored = fs.allocated[0] - (shape[0] + n_steps)
    assert n_steps // (fs.window + 1) <= restored <= n_steps // (fs.window - 1)


@pytest.mark.parametrize("seed", range(3))
def test_tight_ring_never_loses_a_live_frame(seed):
    """The ring grown to exactly what is needed (growth 1), on streams that keep a frame in
    use up to the window's edge, with bursts of 2S new frames: the safety bounds are met with
    no slack, so an off-by-one in them shows here."""
    shape, capacity = (4, 2, 4), 9
    fs, rr = _pair(1, capacity, shape, frame_reserve=0.01)
    fs.growth = 1.0
    for t, step in enumerate(_keep_stream(400, shape, seed, break_prob=0.1 * seed)):
        fs.add(*step)
        rr.add(*step)
        _assert_same(fs, rr, seed=t)
    assert fs.frames.shape[1] <= 2 * shape[0] * capacity + fs.window


def test_unrelated_stacks_grow_the_ring_exactly():
    """Worst case: every stack unrelated to the others (nothing shared) needs 2S frames per
    transition; the ring grows instead of overwriting live frames."""
    shape, capacity = (4, 4, 6), 30
    fs, rr = _pair(2, capacity, shape)
    n_frames = fs.frames.shape[1]
    for t, step in enumerate(_stream(150, 2, shape, 11, glitch=1.0, fresh=1.0)):
        fs.add(*step)
        rr.add(*step)
        if t % 5 == 0:
            _assert_same(fs, rr, seed=t)
    _assert_same(fs, rr)
    assert fs.frames.shape[1] > max(n_frames, 2 * shape[0] * (capacity - 1))


def test_small_reserve_grows_on_ordinary_data():
    shape = (4, 5, 7)
    fs, rr = _pair(2, 40, shape, frame_reserve=0.1)
    for t, step in enumerate(_stream(200, 2, shape, 12)):
        fs.add(*step)
        rr.add(*step)
        if t % 7 == 0:
            _assert_same(fs, rr, seed=t)
    _assert_same(fs, rr)


def _round_trip(sd: dict) -> dict:
    f = io.BytesIO()
    torch.save(sd, f)
    f.seek(0)
    return torch.load(f, weights_only=True)


@pytest.mark.parametrize("steps_before", [15, 57])  # before and after the first wrap (cap 23)
def test_state_dict_round_trip_same_capacity(steps_before):
    shape = (4, 5, 7)
    steps = list(_stream(140, 2, shape, 21))
    fs, rr = _pair(2, 23, shape)
    _feed((fs, rr), steps[:steps_before])
    restored = FrameStackReplay(2, 23, shape)
    restored.load_state_dict(_round_trip(fs.state_dict()))
    _assert_same(restored, rr)
    for t, step in enumerate(steps[steps_before:]):
        for b in (fs, rr, restored):
            b.add(*step)
        _assert_same(restored, rr, seed=t)
    assert restored.allocated == fs.allocated  # sharing went on across the resume
    assert torch.equal(restored.refs, fs.refs)


def test_state_dict_into_larger_buffer():
    shape = (4, 4, 6)
    steps = list(_stream(160, 2, shape, 22))
    fs, rr = _pair(2, 40, shape)
    _feed((fs, rr), steps[:40])  # full, pos back at 0: not yet overwritten
    big_fs, big_rr = _pair(2, 64, shape)
    big_fs.load_state_dict(_round_trip(fs.state_dict()))
    big_rr.load_state_dict(rr.state_dict())
    _assert_same(big_fs, big_rr)
    for t, step in enumerate(steps[40:]):
        big_fs.add(*step)
        big_rr.add(*step)
        _assert_same(big_fs, big_rr, seed=t)


def test_state_dict_refusals_match_run_replay():
    shape = (4, 4, 6)
    fs = FrameStackReplay(1, 10, shape)
    _feed((fs,), _stream(13, 1, shape, 23))  # wrapped
    with pytest.raises(UserError, match="wrapped around"):
        FrameStackReplay(1, 20, shape).load_state_dict(fs.state_dict())
    with pytest.raises(UserError, match="more than"):
        FrameStackReplay(1, 5, shape).load_state_dict(fs.state_dict())
    with pytest.raises(UserError, match="stacks of"):
        FrameStackReplay(1, 10, (2, 4, 6)).load_state_dict(fs.state_dict())
    with pytest.raises(UserError, match=r"\(stack, H, W\)"):
        FrameStackReplay(1, 10, (4, 6))


def test_pong_like_memory_per_transition():
    """Capacity 10_000 of (4, 84, 84) stacks, episodes of ~850 agent steps with zero-padded
    starts and same-step autoreset (Pong's shape of data): about 1.1 frames per transition
    against RunReplay's 8, and the last transitions still rebuilt exactly."""
    shape, capacity, n_steps = (4, 84, 84), 10_000, 10_300
    s, h, w = shape
    fs = FrameStackReplay(1, capacity, shape)
    n_frames = fs.frames.shape[1]
    rng = np.random.default_rng(5)

    def start() -> np.ndarray:
        st = np.zeros(shape, np.uint8)
        st[-1] = rng.integers(0, 256, (h, w), np.uint8)
        return st

    stack, left, recent = start(), 850, []
    a, r, te = torch.zeros(1, dtype=torch.int64), torch.zeros(1), torch.zeros(1)
    for t in range(n_steps):
        nxt = np.concatenate([stack[1:], rng.integers(0, 256, (1, h, w), np.uint8)])
        fs.add(torch.from_numpy(stack[None]), a, r, torch.from_numpy(nxt[None]), te)
        if t >= n_steps - 64:
            recent.append((t % capacity, stack, nxt))
        left -= 1
        stack, left = (start(), int(rng.integers(700, 1000))) if left == 0 else (nxt, left)
    assert fs.frames.shape[1] == n_frames  # no growth needed
    per_transition = fs.nbytes() / capacity
    frame = h * w
    print(f"\nFrameStackReplay: {per_transition:.0f} B/transition "
          f"({per_transition / frame:.3f} frames); RunReplay: {2 * s * frame + 16} B")
    assert per_transition < 1.15 * frame + 120
    idx = torch.tensor([[slot for slot, _, _ in recent]])
    obs, _, _, next_obs, _ = fs.gather(idx)
    assert np.array_equal(obs[0].numpy(), np.stack([o for _, o, _ in recent]))
    assert np.array_equal(next_obs[0].numpy(), np.stack([n for _, _, n in recent]))
