"""The evaluation loop: features → kornia matcher → kornia geometry → metrics, with a per-pair table.

:func:`evaluate_homography` runs the HPatches protocol (D2-Net's MMA, homography accuracy) on any
:class:`~rdn_kornia.evaluation.datasets.HomographyPair` iterable, :func:`evaluate_relative_pose` the MegaDepth-1500
protocol (LoFTR's pose AUC) on :class:`~rdn_kornia.evaluation.datasets.PosePair` ones. Both take a
:class:`kornia.feature.LocalFeatureMatcher`, so every method goes through the same matcher and geometry.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import torch
from kornia.feature import DescriptorMatcher, LocalFeatureMatcher
from kornia.geometry.epipolar import (
    essential_from_Rt,
    motion_from_essential_choose_solution,
    symmetrical_epipolar_distance,
)
from kornia.geometry.linalg import transform_points
from kornia.geometry.ransac import RANSAC
from torchmetrics import MeanMetric
from tqdm import tqdm

from ..data.builtin import builtin_images
from ..data.homography import sample_homography_pair, seeded_generator
from ..matching import Matches, Refiner, match_pair
from .datasets import HomographyPair, PosePair
from .metrics import (
    MMA_THRESHOLDS,
    POSE_THRESHOLDS,
    FlatRegionCorrectMatches,
    HomographyAccuracy,
    MatchCoverage,
    MeanMatchingAccuracy,
    RelativePoseAUC,
    corner_error,
    count_flat_region_correct,
    flat_region_mask,
    match_coverage,
    match_errors,
    matching_accuracy,
    relative_pose_error,
)

__all__ = [
    "CORRECT_THRESHOLD",
    "EPIPOLAR_THRESHOLD",
    "MatchExample",
    "EvaluationResult",
    "reference_pair_accuracy",
    "estimate_homography",
    "estimate_relative_pose",
    "evaluate_homography",
    "evaluate_relative_pose",
]

CORRECT_THRESHOLD = 3.0
"""Pixels within which a homography match counts as correct (flat-region, coverage, visualisation)."""
EPIPOLAR_THRESHOLD = 1e-4
"""Squared symmetric epipolar distance in normalised coordinates below which a pose match is correct (LoFTR)."""


@dataclass(frozen=True)
class MatchExample:
    """A pair kept for the match visualisation: images, matches and which matches are correct."""

    name: str
    image0: torch.Tensor
    image1: torch.Tensor
    points0: torch.Tensor
    points1: torch.Tensor
    correct: torch.Tensor


@dataclass
class EvaluationResult:
    """What an evaluation produces.

    Attributes:
        summary: all metrics, JSON-ready (NaN written as ``None``).
        rows: one dict per pair, the columns of the per-pair table.
        curves: label → ``(x, y)`` of the benchmark's curve (MMA per split, or pose accuracy per threshold).
        examples: the first pairs, for the match visualisation.
    """

    summary: dict
    rows: list[dict]
    curves: dict[str, tuple[list[float], list[float]]]
    examples: list[MatchExample] = field(default_factory=list)


def estimate_homography(
    points0: torch.Tensor, points1: torch.Tensor, threshold: float = 3.0, seed: int = 0
) -> torch.Tensor | None:
    """RANSAC homography from image 0 to image 1 (kornia, ``inl_th=threshold`` pixels), or ``None`` if it fails.

    Args:
        points0: matched image-0 keypoints :math:`(M, 2)`.
        points1: matched image-1 keypoints :math:`(M, 2)`.
        threshold: inlier threshold in pixels.
        seed: RANSAC's seed, so a run is reproducible.

    Returns:
        :math:`(3, 3)` float64, or ``None`` with fewer than 5 matches or when RANSAC finds no model.
    """
    if points0.shape[0] < 5:
        return None
    model, _ = RANSAC("homography", inl_th=threshold, seed=seed)(points0.double(), points1.double())
    return None if not model.any() else model.double()


def estimate_relative_pose(
    points0: torch.Tensor,
    points1: torch.Tensor,
    K0: torch.Tensor,
    K1: torch.Tensor,
    threshold: float = 0.5,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Relative pose from an essential matrix: kornia RANSAC on normalised coordinates, then cheirality.

    The inlier threshold is ``threshold`` pixels divided by the mean focal length, as in LoFTR.

    Args:
        points0: matched image-0 keypoints :math:`(M, 2)` in pixels.
        points1: matched image-1 keypoints :math:`(M, 2)`.
        K0: image-0 intrinsics :math:`(3, 3)`.
        K1: image-1 intrinsics :math:`(3, 3)`.
        threshold: inlier threshold in pixels.
        seed: RANSAC's seed.

    Returns:
        ``(R, t)`` with :math:`X_1 = R X_0 + t`, :math:`(3, 3)` and unit :math:`(3,)`, or ``None`` with fewer than
        6 matches, no essential matrix, or no inlier in front of both cameras.
    """
    if points0.shape[0] < 6:
        return None
    K0, K1 = K0.double(), K1.double()
    normalised0 = transform_points(torch.linalg.inv(K0)[None], points0.double()[None])[0]
    normalised1 = transform_points(torch.linalg.inv(K1)[None], points1.double()[None])[0]
    mean_focal = float(torch.stack([K0[0, 0], K0[1, 1], K1[0, 0], K1[1, 1]]).mean())
    E, inliers = RANSAC("essential", inl_th=threshold / mean_focal, seed=seed)(normalised0, normalised1)
    if not E.any():
        return None
    R, t, _, count = motion_from_essential_choose_solution(
        E[None], K0[None], K1[None], points0.double()[None], points1.double()[None], inliers[None]
    )
    if int(count[0]) == 0:
        return None
    return R[0], t[0, :, 0]


