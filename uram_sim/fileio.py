"""Crash-safe file writing shared by every module that saves results, and the reading
of what they saved.

A file is written to a temporary sibling, flushed to disk and renamed over the
target, so a crash mid-write leaves either the old file or the new one, never half.
"""

from __future__ import annotations

import contextlib
import csv
import functools
import hashlib
import json
import os
import pickle
import tempfile
import zipfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, TypeVar

T = TypeVar("T")


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w", **kwargs: object) -> Iterator[IO]:
    """Open a temporary file beside ``path``; on success it replaces ``path`` atomically.

    Args:
        path: Final file path; its parent folder is created if needed.
        mode: ``"w"`` (text) or ``"wb"`` (binary).
        **kwargs: Passed to :func:`open` (``encoding``, ``newline``, ...).
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open mode must be 'w' or 'wb', got {mode!r}")
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; results are for people to open
        with os.fdopen(fd, mode, **kwargs) as f:  # type: ignore[call-overload]
            yield f
            f.flush()
            os.fsync(f.fileno())
        Path(tmp).replace(target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            Path(tmp).unlink()
        raise


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """A temporary path beside ``path`` (same suffix) for writers that want a file name
    (video encoders, databases); on success it replaces ``path`` atomically."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.stem}.", suffix=target.suffix, dir=target.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        Path(tmp).chmod(0o666 & ~_umask())
        Path(tmp).replace(target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


class UnreadableFileError(ValueError):
    """A saved file (weights, a checkpoint) that exists but cannot be read; the message names
    the file and how to make it again."""


# what reading a file that is cut short or of another kind raises (torch's zip reader: RuntimeError
# or OSError EINVAL, by where the cut falls)
_UNREADABLE = (EOFError, pickle.UnpicklingError, zipfile.BadZipFile, RuntimeError, OSError)


def load_saved(path: str | os.PathLike[str], load: Callable[[Path], T], *, what: str, fix: str) -> T:
    """``load(path)`` for a file a uram-sim command saves (trained weights, a checkpoint), with
    an error that names the file and ``fix`` (the command that makes it again) where it is
    missing or cannot be read.

    uram-sim writes such files atomically, so an unreadable one was cut short or replaced from
    outside: a copy or download stopped part way, a Git LFS pointer, another kind of file.
    Errors of other kinds pass through unchanged.

    Args:
        path: The file.
        load: Reads it (``torch.load``, ``PPO.load``, ...).
        what: What the file holds, after "no" (``"trained Bayesian UNet"``).
        fix: How to make it again (``"train one with `uram-sim train recon`"``).

    Raises:
        FileNotFoundError: no file at ``path``.
        UnreadableFileError: ``load`` failed as it does on a file cut short or of another kind.
    """
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{p}: no {what}; {fix}")
    try:
        return load(p)
    except Exception as err:
        # stable-baselines3 re-raises a broken zip as a ValueError; its cause tells
        cause = err if isinstance(err, _UNREADABLE) else err.__cause__
        if not isinstance(cause, _UNREADABLE) or isinstance(cause, PermissionError):
            raise
        # the first sentence: torch's zip reader goes on for three more about checkpoints
        reason = str(err).split(". ")[0].splitlines()[0] if str(err) else "empty file"
        raise UnreadableFileError(
            f"{p} cannot be read as a {what} ({type(err).__name__}: {reason}): it was cut short or is "
            f"another kind of file; {fix}"
        ) from err


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(text)


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_csv(path: str | os.PathLike[str], rows: Sequence[Mapping[str, Any]]) -> None:
    """Write dict rows as CSV (columns: every key, in order of first appearance), atomically."""
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with atomic_open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=keys)
        writer.writeheader()
        writer.writerows(rows)


def write_table_report(
    out_dir: str | os.PathLike[str], rows_file: str, rows: Sequence[Mapping[str, Any]], summary_lines: Sequence[str]
) -> None:
    """A diagnostic's outputs: ``rows`` as CSV at ``out_dir/rows_file`` and the lines of its
    Markdown summary at ``out_dir/summary.md`` (the folder made if needed), each atomically;
    the summary is printed too."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_csv(out / rows_file, rows)
    text = "\n".join(summary_lines)
    atomic_write_text(out / "summary.md", text + "\n")
    print(text)


class JsonLinesStore:
    """A ``.jsonl`` file of results: one JSON object per finished unit of work (an episode, a
    benchmark field), appended and fsynced, so a crash loses at most the unit in progress."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)

    def rows(self) -> list[dict[str, Any]]:
        """The stored objects; a torn last line (a crash mid-write) is dropped."""
        if not self.path.is_file():
            return []
        rows = []
        lines = self.path.read_text(encoding="utf-8").splitlines()
        for i, line in enumerate(lines):
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                if i != len(lines) - 1:
                    raise ValueError(
                        f"{self.path}: line {i + 1} is not JSON; the store is damaged (delete the line to continue)"
                    ) from None
        return rows

    def repair(self) -> None:
        """Drop a torn last line (a crash mid-write), so that appending continues a clean store."""
        text = self.path.read_text(encoding="utf-8") if self.path.is_file() else ""
        if text and not text.endswith("\n"):
            atomic_write_text(self.path, text[: text.rfind("\n") + 1])

    def append(self, row: dict[str, Any]) -> None:
        """Add one object (call :meth:`repair` once before a run appends)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with self.path.open("a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())


def file_sha256(path: str | os.PathLike[str]) -> str:
    """SHA-256 of a file's bytes (hex), cached by path, modification time and size, so a file
    rewritten during a run is hashed again and an unchanged one only once."""
    p = Path(path)
    stat = p.stat()
    return _cached_sha256(p.resolve(), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=64)
def _cached_sha256(path: Path, mtime_ns: int, size: int) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:  # in blocks: a dataset shard need not fit in memory twice
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
