"""One run per output: an exclusive lock beside each file that ``extract``, ``match-pairs`` and ``match-dense`` write.

A run holds ``<output>.lock`` (an ``fcntl.flock``) from before it reads what the output and its shards hold until
its final merge is in place, so the shards it finds are never those of a live run, only of an interrupted one. A
second run on the same output refuses in one line naming it and the holder's PID. The kernel drops the lock when its
process dies, however it dies: a lock file left by a killed run blocks nobody, and the next run takes it over. In a
multi-process run only global rank zero holds it; with several nodes it needs a file system whose locks span them.
"""

from __future__ import annotations

import os
import socket
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

try:
    import fcntl
except ImportError:  # Windows: runs go unlocked
    fcntl = None  # type: ignore[assignment]

__all__ = ["lock_path", "output_lock", "remove_stale_lock"]


def lock_path(output: Path) -> Path:
    """The lock file of ``output``."""
    return output.with_name(f"{output.name}.lock")


@contextmanager
def output_lock(output: str | Path) -> Iterator[None]:
    """Hold the lock of ``output`` for the block; the lock file is deleted when it ends.

    Raises:
        BlockingIOError: another live process holds it (the message names ``output`` and that process).

    Example:
        >>> import tempfile
        >>> output = Path(tempfile.mkdtemp()) / "features.h5"
        >>> with output_lock(output):
        ...     with output_lock(output):  # doctest: +ELLIPSIS
        ...         pass
        Traceback (most recent call last):
        BlockingIOError: .../features.h5 is being written by another run (PID ...); wait for it to end or ...
        >>> lock_path(output).exists()
        False
    """
    output = Path(output)
    if fcntl is None:
        yield
        return
    lock = lock_path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    try:
        locked = _try_lock(lock)
    except OSError as error:  # e.g. a network file system mounted without locks
        warnings.warn(f"cannot lock {lock} ({error}): make sure that no other run writes {output}", stacklevel=3)
        yield
        return
    if isinstance(locked, str):
        raise BlockingIOError(
            f"{output} is being written by another run (PID {locked}); wait for it to end or choose another output "
            f"(its lock: {lock})"
        )
    os.ftruncate(locked, 0)
    os.pwrite(locked, f"{os.getpid()} on {socket.gethostname()}\n".encode(), 0)
    try:
        yield
    finally:
        _release(lock, locked)


def remove_stale_lock(output: str | Path) -> None:
    """Delete the lock file of ``output`` that a killed run left; one that a live run holds stays."""
    lock = lock_path(Path(output))
    if fcntl is None or not lock.exists():
        return
    try:
        locked = _try_lock(lock)
    except OSError:
        return
    if isinstance(locked, int):
        _release(lock, locked)


def _try_lock(lock: Path) -> int | str:
    """The descriptor of ``lock``, now locked by this process, or what the live process that holds it wrote."""
    while True:
        descriptor = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(descriptor, 200, 0).decode(errors="replace").strip()
            os.close(descriptor)
            return holder or "unknown"
        except BaseException:
            os.close(descriptor)
            raise
        if _same_file(descriptor, lock):
            return descriptor
        os.close(descriptor)  # its holder deleted it between our open and our lock: take the new one


def _release(lock: Path, descriptor: int) -> None:
    # deleted before it is unlocked: a run that opened this file meanwhile finds it gone and opens a new one
    lock.unlink(missing_ok=True)
    fcntl.flock(descriptor, fcntl.LOCK_UN)
    os.close(descriptor)


def _same_file(descriptor: int, path: Path) -> bool:
    try:
        on_disk = os.stat(path)
    except FileNotFoundError:
        return False
    opened = os.fstat(descriptor)
    return (opened.st_dev, opened.st_ino) == (on_disk.st_dev, on_disk.st_ino)
