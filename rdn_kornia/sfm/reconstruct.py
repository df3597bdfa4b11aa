"""An image folder in, a COLMAP reconstruction out: correspondences, database, verification, mapping on a share of
the tracks, triangulation of all, summary."""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from kornia.feature import LocalFeatureMatcher

from ..feature import MAX_KEYPOINTS
from ..files import atomic_folder
from ..image import image_size, list_images
from .colmap import (
    drop_repeated_observations,
    incremental_mapping,
    model_statistics,
    sample_tracks,
    triangulate,
    verify_matches,
    write_database,
)
from .correspondences import Correspondences, dense_correspondences, sparse_correspondences

if TYPE_CHECKING:
    import pycolmap

__all__ = [
    "DEFAULT_MAX_EXHAUSTIVE",
    "DEFAULT_MERGE_CELL",
    "DENSE_TRANSITIVITY",
    "SFM_BOTH_WAYS",
    "SFM_MAPPING_SHARE",
    "SFM_MAX_KEYPOINTS",
    "SFM_MAX_RESIDUAL",
    "SFM_UNCHECKED_BELOW",
    "STAGES",
    "exhaustive_pairs",
    "read_pairs",
    "reconstruct",
]

#: without a pairs file, image sets up to this size are matched exhaustively (all N (N - 1) / 2 pairs)
DEFAULT_MAX_EXHAUSTIVE = 50
#: RDN's matched points of an image within one cell of this side (pixels of the resized image) become one keypoint,
#: so that tracks chain (chosen on the pose benchmark's validation scenes: docs/posebench.md)
DEFAULT_MERGE_CELL = 2.0
#: ``rdn-kornia sfm``'s bound of RDNMatcher's neighbours' check (``MatcherConfig.max_residual``, 1 px for a pair):
#: none, as COLMAP's two-view verification filters the mutual matches again, and with the mapper on a share of the
#: tracks (:data:`SFM_MAPPING_SHARE`) their larger number costs little time (chosen on the pose benchmark's
#: validation scenes: docs/posebench.md)
SFM_MAX_RESIDUAL = None
#: ``rdn-kornia sfm`` matches each pair both ways (``MatcherConfig.both_ways``, off for a pair), so that every image's
#: grid seeds tracks (:func:`~rdn_kornia.sfm.dense_correspondences`; chosen on the same scenes)
SFM_BOTH_WAYS = True
#: where ``rdn-kornia sfm``'s check is turned on (``--max-residual``), it applies to every pair
#: (``MatcherConfig.unchecked_below`` off): a pair too sparse to verify brings nothing rather than unverified matches
#: into the tracks
SFM_UNCHECKED_BELOW = None
#: ``rdn-kornia sfm``'s grid cap: :data:`~rdn_kornia.feature.MAX_KEYPOINTS`, not RDNMatcher's own
#: (:data:`~rdn_kornia.matcher.MATCHER_MAX_KEYPOINTS`, the stride-4 grid of a 1024-px image), as COLMAP's mapping time
#: grows with the points and their observations (chosen on the pose benchmark's validation scenes: docs/posebench.md)
SFM_MAX_KEYPOINTS = MAX_KEYPOINTS
#: ``rdn-kornia sfm``'s mapper runs on this share of the tracks, then all verified matches are triangulated from its
#: poses (:func:`~rdn_kornia.sfm.sample_tracks`; ``None``: the mapper on all; chosen on the pose benchmark's
#: validation scenes: docs/posebench.md)
SFM_MAPPING_SHARE = 0.1
#: the triangulation's hops through the correspondence graph (:func:`~rdn_kornia.sfm.triangulate`) for RDN's
#: merged tracks: a grid point matched both ways into two images links them through itself, two hops apart; a
#: detector's keypoints, matched in every pair, keep COLMAP's 1 (chosen on the pose benchmark's validation scenes:
#: docs/posebench.md)
DENSE_TRANSITIVITY = 2
#: the timed stages, in the order they run (``seconds`` of the summary; ``total`` is the whole run)
STAGES: tuple[str, ...] = ("features", "matches", "import", "verification", "mapping", "triangulation")


def exhaustive_pairs(count: int) -> list[tuple[int, int]]:
    """All pairs ``(i, j)``, ``i < j < count``, in rows: ``(0, 1), (0, 2), ..., (1, 2), ...``."""
    return [(i, j) for i in range(count) for j in range(i + 1, count)]


