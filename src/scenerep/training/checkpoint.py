"""Checkpoints: atomic save, safe (weights-only) load, with a format header and RNG states.

A checkpoint is one `torch.save` zip file holding a plain dict:

    {"format": "scenerep-checkpoint", "version": 1, "config": <JSON string>,
     "meta": <JSON string>, "state": <nested dict of tensors / numbers / strings>,
     "rng": {"python": LongTensor, "numpy": {...}, "torch": ByteTensor}}

It is written to a temporary file in the same directory, fsynced, then `os.replace`d
over the target, so a crash never leaves a half-written checkpoint under the real
name. Loading uses `torch.load(weights_only=True)`: no arbitrary object is ever
unpickled. Every failure (missing, truncated, foreign, wrong version) raises
`CheckpointError` saying what is wrong.
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import random
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from scenerep.files import atomic_write

FORMAT = "scenerep-checkpoint"
FORMAT_VERSION = 1
_ZIP_MAGIC = b"PK\x03\x04"


class CheckpointError(RuntimeError):
    """A checkpoint file is missing, damaged, foreign or of an unsupported version."""


class Checkpoint(NamedTuple):
    """What `load_checkpoint` returns."""

    state: dict[str, Any]
    """The saved state (e.g. {"agent": agent.state_dict(), "step": 123})."""
    config: dict[str, Any]
    """The run's configuration, as saved (JSON round trip)."""
    meta: dict[str, Any]
    """Free-form JSON metadata (e.g. git hash, wall time)."""
    rng: dict[str, Any] | None
    """RNG states as saved (pass to `restore_rng_state`), or None."""


# ---------------------------------------------------------------------- RNG states
def capture_rng_state() -> dict[str, Any]:
    """Python, numpy (legacy global) and torch CPU RNG states, weights_only-loadable."""
    version, internal, gauss = random.getstate()
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    return {
        "python": {
            "version": int(version),
            "internal": torch.tensor(internal, dtype=torch.int64),
            "gauss": gauss,
        },
        "numpy": {
            "kind": str(kind),
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached": float(cached),
        },
        "torch": torch.get_rng_state(),
    }


def restore_rng_state(rng: Mapping[str, Any]) -> None:
    """Inverse of `capture_rng_state`."""
    py = rng["python"]
    random.setstate((py["version"], tuple(int(x) for x in py["internal"].tolist()), py["gauss"]))
    npst = rng["numpy"]
    np.random.set_state(
        (npst["kind"], npst["keys"].numpy().astype(np.uint32), npst["pos"], npst["has_gauss"], npst["cached"])
    )
    torch.set_rng_state(rng["torch"])


# ---------------------------------------------------------------------- save / load
def _config_json(config: Any) -> str:
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = config.to_dict() if hasattr(config, "to_dict") else dataclasses.asdict(config)
    try:
        return json.dumps(config if config is not None else {}, sort_keys=True)
    except TypeError as e:
        raise CheckpointError(f"config is not JSON-serialisable: {e}") from e


def save_checkpoint(
    path: str | os.PathLike,
    state: Mapping[str, Any],
    config: Any = None,
    meta: Mapping[str, Any] | None = None,
    include_rng: bool = True,
) -> Path:
    """Atomically write `state` (tensors, numbers, strings, lists, dicts) with a header."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "config": _config_json(config),
        "meta": json.dumps(dict(meta or {}), sort_keys=True, default=str),
        "state": dict(state),
        "rng": capture_rng_state() if include_rng else None,
    }
    atomic_write(path, lambda f: torch.save(payload, f))
    return path


def load_checkpoint(
    path: str | os.PathLike,
    map_location: str | torch.device = "cpu",
    restore_rng: bool = False,
) -> Checkpoint:
    """Load a checkpoint written by `save_checkpoint`; raise `CheckpointError` if unusable."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    with open(path, "rb") as f:
        magic = f.read(4)
    if magic != _ZIP_MAGIC:
        raise CheckpointError(
            f"{path} is not a scenerep checkpoint: not a torch zip archive (starts with {magic!r}); "
            "foreign or legacy pickle files are refused"
        )
    try:
        with zipfile.ZipFile(path) as zf:
            bad = zf.testzip()
        if bad is not None:
            raise CheckpointError(f"checkpoint {path} is corrupt: member {bad} fails its CRC check")
    except zipfile.BadZipFile as e:
        raise CheckpointError(f"checkpoint {path} is truncated or corrupt ({e})") from e
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's message advises retrying with the unsafe loader: never offered here, and
        # not chained either (a --debug traceback would repeat it).
        found = re.search(r"GLOBAL ([\w.]+)", str(e))
        what = f" (e.g. {found.group(1)})" if found else ""
        raise CheckpointError(
            f"{path} holds objects other than tensors and plain data{what}; refused unrun by the "
            "safe loader (torch.load weights_only): a scenerep checkpoint never holds any"
        ) from None
    except Exception as e:  # RuntimeError and others for a damaged archive
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {path} is damaged: {reason}") from e
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a scenerep checkpoint: missing '{FORMAT}' header")
    if payload.get("version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has checkpoint format version {payload.get('version')}, this code reads {FORMAT_VERSION}"
        )
    try:
        config = json.loads(payload["config"])
        meta = json.loads(payload["meta"])
        state = payload["state"]
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path} has a damaged header: {e}") from e
    rng = payload.get("rng")
    if restore_rng and rng is not None:
        restore_rng_state(rng)
    return Checkpoint(state=state, config=config, meta=meta, rng=rng)
