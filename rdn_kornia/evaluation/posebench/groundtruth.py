"""Benchmark pairs from a reconstruction, and how far two sets of camera poses agree.

- **Pairs** (:func:`covisibility`, :class:`PairSelection`): two registered images make a pair when they see enough
  3D points in common (``shared``), with an ``overlap`` (shared points over the smaller of the two images' point
  sets) in MegaDepth-1500's range, and a baseline that makes the translation direction measurable: the median
  triangulation angle of the shared points at least ``min_angle``.
- **Agreement** (:func:`pose_agreement`): the relative pose of each benchmark pair in a second set of poses (another
  reconstruction, or a source's reference cameras) scored against the ground truth with the benchmark's own
  errors (:func:`~rdn_kornia.evaluation.metrics.relative_pose_error`, pose AUC), so the numbers read as "a method
  that reproduced those poses would score this"; and, after the similarity that best maps the second set's camera
  centres onto the ground truth's (Umeyama), each camera's rotation and centre differences.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pycolmap
import torch

from ..metrics import POSE_THRESHOLDS, pose_auc, relative_pose_error

__all__ = [
    "PairCovisibility",
    "PairSelection",
    "align_similarity",
    "covisibility",
    "model_poses",
    "pose_agreement",
    "select_pairs",
    "value_spread",
]


@dataclass(frozen=True)
class PairSelection:
    """The rule that makes two registered images a benchmark pair (the module's rule).

    Attributes:
        min_shared: at least this many 3D points seen in both images.
        min_overlap: the overlap at least this (MegaDepth-1500's scene subsets span 0.1 to 0.7).
        max_overlap: the overlap at most this: nearly identical views make no test.
        min_angle: the median triangulation angle of the shared points at least this many degrees.
    """

    min_shared: int = 50
    min_overlap: float = 0.1
    max_overlap: float = 0.7
    min_angle: float = 1.0


@dataclass(frozen=True)
class PairCovisibility:
    """Two registered images ``(i, j)`` (``i < j``, indices into the name-sorted registered images) and what they
    share: ``shared`` 3D points, ``overlap`` (shared over the smaller point set) and ``angle`` (median
    triangulation angle of the shared points in degrees, 0 without any)."""

    i: int
    j: int
    shared: int
    overlap: float
    angle: float


def model_poses(model: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """World-to-camera :math:`(4, 4)` float64 of each registered image, by name, sorted by name."""
    poses = {}
    for image in sorted((image for image in model.images.values() if image.has_pose), key=lambda image: image.name):
        pose = np.eye(4)
        pose[:3] = image.cam_from_world().matrix()
        poses[image.name] = pose
    return poses


def covisibility(model: pycolmap.Reconstruction) -> list[PairCovisibility]:
    """Every pair of registered images of ``model`` (name order) with its shared points, overlap and angle."""
    images = sorted((image for image in model.images.values() if image.has_pose), key=lambda image: image.name)
    index = {image.image_id: position for position, image in enumerate(images)}
    seen: list[set[int]] = [set() for _ in images]
    for point_id, point in model.points3D.items():
        for element in point.track.elements:
            if element.image_id in index:
                seen[index[element.image_id]].add(point_id)
    centres = [np.asarray(image.projection_center(), np.float64).reshape(3) for image in images]
    pairs = []
    for i in range(len(images)):
        for j in range(i + 1, len(images)):
            shared = sorted(seen[i] & seen[j])
            smaller = min(len(seen[i]), len(seen[j]))
            angle = 0.0
            if shared:
                points = np.stack([model.points3D[point_id].xyz for point_id in shared])
                rays_i, rays_j = points - centres[i], points - centres[j]
                cosine = (rays_i * rays_j).sum(1) / (np.linalg.norm(rays_i, axis=1) * np.linalg.norm(rays_j, axis=1))
                angle = float(np.degrees(np.median(np.arccos(np.clip(cosine, -1.0, 1.0)))))
            pairs.append(PairCovisibility(i, j, len(shared), len(shared) / smaller if smaller else 0.0, angle))
    return pairs


def select_pairs(
    candidates: Sequence[PairCovisibility], selection: PairSelection = PairSelection()
) -> tuple[list[PairCovisibility], dict[str, int]]:
    """The candidates that pass ``selection``, and how many each test rejected first (``shared``, ``overlap``,
    ``angle``, in that order)."""
    selected, rejected = [], {"shared": 0, "overlap": 0, "angle": 0}
    for pair in candidates:
        if pair.shared < selection.min_shared:
            rejected["shared"] += 1
        elif not selection.min_overlap <= pair.overlap <= selection.max_overlap:
            rejected["overlap"] += 1
        elif pair.angle < selection.min_angle:
            rejected["angle"] += 1
        else:
            selected.append(pair)
    return selected, rejected


def align_similarity(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``(s, R, t)`` that best maps points ``source`` :math:`(N, 3)` onto ``target`` :math:`(N, 3)`
    in least squares, :math:`s R x + t` (Umeyama); ``N >= 3`` points, not all on one line.

    Example:
        >>> source = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
        >>> s, R, t = align_similarity(source, 2.0 * source + 1.0)
        >>> round(s, 6), np.allclose(R, np.eye(3)), t.round(6).tolist()
        (2.0, True, [1.0, 1.0, 1.0])
    """
    mean_source, mean_target = source.mean(0), target.mean(0)
    centred_source, centred_target = source - mean_source, target - mean_target
    u, singular, vt = np.linalg.svd(centred_target.T @ centred_source)
    sign = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(singular) @ sign) / (centred_source**2).sum())
    return scale, rotation, mean_target - scale * rotation @ mean_source


