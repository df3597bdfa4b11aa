"""The evaluation loop: features → kornia matcher → kornia geometry → per-pair scores → summary.

Each pair is matched once (:func:`~rdn_kornia.matching.match_pair`, timed) and scored once into a frozen
:class:`HomographyPairScores` or :class:`PosePairScores`, whose :meth:`row` is its line of ``pairs.csv``; the summary
averages those scores in plain code. :func:`evaluate_homography` runs the HPatches protocol (D2-Net's MMA,
homography accuracy) on :class:`~rdn_kornia.evaluation.datasets.HomographyPair` iterables, reported for the
illumination (``i``) and viewpoint (``v``) splits apart and together (``all``); :func:`evaluate_relative_pose` runs
the MegaDepth-1500 protocol (LoFTR's pose AUC) on :class:`~rdn_kornia.evaluation.datasets.PosePair` ones. Both take a
:class:`kornia.feature.LocalFeatureMatcher`, so every method goes through the same matcher and geometry.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterable, Sequence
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
from tqdm import tqdm

from ..data.builtin import builtin_images
from ..data.homography import sample_homography_pair, seeded_generator
from ..matching import Matches, Refiner, match_pair
from ..viz import MatchExample
from .datasets import HomographyPair, PosePair
from .metrics import (
    HOMOGRAPHY_THRESHOLDS,
    MMA_THRESHOLDS,
    POSE_THRESHOLDS,
    corner_error,
    count_flat_region_correct,
    flat_region_mask,
    match_coverage,
    match_errors,
    matching_accuracy,
    pose_auc,
    relative_pose_error,
)

__all__ = [
    "CORRECT_THRESHOLD",
    "EPIPOLAR_THRESHOLD",
    "HomographyPairScores",
    "PosePairScores",
    "EvaluationResult",
    "reference_pair_accuracy",
    "estimate_homography",
    "estimate_relative_pose",
    "score_homography_pair",
    "score_relative_pose_pair",
    "summarise_homography",
    "summarise_relative_pose",
    "evaluate_homography",
    "evaluate_relative_pose",
]

CORRECT_THRESHOLD = 3.0
"""Pixels within which a homography match counts as correct (correct, flat-region, coverage, visualisation)."""
EPIPOLAR_THRESHOLD = 1e-4
"""Squared symmetric epipolar distance in normalised coordinates below which a pose match is correct (LoFTR)."""


def _finite(value: float) -> float | None:
    return value if math.isfinite(value) else None


@dataclass(frozen=True)
class HomographyPairScores:
    """The scores of one homography pair.

    Attributes:
        name: the pair, ``"<sequence>/1_<k>"``.
        kind: its split, ``"i"`` or ``"v"``.
        num_keypoints0: keypoints detected in image 0.
        num_keypoints1: keypoints detected in image 1.
        num_matches: matches.
        mma: matching accuracy at each of :data:`~rdn_kornia.evaluation.metrics.MMA_THRESHOLDS` (matches without a
            finite ground-truth position left out; 0 without matches).
        corner_error: mean corner error in pixels of the RANSAC homography, ``None`` when it could not be estimated.
        correct: matches within :data:`CORRECT_THRESHOLD` pixels.
        flat_region_correct: correct matches whose image-0 keypoint lies in a flat region of image 0.
        coverage: fraction of the 32 x 32 cells of image 0 holding a correct match.
        seconds: time of matching the pair (detection, description, matching, refinement).
        failed: no match has a finite ground-truth position (MMA 0 at every threshold).
    """

    name: str
    kind: str
    num_keypoints0: int
    num_keypoints1: int
    num_matches: int
    mma: tuple[float, ...]
    corner_error: float | None
    correct: int
    flat_region_correct: int
    coverage: float
    seconds: float
    failed: bool

    def row(self) -> dict[str, object]:
        """The pair's line of ``pairs.csv``."""
        return {
            "pair": self.name,
            "kind": self.kind,
            "num_keypoints0": self.num_keypoints0,
            "num_keypoints1": self.num_keypoints1,
            "num_matches": self.num_matches,
            **{f"mma@{t:g}": accuracy for t, accuracy in zip(MMA_THRESHOLDS, self.mma)},
            "corner_error": self.corner_error,
            "correct": self.correct,
            "flat_region_correct": self.flat_region_correct,
            "coverage": self.coverage,
            "seconds": self.seconds,
        }


