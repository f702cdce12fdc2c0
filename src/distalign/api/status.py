"""``distalign status OUT``: where a run directory stands, read without touching it.

Long studies run for hours in the background and are resumed by rerunning their command, so
the question a user keeps asking is "is it still going, and how far has it got?". The
answer is on disk already: ``OUT/run.json`` (:mod:`distalign.rundir`) says what made the
directory, the lock file says whether a process holds it, the study parts say which jobs
are done (and their ``.running`` markers which are being computed), and each checkpoint
says how many steps its run has taken. This module reads them and nothing else: it never
takes the directory's lock (taking it, even for a moment, could make a run that starts at
that moment fail as "in use"), never writes, and reports a damaged checkpoint as a line
instead of failing the whole report.

Whether the run is alive is read from ``/proc/locks`` on Linux (the flock on
``OUT/.distalign.lock`` is held exactly as long as the run lives, however it ended). Where
that file cannot be read, the recorded pid is checked instead, which can be fooled by a
reused pid; the report says which of the two it used.
"""

from __future__ import annotations

import json
import math
import os
import socket
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from distalign.errors import UserError
from distalign.integrity import first_line
from distalign.rundir import LOCK_NAME, RECORD_NAME, _read_record

__all__ = ["format_status", "run_status"]

# the checkpoint kinds this report can read progress from: their writers' CHECKPOINT_KIND,
# spelled out because importing pebble or online needs the metaworld extra (a test holds
# them equal)
TRAIN, PEBBLE, ONLINE = "train checkpoint", "PEBBLE checkpoint", "online PPL checkpoint"
# the training statistic of the MinAtar and Pong controls (Young & Tian's, Lapan's)
LAST_EPISODES = 100
# the study's list of its jobs beside its parts (experiments.common.JOBS_NAME; spelled out so
# that the report imports no study code; a test holds them equal), and how many of the
# unfinished jobs the report names
JOBS = "jobs.json"
SHOWN_TO_GO = 4
# beside a part while a process computes its job (experiments.common.RUNNING_SUFFIX)
RUNNING = ".running"


def _lock_holder(lock: Path) -> int | None | bool:
    """The pid holding the flock on ``lock`` (from ``/proc/locks``), None when nobody holds
    it, False when ``/proc/locks`` cannot tell (another OS, or the file is unreadable)."""
    try:
        st = lock.stat()
    except OSError:
        return None
    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return False
    dev = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
    for line in lines:
        f = line.split()
        if len(f) >= 6 and f[1] == "FLOCK" and f[5] == dev:
            return int(f[4]) if f[4].isdigit() else -1
    return None


def _pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _liveness(out: Path, record: dict) -> dict:
    """``state`` (running / finished / failed / interrupted / stopped) and how it was read."""
    recorded = record.get("status")
    holder = _lock_holder(out / LOCK_NAME)
    if holder is False:  # no /proc/locks: fall back to the recorded pid on this host
        same_host = record.get("host") == socket.gethostname()
        alive = same_host and _pid_alive(record.get("pid"))
        if recorded == "running" and not same_host:
            return {"state": "unknown", "pid": record.get("pid"), "via": "record",
                    "note": f"recorded as running on host {record.get('host')!r}, which "
                            "cannot be checked from here"}
        holder, via = (record.get("pid") if alive else None), "pid"
    else:
        via = "lock"
    if holder is not None:
        return {"state": "running", "pid": holder, "via": via}
    if recorded == "running":  # the record was never closed: the process died
        return {"state": "stopped", "pid": record.get("pid"), "via": via,
                "note": "its process is gone (killed, or the machine restarted); rerun its "
                        "command into this directory to resume"}
    if recorded in ("failed", "interrupted"):
        return {"state": str(recorded), "pid": record.get("pid"), "via": via,
                "note": "rerun its command into this directory to resume"}
    return {"state": str(recorded), "pid": record.get("pid"), "via": via}


