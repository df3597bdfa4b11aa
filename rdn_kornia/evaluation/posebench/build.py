"""The real-3D pose benchmark in LoFTR's MegaDepth-1500 layout, built from pooled COLMAP reconstructions.

For each scene of the source list (:mod:`~rdn_kornia.evaluation.posebench.sources`):

1. its listed images, upright and shrunk to ``long_side``, into ``scenes/<scene>/sfm/images``;
2. each member's correspondences of all pairs, once (COLMAP's SIFT, or a matcher as ``rdn-kornia sfm`` uses it);
   the ``pool``'s side by side (:func:`~rdn_kornia.sfm.pooled.pool_correspondences`) → COLMAP's verification and
   incremental mapper (bundle adjustment over all images) → ``sfm/pooled``, the pseudo ground truth; the
   ``check`` pool's the same way → ``sfm/check``, a second reconstruction to measure the ground truth against;
3. the ground truth undistorted by COLMAP (``PINHOLE`` cameras, images resampled) → ``scenes/<scene>/images`` and
   ``scenes/<scene>/sparse``;
4. its pairs (:class:`~rdn_kornia.evaluation.posebench.groundtruth.PairSelection`) → ``scene_info.npz``, and
   ``quality.json`` (:func:`build_posebench` lists its fields).

Then per split, ``scene_info/<split>/<scene>.npz`` and ``megadepth_test_1500.txt``, and ``gt_quality.json`` (the
settings and each scene's quality). :class:`~rdn_kornia.evaluation.datasets.MegaDepth1500` reads a split with
``root=OUTPUT, scene_info=OUTPUT/scene_info/<split>``; image paths are ``scenes/<scene>/images/<name>``, poses
world-to-camera, intrinsics in COLMAP's convention, as in LoFTR's files.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import torch
from kornia.feature import LocalFeatureMatcher

from ...data.scene_info import object_array
from ...files import atomic_folder, atomic_output
from ...sfm.colmap import model_statistics
from ...sfm.correspondences import Correspondences, dense_correspondences, sparse_correspondences
from ...sfm.pooled import map_correspondences, member_of_keypoints, pool_correspondences, sift_correspondences
from ...sfm.reconstruct import exhaustive_pairs
from .groundtruth import PairSelection, covisibility, model_poses, pose_agreement, select_pairs, value_spread
from .sources import (
    POSEBENCH_SOURCES,
    SPLITS,
    load_posebench_sources,
    prepare_scene_images,
    read_reference_poses,
    read_source_file,
    scene_split,
)

__all__ = ["SIFT", "build_posebench", "scene_line", "write_scene_info"]

SIFT = "sift"
"""The member name of COLMAP's own SIFT (its matcher is ``None``)."""
_SETTINGS = "posebench.json"
_LISTING = "megadepth_test_1500.txt"
_JPEG_QUALITY = 95
#: RDN's merge cell in the ground truth's pool (pixels), as it was built
_MERGE_CELL = 1.0


def write_scene_info(
    path: Path,
    image_paths: Sequence[str],
    intrinsics: Sequence[np.ndarray],
    poses: Sequence[np.ndarray],
    pairs: Sequence[tuple[tuple[int, int], float]],
) -> None:
    """A LoFTR scene-info file: ``image_paths``, ``depth_paths`` (``None``), ``intrinsics`` :math:`(3, 3)` (COLMAP
    convention), ``poses`` :math:`(4, 4)` (world-to-camera) and ``pair_infos`` ``((i0, i1), overlap, (0, 2))``."""
    info = {
        "image_paths": object_array(list(image_paths)),
        "depth_paths": object_array([None] * len(image_paths)),
        "intrinsics": object_array([np.asarray(K, np.float64) for K in intrinsics]),
        "poses": object_array([np.asarray(pose, np.float64) for pose in poses]),
        "pair_infos": object_array([((i, j), float(overlap), np.zeros((0, 2))) for (i, j), overlap in pairs]),
    }
    with atomic_output(path) as partial, partial.open("wb") as file:
        np.savez(file, **info)