@dataclass(frozen=True)
class PosePairScores:
    """The scores of one relative-pose pair.

    Attributes:
        name: the pair, ``"<scene>/<pair index>"``.
        scene: the scene-info file stem.
        num_keypoints0: keypoints detected in image 0.
        num_keypoints1: keypoints detected in image 1.
        num_matches: matches.
        rotation_error: rotation error in degrees, ``inf`` when no pose could be estimated.
        translation_error: translation-direction error in degrees, ``inf`` when no pose could be estimated.
        epipolar_precision: fraction of the matches with a squared symmetric epipolar distance below
            :data:`EPIPOLAR_THRESHOLD` under the true pose (0 without matches).
        correct: matches within that distance.
        flat_region_correct: those of them whose image-0 keypoint lies in a flat region of image 0
            (:func:`~rdn_kornia.evaluation.metrics.flat_region_mask`).
        seconds: time of matching the pair.
    """

    name: str
    scene: str
    num_keypoints0: int
    num_keypoints1: int
    num_matches: int
    rotation_error: float
    translation_error: float
    epipolar_precision: float
    correct: int
    flat_region_correct: int
    seconds: float

    @property
    def pose_error(self) -> float:
        """The larger of the two errors (LoFTR's pose error), ``inf`` for a failed pair."""
        return max(self.rotation_error, self.translation_error)

    def row(self) -> dict[str, object]:
        """The pair's line of ``pairs.csv`` (``None`` for the errors of a failed pair)."""
        return {
            "pair": self.name,
            "scene": self.scene,
            "num_keypoints0": self.num_keypoints0,
            "num_keypoints1": self.num_keypoints1,
            "num_matches": self.num_matches,
            "rotation_error": _finite(self.rotation_error),
            "translation_error": _finite(self.translation_error),
            "pose_error": _finite(self.pose_error),
            "epipolar_precision": self.epipolar_precision,
            "correct": self.correct,
            "flat_region_correct": self.flat_region_correct,
            "seconds": self.seconds,
        }


@dataclass(frozen=True)
class EvaluationResult:
    """What an evaluation produces.

    Attributes:
        summary: all metrics, JSON-ready (NaN and infinity written as ``None``).
        scores: one :class:`HomographyPairScores` or :class:`PosePairScores` per pair, in order.
        curves: label → ``(x, y)`` of the benchmark's curve (MMA per split, or pose accuracy per threshold).
        examples: the first pairs, for the match visualisation.
    """

    summary: dict
    scores: list[HomographyPairScores] | list[PosePairScores]
    curves: dict[str, tuple[list[float], list[float]]]
    examples: list[MatchExample] = field(default_factory=list)

    @property
    def rows(self) -> list[dict[str, object]]:
        """The lines of ``pairs.csv``."""
        return [scores.row() for scores in self.scores]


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


def _mean(values: Sequence[float]) -> float:
    """Mean of ``values`` added up in order (0 for none)."""
    return sum(values, 0.0) / len(values) if values else 0.0


def _timed_match(
    matcher: LocalFeatureMatcher, pair: HomographyPair | PosePair, refiner: Refiner | None
) -> tuple[Matches, float]:
    start = time.perf_counter()
    matches = match_pair(matcher, pair.image0, pair.image1, refiner)  # returns on the CPU, so the time is complete
    return matches, time.perf_counter() - start


def score_homography_pair(
    pair: HomographyPair, matches: Matches, seconds: float = 0.0, ransac_threshold: float = 3.0
) -> tuple[HomographyPairScores, torch.Tensor]:
    """Score the matches of one homography pair against its true homography.

    Args:
        pair: the pair, images :math:`(1, 3, H, W)`.
        matches: its matches, see :func:`~rdn_kornia.matching.match_pair`.
        seconds: the time matching took, recorded in the scores.
        ransac_threshold: inlier threshold of the homography RANSAC in pixels.

    Returns:
        The scores, and which matches are correct within :data:`CORRECT_THRESHOLD` pixels :math:`(M,)`.
    """
    size0 = tuple(pair.image0.shape[-2:])
    truth1 = transform_points(pair.H_0to1[None], matches.points0.double()[None])[0]
    errors = match_errors(matches.points1, truth1)
    finite = errors[torch.isfinite(errors)]
    correct = errors <= CORRECT_THRESHOLD
    H = estimate_homography(matches.points0, matches.points1, ransac_threshold)
    scores = HomographyPairScores(
        name=pair.name,
        kind=pair.kind,
        num_keypoints0=matches.num_keypoints0,
        num_keypoints1=matches.num_keypoints1,
        num_matches=matches.points0.shape[0],
        mma=tuple(matching_accuracy(finite, MMA_THRESHOLDS).tolist()),
        corner_error=None if H is None else corner_error(H, pair.H_0to1, size0),
        correct=int(correct.sum()),
        flat_region_correct=count_flat_region_correct(matches.points0, correct, flat_region_mask(pair.image0)[0]),
        coverage=match_coverage(matches.points0, correct, size0),
        seconds=seconds,
        failed=finite.numel() == 0,
    )
    return scores, correct