def _example(pair: HomographyPair | PosePair, matches: Matches, correct: torch.Tensor) -> MatchExample:
    return MatchExample(pair.name, pair.image0, pair.image1, matches.points0, matches.points1, correct)


def _progress(pairs: Iterable, description: str, progress: bool) -> Iterable:
    return tqdm(pairs, desc=description, total=len(pairs) if hasattr(pairs, "__len__") else None, disable=not progress)


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


def _by_threshold(values: torch.Tensor, thresholds: Iterable[float]) -> dict[str, float]:
    return {f"{threshold:g}": float(value) for threshold, value in zip(thresholds, values)}


_HOMOGRAPHY_KEYS = (
    "pairs",
    "mma",
    "homography",
    "num_keypoints",
    "num_matches",
    "flat_region_correct",
    "coverage",
    "failures",
)


class _HomographySplit:
    """The metrics of one HPatches split (``i``, ``v`` or ``all``)."""

    def __init__(self) -> None:
        self.mma = MeanMatchingAccuracy(MMA_THRESHOLDS)
        self.homography = HomographyAccuracy()
        self.flat_region_correct = FlatRegionCorrectMatches(CORRECT_THRESHOLD)
        self.coverage = MatchCoverage(CORRECT_THRESHOLD)
        self.num_keypoints = MeanMetric()
        self.num_matches = MeanMetric()

    def update(self, pair: HomographyPair, matches: Matches, truth1: torch.Tensor, H: torch.Tensor | None) -> None:
        size0 = tuple(pair.image0.shape[-2:])
        self.mma.update(matches.points1, truth1)
        self.homography.update(H, pair.H_0to1, size0)
        self.flat_region_correct.update(pair.image0, matches.points0, matches.points1, truth1)
        self.coverage.update(matches.points0, matches.points1, truth1, size0)
        self.num_keypoints.update((matches.num_keypoints0 + matches.num_keypoints1) / 2)  # per image
        self.num_matches.update(matches.points0.shape[0])

    def summary(self) -> dict:
        homography = self.homography.compute()
        return {
            "pairs": int(self.mma.pairs),
            "mma": _by_threshold(self.mma.compute(), self.mma.thresholds),
            "homography": {
                "corner_error": _finite(float(homography["corner_error"])),
                **{f"accuracy@{t:g}": float(a) for t, a in zip(self.homography.thresholds, homography["accuracy"])},
                "failures": int(homography["failures"]),
            },
            "flat_region_correct": float(self.flat_region_correct.compute()),
            "coverage": float(self.coverage.compute()),
            "num_keypoints": float(self.num_keypoints.compute()),
            "num_matches": float(self.num_matches.compute()),
            "failures": int(self.mma.failures),
        }


