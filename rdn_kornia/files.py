"""Crash-safe output files: everything is written beside its target and moved into place in one step."""

from __future__ import annotations

import os
import secrets
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = ["atomic_folder", "atomic_output", "refuse_existing"]


@contextmanager
def atomic_output(path: str | Path) -> Iterator[Path]:
    """A temporary path beside ``path`` to write to; on success it replaces ``path`` with ``os.replace``.

    A process killed at any moment leaves either the old ``path`` or the new one, never a partial file (the
    temporary file may be left behind: its name starts with ``.<name>.`` and ends with ``.partial``). On an
    exception the temporary file is removed and ``path`` is untouched. An ``OSError`` of the write that names no
    other file (a full disk, a lost permission) is raised again with ``path`` as its file name, which its message
    shows: ``[Errno 28] No space left on device: '<path>'``.

    Example:
        >>> import tempfile
        >>> target = Path(tempfile.mkdtemp()) / "out.txt"
        >>> with atomic_output(target) as partial:
        ...     _ = partial.write_text("done")
        >>> target.read_text()
        'done'
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = None
    try:
        partial = _new_partial(path)
        yield partial
        _fsync(partial)
        os.replace(partial, path)
        _fsync(path.parent)
    except BaseException as error:
        if partial is not None:
            partial.unlink(missing_ok=True)
        if isinstance(error, OSError) and _names_no_other_file(error, partial, path):
            raise _naming(error, path) from error
        raise


def _names_no_other_file(error: OSError, *paths: Path | None) -> bool:
    if error.filename is None:
        return True
    if isinstance(error.filename, int):  # a file descriptor
        return False
    return Path(os.fsdecode(error.filename)) in paths


def _naming(error: OSError, path: Path) -> OSError:
    """``error`` with ``path`` as its file name (same ``errno``, hence same subclass, e.g. ``PermissionError``)."""
    if error.errno is None:
        return OSError(f"cannot write {path}: {error}")
    return OSError(error.errno, error.strerror, str(path))


@contextmanager
def atomic_folder(root: str | Path) -> Iterator[Path]:
    """A temporary folder beside ``root`` to fill; on success it becomes ``root`` (which must be absent or empty).

    A process killed at any moment leaves no partly written ``root``; on an exception the temporary folder is
    removed.
    """
    root = Path(root)
    root.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{root.name}.", dir=root.parent))
    try:
        yield staging
        if root.exists():
            root.rmdir()
        staging.rename(root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _new_partial(path: Path) -> Path:
    """A new empty file ``.<name>.<random>.partial`` beside ``path``, with the mode the umask gives new files."""
    while True:
        partial = path.with_name(f".{path.name}.{secrets.token_hex(4)}.partial")
        try:
            os.close(os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            return partial
        except FileExistsError:
            continue


def _fsync(path: Path) -> None:
    flags = os.O_RDONLY | (os.O_DIRECTORY if path.is_dir() and hasattr(os, "O_DIRECTORY") else 0)
    try:
        descriptor = os.open(path, flags)
    except OSError:  # e.g. directories on platforms that cannot open them
        return
    try:
        os.fsync(descriptor)
    except OSError:
        pass
    finally:
        os.close(descriptor)


def refuse_existing(path: str | Path, overwrite: bool, option: str = "--overwrite") -> Path:
    """``path``, after refusing an existing file unless ``overwrite`` (the message names the file and the option)."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} exists; pass {option} to replace it")
    return path
