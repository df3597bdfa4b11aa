"""hloc's naming rules and the crash-safe HDF5 writing that ``extract`` and ``match-pairs`` share.

Results are never written into the output itself. A writer appends each result to a *shard* beside it
(``<output>.rank<R>.h5``) as a group that is complete once it carries :data:`COMPLETE_ATTR`; :func:`merge_shards`
then builds the new output in a temporary file beside it (a copy of the old output plus the shards' complete
groups), moves it into place with ``os.replace`` and deletes the shards only after that. A process killed at any
moment therefore leaves the old output intact and the shards that hold the rest; the next run merges them. Each run
holds the output's lock (:mod:`rdn_kornia.hloc.lock`) while it does this, so the shards it finds beside the output are
never those of a live run.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..files import atomic_output

__all__ = [
    "COMPLETE_ATTR",
    "SETTINGS_ATTR",
    "check_output",
    "complete_names",
    "completed_names",
    "list_h5_names",
    "merge_shards",
    "names_to_pair",
    "new_shard",
    "open_h5",
    "remove_partials",
    "resume_shards",
    "settings_json",
    "shard_names",
    "shard_path",
    "shards",
    "write_group",
]

#: a root attribute holding the settings as JSON (hloc only visits datasets, so it never sees it); a file without it
#: was not written by rdn-kornia and is never written into
SETTINGS_ATTR = "rdn_kornia_settings"
#: a shard group's mark, set only after its datasets are flushed: a group without it was cut short by a kill
COMPLETE_ATTR = "rdn_kornia_complete"


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's key of a pair in ``matches.h5``: each name with ``'/'`` replaced by ``'-'``, joined by ``'/'``.

    Example:
        >>> names_to_pair("db/a.jpg", "query/day/b.jpg")
        'db-a.jpg/query-day-b.jpg'
    """
    return f"{name0.replace('/', '-')}/{name1.replace('/', '-')}"


def list_h5_names(file: h5py.File) -> list[str]:
    """The names of the groups that hold datasets (hloc's ``list_h5_names``), sorted: the images of a features file."""
    return _group_names(file, lambda item: isinstance(item, h5py.Dataset), parent=True)


def complete_names(file: h5py.File) -> list[str]:
    """The names of a shard's groups that carry :data:`COMPLETE_ATTR`, sorted."""
    return _group_names(file, lambda item: isinstance(item, h5py.Group) and COMPLETE_ATTR in item.attrs)


def _group_names(file: h5py.File, keep: Callable[[h5py.HLObject], bool], parent: bool = False) -> list[str]:
    names: set[str] = set()

    def visit(_: str, item: h5py.HLObject) -> None:
        if keep(item):
            names.add((item.parent if parent else item).name.strip("/"))

    file.visititems(visit)
    return sorted(names)


def open_h5(path: Path, mode: str = "r") -> h5py.File:
    """``h5py.File`` with errors that name the file (h5py's own say only "unable to open file")."""
    if mode == "r" and not path.is_file():
        if path.exists():
            raise ValueError(f"{path} is not a regular file (a FIFO, a folder or a device?), so not an HDF5 file")
        raise FileNotFoundError(f"HDF5 file not found: {path}")
    try:
        return h5py.File(path, mode)
    except OSError as error:
        raise ValueError(f"cannot read {path} as an HDF5 file ({error}): corrupt, or open elsewhere?") from error


def settings_json(settings: Mapping[str, Any]) -> str:
    """Settings as canonical JSON, the form stored in :data:`SETTINGS_ATTR` and compared."""
    return json.dumps(settings, sort_keys=True)


def check_output(path: Path, settings: str, what: str) -> list[str]:
    """The names already in an existing output ``path`` (none if absent), opened read-only and left unchanged.

    Refuses a file that rdn-kornia did not write (no :data:`SETTINGS_ATTR`: another program's file, even one that
    holds only groups or attributes) and one written with other settings (resuming would mix them).
    """
    if not path.exists():
        return []
    with open_h5(path) as file:
        stored = file.attrs.get(SETTINGS_ATTR)
        if stored is None:
            raise FileExistsError(
                f"{path} was not written by rdn-kornia (no {SETTINGS_ATTR} attribute): refusing to write into it; "
                "choose another output, or pass --overwrite (overwrite=True) to replace it"
            )
        if stored != settings:
            raise FileExistsError(
                f"{path} holds {what} written with other settings ({stored}); this run asks for {settings}. Pass "
                "--overwrite (overwrite=True) to start it afresh, or choose another output"
            )
        return list_h5_names(file)


