"""Correspondences into a COLMAP database, two-view verification and incremental mapping, all through pycolmap.

- **Cameras** (:func:`write_database`): ``SIMPLE_RADIAL`` (COLMAP's default model) with the focal length that
  COLMAP infers from the file (EXIF, else ``1.2 * max(W, H)``), one per image (``per-image``), one for all
  (``single``, images of one size), or, with ``auto``, one per group of images of one size and one inferred camera
  (close to COLMAP's ``AUTO``, which groups by EXIF camera and size). Each camera gets a trivial rig and each image
  a trivial frame, as pycolmap's own importer makes them.
- **Keypoints** go in with COLMAP's pixel convention (the top-left pixel's corner at ``(0, 0)``: kornia's ``+ 0.5``),
  without descriptors; **matches** as the raw matches of each pair.
- **Verification** is COLMAP's (:func:`pycolmap.geometric_verification` on the matched pairs: RANSAC of
  E / F / H per pair, the two-view geometries that the mapper reads); **mapping** is
  :func:`pycolmap.incremental_mapping`, seeded.
- **Mapping on a share of the tracks** (:func:`sample_tracks`, then :func:`triangulate`): the incremental mapper's
  repeated bundle adjustments cost time with every 3D point, while the poses need far fewer points than a dense
  grid gives. So the mapper may run on a seeded random share of the tracks (the connected components of the
  verified matches, :func:`match_tracks`, with at most one keypoint an image: a sampled track keeps all its
  matches; the matches of other components are sampled one by one; a pair keeps at least 100 matches where it has
  them, so that weakly connected images still register), and COLMAP's
  point triangulator then triangulates all verified matches from the found poses, which it keeps fixed
  (:func:`pycolmap.triangulate_points`, as hloc triangulates from reference poses).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pycolmap
import torch

from ..geometry import to_pixel_corner

__all__ = [
    "CAMERA_MODES",
    "colmap_log_level",
    "drop_repeated_observations",
    "incremental_mapping",
    "match_tracks",
    "model_statistics",
    "sample_tracks",
    "triangulate",
    "verify_matches",
    "write_database",
]

CAMERA_MODES: tuple[str, ...] = ("auto", "single", "per-image")
_CAMERA_MODEL = "SIMPLE_RADIAL"


def _cameras(paths: Sequence[Path], sizes: Sequence[tuple[int, int]], mode: str) -> list[pycolmap.Camera]:
    """The camera of each image (shared objects where images share one), ids from 1."""
    if mode not in CAMERA_MODES:
        raise ValueError(f"camera mode must be one of {', '.join(CAMERA_MODES)}, got {mode!r}")
    if mode == "single" and len(set(sizes)) > 1:
        raise ValueError(f"camera mode 'single' needs images of one size, got {len(set(sizes))} sizes: {set(sizes)}")
    options = pycolmap.ImageReaderOptions(camera_model=_CAMERA_MODEL)
    groups: dict[object, pycolmap.Camera] = {}
    cameras = []
    for index, (path, size) in enumerate(zip(paths, sizes)):
        try:
            camera = pycolmap.infer_camera_from_image(path, options)
        except ValueError:  # a file PIL reads and COLMAP's reader does not: COLMAP's guess without EXIF
            camera = None
        if camera is None or (camera.width, camera.height) != size:  # trust the size we matched in
            camera = pycolmap.Camera.create_from_model_name(0, _CAMERA_MODEL, 1.2 * max(size), *size)
        inferred = (size, tuple(camera.params.tolist()), camera.has_prior_focal_length)
        key = {"single": 0, "per-image": index, "auto": inferred}[mode]
        if key not in groups:
            camera.camera_id = len(groups) + 1
            groups[key] = camera
        cameras.append(groups[key])
    return cameras


def write_database(
    database: Path,
    names: Sequence[str],
    paths: Sequence[Path],
    sizes: Sequence[tuple[int, int]],
    keypoints: Sequence[np.ndarray],
    matches: dict[tuple[int, int], np.ndarray],
    camera_mode: str = "auto",
) -> None:
    """A new COLMAP database of cameras, images (ids ``1 + index``), keypoints and raw matches.

    Args:
        database: the file to create (must not exist).
        names: image names relative to the image folder, as the mapper reads them.
        paths: the image files (for the cameras' EXIF).
        sizes: ``(W, H)`` of each image file.
        keypoints: per image :math:`(N_i, 2)`, kornia's pixel-centre convention, pixels of the file.
        matches: per pair ``(i, j)`` :math:`(M, 2)` keypoint indices.
        camera_mode: one of :data:`CAMERA_MODES`.
    """
    if database.exists():
        raise FileExistsError(f"{database} exists: the database must be new")
    cameras = _cameras(paths, sizes, camera_mode)
    layout = pycolmap.Reconstruction()  # builds the trivial rigs and frames COLMAP 3.12+ databases need
    for camera in {camera.camera_id: camera for camera in cameras}.values():
        layout.add_camera_with_trivial_rig(camera)
    for index, (name, camera) in enumerate(zip(names, cameras)):
        layout.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=camera.camera_id, image_id=index + 1))
    with pycolmap.Database.open(database) as db:
        for camera in layout.cameras.values():
            db.write_camera(camera, use_camera_id=True)
        for rig in layout.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in layout.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in layout.images.values():
            db.write_image(image, use_image_id=True)
        for index, points in enumerate(keypoints):
            corner = to_pixel_corner(torch.from_numpy(np.asarray(points, np.float64))).numpy()
            db.write_keypoints(index + 1, corner.astype(np.float32).reshape(-1, 2))
        for (i, j), pair_matches in matches.items():
            db.write_matches(i + 1, j + 1, np.asarray(pair_matches, np.uint32).reshape(-1, 2))


def verify_matches(database: Path, num_threads: int = -1, seed: int = 0) -> int:
    """COLMAP's two-view geometric verification of every matched pair of ``database``; the verified pairs."""
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = seed
    pycolmap.geometric_verification(
        database,
        verifier_options=pycolmap.GeometricVerifierOptions(num_threads=num_threads),
        pairing_options=pycolmap.ExistingMatchedPairingOptions(),
        two_view_geometry_options=options,
    )
    with pycolmap.Database.open(database) as db:
        return int(db.num_verified_image_pairs())


def incremental_mapping(
    database: Path, image_dir: Path, scratch: Path, num_threads: int = -1, seed: int = 0
) -> list[pycolmap.Reconstruction]:
    """COLMAP's incremental mapper on ``database``: its models, the most registered images first (COLMAP writes
    them into ``scratch`` as it finds them; the caller writes the sorted ones)."""
    options = pycolmap.IncrementalPipelineOptions(num_threads=num_threads, random_seed=seed)
    scratch.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, scratch, options)
    return sorted(models.values(), key=lambda model: -model.num_reg_images())


