"""What every learned agent shares: the divergence error and seeded network construction."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch


class NonFiniteLossError(FloatingPointError):
    """A loss came out NaN or infinite; `loss_name` says which."""

    def __init__(self, loss_name: str, value: float) -> None:
        super().__init__(f"non-finite {loss_name}: {value}")
        self.loss_name = loss_name
        self.value = value


@contextlib.contextmanager
def seeded_init(seed: int) -> Iterator[None]:
    """Networks built inside draw their initial weights from torch's CPU generator seeded
    with `seed`, and the global generator is left as it was (`fork_rng`): an agent's
    weights depend on its seed alone, whatever ran before."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        yield