_SPLIT_KEYS = (
    "pairs",
    "mma",
    "homography",
    "num_keypoints",
    "num_matches",
    "correct",
    "flat_region_correct",
    "coverage",
    "failures",
    "seconds_per_pair",
)


def _summarise_split(scores: Sequence[HomographyPairScores]) -> dict[str, object]:
    estimated = [s.corner_error for s in scores if s.corner_error is not None]
    return {
        "pairs": len(scores),
        "mma": {f"{t:g}": _mean([s.mma[k] for s in scores]) for k, t in enumerate(MMA_THRESHOLDS)},
        "homography": {
            "corner_error": _mean(estimated) if estimated else None,
            **{f"accuracy@{t:g}": sum(e <= t for e in estimated) / len(scores) for t in HOMOGRAPHY_THRESHOLDS},
            "failures": len(scores) - len(estimated),
        },
        "num_keypoints": _mean([(s.num_keypoints0 + s.num_keypoints1) / 2 for s in scores]),  # per image
        "num_matches": _mean([s.num_matches for s in scores]),
        "correct": _mean([s.correct for s in scores]),
        "flat_region_correct": _mean([s.flat_region_correct for s in scores]),
        "coverage": _mean([s.coverage for s in scores]),
        "failures": sum(s.failed for s in scores),
        "seconds_per_pair": _mean([s.seconds for s in scores]),
    }


def summarise_homography(scores: Sequence[HomographyPairScores]) -> dict[str, object]:
    """The summary of a homography benchmark: every metric by split, ``{"mma": {"i": ..., "v": ..., "all": ...}}``.

    The splits are the pairs' kinds (``i``, ``v``) and ``all``; a split without pairs is left out. Every metric
    is a mean over the split's pairs, except ``pairs`` and the ``failures`` counts; the mean corner error is over
    the pairs whose homography could be estimated (``None`` if none), and a failed estimation is incorrect at every
    threshold.
    """
    splits = {kind: [s for s in scores if s.kind == kind] for kind in sorted({s.kind for s in scores})}
    summaries = {name: _summarise_split(split) for name, split in {**splits, "all": list(scores)}.items() if split}
    return {"protocol": "homography", **{key: {name: s[key] for name, s in summaries.items()} for key in _SPLIT_KEYS}}


def score_relative_pose_pair(
    pair: PosePair, matches: Matches, seconds: float = 0.0, ransac_threshold: float = 0.5
) -> tuple[PosePairScores, torch.Tensor]:
    """Score the matches of one calibrated pair against its true relative pose.

    Args:
        pair: the pair, images :math:`(1, 3, H, W)`.
        matches: its matches, see :func:`~rdn_kornia.matching.match_pair`.
        seconds: the time matching took, recorded in the scores.
        ransac_threshold: RANSAC threshold in pixels (divided by the mean focal length).

    Returns:
        The scores, and which matches are correct under the true epipolar geometry :math:`(M,)`.
    """
    R_true, t_true = pair.T_0to1[:3, :3], pair.T_0to1[:3, 3]
    pose = estimate_relative_pose(matches.points0, matches.points1, pair.K0, pair.K1, ransac_threshold)
    errors = (math.inf, math.inf) if pose is None else relative_pose_error(*pose, R_true, t_true)
    E = essential_from_Rt(torch.eye(3, dtype=R_true.dtype), R_true.new_zeros(3, 1), R_true, t_true[:, None])
    normalised = [
        transform_points(torch.linalg.inv(K)[None], points.double()[None])
        for K, points in ((pair.K0, matches.points0), (pair.K1, matches.points1))
    ]
    correct = symmetrical_epipolar_distance(*normalised, E[None])[0] < EPIPOLAR_THRESHOLD
    scores = PosePairScores(
        name=pair.name,
        scene=pair.scene,
        num_keypoints0=matches.num_keypoints0,
        num_keypoints1=matches.num_keypoints1,
        num_matches=matches.points0.shape[0],
        rotation_error=errors[0],
        translation_error=errors[1],
        epipolar_precision=float(correct.double().mean()) if correct.numel() else 0.0,
        correct=int(correct.sum()),
        flat_region_correct=count_flat_region_correct(matches.points0, correct, flat_region_mask(pair.image0)[0]),
        seconds=seconds,
    )
    return scores, correct


