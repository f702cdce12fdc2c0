"""The model file: what ``model.save(path)`` writes and ``Cls.load(path)`` reads back.

One file (``model.pt``; ``distalign train`` / ``fit`` / ``online`` write it into ``--out``)
written by :func:`distalign.integrity.save_checked`, atomically, with a content digest. Its
payload holds only tensors and one JSON string, so it is read with
``torch.load(weights_only=True)`` and never unpickles code:

* ``meta_json``: ``format`` (``"distalign-model"``), ``format_version`` (1),
  ``distalign_version`` (the library that wrote it), ``torch_version``, ``class`` (``PQR``,
  ``PPL``, ...), ``algo`` (``pqr``, ``ppl``, ...), ``config`` (the resolved config
  dataclass, every field), ``observation_space`` and ``action_space`` (type, shape or size,
  dtype, bounds when uniform), ``env`` (the id it was trained on, when it was given as one),
  ``env_kwargs``, ``seed``, ``steps`` and a class-specific ``extra``;
* ``weights``: ``{module name: {parameter name: tensor}}``, on the CPU.

Loading refuses, each in one line naming the file (:class:`ModelFileError`, exit status 2 in
the CLI): a path with no model, an unreadable, truncated, pickled or corrupted file (the
digest), a file that is not a model, a model written by another distalign version, a model of
another class than asked for, and -- when an environment is given -- one whose observation or
action space differs from the model's.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from distalign import __version__, integrity
from distalign.errors import UserError

KIND = "distalign model"
FORMAT = "distalign-model"
FORMAT_VERSION = 1
FILE_NAME = "model.pt"


class ModelFileError(UserError):
    """A model file that cannot be used here: missing, damaged, foreign, from another
    distalign version, of another learner or for another environment (one line)."""


def model_path(path: str | Path) -> Path:
    """``path`` itself, or ``path/model.pt`` when ``path`` is a directory (a run's ``--out``)."""
    p = Path(path)
    return p / FILE_NAME if p.is_dir() else p


# ----------------------------------------------------------------------------------- spaces

def space_to_dict(space: Any) -> dict[str, Any]:
    """A JSON description of a Discrete or Box space (enough to rebuild it and to compare)."""
    from gymnasium import spaces

    if isinstance(space, spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, spaces.Box):
        def bound(a: np.ndarray) -> float | None:
            flat = np.asarray(a).ravel()
            if flat.size and np.all(flat == flat[0]) and np.isfinite(flat[0]):
                return float(flat[0])
            return None
        return {"type": "Box", "shape": [int(d) for d in space.shape],
                "dtype": np.dtype(space.dtype).name, "low": bound(space.low),
                "high": bound(space.high)}
    raise UserError(f"cannot save a model for a {type(space).__name__} space; models take "
                    "Discrete or Box spaces")


def space_from_dict(d: dict[str, Any]) -> Any:
    """The space :func:`space_to_dict` described (non-uniform bounds become unbounded)."""
    from gymnasium import spaces

    if d["type"] == "Discrete":
        return spaces.Discrete(int(d["n"]), start=int(d.get("start", 0)))
    dtype = np.dtype(d["dtype"])
    if np.issubdtype(dtype, np.integer):
        info = np.iinfo(dtype)
        lo, hi = info.min, info.max
    else:
        lo, hi = -np.inf, np.inf
    low = d["low"] if d.get("low") is not None else lo
    high = d["high"] if d.get("high") is not None else hi
    return spaces.Box(low=low, high=high, shape=tuple(d["shape"]), dtype=dtype)


def space_text(d: dict[str, Any]) -> str:
    if d["type"] == "Discrete":
        return f"Discrete({d['n']})"
    return f"Box{tuple(d['shape'])} {d['dtype']}"


def same_space(a: dict[str, Any], b: dict[str, Any]) -> bool:
    """Whether a model made for space ``a`` can run on space ``b``: same type and size, and
    for boxes the same dtype unless both are floating point (uint8 frames are stored and
    scaled as frames); bounds do not matter to a network."""
    if a["type"] != b["type"]:
        return False
    if a["type"] == "Discrete":
        return a["n"] == b["n"] and a.get("start", 0) == b.get("start", 0)
    floats = all(np.issubdtype(np.dtype(x["dtype"]), np.floating) for x in (a, b))
    return list(a["shape"]) == list(b["shape"]) and (floats or a["dtype"] == b["dtype"])


def check_spaces(meta: dict[str, Any], observation_space: Any, action_space: Any,
                 where: str) -> None:
    """One line unless the environment's spaces are the ones the model was made for."""
    for what, key, space in (("observation", "observation_space", observation_space),
                             ("action", "action_space", action_space)):
        have = space_to_dict(space)
        if not same_space(meta[key], have):
            raise ModelFileError(f"{where} was made for {what} space {space_text(meta[key])}; "
                                 f"this environment has {space_text(have)}")


# ------------------------------------------------------------------------------ read, write

@dataclass
class ModelFile:
    path: Path
    meta: dict[str, Any]
    weights: dict[str, dict[str, Any]]


def save_model(path: str | Path, meta: dict[str, Any], weights: dict[str, dict[str, Any]]
               ) -> Path:
    """Write a model file atomically (``path`` or ``path/model.pt`` for a directory); returns
    the file written."""
    import torch

    p = Path(path)
    if p.is_dir():
        p = p / FILE_NAME
    full = {"format": FORMAT, "format_version": FORMAT_VERSION,
            "distalign_version": __version__, "torch_version": torch.__version__, **meta}
    # allow_nan: a few settings mean something at infinity (the oracle teacher's beta = inf);
    # Python's json reads its Infinity back
    text = json.dumps(full, sort_keys=True)
    cpu = {m: {k: v.detach().cpu().contiguous() for k, v in sd.items()}
           for m, sd in weights.items()}
    integrity.save_checked(p, {"meta_json": text, "weights": cpu}, KIND,
                           integrity.config_hash(full))
    return p


def read_model(path: str | Path) -> ModelFile:
    """A model file's meta and weights, checked (see the module docstring)."""
    p = model_path(path)
    if not p.exists():
        raise ModelFileError(f"no model at {path} (expected a model file, or a run directory "
                             f"holding {FILE_NAME})")
    try:
        payload = integrity.load_checked(p, KIND, map_location="cpu")
    except UserError as e:
        raise ModelFileError(str(e)) from None
    try:
        meta = json.loads(payload["meta_json"])
        weights = payload["weights"]
        ok = (isinstance(meta, dict) and meta.get("format") == FORMAT
              and isinstance(weights, dict))
    except (KeyError, TypeError, ValueError):
        ok = False
    if not ok:
        raise ModelFileError(f"{p} is not a distalign model file")
    if meta.get("format_version") != FORMAT_VERSION:
        raise ModelFileError(f"{p} has model format {meta.get('format_version')!r}; this "
                             f"distalign reads format {FORMAT_VERSION}")
    if meta.get("distalign_version") != __version__:
        raise ModelFileError(f"{p} was saved by distalign {meta.get('distalign_version')}; "
                             f"this is distalign {__version__}: load it with that version or "
                             "train it again")
    return ModelFile(p, meta, weights)


def unfit(mf: ModelFile, e: BaseException) -> ModelFileError:
    """A checked model file whose content does not fit its own config (a missing key, a
    tensor of another shape): one line."""
    return ModelFileError(str(integrity.unfit(mf.path, KIND, e)))


# ------------------------------------------------------------------------------ the classes

#: class name -> class, for every model class that can be saved (filled by :func:`register`)
CLASSES: dict[str, type] = {}


def register(cls: type) -> type:
    CLASSES[cls.__name__] = cls
    return cls


class SavedModel:
    """What every saveable model shares: ``save(path)`` and ``Cls.load(path)``.

    Subclasses give ``_meta()`` (their entries of the file's meta: ``algo``, ``config``,
    spaces, ...), ``_weights()`` and ``_from_file(model_file, **options)``."""

    def _meta(self) -> dict[str, Any]:
        raise NotImplementedError

    def _weights(self) -> dict[str, dict[str, Any]]:
        raise NotImplementedError

    @classmethod
    def _from_file(cls, mf: ModelFile, **options: Any) -> SavedModel:
        raise NotImplementedError

    def save(self, path: str | Path) -> Path:
        """Write the model to ``path`` (a file, or ``path/model.pt`` if ``path`` is a
        directory), atomically; returns the file written."""
        return save_model(path, {"class": type(self).__name__, **self._meta()},
                          self._weights())

    @classmethod
    def load(cls, path: str | Path, **options: Any) -> Any:
        """The model saved at ``path`` (a file, or a directory holding ``model.pt``). On a
        subclass (``PQR.load``) the file must hold that kind of model; ``SavedModel.load``
        and :func:`distalign.load` take any."""
        mf = read_model(path)
        name = mf.meta.get("class")
        target = CLASSES.get(name) if isinstance(name, str) else None
        if target is None:
            raise ModelFileError(f"{mf.path} holds a model of unknown class {name!r}")
        if not issubclass(target, cls):
            raise ModelFileError(f"{mf.path} holds a model of class {name}, not {cls.__name__} "
                                 f"(load it with {name}.load or distalign.load)")
        try:
            return target._from_file(mf, **options)
        except ModelFileError:
            raise
        except UserError as e:
            raise ModelFileError(f"{mf.path}: {e}") from None
        except (KeyError, RuntimeError, ValueError, TypeError, IndexError) as e:
            raise unfit(mf, e) from None


def load(path: str | Path, **options: Any) -> Any:
    """Any model file, as the object of the class that saved it."""
    return SavedModel.load(path, **options)