def shard_path(output: Path, rank: int) -> Path:
    """Where process ``rank`` appends its results before they are merged into ``output``."""
    return output.with_name(f"{output.name}.rank{rank}.h5")


def shards(output: Path) -> list[Path]:
    """The shards of ``output`` on disk, left by this run or an interrupted one."""
    return sorted(output.parent.glob(f"{output.name}.rank*.h5"))


def shard_names(shard: Path, settings: str, what: str) -> list[str]:
    """The complete groups of a shard (none when a kill left it unreadable: they are redone); refused when it was
    written with other settings (a shard without settings was killed before its first flush: it holds nothing)."""
    with _open_shard(shard) as file:
        if file is None:
            return []
        stored = file.attrs.get(SETTINGS_ATTR)
        if stored is not None and stored != settings:
            raise FileExistsError(
                f"{shard} holds {what} of an interrupted run with other settings ({stored}); this run asks for "
                f"{settings}. Pass --overwrite (overwrite=True) to start afresh, or delete it"
            )
        return complete_names(file)


@contextmanager
def _open_shard(shard: Path) -> Iterator[h5py.File | None]:
    """A shard opened read-only, or ``None`` (with a message) when a kill left it unreadable."""
    file = None
    try:
        file = h5py.File(shard, "r")
        complete_names(file)  # a file cut short may open, yet fail when its groups are visited
    except (OSError, KeyError, RuntimeError) as error:
        print(f"ignoring unreadable shard {shard} of an interrupted run ({error}); its results are redone")
        if file is not None:
            file.close()
        file = None
    if file is None:
        yield None
        return
    with file:
        yield file


def completed_names(output: Path, settings: str, what: str) -> set[str]:
    """The results already in ``output`` or complete in shards of an interrupted run; refuses files with other
    settings and files that rdn-kornia did not write."""
    done = set(check_output(output, settings, what))
    for shard in shards(output):
        done.update(shard_names(shard, settings, what))
    return done


def resume_shards(output: Path, settings: str, overwrite: bool) -> None:
    """Before new shards are written: merge those of an interrupted run into ``output`` (with ``overwrite``, delete
    them) and remove the temporary files of a merge that a kill cut short."""
    remove_partials(output)
    if overwrite:
        for shard in shards(output):
            shard.unlink()
    elif shards(output):
        merge_shards(output, shards(output), settings)


def new_shard(output: Path, rank: int, settings: str) -> h5py.File:
    """The shard of process ``rank``, created empty with the ``settings`` (JSON) of its results."""
    file = h5py.File(shard_path(output, rank), "w")
    file.attrs[SETTINGS_ATTR] = settings
    return file


def write_group(
    file: h5py.File, name: str, arrays: Mapping[str, np.ndarray], attrs: Mapping[str, Mapping[str, Any]] | None = None
) -> None:
    """Append the group ``name`` with ``arrays`` (and ``attrs`` per array) to a shard, crash-safely.

    The datasets are flushed before :data:`COMPLETE_ATTR` is set and flushed in turn, so a group that carries the
    mark holds all its data whenever the process is killed.
    """
    group = file.create_group(name)
    for key, value in arrays.items():
        group.create_dataset(key, data=value)
        group[key].attrs.update((attrs or {}).get(key, {}))
    file.flush()
    group.attrs[COMPLETE_ATTR] = True
    file.flush()


def merge_shards(output: Path, sources: Sequence[Path], settings: str, keep_output: bool = True) -> None:
    """Replace ``output`` by itself (unless not ``keep_output``) plus the complete groups of ``sources`` it lacks (the
    first copy wins), with ``os.replace``; delete ``sources`` only once it is in place.

    Unreadable sources and groups that a kill cut short are skipped: their results are computed again.
    """
    with atomic_output(output) as partial:
        if keep_output and output.exists():
            shutil.copyfile(output, partial)
        with h5py.File(partial, "a" if keep_output and output.exists() else "w") as target:
            target.attrs[SETTINGS_ATTR] = settings
            for source in sources:
                _copy_complete(source, target)
    for source in sources:
        source.unlink(missing_ok=True)


def _copy_complete(source: Path, target: h5py.File) -> None:
    with _open_shard(source) as file:
        if file is None:
            return
        for name in complete_names(file):
            if name not in target:
                file.copy(file[name], target, name=name)
                del target[name].attrs[COMPLETE_ATTR]


def remove_partials(output: Path) -> None:
    """Delete the temporary files that :func:`merge_shards` of a killed run left beside ``output``."""
    for partial in output.parent.glob(f".{output.name}.*.partial"):
        partial.unlink(missing_ok=True)
