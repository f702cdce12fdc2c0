"""The seed tests train small nets: one intra-op thread each (``single_thread``)."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True)
def _one_thread(single_thread):
    yield
