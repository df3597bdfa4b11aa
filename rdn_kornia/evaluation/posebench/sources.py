"""The reviewed sources of the real-3D pose benchmark: multi-view photo sets in public git repositories.

``posebench_sources.json`` (shipped in :mod:`rdn_kornia.data`) records each repository (URL, commit, licence) and each
scene: its repository, folder, the exact files used with their git blob ids, optional reference cameras, and the
scene split (``validation`` / ``test``) with the rule that made it. A repository is read from ``repos/<owner>+<name>``:
a checkout (the files at their paths) or a git directory (``repo/``, ``.git/`` or the folder itself: files are read by
blob id). Every file is checked against its blob id, so any copy of the repository gives the same benchmark.
"""

from __future__ import annotations

import hashlib
import io
import json
import subprocess
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

__all__ = [
    "POSEBENCH_SOURCES",
    "SPLITS",
    "git_blob_id",
    "load_posebench_sources",
    "prepare_scene_images",
    "read_reference_poses",
    "read_source_file",
]

POSEBENCH_SOURCES = Path(__file__).resolve().parents[2] / "data" / "posebench_sources.json"
"""The reviewed source list shipped with the package."""
SPLITS: tuple[str, ...] = ("validation", "test")
_MIN_IMAGES = 3
_JPEG_QUALITY = 95