def match_tracks(first: np.ndarray, second: np.ndarray, count: int) -> np.ndarray:
    """The component of each of ``count`` keypoints in the graph whose edges are matches (a track where it holds at
    most one keypoint an image: :func:`sample_tracks`).

    Args:
        first, second: :math:`(M,)` the two keypoints of each match, global keypoint numbers in ``[0, count)``.
        count: the number of keypoints.

    Returns:
        :math:`(count,)` int64, the smallest keypoint number of each keypoint's component (an unmatched keypoint is its
        own track).
    """
    first, second = np.asarray(first, np.int64), np.asarray(second, np.int64)
    label = np.arange(count, dtype=np.int64)  # always a member of the keypoint's component, at most the keypoint
    while True:
        smaller = np.minimum(label[first], label[second])
        for ends in (first, second):  # each end and the label it points to take the match's smaller label
            np.minimum.at(label, label[ends], smaller)
            np.minimum.at(label, ends, smaller)
        while not np.array_equal(label[label], label):  # labels jump to their label's label
            label = label[label]
        if np.array_equal(label[first], label[second]):
            return label


def sample_tracks(database: Path, subset: Path, share: float, *, min_matches: int = 100, seed: int = 0) -> int:
    """A copy ``subset`` of a verified ``database`` whose two-view geometries keep only the inlier matches of a
    seeded random ``share`` of the tracks (:func:`match_tracks`), and of the matches that no track holds; the
    inlier matches kept.

    A track is a component of the matches with at most one keypoint in each image, and is kept whole or not at all.
    A component with two keypoints in one image is not one point but several, joined by matches of neighbouring
    keypoints (dense matches percolate into components of thousands of keypoints): each of its matches is kept or
    not on its own. A pair left with fewer than ``min_matches`` of its inlier matches gets random further tracks
    (or such matches) of its own until it has ``min_matches`` (or all of them), so that a weakly connected image can
    still be registered.

    Raises:
        ValueError: ``share`` is not in ``(0, 1]``, or ``min_matches`` is negative.
        FileExistsError: ``subset`` exists.
    """
    if not 0 < share <= 1:
        raise ValueError(f"the share of the tracks to map must be in (0, 1], got {share}")
    if min_matches < 0:
        raise ValueError(f"the least matches a pair keeps must be >= 0, got {min_matches}")
    if subset.exists():
        raise FileExistsError(f"{subset} exists: the database must be new")
    with pycolmap.Database.open(database) as db:
        pair_ids, geometries = db.read_two_view_geometries()
        counts = {image.image_id: db.num_keypoints_for_image(image.image_id) for image in db.read_all_images()}
    ids = sorted(counts)
    sizes = np.array([counts[image_id] for image_id in ids], np.int64)
    offset, total = dict(zip(ids, (np.cumsum(sizes) - sizes).tolist())), int(sizes.sum())
    pairs = [pycolmap.pair_id_to_image_pair(pair_id) for pair_id in pair_ids]
    inliers = [np.asarray(geometry.inlier_matches, np.int64).reshape(-1, 2) for geometry in geometries]
    # each pair's matches as global keypoint numbers (M, 2): image i's keypoints numbered after those of lower ids
    numbered = [matches + np.array([offset[i], offset[j]]) for (i, j), matches in zip(pairs, inliers)]
    first, second = np.concatenate([np.zeros((0, 2), np.int64), *numbered]).T
    track = match_tracks(first, second, total)
    image = np.repeat(np.arange(len(ids)), sizes)  # of each keypoint
    matched = np.unique(np.concatenate([first, second]))
    images = np.unique(track[matched] * len(counts) + image[matched]) // len(counts)  # a track's label per image
    whole = np.bincount(track[matched], minlength=total) == np.bincount(images, minlength=total)
    # what is sampled: a track at its label (its smallest keypoint), any other match at total + its number
    starts = np.cumsum([0, *(len(matches) for matches in numbered)])
    tracks = [
        np.where(whole[track[matches[:, 0]]], track[matches[:, 0]], total + start + np.arange(len(matches)))
        for matches, start in zip(numbered, starts)
    ]
    rng = np.random.default_rng(seed)
    sampled = rng.random(total + starts[-1]) < share
    for pair_tracks in tracks:
        missing = min_matches - int(sampled[pair_tracks].sum())
        if missing > 0:
            sampled[rng.permutation(pair_tracks[~sampled[pair_tracks]])[:missing]] = True
    kept = 0
    shutil.copyfile(database, subset)
    with pycolmap.Database.open(subset) as db:
        db.clear_two_view_geometries()
        for (i, j), matches, pair_tracks, geometry in zip(pairs, inliers, tracks, geometries):
            geometry.inlier_matches = matches[sampled[pair_tracks]]
            kept += len(geometry.inlier_matches)
            db.write_two_view_geometry(i, j, geometry)
    return kept


