"""Fixtures of the API tests. Everything is sized so that a test trains for well under a
second of arithmetic: what is tested is the front door (environments, files, commands); the
learners have their own tests."""

from __future__ import annotations

import pytest
from api_helpers import TINY


@pytest.fixture(scope="session")
def cartpole_model(tmp_path_factory):
    """One tiny QR-DQN trained on CartPole and saved: (model, path)."""
    from distalign import QRDQN

    model = QRDQN(**TINY).learn("CartPole-v1", 120)
    path = model.save(tmp_path_factory.mktemp("model") / "qrdqn.pt")
    return model, path
