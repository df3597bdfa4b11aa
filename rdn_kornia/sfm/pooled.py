"""Several methods' correspondences of one image set pooled into one, and COLMAP's mapper on correspondences.

A reconstruction that one method's matches alone define favours that method when it serves as ground truth. Pooling
lets several methods (COLMAP's SIFT, XFeat, RDN, ...) each contribute their tracks to one reconstruction:

- :func:`sift_correspondences`: COLMAP's own SIFT features and matches (``pycolmap.extract_features``,
  ``pycolmap.match_exhaustive`` without its verification), read back from a scratch database;
- :func:`pool_correspondences`: the members' correspondences side by side. Image ``i``'s keypoints are member 0's,
  then member 1's, ...; a pair's matches are each member's matches shifted by those offsets. Members share no
  keypoint, so each member's tracks stay as that member made them and the mapper weighs all of them together;
- :func:`map_correspondences`: a COLMAP database of correspondences, COLMAP's two-view verification and its
  incremental mapper (:mod:`~rdn_kornia.sfm.colmap`).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pycolmap
import torch

from ..geometry import from_pixel_corner
from ..image import image_size
from .colmap import incremental_mapping, verify_matches, write_database
from .correspondences import Correspondences

__all__ = ["map_correspondences", "member_of_keypoints", "pool_correspondences", "sift_correspondences"]

Pair = tuple[int, int]


def sift_correspondences(
    image_dir: Path, names: Sequence[str], pairs: Sequence[Pair], max_size: int | None = 1024, num_threads: int = -1
) -> Correspondences:
    """COLMAP's SIFT keypoints of ``names`` (relative to ``image_dir``) and its matches of ``pairs``.

    Args:
        image_dir: the image folder.
        names: the images, in the order the indices of ``pairs`` refer to.
        pairs: index pairs ``(i, j)``.
        max_size: COLMAP extracts at this long side at most (keypoints come back in pixels of the file); ``None``
            keeps the images' size.
        num_threads: COLMAP's threads (-1: all cores).

    Returns:
        :class:`~rdn_kornia.sfm.Correspondences` in kornia's pixel-centre convention, pixels of the files.
    """
    start = time.perf_counter()
    extraction = pycolmap.FeatureExtractionOptions(max_image_size=max_size or -1, num_threads=num_threads)
    matching = pycolmap.FeatureMatchingOptions(num_threads=num_threads, skip_geometric_verification=True)
    with tempfile.TemporaryDirectory(prefix="sift-") as scratch:
        database = Path(scratch) / "sift.db"
        pycolmap.extract_features(database, image_dir, image_names=list(names), extraction_options=extraction)
        extracted = time.perf_counter()
        pycolmap.match_exhaustive(database, matching_options=matching)
        with pycolmap.Database.open(database) as db:
            ids = {image.name: image.image_id for image in db.read_all_images()}
            keypoints = [
                from_pixel_corner(torch.from_numpy(db.read_keypoints(ids[name])[:, :2].astype(np.float64))).numpy()
                for name in names
            ]
            matches = {
                (i, j): db.read_matches(ids[names[i]], ids[names[j]]).astype(np.int64).reshape(-1, 2) for i, j in pairs
            }
    seconds = {"features": extracted - start, "matches": time.perf_counter() - extracted}
    return Correspondences(keypoints, matches, seconds)


def pool_correspondences(members: Sequence[Correspondences]) -> tuple[Correspondences, list[np.ndarray]]:
    """The members' correspondences of one image set side by side (the module's rule).

    Args:
        members: correspondences of the same images, each with its own keypoints and matches.

    Returns:
        The pooled correspondences (``seconds`` summed over members), and per image the offsets :math:`(M + 1,)`
        int64 of the members' keypoints: member ``m``'s are ``offsets[m]:offsets[m + 1]``.

    Example:
        >>> a = Correspondences([np.zeros((2, 2)), np.zeros((3, 2))], {(0, 1): np.array([[1, 2]])})
        >>> b = Correspondences([np.ones((1, 2)), np.ones((1, 2))], {(0, 1): np.array([[0, 0]])})
        >>> pooled, offsets = pool_correspondences([a, b])
        >>> pooled.matches[(0, 1)].tolist(), offsets[1].tolist()
        ([[1, 2], [2, 3]], [0, 3, 4])
    """
    if not members:
        raise ValueError("pooling needs at least one member's correspondences")
    count = len(members[0].keypoints)
    if any(len(member.keypoints) != count for member in members):
        raise ValueError(f"pooled members must describe the same images, got {[len(m.keypoints) for m in members]}")
    offsets = [np.cumsum([0] + [len(member.keypoints[i]) for member in members]) for i in range(count)]
    keypoints = [
        np.concatenate([np.asarray(member.keypoints[i], np.float64).reshape(-1, 2) for member in members])
        for i in range(count)
    ]
    matches: dict[Pair, list[np.ndarray]] = {}
    for index, member in enumerate(members):
        for (i, j), pair in member.matches.items():
            shift = np.array([offsets[i][index], offsets[j][index]], np.int64)
            matches.setdefault((i, j), []).append(np.asarray(pair, np.int64).reshape(-1, 2) + shift)
    seconds: dict[str, float] = {}
    for member in members:
        for stage, value in member.seconds.items():
            seconds[stage] = seconds.get(stage, 0.0) + value
    pooled = {pair: np.concatenate(parts) for pair, parts in matches.items()}
    return Correspondences(keypoints, pooled, seconds), offsets


def member_of_keypoints(offsets: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """The member :math:`(K,)` int64 of keypoint ``indices`` :math:`(K,)` of an image with member ``offsets``."""
    return np.searchsorted(np.asarray(offsets), np.asarray(indices), side="right") - 1


def map_correspondences(
    output: Path,
    image_dir: Path,
    names: Sequence[str],
    correspondences: Correspondences,
    camera_mode: str = "auto",
    num_threads: int = -1,
    seed: int = 0,
) -> tuple[pycolmap.Reconstruction | None, dict[str, int]]:
    """COLMAP's reconstruction of ``names`` (relative to ``image_dir``) from ``correspondences``.

    Writes ``output/database.db`` (cameras, keypoints, raw matches, two-view geometries) and, when a model is found,
    ``output/sparse`` (the model with the most registered images, COLMAP binary); ``output`` must be new.

    Returns:
        The model (``None`` without one) and counts: ``models`` and ``verified_pairs``.
    """
    output.mkdir(parents=True)
    paths = [image_dir / name for name in names]
    sizes = [image_size(path) for path in paths]
    database = output / "database.db"
    write_database(database, names, paths, sizes, correspondences.keypoints, correspondences.matches, camera_mode)
    verified = verify_matches(database, num_threads, seed)
    models = incremental_mapping(database, image_dir, output / "mapper", num_threads, seed)
    shutil.rmtree(output / "mapper")
    if models:
        (output / "sparse").mkdir()
        models[0].write(output / "sparse")
    return (models[0] if models else None), {"models": len(models), "verified_pairs": verified}