def summarise_relative_pose(scores: Sequence[PosePairScores]) -> dict[str, object]:
    """The summary of a relative-pose benchmark: pose AUC at 5/10/20 degrees (a failed pair has an infinite
    error), means over the pairs, and the number of failed pairs."""
    errors = torch.tensor([s.pose_error for s in scores], dtype=torch.float64)
    return {
        "protocol": "relative_pose",
        "pairs": len(scores),
        "auc": {f"{t:g}": float(auc) for t, auc in zip(POSE_THRESHOLDS, pose_auc(errors, POSE_THRESHOLDS))},
        f"epipolar_precision@{EPIPOLAR_THRESHOLD:g}": _mean([s.epipolar_precision for s in scores]),
        "correct": _mean([s.correct for s in scores]),  # per pair, as the next
        "flat_region_correct": _mean([s.flat_region_correct for s in scores]),
        "num_keypoints": _mean([(s.num_keypoints0 + s.num_keypoints1) / 2 for s in scores]),  # per image
        "num_matches": _mean([s.num_matches for s in scores]),
        "failures": sum(not math.isfinite(s.pose_error) for s in scores),
        "seconds_per_pair": _mean([s.seconds for s in scores]),
    }


def _progress(pairs: Iterable, progress: bool) -> Iterable:
    return tqdm(pairs, desc="pairs", total=len(pairs) if hasattr(pairs, "__len__") else None, disable=not progress)


def _evaluate(
    pairs: Iterable[HomographyPair] | Iterable[PosePair],
    matcher: LocalFeatureMatcher,
    score: Callable[[HomographyPair | PosePair, Matches, float], tuple[object, torch.Tensor]],
    num_examples: int,
    progress: bool,
    refiner: Refiner | None,
) -> tuple[list[object], list[MatchExample]]:
    """Match and score every pair once; keep the first ``num_examples`` for the visualisation."""
    scores, examples = [], []
    for pair in _progress(pairs, progress):
        matches, seconds = _timed_match(matcher, pair, refiner)
        pair_scores, correct = score(pair, matches, seconds)
        scores.append(pair_scores)
        if len(examples) < num_examples:
            examples.append(
                MatchExample(pair.name, pair.image0, pair.image1, matches.points0, matches.points1, correct)
            )
    return scores, examples


def evaluate_homography(
    pairs: Iterable[HomographyPair],
    matcher: LocalFeatureMatcher,
    ransac_threshold: float = 3.0,
    num_examples: int = 3,
    progress: bool = True,
    refiner: Refiner | None = None,
) -> EvaluationResult:
    """HPatches protocol on homography pairs: MMA at 1..10 px, homography accuracy, counts, flat-region matches.

    Every metric is reported for the splits ``i``, ``v`` and ``all`` (see :func:`summarise_homography`). A pair
    without a match has MMA 0 and is counted as a failure; a pair whose homography cannot be estimated counts as a
    homography failure.

    Args:
        pairs: the pairs, images :math:`(1, 3, H, W)`, e.g. :class:`~rdn_kornia.evaluation.datasets.HPatchesSequences`.
        matcher: a kornia ``LocalFeatureMatcher`` of the method under test.
        ransac_threshold: inlier threshold of the homography RANSAC in pixels.
        num_examples: how many of the first pairs to keep for the match visualisation.
        progress: show a tqdm progress bar.
        refiner: moves the image-1 keypoints of the matches (see :func:`~rdn_kornia.matching.match_pair`).
    """

    def score(pair: HomographyPair, matches: Matches, seconds: float) -> tuple[HomographyPairScores, torch.Tensor]:
        return score_homography_pair(pair, matches, seconds, ransac_threshold)

    scores, examples = _evaluate(pairs, matcher, score, num_examples, progress, refiner)
    summary = summarise_homography(scores)
    curves = {split: (list(MMA_THRESHOLDS), list(mma.values())) for split, mma in summary["mma"].items()}
    return EvaluationResult(summary, scores, curves, examples)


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
        pairs: the pairs, images :math:`(1, 3, H, W)`, e.g. :class:`~rdn_kornia.evaluation.datasets.MegaDepth1500`.
        matcher: a kornia ``LocalFeatureMatcher`` of the method under test.
        ransac_threshold: RANSAC threshold in pixels (divided by the mean focal length).
        num_examples: how many of the first pairs to keep for the match visualisation.
        progress: show a tqdm progress bar.
        refiner: moves the image-1 keypoints of the matches (see :func:`~rdn_kornia.matching.match_pair`).
    """

    def score(pair: PosePair, matches: Matches, seconds: float) -> tuple[PosePairScores, torch.Tensor]:
        return score_relative_pose_pair(pair, matches, seconds, ransac_threshold)

    scores, examples = _evaluate(pairs, matcher, score, num_examples, progress, refiner)
    degrees = [float(t) for t in range(1, int(max(POSE_THRESHOLDS)) + 1)]
    fractions = [sum(s.pose_error <= d for s in scores) / max(len(scores), 1) for d in degrees]
    return EvaluationResult(summarise_relative_pose(scores), scores, {"pose": (degrees, fractions)}, examples)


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
