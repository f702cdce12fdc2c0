"""distalign: the algorithms of "A Distributional Perspective on Human-Aligned Decision
Making under Uncertainty", implemented to the equation and checked against exact ground truth.

The learners are one import away (``from distalign import PQR, evaluate``); they are loaded on
first use, so ``import distalign`` and the command line stay fast."""

from __future__ import annotations

__version__ = "0.1.0"

_API = ("BC", "CPL", "DLTV", "DPO", "IQN", "LSVIUCB", "PDLTV", "PEBBLE", "PIQL", "PPL", "PQR",
        "QRDQN", "SFLSVI", "SFT", "UCBVI", "LSVIResult", "ModelFileError", "OnlinePPL",
        "PreferenceModel", "QuantileModel", "evaluate", "learn_many", "load")
_OTHER = {"AgentConfig": "distalign.distributional.config",
          "LSVIConfig": "distalign.lsvi.config",
          "TabularConfig": "distalign.preference.tabular",
          "GaussianConfig": "distalign.preference.gaussian",
          "PIQLConfig": "distalign.preference.piql",
          "OnlinePPLConfig": "distalign.preference.online",
          "PebbleConfig": "distalign.preference.pebble",
          "TeacherConfig": "distalign.preference.teacher",
          "make_mdp": "distalign.envs.finite",
          "UserError": "distalign.errors"}

__all__ = ["__version__", *_API, *_OTHER]


def __getattr__(name: str):
    import importlib

    if name in _API:
        return getattr(importlib.import_module("distalign.api"), name)
    if name in _OTHER:
        return getattr(importlib.import_module(_OTHER[name]), name)
    raise AttributeError(f"module 'distalign' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