def evaluate_homography(
    pairs: Iterable[HomographyPair],
    matcher: LocalFeatureMatcher,
    ransac_threshold: float = 3.0,
    num_examples: int = 3,
    progress: bool = True,
    refiner: Refiner | None = None,
) -> EvaluationResult:
    """HPatches protocol on homography pairs: MMA at 1..10 px, homography accuracy, counts, flat-region matches.

    Every metric is reported for the splits ``i``, ``v`` and ``all`` (a split without pairs is left out). A pair
    without a match has MMA 0 and is counted as a failure; a pair whose homography cannot be estimated counts as a
    homography failure.

    Args:
        pairs: the pairs, e.g. :class:`~rdn_kornia.evaluation.datasets.HPatchesSequences`.
        matcher: a kornia ``LocalFeatureMatcher`` of the method under test.
        ransac_threshold: inlier threshold of the homography RANSAC in pixels.
        num_examples: how many of the first pairs to keep for the match visualisation.
        progress: show a tqdm progress bar.
        refiner: moves the image-1 keypoints of the matches (see :func:`match_pair`).
    """
    splits = {"i": _HomographySplit(), "v": _HomographySplit(), "all": _HomographySplit()}
    rows, examples = [], []
    for pair in _progress(pairs, "pairs", progress):
        matches = match_pair(matcher, pair.image0[None], pair.image1[None], refiner)
        truth1 = transform_points(pair.H_0to1[None], matches.points0.double()[None])[0]
        H = estimate_homography(matches.points0, matches.points1, ransac_threshold)
        for split in (pair.kind, "all"):
            splits[split].update(pair, matches, truth1, H)
        errors = match_errors(matches.points1, truth1)
        correct = errors <= CORRECT_THRESHOLD
        flat = flat_region_mask(pair.image0)
        rows.append(
            {
                "pair": pair.name,
                "kind": pair.kind,
                "num_keypoints0": matches.num_keypoints0,
                "num_keypoints1": matches.num_keypoints1,
                "num_matches": matches.points0.shape[0],
                **{f"mma@{t:g}": float(a) for t, a in zip(MMA_THRESHOLDS, matching_accuracy(errors, MMA_THRESHOLDS))},
                "corner_error": None if H is None else corner_error(H, pair.H_0to1, tuple(pair.image0.shape[-2:])),
                "flat_region_correct": count_flat_region_correct(matches.points0, correct, flat),
                "coverage": match_coverage(matches.points0, correct, tuple(pair.image0.shape[-2:])),
            }
        )
        if len(examples) < num_examples:
            examples.append(_example(pair, matches, correct))
    summaries = {name: split.summary() for name, split in splits.items() if split.mma.pairs > 0}
    summary = {
        "protocol": "homography",
        **{key: {name: s[key] for name, s in summaries.items()} for key in _HOMOGRAPHY_KEYS},
    }
    curves = {name: (list(MMA_THRESHOLDS), list(s["mma"].values())) for name, s in summaries.items()}
    return EvaluationResult(summary, rows, curves, examples)