def load_posebench_sources(path: str | Path = POSEBENCH_SOURCES) -> dict:
    """The source list: ``repositories``, ``scenes`` and ``split`` (scene names per :data:`SPLITS`).

    Raises:
        FileNotFoundError: ``path`` is missing.
        ValueError: not JSON, a key missing, a scene with an unknown repository or fewer than 3 images, or a scene
            in no split or in two; the message names the file and the scene.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"posebench source list not found: {path}")
    try:
        sources = json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"posebench source list {path} is not JSON: {error}") from error
    missing = [key for key in ("repositories", "scenes", "split") if key not in sources]
    if missing:
        raise ValueError(f"posebench source list {path} lacks {missing}")
    for name, scene in sources["scenes"].items():
        if scene.get("repository") not in sources["repositories"]:
            raise ValueError(f"{path}: scene {name} names unknown repository {scene.get('repository')!r}")
        if len(scene.get("files", {})) < _MIN_IMAGES:
            raise ValueError(
                f"{path}: scene {name} lists {len(scene.get('files', {}))} images; a pose scene needs at least "
                f"{_MIN_IMAGES}"
            )
    placed = [name for split in SPLITS for name in sources["split"].get(split, [])]
    unplaced = sorted(set(sources["scenes"]) - set(placed))
    twice = sorted({name for name in placed if placed.count(name) > 1})
    unknown = sorted(set(placed) - set(sources["scenes"]))
    if unplaced or twice or unknown:
        raise ValueError(
            f"{path}: the split must place each scene once: unplaced {unplaced}, twice {twice}, unknown {unknown}"
        )
    return sources


def scene_split(sources: dict, scene: str) -> str:
    """``"validation"`` or ``"test"``."""
    return next(split for split in SPLITS if scene in sources["split"].get(split, []))


def git_blob_id(data: bytes) -> str:
    r"""Git's id of a file's content (SHA-1 of ``blob <size>\0`` and the bytes), as ``git hash-object`` gives it.

    Example:
        >>> git_blob_id(b"hello\n")
        'ce013625030ba8dba906f756967f9e9ca394464a'
    """
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def _git_dir(base: Path) -> Path | None:
    for candidate in (base / "repo", base / ".git", base):
        if (candidate / "HEAD").is_file() and (candidate / "objects").is_dir():
            return candidate
    return None


def read_source_file(repos: Path, repository: str, path: str, blob: str) -> bytes:
    """The bytes of ``path`` in ``repository``, checked against its git ``blob`` id (the module's lookup).

    Raises:
        FileNotFoundError: no ``repos/<owner>+<name>`` folder, or it holds neither the file nor a git directory
            with the blob; the message names the folder and what fetches it.
        ValueError: the file's content is not the listed blob.
    """
    base = Path(repos) / repository.replace("/", "+")
    if not base.is_dir():
        raise FileNotFoundError(
            f"source repository {repository} not found: {base} (fetch it: git clone https://github.com/{repository} "
            f"{base})"
        )
    if (base / path).is_file():
        data = (base / path).read_bytes()
    else:
        git_dir = _git_dir(base)
        if git_dir is None:
            raise FileNotFoundError(f"{base} holds neither {path} nor a git directory to read it from")
        result = subprocess.run(["git", f"--git-dir={git_dir}", "cat-file", "blob", blob], capture_output=True)
        if result.returncode:
            raise FileNotFoundError(f"{git_dir} lacks {path} (blob {blob}): {result.stderr.decode().strip()}")
        data = result.stdout
    if git_blob_id(data) != blob:
        raise ValueError(f"{repository}:{path} has blob id {git_blob_id(data)}, not the listed {blob}")
    return data


def _scene_files(sources: dict, scene: str) -> tuple[str, str, dict[str, str]]:
    if scene not in sources["scenes"]:
        raise ValueError(f"unknown posebench scene {scene!r}; the list has {sorted(sources['scenes'])}")
    record = sources["scenes"][scene]
    return record["repository"], record["folder"], record["files"]


def prepare_scene_images(sources: dict, scene: str, repos: Path, folder: Path, long_side: int | None) -> list[str]:
    """Write the images of ``scene`` into ``folder`` (created): upright (EXIF orientation applied, the tag dropped,
    so that every reader sees the same pixels) and shrunk to ``long_side`` (Lanczos; ``None`` keeps the size); other
    EXIF (focal length, camera) is kept for COLMAP's camera prior. Returns the names written, sorted."""
    repository, source_folder, files = _scene_files(sources, scene)
    folder.mkdir(parents=True)
    for name, blob in sorted(files.items()):
        data = read_source_file(repos, repository, f"{source_folder}/{name}", blob)
        image = Image.open(io.BytesIO(data))
        upright = ImageOps.exif_transpose(image)
        factor = 1.0 if long_side is None else long_side / max(upright.size)
        if factor >= 1.0 and upright.size == image.size and image.getexif().get(0x0112, 1) == 1:
            (folder / name).write_bytes(data)  # nothing to change: the file as listed
            continue
        if factor < 1.0:
            size = (max(1, round(upright.width * factor)), max(1, round(upright.height * factor)))
            upright = upright.resize(size, Image.Resampling.LANCZOS, reducing_gap=3.0)
        exif = upright.getexif()
        exif.pop(0x0112, None)
        options = {"quality": _JPEG_QUALITY} if image.format == "JPEG" else {}
        upright.save(folder / name, format=image.format, exif=exif, **options)
    return sorted(files)


def read_reference_poses(sources: dict, scene: str, repos: Path) -> dict[str, np.ndarray] | None:
    """The scene's reference cameras as world-to-camera :math:`(4, 4)` float64 by image name, or ``None`` if it has
    none. Format ``strecha`` (Strecha et al.'s ``<image>.camera``: K, distortion, R, C, size; the projection is
    :math:`K R^\\top (X - C)`)."""
    repository, _, files = _scene_files(sources, scene)
    reference = sources["scenes"][scene].get("reference")
    if reference is None:
        return None
    if reference["format"] != "strecha":
        raise ValueError(f"scene {scene}: unknown reference camera format {reference['format']!r} (strecha)")
    poses = {}
    for name in files:
        camera = f"{name}.camera"
        text = read_source_file(repos, repository, f"{reference['folder']}/{camera}", reference["files"][camera])
        values = np.array(text.split(), dtype=np.float64)
        if values.shape != (26,):
            raise ValueError(f"{repository}:{reference['folder']}/{camera} is not a Strecha camera (26 numbers)")
        rotation, centre = values[12:21].reshape(3, 3), values[21:24]
        pose = np.eye(4)
        pose[:3, :3] = rotation.T
        pose[:3, 3] = -rotation.T @ centre
        poses[name] = pose
    return poses