def _member_correspondences(
    matcher: torch.nn.Module | None, image_dir: Path, names, pairs, max_size, num_threads, progress
) -> Correspondences:
    if matcher is None:
        return sift_correspondences(image_dir, names, pairs, max_size, num_threads)
    paths = [image_dir / name for name in names]
    if isinstance(matcher, LocalFeatureMatcher):
        return sparse_correspondences(matcher, paths, pairs, max_size, progress)
    return dense_correspondences(matcher, paths, pairs, max_size, _MERGE_CELL, progress)


def _observations_by_member(model: pycolmap.Reconstruction, offsets: list[np.ndarray], pool: Sequence[str]) -> dict:
    """The fraction of the model's 3D-point observations on each member's keypoints (image ids are 1 + index)."""
    counts = np.zeros(len(pool), np.int64)
    for point in model.points3D.values():
        for element in point.track.elements:
            counts[member_of_keypoints(offsets[element.image_id - 1], element.point2D_idx)] += 1
    return {member: float(count / max(counts.sum(), 1)) for member, count in zip(pool, counts)}


def _undistort(model_dir: Path, image_dir: Path, scene_dir: Path, num_threads: int) -> pycolmap.Reconstruction:
    """COLMAP's undistortion of the model's images into ``scene_dir/images`` and its model into ``scene_dir/sparse``."""
    scratch = scene_dir / "undistorted"
    pycolmap.undistort_images(scratch, model_dir, image_dir, jpeg_quality=_JPEG_QUALITY, num_threads=num_threads)
    (scratch / "images").rename(scene_dir / "images")
    (scratch / "sparse").rename(scene_dir / "sparse")
    shutil.rmtree(scratch)
    return pycolmap.Reconstruction(scene_dir / "sparse")


def _build_scene(scene_dir: Path, scene: str, sources: dict, repos: Path, members: Mapping, conf: dict, progress):
    """One scene into ``scene_dir`` (new); its quality."""
    start = time.perf_counter()
    seconds: dict[str, float] = {}
    image_dir = scene_dir / "sfm" / "images"
    names = prepare_scene_images(sources, scene, repos, image_dir, conf["long_side"])
    pairs = exhaustive_pairs(len(names))
    found = {}
    for member in dict.fromkeys([*conf["pool"], *conf["check"]]):
        print(f"{scene}: {member} correspondences of {len(pairs)} pairs ...")
        tick = time.perf_counter()
        found[member] = _member_correspondences(
            members[member], image_dir, names, pairs, conf["max_size"], conf["num_threads"], progress
        )
        seconds[member] = time.perf_counter() - tick
    reconstructions = {}
    for role in ("pool", "check"):
        tick = time.perf_counter()
        pooled, offsets = pool_correspondences([found[member] for member in conf[role]])
        model, counts = map_correspondences(
            scene_dir / "sfm" / ("pooled" if role == "pool" else "check"),
            image_dir,
            names,
            pooled,
            conf["camera_mode"],
            conf["num_threads"],
            conf["seed"],
        )
        reconstructions[role] = (model, counts, offsets)
        seconds[f"mapping_{role}"] = time.perf_counter() - tick
    truth, counts, offsets = reconstructions["pool"]
    quality: dict[str, Any] = {"split": scene_split(sources, scene), "images": len(names), "excluded": None}
    if truth is None:
        quality["excluded"] = "COLMAP found no model"
        return {**quality, "seconds": {**seconds, "total": time.perf_counter() - start}}
    quality["ground_truth"] = {
        **model_statistics(truth),
        **counts,
        "observations_by_member": _observations_by_member(truth, offsets, conf["pool"]),
    }
    undistorted = _undistort(scene_dir / "sfm" / "pooled" / "sparse", image_dir, scene_dir, conf["num_threads"])
    poses = model_poses(undistorted)
    registered = list(poses)
    candidates = covisibility(undistorted)
    selected, rejected = select_pairs(candidates, PairSelection(**conf["selection"]))
    pair_names = [(registered[pair.i], registered[pair.j]) for pair in selected]
    quality["pairs"] = {
        "candidates": len(candidates),
        "selected": len(selected),
        "rejected": rejected,
        "shared": value_spread([pair.shared for pair in selected]),
        "overlap": value_spread([pair.overlap for pair in selected]),
        "angle_deg": value_spread([pair.angle for pair in selected]),
    }
    check, check_counts, _ = reconstructions["check"]
    check_poses = model_poses(check) if check is not None else {}
    quality["check"] = {
        "pool": list(conf["check"]),
        "model": None if check is None else {**model_statistics(check), **check_counts},
        **pose_agreement(poses, check_poses, pair_names),
    }
    reference = read_reference_poses(sources, scene, repos)
    quality["reference"] = None if reference is None else pose_agreement(poses, reference, pair_names)
    if selected:
        by_name = {image.name: image for image in undistorted.images.values()}
        write_scene_info(
            scene_dir / "scene_info.npz",
            [f"scenes/{scene}/images/{name}" for name in registered],
            [by_name[name].camera.calibration_matrix() for name in registered],
            [poses[name] for name in registered],
            [((pair.i, pair.j), pair.overlap) for pair in selected],
        )
    else:
        quality["excluded"] = "no pair passes the selection"
    return {**quality, "seconds": {**seconds, "total": time.perf_counter() - start}}