def value_spread(values: Sequence[float]) -> dict[str, float | None]:
    """``median``, ``p90`` and ``max`` of the finite ``values`` (``None`` each without any)."""
    finite = np.asarray([value for value in values if np.isfinite(value)], np.float64)
    if not finite.size:
        return {"median": None, "p90": None, "max": None}
    return {"median": float(np.median(finite)), "p90": float(np.quantile(finite, 0.9)), "max": float(finite.max())}


def _centre(pose: np.ndarray) -> np.ndarray:
    return -pose[:3, :3].T @ pose[:3, 3]


def _rotation_angle(rotation: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0))))


def pose_agreement(
    truth: Mapping[str, np.ndarray], other: Mapping[str, np.ndarray], pairs: Sequence[tuple[str, str]]
) -> dict:
    """How well the poses ``other`` agree with the ground truth ``truth`` (world-to-camera :math:`(4, 4)` by name).

    Args:
        truth: the ground truth's poses.
        other: the poses to compare, in any frame and scale; images it lacks count as failed pairs.
        pairs: the benchmark pairs, as image names.

    Returns:
        ``pairs`` (compared), ``missing`` (pairs with an image ``other`` lacks), ``rotation_deg`` and
        ``translation_deg`` (each ``median``, ``p90``, ``max`` over the pairs) and ``auc`` (pose AUC of the larger
        of the two errors at ``@5`` ``@10`` ``@20`` degrees, missing pairs failed, as the benchmark scores a
        method); ``common_images`` and ``aligned`` (after :func:`align_similarity` of the common cameras' centres:
        ``rotation_deg`` and ``centre_error`` over the cameras, the centre error relative to the largest distance of
        a ground-truth centre from their mean; ``None`` with fewer than 3 common images).
    """
    rotation_errors, translation_errors, worst = [], [], []
    for name0, name1 in pairs:
        if name0 not in other or name1 not in other:
            worst.append(float("inf"))
            continue
        true, found = (torch.from_numpy(poses[name1] @ np.linalg.inv(poses[name0])) for poses in (truth, other))
        errors = relative_pose_error(found[:3, :3], found[:3, 3], true[:3, :3], true[:3, 3])
        rotation_errors.append(errors[0])
        translation_errors.append(errors[1])
        worst.append(max(errors))
    aucs = pose_auc(torch.tensor(worst, dtype=torch.float64), POSE_THRESHOLDS)
    common = sorted(set(truth) & set(other))
    report = {
        "pairs": len(rotation_errors),
        "missing": len(pairs) - len(rotation_errors),
        "rotation_deg": value_spread(rotation_errors),
        "translation_deg": value_spread(translation_errors),
        "auc": {f"@{threshold:g}": float(auc) for threshold, auc in zip(POSE_THRESHOLDS, aucs)},
        "common_images": len(common),
        "aligned": None,
    }
    if len(common) >= 3:
        true_centres, other_centres = (np.stack([_centre(poses[name]) for name in common]) for poses in (truth, other))
        scale, rotation, shift = align_similarity(other_centres, true_centres)
        extent = float(np.linalg.norm(true_centres - true_centres.mean(0), axis=1).max())
        aligned = other_centres @ (scale * rotation).T + shift
        rotations = [_rotation_angle(truth[name][:3, :3] @ (other[name][:3, :3] @ rotation.T).T) for name in common]
        report["aligned"] = {
            "rotation_deg": value_spread(rotations),
            "centre_error": value_spread(list(np.linalg.norm(aligned - true_centres, axis=1) / max(extent, 1e-12))),
        }
    return report