def read_pairs(path: Path, names: Sequence[str]) -> list[tuple[int, int]]:
    """The pairs of a text file of ``name0 name1`` lines (hloc's format, names relative to the image folder) as
    index pairs into ``names``; a pair named twice, in either order, is kept once, as first named."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pairs file not found: {path}")
    index = {name: i for i, name in enumerate(names)}
    pairs: dict[frozenset[int], tuple[int, int]] = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 2:
            raise ValueError(f"{path}:{number}: a pair is two image names, got {line!r}")
        unknown = [name for name in fields if name not in index]
        if unknown:
            raise ValueError(f"{path}:{number}: {unknown[0]!r} is not an image of the image folder")
        if fields[0] == fields[1]:
            raise ValueError(f"{path}:{number}: an image paired with itself, {fields[0]!r}")
        pair = (index[fields[0]], index[fields[1]])
        pairs.setdefault(frozenset(pair), pair)
    if not pairs:
        raise ValueError(f"{path} holds no pairs")
    return list(pairs.values())


def _new_output(output: Path) -> Path:
    if output.exists() and (not output.is_dir() or any(output.iterdir())):
        raise FileExistsError(f"{output} exists and is not an empty folder: choose a new output folder")
    return output


def _correspondences(matcher: torch.nn.Module, paths, pairs, max_size, merge_cell, progress) -> Correspondences:
    if isinstance(matcher, LocalFeatureMatcher):
        return sparse_correspondences(matcher, paths, pairs, max_size, progress)
    return dense_correspondences(matcher, paths, pairs, max_size, merge_cell, progress)


def _triangulated(
    models: list[pycolmap.Reconstruction], database: Path, image_dir: Path, scratch: Path, num_threads: int, hops: int
) -> list[pycolmap.Reconstruction]:
    """Each mapped model with all verified matches triangulated from its poses
    (:func:`~rdn_kornia.sfm.triangulate`), or as it is where that leaves fewer points (poses too poor for the
    matches: a model that fell apart)."""
    kept = []
    scratch.mkdir()
    for index, model in enumerate(models):
        triangulated = triangulate(model, database, image_dir, scratch / str(index), num_threads, hops)
        if triangulated.num_points3D() < model.num_points3D():
            print(
                f"model {index}: the triangulation from its poses kept {triangulated.num_points3D()} of its "
                f"{model.num_points3D()} mapped points; keeping the mapper's"
            )
            triangulated = model
        kept.append(triangulated)
    shutil.rmtree(scratch)
    return kept


def reconstruct(
    image_dir: str | Path,
    output: str | Path,
    matcher: torch.nn.Module,
    *,
    pairs: str | Path | None = None,
    max_exhaustive: int = DEFAULT_MAX_EXHAUSTIVE,
    max_size: int | None = 1024,
    merge_cell: float = DEFAULT_MERGE_CELL,
    mapping_share: float | None = SFM_MAPPING_SHARE,
    camera_mode: str = "auto",
    num_threads: int = -1,
    seed: int = 0,
    settings: dict[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Reconstruct the images of ``image_dir`` with COLMAP's incremental mapper on ``matcher``'s correspondences.

    Writes a new folder ``output``: ``database.db`` (cameras, images, keypoints, raw matches, two-view geometries,
    all verified inliers),
    ``sparse/0``, ``sparse/1``, ... (COLMAP binary models, the most registered images first, each 3D point observed
    at most once an image: :func:`~rdn_kornia.sfm.drop_repeated_observations`) and ``summary.json`` (what is
    returned). The folder appears only when the run finishes; an existing non-empty ``output`` is refused.

    Args:
        image_dir: images, searched recursively (:func:`~rdn_kornia.image.list_images`); names in the database
            are relative to it.
        output: the new output folder.
        matcher: a pair matcher that makes its own points per pair (:class:`~rdn_kornia.RDNMatcher`: the points
            are merged into tracks, :func:`~rdn_kornia.sfm.dense_correspondences`), or a kornia
            ``LocalFeatureMatcher`` (features once per image, :func:`~rdn_kornia.sfm.sparse_correspondences`).
        pairs: a file of ``name0 name1`` lines; ``None`` matches all pairs of up to ``max_exhaustive`` images.
        max_exhaustive: the most images matched exhaustively without ``pairs``.
        max_size: shrink images whose long side exceeds this before extraction; ``None`` keeps their size.
        merge_cell: the dense path's merge cell in pixels of the shrunk images
            (:func:`~rdn_kornia.sfm.merge_keypoints`).
        mapping_share: the share of the tracks, in ``(0, 1]``, that the incremental mapper runs on, after which all
            verified matches are triangulated from its poses (:func:`~rdn_kornia.sfm.sample_tracks`,
            :func:`~rdn_kornia.sfm.triangulate`, :data:`DENSE_TRANSITIVITY` hops for the dense path); ``None``: the
            mapper on all of them, no triangulation.
        camera_mode: ``auto``, ``single`` or ``per-image`` (:func:`~rdn_kornia.sfm.write_database`).
        num_threads: COLMAP's threads (-1: all cores).
        seed: the seed of COLMAP's RANSAC and mapper, and of the tracks' sampling.
        settings: recorded in the summary as they are (the command puts its feature options there).
        progress: show progress bars.

    Returns:
        The summary: ``images``, ``pairs``, ``keypoints_per_image``, ``matches_per_pair``, ``verified_pairs``,
        ``models``, ``model`` (:func:`~rdn_kornia.sfm.model_statistics` of ``sparse/0``, ``None`` without a model),
        ``seconds`` (each of :data:`STAGES` and ``total``; ``mapping`` includes the tracks' sampling) and
        ``settings``.

    Raises:
        FileNotFoundError, NotADirectoryError: ``image_dir`` or ``pairs`` is missing.
        FileExistsError: ``output`` exists and is not an empty folder.
        ValueError: fewer than 2 images, an unreadable image, a bad pairs file, too many images without one, a
            ``mapping_share`` outside ``(0, 1]``.
    """
    start = time.perf_counter()
    if mapping_share is not None and not 0 < mapping_share <= 1:
        raise ValueError(f"the share of the tracks to map must be in (0, 1] or None, got {mapping_share}")
    image_dir, output = Path(image_dir), _new_output(Path(output))
    paths = list_images(image_dir)
    if len(paths) < 2:
        raise ValueError(f"{image_dir} holds {len(paths)} image: structure from motion needs at least 2")
    names = [path.relative_to(image_dir).as_posix() for path in paths]
    sizes = [image_size(path) for path in paths]  # refuses an unreadable image before any work
    if pairs is not None:
        pair_list = read_pairs(Path(pairs), names)
    elif len(paths) > max_exhaustive:
        raise ValueError(
            f"{image_dir} holds {len(paths)} images, more than {max_exhaustive} to match exhaustively: give a pairs "
            "file or raise the limit"
        )
    else:
        pair_list = exhaustive_pairs(len(paths))
    print(f"{len(paths)} images, {len(pair_list)} pairs")
    with atomic_folder(output) as staging:
        found = _correspondences(matcher, paths, pair_list, max_size, merge_cell, progress)
        seconds = dict(found.seconds)
        keypoints = float(np.mean([len(points) for points in found.keypoints]))
        matches = float(np.mean([len(pair) for pair in found.matches.values()]))
        print(f"features: {keypoints:.0f} keypoints per image ({seconds['features']:.1f} s)")
        print(f"matches: {matches:.0f} per pair ({seconds['matches']:.1f} s)")
        tick = time.perf_counter()
        database = staging / "database.db"
        write_database(database, names, paths, sizes, found.keypoints, found.matches, camera_mode)
        seconds["import"] = time.perf_counter() - tick
        print("verifying pairs (COLMAP two-view geometry) ...")
        tick = time.perf_counter()
        verified = verify_matches(database, num_threads, seed)
        seconds["verification"] = time.perf_counter() - tick
        print(f"verification: {verified} of {len(pair_list)} pairs verified ({seconds['verification']:.1f} s)")
        tick = time.perf_counter()
        if mapping_share is None:
            print("mapping (COLMAP incremental mapper) ...")
            models = incremental_mapping(database, image_dir, staging / "mapper", num_threads, seed)
        else:
            subset = staging / "mapped_tracks.db"
            kept = sample_tracks(database, subset, mapping_share, seed=seed)
            print(
                f"mapping (COLMAP incremental mapper) on {mapping_share:g} of the tracks: {kept} verified matches ..."
            )
            models = incremental_mapping(subset, image_dir, staging / "mapper", num_threads, seed)
            subset.unlink()
        seconds["mapping"] = time.perf_counter() - tick
        tick = time.perf_counter()
        if mapping_share is not None and models:
            print("triangulating all verified matches from the poses (COLMAP point triangulator) ...")
            hops = 1 if isinstance(matcher, LocalFeatureMatcher) else DENSE_TRANSITIVITY
            models = _triangulated(models, database, image_dir, staging / "triangulation", num_threads, hops)
        seconds["triangulation"] = time.perf_counter() - tick
        repeated = sum(drop_repeated_observations(model) for model in models)
        print(f"{repeated} repeated observations dropped (a 3D point observed twice in one image)")
        shutil.rmtree(staging / "mapper")
        for index, model in enumerate(models):
            (staging / "sparse" / str(index)).mkdir(parents=True)
            model.write(staging / "sparse" / str(index))
        seconds["total"] = time.perf_counter() - start
        summary = {
            "image_dir": str(image_dir),
            "images": len(paths),
            "pairs": len(pair_list),
            "keypoints_per_image": keypoints,
            "matches_per_pair": matches,
            "verified_pairs": verified,
            "models": len(models),
            "model": model_statistics(models[0]) if models else None,
            "seconds": {stage: round(seconds[stage], 3) for stage in (*STAGES, "total")},
            "settings": {
                "max_size": max_size,
                "merge_cell": merge_cell,
                "mapping_share": mapping_share,
                "camera_mode": camera_mode,
                "seed": seed,
                **(settings or {}),
            },
        }
        (staging / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    for line in summary_lines(summary):
        print(line)
    return summary


def summary_lines(summary: dict[str, Any]) -> list[str]:
    """The summary as printed lines: the model's numbers and each stage's time."""
    model = summary["model"]
    if model is None:
        lines = [f"no model: COLMAP registered no image pair of the {summary['images']} images"]
    else:
        lines = [
            f"model sparse/0 of {summary['models']}: {model['registered_images']} of {summary['images']} images "
            f"registered, {model['points3D']} 3D points, mean track length {model['mean_track_length']:.2f} "
            f"({model['mean_track_images']:.2f} images), "
            f"mean reprojection error {model['mean_reprojection_error']:.3f} px"
        ]
    times = ", ".join(f"{stage} {summary['seconds'][stage]:.1f} s" for stage in (*STAGES, "total"))
    return [*lines, f"time: {times}"]