def _check_output(output: Path, settings: dict) -> None:
    """Refuse an output that is not empty and not a benchmark of ``settings``; record them in a new one."""
    path = output / _SETTINGS
    if path.is_file():
        existing = json.loads(path.read_text())
        if existing != settings:
            differing = sorted(key for key in {**existing, **settings} if existing.get(key) != settings.get(key))
            raise FileExistsError(f"{output} holds a posebench of other settings (differing: {differing})")
        return
    if output.exists() and (not output.is_dir() or any(output.iterdir())):
        raise FileExistsError(f"{output} exists and is not an empty folder: choose a new output folder")
    with atomic_output(path) as partial:
        partial.write_text(json.dumps(settings, indent=2) + "\n")


def scene_line(scene: str, quality: dict) -> str:
    """One printed line of a scene's quality."""
    if quality["excluded"] and "ground_truth" not in quality:
        return f"{scene} ({quality['split']}): excluded, {quality['excluded']}"
    truth, check, reference = quality["ground_truth"], quality["check"], quality["reference"]
    line = (
        f"{scene} ({quality['split']}): {truth['registered_images']}/{quality['images']} registered, "
        f"reprojection {truth['mean_reprojection_error']:.2f} px, {quality['pairs']['selected']} pairs; "
        f"check {'+'.join(check['pool'])}: AUC@5 {check['auc']['@5']:.3f}, "
        f"median rotation {check['rotation_deg']['median'] or float('nan'):.2f} deg"
    )
    if reference is not None:
        line += f"; reference cameras: AUC@5 {reference['auc']['@5']:.3f}"
    return line + (f" (excluded: {quality['excluded']})" if quality["excluded"] else "")


