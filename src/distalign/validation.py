"""Value checks shared by every config dataclass, the CLI's option types and the entry points.

One validator instead of one ``require`` per option, so that a field added to any config is
covered the day it is added: :func:`check_config` reads the dataclass's own annotations and
refuses NaN and infinities in every float (also inside tuples), bools where an int is meant and
values of the wrong kind, each with one line naming the field. A field whose infinity means
something (the oracle teacher's ``beta = inf``) says so in its metadata (:data:`ALLOW_INF`).

The same module holds the other checks that would otherwise be copied around: seeds
(:data:`MAX_SEED`), torch devices, keyword arguments by their annotations (environment and MDP
options from the command line), and memory: :func:`check_memory` compares an estimate, made by
the code that will allocate, with the memory this process can still get, so that a run that
cannot fit is refused up front instead of dying in the allocator (or swapping for an hour).
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import inspect
import math
import os
from collections.abc import Callable, Iterable, Mapping
from numbers import Integral, Real
from typing import Any

from distalign.errors import UserError, require

#: Field metadata key: ``field(..., metadata={ALLOW_INF: True})`` lets +-inf through (NaN never).
ALLOW_INF = "allow_inf"
#: Seeds are 32-bit unsigned integers: what every generator underneath (numpy, torch, MinAtar,
#: the ALE, gymnasium) accepts, so one range holds for every environment.
MAX_SEED = 2**32 - 1
SEED_HELP = f"an integer in 0..2^32-1 ({MAX_SEED})"


# ----------------------------------------------------------------------------- kinds of value
def _is_bool(v: Any) -> bool:
    # numpy's bool (numpy.bool_), recognised without importing numpy
    return isinstance(v, bool) or type(v).__name__ in ("bool", "bool_")


def _is_int(v: Any) -> bool:
    return isinstance(v, Integral) and not _is_bool(v)


def is_int(v: Any) -> bool:
    """An integer (Python or numpy), not a bool."""
    return _is_int(v)


def _is_real(v: Any) -> bool:
    return isinstance(v, Real) and not _is_bool(v)


def _annotation(ann: Any) -> str:
    """An annotation as the text it was written as (``from __future__ import annotations``
    keeps them strings; a class or ``typing`` object is turned into the same text)."""
    if isinstance(ann, str):
        text = ann
    elif isinstance(ann, type):
        text = ann.__name__
    else:
        text = str(ann)
    text = text.replace("typing.", "").replace("NoneType", "None").strip()
    if text.startswith("Optional[") and text.endswith("]"):
        text = f"{text[len('Optional['):-1]} | None"
    return text


def _split_top(text: str, sep: str) -> list[str]:
    """``text`` split at ``sep`` outside brackets."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        depth += ch == "["
        depth -= ch == "]"
        if ch == sep and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    parts.append(cur.strip())
    return parts


def _fmt(v: Any) -> str:
    return repr(v) if isinstance(v, str) else str(v)


def check_value(value: Any, annotation: Any, name: str, allow_inf: bool = False) -> None:
    """Refuse ``value`` unless it is what ``annotation`` (``float``, ``int``, ``bool``,
    ``str``, ``tuple[...]``, ``X | None``) means; floats must be finite unless ``allow_inf``
    (NaN is never a setting). Unknown annotations only get the finiteness check."""
    _checker(_annotation(annotation))(value, name, allow_inf)


_Check = Callable[[Any, str, bool], None]


@functools.cache
def _checker(kind: str) -> _Check:
    """The check of one annotation, parsed once (configs are built in loops: a sweep's grid
    check builds one per setting)."""
    options = _split_top(kind, "|")
    if "None" in options:
        rest = _checker(" | ".join(o for o in options if o != "None"))

        def optional(v: Any, name: str, allow_inf: bool) -> None:
            if v is not None:
                rest(v, name, allow_inf)
        return optional
    if len(options) > 1:
        return _finite_anywhere
    if kind == "float":
        return _check_float
    if kind == "int":
        return _check_int
    if kind == "bool":
        return _check_bool
    if kind == "str":
        return _check_str
    if kind.startswith("tuple[") and kind.endswith("]"):
        inner = _split_top(kind[len("tuple["):-1], ",")
        if len(inner) == 2 and inner[1] == "...":
            each = _checker(inner[0])

            def homogeneous(v: Any, name: str, allow_inf: bool) -> None:
                if not isinstance(v, tuple | list):
                    raise UserError(f"{name} must be a sequence ({kind}), got {_fmt(v)}")
                for item in v:
                    each(item, f"{name} entries", allow_inf)
            return homogeneous
        checks = [_checker(a) for a in inner]

        def fixed(v: Any, name: str, allow_inf: bool) -> None:
            if not (isinstance(v, tuple | list) and len(v) == len(checks)):
                raise UserError(f"{name} must be a sequence of {len(checks)} ({kind}), "
                                f"got {_fmt(v)}")
            for item, check in zip(v, checks, strict=True):
                check(item, f"{name} entries", allow_inf)
        return fixed
    return _finite_anywhere


# (these run on every config built, so a message is formatted only when a check fails)
def _check_float(value: Any, name: str, allow_inf: bool) -> None:
    if type(value) is not float and not _is_real(value):
        raise UserError(f"{name} must be a number, got {_fmt(value)}")
    _finite(value, name, allow_inf)


def _check_int(value: Any, name: str, allow_inf: bool) -> None:
    if type(value) is not int and not _is_int(value):
        raise UserError(f"{name} must be an integer, got {_fmt(value)}")


def _check_bool(value: Any, name: str, allow_inf: bool) -> None:
    if type(value) is not bool and not _is_bool(value):
        raise UserError(f"{name} must be true or false, got {_fmt(value)}")


def _check_str(value: Any, name: str, allow_inf: bool) -> None:
    if not isinstance(value, str):
        raise UserError(f"{name} must be a string, got {_fmt(value)}")


def _finite(value: Any, name: str, allow_inf: bool) -> None:
    v = float(value)
    if math.isfinite(v):
        return
    if math.isnan(v):
        raise UserError(f"{name} must be a {'' if allow_inf else 'finite '}number, got {v}")
    if not allow_inf:
        raise UserError(f"{name} must be a finite number, got {v}")


def _finite_anywhere(value: Any, name: str, allow_inf: bool) -> None:
    if isinstance(value, Real) and not _is_bool(value) and not _is_int(value):
        _finite(value, name, allow_inf)
    elif isinstance(value, tuple | list):
        for item in value:
            _finite_anywhere(item, f"{name} entries", allow_inf)


@functools.cache
def _field_checks(cls: type) -> tuple[tuple[str, _Check, bool], ...]:
    return tuple((f.name, _checker(_annotation(f.type)), bool(f.metadata.get(ALLOW_INF)))
                 for f in dataclasses.fields(cls)
                 if f.name != "device")  # a torch.device is as good as its name: check_device


def check_config(obj: Any, prefix: str = "") -> None:
    """Check every field of the dataclass ``obj`` against its annotation (see
    :func:`check_value`); messages read ``<prefix><field> must ...``. Call it first in
    ``__post_init__``: the range checks after it may then assume numbers are numbers."""
    for name, check, allow_inf in _field_checks(type(obj)):
        check(getattr(obj, name), prefix + name, allow_inf)


# ------------------------------------------------------------------------------------ seeds
def check_seed(seed: Any, name: str = "seed") -> int:
    """``seed`` as an int if it is one in 0..2^32-1, else one UserError line."""
    require(_is_int(seed) and 0 <= int(seed) <= MAX_SEED,
            f"{name} must be {SEED_HELP}, got {_fmt(seed)}")
    return int(seed)


def check_seeds(seeds: Iterable[Any], name: str = "seed") -> list[int]:
    return [check_seed(s, name) for s in seeds]


# ---------------------------------------------------------------------------------- devices
def check_device(device: Any, name: str = "device") -> str:
    """The canonical name of a usable torch device, else one line saying why not: an
    unparsable name, or an accelerator this machine does not have (``cuda`` without a GPU,
    ``cuda:3`` on a 2-GPU machine)."""
    if device == "cpu":
        return "cpu"  # the common case, without importing torch's device machinery
    import torch

    require(isinstance(device, str | torch.device),
            f"{name} must be a device name such as cpu or cuda:0, got {_fmt(device)}")
    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise UserError(f"unknown torch {name} {str(device)!r}; use cpu, cuda, cuda:<index> "
                        "or mps") from None
    if dev.type == "cpu":
        return str(dev)
    backend = {"mps": getattr(torch.backends, "mps", None)}.get(dev.type,
                                                                 getattr(torch, dev.type, None))
    available = getattr(backend, "is_available", None)
    require(callable(available) and available(),
            f"{name} {str(device)!r} is not available on this machine (torch sees no "
            f"{dev.type} device); use cpu")
    count = getattr(backend, "device_count", None)
    if dev.index is not None and callable(count):
        n = int(count())
        require(dev.index < n, f"{name} {str(device)!r} does not exist: this machine has {n} "
                               f"{dev.type} device(s), 0..{n - 1}")
    return str(dev)


# -------------------------------------------------------------------------- keyword options
def check_kwargs(fn: Callable, kwargs: Mapping[str, Any], what: str,
                 fixed: Iterable[str] = (), extra: Mapping[str, Any] | None = None) -> None:
    """Refuse keyword arguments ``fn`` does not take, or whose value does not match the
    parameter's annotation (or its default's type where it has no annotation), before ``fn``
    runs: ``--env-arg right_modes=5`` should be one line naming ``right_modes``, not a
    TypeError deep inside a constructor. ``fixed`` names parameters the caller sets itself
    (not settable here); ``extra`` adds parameters ``fn`` passes on (name -> annotation)."""
    fixed = set(fixed)
    try:
        params = dict(inspect.signature(fn).parameters)
    except (TypeError, ValueError):  # a builtin without a signature: nothing to check by
        return
    takes_any = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    known = {n: p for n, p in params.items()
             if p.kind in (inspect.Parameter.POSITIONAL_OR_KEYWORD,
                           inspect.Parameter.KEYWORD_ONLY) and n not in fixed and n != "self"}
    annotations = {n: p.annotation for n, p in known.items()}
    for n, p in known.items():
        if p.annotation is inspect.Parameter.empty:
            default = p.default
            annotations[n] = (type(default).__name__ if isinstance(default, bool | int | float
                                                                    | str) else None)
    annotations.update(extra or {})
    for key, value in kwargs.items():
        require(key not in fixed, f"{what}: {key!r} is set by its own option, not here")
        if key not in annotations:
            require(takes_any, f"{what}: unknown argument {key!r}; known: "
                               f"{', '.join(sorted(annotations)) or 'none'}")
            continue
        ann = annotations[key]
        if ann is not None and ann is not inspect.Parameter.empty:
            check_value(value, ann, f"{what}: {key}")


# ----------------------------------------------------------------------------------- memory
def format_bytes(n: float) -> str:
    """1536 -> '1.5 KiB'."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"):
        if abs(n) < 1024 or unit == "EiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")


def _cgroup_room() -> int | None:
    """Bytes left under this process's cgroup memory limit (containers), if it has one:
    /proc/meminfo shows the host's memory there, not the container's."""
    for limit_file, usage_file in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                                   ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                                    "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        try:
            with open(limit_file) as f:
                limit = f.read().strip()
            with open(usage_file) as f:
                usage = int(f.read().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) < 2**60:  # "max" or v1's "unlimited" 2^63-4096
            return max(0, int(limit) - usage)
    return None


def available_memory() -> int | None:
    """Bytes of memory a new allocation can still get without swapping: MemAvailable from
    /proc/meminfo (or psutil's equivalent, or free physical pages where neither exists),
    capped by the cgroup limit; None where nothing can tell."""
    room = None
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    room = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError, IndexError):
        pass
    if room is None:
        try:
            import psutil

            room = int(psutil.virtual_memory().available)
        except Exception:  # noqa: BLE001 - not installed, or no answer on this platform
            try:
                room = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
            except (ValueError, OSError, AttributeError):
                room = None
    cg = _cgroup_room()
    if cg is not None:
        room = cg if room is None else min(room, cg)
    return room


def check_memory(needed: int, what: str, parts: Mapping[str, int] | None = None,
                 device: str = "cpu") -> None:
    """Refuse, with the estimate and what is available, when ``needed`` bytes cannot fit.

    ``what`` names the run (``"this train run"``), ``parts`` breaks the estimate down for the
    message. On a CUDA ``device`` the comparison is with that GPU's free memory. Where the
    available memory cannot be read nothing is refused (the allocator will say)."""
    needed = int(needed)
    where = "available"
    if device != "cpu" and str(device).startswith("cuda"):
        import torch

        try:
            free, _ = torch.cuda.mem_get_info(torch.device(device))
        except (RuntimeError, AssertionError):
            return
        room: int | None = int(free)
        where = f"free on {device}"
    else:
        room = available_memory()
    if room is None or needed <= room:
        return
    detail = ""
    if parts:
        detail = " (" + ", ".join(f"{k} {format_bytes(v)}" for k, v in parts.items() if v) + ")"
    raise UserError(f"{what} needs about {format_bytes(needed)} of memory{detail} but only "
                    f"{format_bytes(room)} is {where}; reduce its size")


# ------------------------------------------------------------------------- argparse types
def _parse_float(text: str, allow_inf: bool) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid float value: {text!r}") from None
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise argparse.ArgumentTypeError(
            f"expected {'a' if allow_inf else 'a finite'} number, got {text!r}")
    return v


def finite_float(text: str) -> float:
    """argparse type: a float that is a number (``inf`` and ``nan`` cannot be settings)."""
    return _parse_float(text, allow_inf=False)


def float_or_inf(text: str) -> float:
    """argparse type for the few settings where infinity means something: NaN refused."""
    return _parse_float(text, allow_inf=True)


def seed_arg(text: str) -> int:
    """argparse type of every ``--seed``: an integer in 0..2^32-1."""
    try:
        v = int(text)
    except ValueError:
        v = None
    if v is None or not 0 <= v <= MAX_SEED:
        raise argparse.ArgumentTypeError(f"expected a seed, {SEED_HELP}, got {text!r}")
    return v
