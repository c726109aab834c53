"""Checkpoints: weights + the config that rebuilds the model + metadata, in one ``torch.save`` file.

File layout (a plain dict, loadable with ``torch.load(weights_only=True)``)::

    {"format": "nmp-checkpoint", "version": 1,
     "config": NMPConfig as JSON-able dict, "meta": CheckpointMeta as JSON-able dict,
     "state_dict": {name: tensor}}

Loading is strict: a missing or unexpected weight is an error, never silently skipped.
The shipped checkpoint lives at ``model/checkpoints/nmp.pt`` (package data).
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Any, NamedTuple

import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from nmp.model.nmp import NMPConfig, NMPModel

__all__ = [
    "CHECKPOINT_DIR",
    "DEFAULT_CHECKPOINT",
    "CheckpointError",
    "CheckpointMeta",
    "LoadedModel",
    "default_model",
    "load_checkpoint",
    "model_digest",
    "save_checkpoint",
    "state_digest",
]

CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "nmp.pt"
DEFAULT_SEED = 0
_FORMAT, _VERSION = "nmp-checkpoint", 1


def state_digest(module: torch.nn.Module) -> str:
    """SHA-256 (hex) of a module's weights and buffers, by name: equal exactly when the numbers are equal."""
    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def model_digest(model: NMPModel) -> str:
    """Short identity of a model (config + weights), e.g. ``nmp-3f2a…``: which model's features a map layer holds.

    The config counts by the fields that differ from their defaults, so a release that adds a field (at a default
    that changes nothing) keeps the identity of every model, and the maps its fleet wrote stay readable.
    """
    h = hashlib.sha256(model.config.model_dump_json(exclude_defaults=True).encode())
    h.update(state_digest(model).encode())
    return f"nmp-{h.hexdigest()[:16]}"


class CheckpointError(ValueError):
    """A checkpoint file that cannot be loaded; the message names the file and what is wrong."""


class CheckpointMeta(BaseModel):
    """What a checkpoint is: ``trained`` is False for freshly initialised weights."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    trained: bool = False
    description: str = ""
    extra: dict[str, Any] = Field(default_factory=dict, description="JSON-able details: data, steps, metrics")


class LoadedModel(NamedTuple):
    model: NMPModel
    config: NMPConfig
    meta: CheckpointMeta


def save_checkpoint(
    path: str | Path,
    model: NMPModel,
    config: NMPConfig | None = None,
    meta: CheckpointMeta | None = None,
) -> Path:
    """Write ``model``'s weights with its config and ``meta`` to ``path`` (atomically: temp file + rename).

    ``config`` defaults to ``model.config`` and must equal it when given.
    """
    config = model.config if config is None else config
    if config != model.config:
        raise ValueError("config differs from model.config; the checkpoint could not rebuild this model")
    meta = CheckpointMeta() if meta is None else meta
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": _FORMAT,
        "version": _VERSION,
        "config": config.model_dump(mode="json"),
        "meta": meta.model_dump(mode="json"),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
    }
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def load_checkpoint(path: str | Path, *, map_location: str | torch.device = "cpu") -> LoadedModel:
    """Rebuild the model saved at ``path`` (strict weight loading), in eval mode."""
    path = Path(path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except FileNotFoundError:
        raise
    except Exception as exc:  # torch raises several unrelated types for a corrupt or foreign file
        raise CheckpointError(f"{path}: not a readable checkpoint: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != _FORMAT:
        raise CheckpointError(f"{path}: not an NMP checkpoint (format {_FORMAT!r} expected)")
    if payload.get("version") != _VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload.get('version')!r}, this code reads {_VERSION}")
    try:
        config = NMPConfig.model_validate(payload["config"])
        meta = CheckpointMeta.model_validate(payload["meta"])
    except (KeyError, ValidationError) as exc:
        raise CheckpointError(f"{path}: bad config or meta: {exc}") from exc
    model = NMPModel(config)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except (KeyError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: weights do not match the config: {exc}") from exc
    model.to(map_location).eval()
    return LoadedModel(model, config, meta)


def default_model(*, path: str | Path | None = None, seed: int = DEFAULT_SEED) -> LoadedModel:
    """The shipped model: ``model/checkpoints/nmp.pt`` (or ``path``) if present, else fresh weights.

    Fresh weights come from a fixed ``seed`` (same model every call, global RNG untouched) and
    carry ``meta.trained = False``; callers should warn that predictions are untrained.
    """
    path = DEFAULT_CHECKPOINT if path is None else Path(path)
    if path.is_file():
        return load_checkpoint(path)
    config = NMPConfig()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = NMPModel(config).eval()
    meta = CheckpointMeta(
        trained=False,
        description=f"untrained: freshly initialised with seed {seed} (no checkpoint at {path})",
    )
    return LoadedModel(model, config, meta)
