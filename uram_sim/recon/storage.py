"""Saving trained models and checkpoints: ``torch.save`` into memory, then an atomic write."""

from __future__ import annotations

import io
import os
import warnings
from typing import Any

import torch

from uram_sim.fileio import atomic_write_bytes, load_saved
from uram_sim.settings import changed_settings


def save_torch(record: Any, path: str | os.PathLike[str]) -> None:
    """Write ``record`` with ``torch.save`` to ``path`` so that a crash never leaves half a file."""
    buffer = io.BytesIO()
    torch.save(record, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def load_torch(path: str | os.PathLike[str], *, what: str, fix: str) -> Any:
    """What :func:`save_torch` wrote to ``path``, on the CPU; an error naming the file and
    ``fix`` where it is missing or unreadable (:func:`uram_sim.fileio.load_saved`)."""
    return load_saved(path, lambda p: torch.load(p, weights_only=False, map_location="cpu"), what=what, fix=fix)


def training_checkpoint(settings: dict[str, Any], **state: Any) -> dict[str, Any]:
    """A checkpoint of a training run: its ``state`` (weights, optimiser, epoch, NumPy
    generator, ...), the ``settings`` it may only be resumed with, and torch's global random
    state, which the networks' training-time dropout draws from."""
    return {"settings": settings, "torch_rng": torch.get_rng_state(), **state}


def load_training_checkpoint(path: str | os.PathLike[str], settings: dict[str, Any]) -> dict[str, Any]:
    """The checkpoint :func:`training_checkpoint` wrote to ``path``, with torch's random state
    restored, so a resumed run draws what an uninterrupted one would. Raises if it was written
    with other ``settings``: resuming under them would mix two runs in one set of weights."""
    ckpt = load_torch(
        path, what="training checkpoint", fix="start the training afresh (--restart) or use another --out-dir"
    )
    stored = ckpt.get("settings")
    if stored is None:
        warnings.warn(f"{path} predates the settings record; resuming it unchecked", stacklevel=2)
    elif stored != settings:
        changed = changed_settings(stored, settings)
        detail = "; ".join(f"{k}: {stored.get(k)!r} then, {settings.get(k)!r} now" for k in changed)
        raise ValueError(
            f"{path} was written with other settings ({detail}); restart training (--restart) or use another --out-dir"
        )
    if "torch_rng" in ckpt:
        torch.set_rng_state(ckpt["torch_rng"])
    return ckpt