def _mean(values: list[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else None


def _train_progress(payload: dict) -> dict:
    """Step, length, training-return statistic and last evaluation of a chapter-3 run (all
    of a batched run's seeds: its counters are shared)."""
    runs = payload["episodes"]  # per run, rows (step, return) of its finished episodes
    info: dict[str, Any] = {"step": int(payload["agent"]["t"]),
                            "total": int(payload["actions"].shape[0]), "runs": len(runs),
                            "episodes": int(sum(e.shape[0] for e in runs)),
                            "seconds": float(payload["seconds"])}
    started = [e[-LAST_EPISODES:, 1].tolist() for e in runs if e.shape[0]]
    recent = [m for m in map(_mean, started) if m is not None]
    if recent:
        info["train_return"] = sum(recent) / len(recent)
        info["window"] = min(len(r) for r in started)
    evals = payload.get("evals")
    if evals is not None and evals.shape[0]:
        rows = evals.tolist()
        info["evals"] = [(int(r[0]), _mean(r[1:])) for r in rows]  # mean over the runs
        info["eval_step"], info["eval"] = info["evals"][-1]
        if len(runs) > 1:  # a batched cell: its lowest and highest run, where one collapses
            info["eval_ranges"] = [_range(r[1:]) for r in rows]
    return info


def _range(values: list[float]) -> tuple[float, float] | None:
    finite = [v for v in values if math.isfinite(v)]
    return (min(finite), max(finite)) if finite else None


def _preference_progress(path: Path, kind: str, payload: dict) -> dict:
    """Step, queries, work time and last success of a PEBBLE or online-PPL run. PEBBLE keeps
    its counters at the top of the payload and its evaluations in ``history``; online PPL
    keeps both in ``st``. A study's own scores (``CKPT.evals.json``) come first."""
    from distalign.experiments.ppl_online import read_evals

    if kind == PEBBLE:
        counters, history, feedback = payload, payload["history"], "total_feedback"
    else:
        counters = history = payload["st"]
        feedback = "feedback"
    steps, success = read_evals(path)
    if not steps:
        steps, success = history["eval_steps"], history["eval_success"]
    info: dict[str, Any] = {"step": int(counters["step"]), "feedback": int(counters[feedback]),
                            "seconds": float(counters["seconds"])}
    if isinstance(payload.get("total_steps"), int):  # written since status could read it
        info["total"] = payload["total_steps"]
    if steps:
        info["evals"] = [(int(t), float(v)) for t, v in zip(steps, success, strict=True)]
        info["eval_step"], info["eval"] = info["evals"][-1]
    return info


def _job_list(path: Path) -> list[str] | None:
    """The job keys a study wrote beside its parts (``experiments.common``), or None when
    the file is unreadable or not such a list: the report then counts parts only."""
    try:
        keys = json.loads(path.read_text())["jobs"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    ok = isinstance(keys, list) and all(isinstance(k, str) and "/" not in k for k in keys)
    return keys if ok else None


def _parts_line(done: int, planned: int | None, to_go: list[str],
                running: Sequence[str] = ()) -> str:
    """``3 of 4 finished; to go: a (running), b`` (a few names, then how many more; the
    running ones first)."""
    if planned is None:
        return f"{done} finished"
    line = f"{done} of {planned} finished"
    if to_go:
        busy = [k for k in to_go if k in running]
        to_go = busy + [k for k in to_go if k not in running]
        shown = ", ".join(k + (" (running)" if k in running else "")
                          for k in to_go[:SHOWN_TO_GO])
        more = len(to_go) - SHOWN_TO_GO
        line += f"; to go: {shown}" + (f" and {more} more" if more > 0 else "")
    return line


def _marker_alive(path: Path) -> bool:
    """Whether a job's running marker names a live process on this host (a marker from
    another host, or one that cannot be read, does not count)."""
    try:
        held = json.loads(path.read_text())
        return held.get("host") == socket.gethostname() and _pid_alive(held.get("pid"))
    except (OSError, ValueError, AttributeError):
        return False


def _mtime(path: Path) -> float | None:
    try:
        return path.stat().st_mtime
    except OSError:  # gone since it was listed: a finished cell removes its checkpoint
        return None


def _checkpoint(path: Path) -> dict | None:
    """One checkpoint's progress, or ``error`` with the one line that says why not; None
    when the file went away while the report was being made."""
    from distalign.integrity import read_checked

    saved = _mtime(path)
    if saved is None:
        return None
    info: dict[str, Any] = {"file": path.name, "saved": saved}
    try:
        kind, payload = read_checked(path, (TRAIN, PEBBLE, ONLINE), map_location="cpu")
        info.update(_train_progress(payload) if kind == TRAIN
                    else _preference_progress(path, kind, payload))
        since = payload.get("since")  # (step, seconds) where the latest stretch began
        if since is not None and len(since) == 2:
            info["since_step"], info["since_seconds"] = int(since[0]), float(since[1])
        info["kind"] = kind
    except UserError as e:
        if not path.exists():
            return None
        info["error"] = str(e)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError) as e:
        info["error"] = f"{path} does not hold the progress this report reads ({first_line(e)})"
    return info


def run_status(out: str | os.PathLike) -> dict:
    """What made ``out``, whether it is running, its finished parts and, per checkpoint, the
    steps taken and the latest scores. Raises :class:`UserError` only when ``out`` is not a
    run directory (no readable ``run.json``)."""
    out = Path(out)
    record = _read_record(out / RECORD_NAME)
    if record is None:
        why = "does not exist" if not out.exists() else f"has no readable {RECORD_NAME}"
        raise UserError(f"{out} is not a distalign run directory (it {why})")
    parts = {p: _mtime(p) for p in sorted(out.rglob("parts/*.npz"))}
    parts = {p: t for p, t in parts.items() if t is not None}
    groups: dict[str, int] = {}
    for p in parts:
        key = str(p.parent.relative_to(out))
        groups[key] = groups.get(key, 0) + 1
    planned = {str(f.parent.relative_to(out)): keys for f in sorted(out.rglob(f"parts/{JOBS}"))
               if (keys := _job_list(f)) is not None}
    to_go = {folder: [k for k in keys if not (out / folder / f"{k}.npz").exists()]
             for folder, keys in planned.items()}
    for folder in planned:
        groups.setdefault(folder, 0)
    alive = _liveness(out, record)
    running = {folder: [k for k in keys if alive["state"] == "running"
                        and _marker_alive(out / folder / f"{k}{RUNNING}")]
               for folder, keys in to_go.items()}
    ckpts = sorted({*out.glob("checkpoint.pt"), *out.rglob("checkpoints/*.pt")})
    config = record.get("config") if isinstance(record.get("config"), dict) else {}
    return {"out": str(out), "kind": record["kind"], "preset": config.get("preset"),
            "config_hash": record.get("config_hash"), "started": record.get("started"),
            "ended": record.get("ended"), "host": record.get("host"),
            **alive, "parts": groups,
            "planned": {f: len(k) for f, k in planned.items()}, "to_go": to_go,
            "running": running,
            "last_part": max(parts.values(), default=None),
            "checkpoints": [c for c in map(_checkpoint, ckpts) if c is not None]}


def _span(seconds: float) -> str:
    s = max(0, int(seconds))
    return f"{s} s" if s < 120 else f"{s // 60} min" if s < 7200 else f"{s / 3600:.1f} h"


def _ago(t: float, now: float) -> str:
    return f"{time.strftime('%Y-%m-%d %H:%M', time.localtime(t))} ({_span(now - t)} ago)"


def _progress(c: dict) -> str:
    if "error" in c:
        return f"cannot read: {c['error']}"
    step = f"step {c['step']:,}"
    if "total" in c:
        step += f" of {c['total']:,} ({100 * c['step'] / max(c['total'], 1):.0f} %)"
    bits = [step]
    if "train_return" in c:
        runs = f"{c['runs']} runs" if c["runs"] > 1 else "1 run"
        bits.append(f"training return {c['train_return']:.1f} (mean of the last "
                    f"{c['window']} episodes, {runs}; {c['episodes']:,} episodes so far)")
    if c.get("feedback"):
        bits.append(f"{c['feedback']:,} queries")
    if c.get("eval") is not None:
        name = "evaluation" if c.get("kind") == TRAIN else "success"
        bits.append(f"last {name} {c['eval']:.3g} at step {c['eval_step']:,}")
    if c.get("seconds", 0) > 0 and c["step"] > 0:
        bits.append(_rate(c))
    return "; ".join(bits)


def _rate(c: dict) -> str:
    """Steps/s over the whole run and, where the checkpoint says where its latest stretch
    began (its ``since``; older checkpoints lack it), over that stretch. The time to go comes
    from the latest rate when there is one: the whole run's average carries every earlier
    pause and slow spell."""
    per_s = c["step"] / c["seconds"]
    rate = f"{per_s:.3g} steps/s over its {_span(c['seconds'])} of work"
    d_step = c["step"] - c.get("since_step", c["step"])
    d_sec = c["seconds"] - c.get("since_seconds", c["seconds"])
    if 0 < d_step < c["step"] and d_sec > 0:  # a stretch from step 0 is the whole run
        per_s = d_step / d_sec
        rate += f", {per_s:.3g} over its last {d_step:,} steps"
    if "total" in c and c["total"] > c["step"]:
        # warm-up steps without updates make a rate that spans them optimistic
        rate += f", about {_span((c['total'] - c['step']) / per_s)} to go"
    return rate


def _evals_line(evals: list[tuple[int, float | None]],
                ranges: list[tuple[float, float] | None] | None = None) -> str:
    """``evaluations (step: score): 10,000: -150 · 20,000: -98.1 · ...``: a run's curve so
    far, ``-`` where a score is missing. With ``ranges`` (a batched cell's lowest and
    highest run at each evaluation): ``20,000: -98.1 (-210…12.5)``, so that one seed's
    collapse is not hidden in the mean."""
    def cell(i: int, t: int, v: float | None) -> str:
        text = f"{t:,}: " + ("-" if v is None or not math.isfinite(v) else f"{v:.3g}")
        if ranges is not None and ranges[i] is not None:
            text += f" ({ranges[i][0]:.3g}…{ranges[i][1]:.3g})"
        return text

    head = "score" if ranges is None else "mean (lowest…highest run)"
    return f"    evaluations (step: {head}): " + " · ".join(
        cell(i, t, v) for i, (t, v) in enumerate(evals))


def format_status(s: dict, now: float | None = None, evals: bool = False) -> str:
    """The report of :func:`run_status` as lines of text (what ``distalign status`` prints);
    ``evals`` adds each checkpoint's evaluations so far (``status --evals``): the learning
    curve of a run that has not written its results yet."""
    now = time.time() if now is None else now
    head = s["kind"] + (f" (preset {s['preset']})" if s.get("preset") else "")
    state = s["state"]
    if state == "running":
        state += f" (pid {s['pid']}" + (", by its lock" if s["via"] == "lock"
                                         else ", by its recorded pid") + ")"
    lines = [f"{s['out']}: {head}", f"  status: {state}"
             + (f": {s['note']}" if s.get("note") else ""),
             f"  started {s['started']}" + (f", ended {s['ended']}" if s.get("ended") else "")
             + (f" on {s['host']}" if s.get("host") else "")]
    for folder, n in s["parts"].items():
        lines.append(f"  {folder}/: " + _parts_line(n, s.get("planned", {}).get(folder),
                                                    s.get("to_go", {}).get(folder, []),
                                                    s.get("running", {}).get(folder, [])))
    if s["parts"] and s["last_part"] is not None:
        lines.append(f"  last part finished {_ago(s['last_part'], now)}")
    for c in s["checkpoints"]:
        lines.append(f"  {c['file']}: {_progress(c)}; saved {_ago(c['saved'], now)}")
        if evals and c.get("evals"):
            lines.append(_evals_line(c["evals"], c.get("eval_ranges")))
    if not s["parts"] and not s["checkpoints"]:
        lines.append("  no parts or checkpoints yet")
    return "\n".join(lines) + "\n"
