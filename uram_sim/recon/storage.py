"""Saving trained models and checkpoints: ``torch.save`` into memory, then an atomic write."""

from __future__ import annotations

import io
import os
from typing import Any

import torch

from uram_sim.fileio import atomic_write_bytes


def save_torch(record: Any, path: str | os.PathLike[str]) -> None:
    """Write ``record`` with ``torch.save`` to ``path`` so that a crash never leaves half a file."""
    buffer = io.BytesIO()
    torch.save(record, buffer)
    atomic_write_bytes(path, buffer.getvalue())