def build_posebench(
    output: str | Path,
    members: Mapping[str, torch.nn.Module | None],
    *,
    repos: str | Path,
    sources: str | Path = POSEBENCH_SOURCES,
    scenes: Sequence[str] | None = None,
    pool: Sequence[str] | None = None,
    check: Sequence[str] = (SIFT,),
    long_side: int | None = 1600,
    max_size: int | None = 1024,
    selection: PairSelection = PairSelection(),
    camera_mode: str = "auto",
    num_threads: int = -1,
    seed: int = 0,
    settings: dict[str, Any] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Build the benchmark of ``scenes`` into ``output`` (the module's steps and layout).

    A scene is written into a temporary folder and moved into place when done, so a killed build resumes with the
    scenes it finished (the same call again); ``posebench.json`` holds the settings, and an output of other
    settings, or any other non-empty folder, is refused.

    Args:
        output: the benchmark folder.
        members: the pool members by name: a matcher (an :class:`~rdn_kornia.RDNMatcher`, or a kornia
            ``LocalFeatureMatcher``, as :func:`~rdn_kornia.sfm.reconstruct` takes them) or ``None`` for COLMAP's
            SIFT (:data:`SIFT`).
        repos: the folder of the source repositories (``<owner>+<name>``, checkouts or git directories).
        sources: the source list.
        scenes: the scenes to build (default: all of the list).
        pool: the members pooled into the ground truth (default: all of ``members``).
        check: the members of the second reconstruction; it must differ from ``pool``.
        long_side: the images' long side (shrunk, never enlarged); ``None`` keeps them.
        max_size: every member's long side for extraction and matching (keypoints map back to the images).
        selection: the pair rule.
        camera_mode: COLMAP's cameras (:func:`~rdn_kornia.sfm.write_database`).
        num_threads: COLMAP's threads (-1: all cores).
        seed: the seed of COLMAP's RANSAC and mapper.
        settings: the members' own settings, recorded with the rest (weights, matcher options).
        progress: show the matchers' progress bars.

    Returns:
        ``gt_quality.json``'s content: ``settings`` and ``scenes``, each scene's quality: ``split``, ``images``,
        ``excluded`` (``None``, or why the scene has no pairs in the layout), ``ground_truth``
        (:func:`~rdn_kornia.sfm.model_statistics` of the pooled model, ``models``, ``verified_pairs``,
        ``observations_by_member``), ``pairs`` (``candidates``, ``selected``, ``rejected`` per test, and the spread
        of ``shared``, ``overlap``, ``angle_deg``), ``check`` (``pool``, ``model``, and
        :func:`~rdn_kornia.evaluation.posebench.groundtruth.pose_agreement` of its poses with the ground truth),
        ``reference`` (the same for the source's reference cameras, or ``None``) and ``seconds``.

    Raises:
        FileNotFoundError: the source list or a scene's repository folder or file is missing.
        FileExistsError: ``output`` is neither new, empty, nor a benchmark of the same settings.
        ValueError: a bad source list (a scene with fewer than 3 images), an unknown scene or member, or ``check``
            equal to ``pool``.
    """
    output, repos = Path(output), Path(repos)
    listing = load_posebench_sources(sources)
    scenes = list(listing["scenes"] if scenes is None else dict.fromkeys(scenes))
    unknown = [scene for scene in scenes if scene not in listing["scenes"]]
    if unknown:
        raise ValueError(f"unknown posebench scenes {unknown}; {sources} lists {sorted(listing['scenes'])}")
    pool = list(members if pool is None else pool)
    missing = [member for member in [*pool, *check] if member not in members]
    if missing or not pool or not check:
        raise ValueError(f"pool {pool} and check {list(check)} must be non-empty and name members of {list(members)}")
    if set(pool) == set(check):
        raise ValueError(f"the check pool {list(check)} equals the pool: the check needs other features")
    for scene in scenes:  # every input before any work: the repository and its first file
        record = listing["scenes"][scene]
        first = sorted(record["files"])[0]
        read_source_file(repos, record["repository"], f"{record['folder']}/{first}", record["files"][first])
    repositories = {listing["scenes"][scene]["repository"] for scene in scenes}
    conf = {
        "scenes": {scene: listing["scenes"][scene] for scene in scenes},
        "split": {split: [scene for scene in listing["split"].get(split, []) if scene in scenes] for split in SPLITS},
        "repositories": {repository: listing["repositories"][repository] for repository in sorted(repositories)},
        "pool": pool,
        "check": list(check),
        "long_side": long_side,
        "max_size": max_size,
        "selection": asdict(selection),
        "camera_mode": camera_mode,
        "seed": seed,
        "members": settings or {},
    }
    _check_output(output, conf)
    qualities = {}
    for scene in scenes:
        scene_dir = output / "scenes" / scene
        if (scene_dir / "quality.json").is_file():
            qualities[scene] = json.loads((scene_dir / "quality.json").read_text())
            print(f"{scene}: built before, kept")
            continue
        with atomic_folder(scene_dir) as staging:
            quality = _build_scene(
                staging, scene, listing, repos, members, {**conf, "num_threads": num_threads}, progress
            )
            (staging / "quality.json").write_text(json.dumps(quality, indent=2) + "\n")
        qualities[scene] = quality
        print(scene_line(scene, quality))
    for split in SPLITS:
        built = [scene for scene in conf["split"][split] if (output / "scenes" / scene / "scene_info.npz").is_file()]
        folder = output / "scene_info" / split
        if built and not folder.exists():
            with atomic_folder(folder) as staging:
                for scene in built:
                    shutil.copyfile(output / "scenes" / scene / "scene_info.npz", staging / f"{scene}.npz")
                (staging / _LISTING).write_text("".join(f"{scene}.npz\n" for scene in built))
    report = {"settings": {key: value for key, value in conf.items() if key != "scenes"}, "scenes": qualities}
    with atomic_output(output / "gt_quality.json") as partial:
        partial.write_text(json.dumps(report, indent=2) + "\n")
    return report
