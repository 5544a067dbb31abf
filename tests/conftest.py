"""Shared pytest fixtures. Helpers may append generic fixtures here."""

from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="session")
def _single_torch_thread():
    """One torch CPU thread for the whole session: the CI/sandbox machines have 2 shared cores and
    oversubscription made small batched ops 10-100x slower."""
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a hard dependency
        yield
        return
    torch.set_num_threads(1)
    yield
