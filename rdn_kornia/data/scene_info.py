"""Reading MegaDepth scene-info files (D2-Net's and LoFTR's) without running code from them.

The files hold object arrays (paths, ``None``, dicts, per-image arrays), which numpy stores as pickles; numpy's
``np.load(allow_pickle=True)`` would run any function a crafted file names. Here object arrays are unpickled by
an unpickler that admits only the numpy globals that rebuild arrays, dtypes and scalars; the containers they hold
(``str``, ``bytes``, ``None``, numbers, lists, tuples, dicts) are pickle opcodes, not globals. A file naming any
other global is refused before that global is ever looked up.
"""

from __future__ import annotations

import io
import pickle
import struct
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["object_array", "read_scene_info"]

try:  # numpy >= 2
    from numpy._core import multiarray, numeric
except ImportError:  # numpy 1
    from numpy.core import multiarray, numeric

_ARRAY_BUILDERS = {
    ("multiarray", "_reconstruct"): multiarray._reconstruct,
    ("multiarray", "scalar"): multiarray.scalar,
    ("numeric", "_frombuffer"): numeric._frombuffer,  # arrays pickled with protocol 5
}
# Pickles name the numpy that wrote them, numpy.core (numpy 1) or numpy._core (numpy 2): both map to the installed one.
_ALLOWED_GLOBALS: dict[tuple[str, str], Any] = {
    ("numpy", "ndarray"): np.ndarray,
    ("numpy", "dtype"): np.dtype,
    **{
        (f"{package}.{module}", name): value
        for package in ("numpy.core", "numpy._core")
        for (module, name), value in _ARRAY_BUILDERS.items()
    },
}

_ZIP_MAGIC, _NPY_MAGIC = b"PK\x03\x04", b"\x93NUMPY"
# What a damaged or foreign file makes zipfile, numpy's header parser or the unpickler raise.
_READ_ERRORS = (
    OSError,
    EOFError,
    ValueError,
    TypeError,
    KeyError,
    IndexError,
    AttributeError,
    OverflowError,
    struct.error,
    zipfile.BadZipFile,
    pickle.UnpicklingError,
)


class _ArrayUnpickler(pickle.Unpickler):
    """Unpickles numpy arrays and plain containers; refuses every other global."""

    def find_class(self, module: str, name: str) -> Any:
        try:
            return _ALLOWED_GLOBALS[module, name]
        except KeyError:
            raise pickle.UnpicklingError(f"refused the global {module}.{name}: only numpy arrays are allowed") from None


def _unpickle(file: IO[bytes]) -> Any:
    return _ArrayUnpickler(file).load()


def _read_npy(file: IO[bytes]) -> np.ndarray:
    """One ``.npy`` stream; object arrays through :class:`_ArrayUnpickler`."""
    version = np.lib.format.read_magic(file)
    if version == (1, 0):
        _, _, dtype = np.lib.format.read_array_header_1_0(file)
    elif version == (2, 0):
        _, _, dtype = np.lib.format.read_array_header_2_0(file)
    else:  # version 3 only changes how field names are encoded: such arrays hold no objects
        dtype = np.dtype(np.uint8)
    if not dtype.hasobject:
        file.seek(0)
        return np.lib.format.read_array(file, allow_pickle=False)
    array = _unpickle(file)
    if not isinstance(array, np.ndarray):
        raise ValueError(f"an object array holds a {type(array).__name__}, not an array")
    return array


def _read_npz(file: IO[bytes], keys: Sequence[str] | None) -> dict[str, Any]:
    with zipfile.ZipFile(file) as archive:
        members = {name.removesuffix(".npy"): name for name in archive.namelist()}
        wanted = list(members) if keys is None else [key for key in keys if key in members]
        info = {}
        for key in wanted:
            with archive.open(members[key]) as member:
                info[key] = _read_npy(member)
    return info


def _as_dict(loaded: Any) -> Any:
    """A dict saved with ``np.save`` (a 0-d object array) as the dict."""
    if isinstance(loaded, np.ndarray) and loaded.dtype == object and loaded.ndim == 0:
        return loaded.item()
    return loaded


def read_scene_info(path: str | Path, keys: Sequence[str] | None = None) -> dict[str, Any]:
    """Read a scene-info file as a dict of arrays, without running any code it might carry.

    Accepted formats: ``np.savez`` archives (D2-Net's ``scene_info/<scene>.npz``, LoFTR's ``<scene>.npz``), a dict
    saved with ``np.save``, or a pickled dict (some of LoFTR's files, despite their ``.npz`` suffix).

    Args:
        path: the scene-info file.
        keys: the keys that must be there; only these are read from an archive (D2-Net's ``points3D_id_to_2D``
            is large). ``None`` reads every key.

    Returns:
        The entries by key: numeric arrays, or object arrays of ``str``, ``None``, dicts, tuples and arrays.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: the file is unreadable, names a global other than numpy's array builders (the message names
            it), is not a dict, or lacks one of ``keys``; the message names the file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"scene info not found: {path}")
    try:
        with path.open("rb") as file:
            magic = file.read(len(_NPY_MAGIC))
            file.seek(0)
            if magic.startswith(_ZIP_MAGIC):
                info = _read_npz(file, keys)
            else:  # from memory: a length in a crafted pickle cannot make a file read allocate that much
                data = io.BytesIO(file.read())
                info = _as_dict(_read_npy(data) if magic == _NPY_MAGIC else _unpickle(data))
    except _READ_ERRORS as error:
        raise ValueError(f"cannot read scene info {path}: {error}") from error
    if not isinstance(info, dict):
        raise ValueError(f"scene info {path} is not a dict of arrays but a {type(info).__name__}")
    missing = [key for key in keys or () if key not in info]
    if missing:
        raise ValueError(f"scene info {path} lacks the keys {missing}; found {sorted(info)}")
    return info if keys is None else {key: info[key] for key in keys}


def object_array(items: Sequence[Any]) -> np.ndarray:
    """``items`` as a 1-D object array :math:`(N,)`, one item per entry even where items are arrays of one shape (as
    scene infos store paths, ``None``, per-image matrices and pair records)."""
    array = np.empty(len(items), dtype=object)
    for index, item in enumerate(items):
        array[index] = item
    return array