def evaluate_relative_pose(
    pairs: Iterable[PosePair],
    matcher: LocalFeatureMatcher,
    ransac_threshold: float = 0.5,
    num_examples: int = 3,
    progress: bool = True,
    refiner: Refiner | None = None,
) -> EvaluationResult:
    """MegaDepth-1500 protocol: relative pose from the essential matrix, AUC of the pose error at 5/10/20 degrees.

    Matches are also scored by their squared symmetric epipolar distance under the true pose (normalised
    coordinates, correct below :data:`EPIPOLAR_THRESHOLD`, LoFTR's precision).

    Args:
        pairs: the pairs, e.g. :class:`~rdn_kornia.evaluation.datasets.MegaDepth1500`.
        matcher: a kornia ``LocalFeatureMatcher`` of the method under test.
        ransac_threshold: RANSAC threshold in pixels (divided by the mean focal length).
        num_examples: how many of the first pairs to keep for the match visualisation.
        progress: show a tqdm progress bar.
        refiner: moves the image-1 keypoints of the matches (see :func:`match_pair`).
    """
    auc = RelativePoseAUC(POSE_THRESHOLDS)
    precision, num_keypoints, num_matches = MeanMetric(), MeanMetric(), MeanMetric()
    rows, examples = [], []
    for pair in _progress(pairs, "pairs", progress):
        matches = match_pair(matcher, pair.image0[None], pair.image1[None], refiner)
        R_true, t_true = pair.T_0to1[:3, :3], pair.T_0to1[:3, 3]
        pose = estimate_relative_pose(matches.points0, matches.points1, pair.K0, pair.K1, ransac_threshold)
        auc.update(*(pose if pose is not None else (None, None)), R_true, t_true)
        errors = (math.inf, math.inf) if pose is None else relative_pose_error(*pose, R_true, t_true)
        E = essential_from_Rt(torch.eye(3, dtype=R_true.dtype), R_true.new_zeros(3, 1), R_true, t_true[:, None])
        normalised = [
            transform_points(torch.linalg.inv(K)[None], points.double()[None])
            for K, points in ((pair.K0, matches.points0), (pair.K1, matches.points1))
        ]
        correct = symmetrical_epipolar_distance(*normalised, E[None])[0] < EPIPOLAR_THRESHOLD
        pair_precision = float(correct.double().mean()) if correct.numel() else 0.0
        precision.update(pair_precision)
        num_keypoints.update((matches.num_keypoints0 + matches.num_keypoints1) / 2)
        num_matches.update(matches.points0.shape[0])
        rows.append(
            {
                "pair": pair.name,
                "scene": pair.scene,
                "num_keypoints0": matches.num_keypoints0,
                "num_keypoints1": matches.num_keypoints1,
                "num_matches": matches.points0.shape[0],
                "rotation_error": _finite(errors[0]),
                "translation_error": _finite(errors[1]),
                "pose_error": _finite(max(errors)),
                "epipolar_precision": pair_precision,
            }
        )
        if len(examples) < num_examples:
            examples.append(_example(pair, matches, correct))
    pose_errors = [math.inf if row["pose_error"] is None else row["pose_error"] for row in rows]
    degrees = [float(t) for t in range(1, int(max(POSE_THRESHOLDS)) + 1)]
    summary = {
        "protocol": "relative_pose",
        "pairs": len(rows),
        "auc": _by_threshold(auc.compute(), POSE_THRESHOLDS),
        f"epipolar_precision@{EPIPOLAR_THRESHOLD:g}": float(precision.compute()) if rows else 0.0,
        "num_keypoints": float(num_keypoints.compute()) if rows else 0.0,
        "num_matches": float(num_matches.compute()) if rows else 0.0,
        "failures": int(auc.failures),
    }
    curves = {"pose": (degrees, [sum(e <= d for e in pose_errors) / max(len(rows), 1) for d in degrees])}
    return EvaluationResult(summary, rows, curves, examples)


def reference_pair_accuracy(
    feature: torch.nn.Module, photo: str = "coffee", seeds: int = 5, crop_size: int = 256, threshold: float = 3.0
) -> float:
    """Mean mutual-NN matching accuracy at ``threshold`` px on fixed built-in pairs: a validation photo and warps.

    The pairs are ``sample_homography_pair(photo, crop_size, seeded_generator(seed))`` for ``seed < seeds``. The
    shipped weights record this number, so a test can check that they load and behave as when they were made.
    """
    source = dict(builtin_images("val"))[photo]
    matcher = LocalFeatureMatcher(feature, DescriptorMatcher("mnn"))
    accuracies = []
    for seed in range(seeds):
        image0, image1, H_0to1 = sample_homography_pair(source, crop_size, seeded_generator(seed))
        matches = match_pair(matcher, image0[None], image1[None])
        truth = transform_points(H_0to1[None].double(), matches.points0.double()[None])[0]
        accuracies.append(float(matching_accuracy(match_errors(matches.points1, truth), (threshold,))[0]))
    return sum(accuracies) / seeds