def triangulate(
    model: pycolmap.Reconstruction,
    database: Path,
    image_dir: Path,
    scratch: Path,
    num_threads: int = -1,
    transitivity: int = 1,
) -> pycolmap.Reconstruction:
    """A copy of ``model`` (its poses and cameras) with its 3D points triangulated again from all verified matches
    of ``database`` (COLMAP's point triangulator: poses and intrinsics fixed, points refined); ``model`` is left
    as it is.

    ``transitivity`` is the triangulator's hops through the correspondence graph to create or continue a track
    (COLMAP's default 1), and five times it the hops to complete one (COLMAP's 5).

    Raises:
        ValueError: ``transitivity`` is below 1.
    """
    if transitivity < 1:
        raise ValueError(f"the triangulation's transitivity must be >= 1 hop, got {transitivity}")
    options = pycolmap.IncrementalPipelineOptions(num_threads=num_threads)
    options.triangulation.max_transitivity = transitivity
    options.triangulation.complete_max_transitivity = 5 * transitivity
    scratch.mkdir(parents=True, exist_ok=True)
    copy = pycolmap.Reconstruction(model)  # the triangulator works in place
    return pycolmap.triangulate_points(copy, database, image_dir, scratch, clear_points=True, options=options)


def drop_repeated_observations(model: pycolmap.Reconstruction) -> int:
    """Keep one observation per image of each 3D point of ``model`` (in place): of a point's observations in one
    image, the one nearest to its projection; the number of observations deleted.

    A track may observe one point twice in an image: two merged keypoints of one image a few pixels apart. Such a
    repeat adds no view, counts twice in COLMAP's track length and weighs the image twice. The keypoints of the
    deleted observations stay, unassigned; the points' mean reprojection errors are recomputed.
    """
    repeated = []
    for point in model.points3D.values():
        observed: dict[int, list[int]] = {}
        for element in point.track.elements:
            observed.setdefault(element.image_id, []).append(element.point2D_idx)
        if len(observed) < 2:  # a point of one image (not the triangulator's): deleting would delete it
            continue
        for image_id, indices in observed.items():
            if len(indices) == 1:
                continue
            image = model.images[image_id]
            projected = image.project_point(point.xyz)  # None behind the camera: the first is kept
            distances = [0.0 if projected is None else np.hypot(*(image.points2D[i].xy - projected)) for i in indices]
            nearest = indices[int(np.argmin(distances))]
            repeated.extend((image_id, index) for index in indices if index != nearest)
    for image_id, index in repeated:
        model.delete_observation(image_id, index)
    model.update_point_3d_errors()
    return len(repeated)


def model_statistics(model: pycolmap.Reconstruction) -> dict[str, float | int]:
    """Registered images, 3D points, mean track length (observations per point, COLMAP's), mean distinct images per
    point (the same once :func:`drop_repeated_observations` has run), observations per image and reprojection error
    (pixels) of a model."""
    images = [len({element.image_id for element in point.track.elements}) for point in model.points3D.values()]
    return {
        "registered_images": int(model.num_reg_images()),
        "points3D": int(model.num_points3D()),
        "mean_track_length": float(model.compute_mean_track_length()),
        "mean_track_images": float(np.mean(images)) if images else 0.0,
        "mean_observations_per_image": float(model.compute_mean_observations_per_reg_image()),
        "mean_reprojection_error": float(model.compute_mean_reprojection_error()),
    }


@contextmanager
def colmap_log_level(level: str) -> Iterator[None]:
    """COLMAP's log (glog, process-wide) at ``level`` (``"INFO"``, ``"WARNING"``, ``"ERROR"``) inside the block; the
    previous level after it. For a command that owns its process; a library call leaves the log as it is."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = int(getattr(pycolmap.logging, level.upper()))
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous
