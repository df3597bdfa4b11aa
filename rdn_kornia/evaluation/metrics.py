"""Per-pair matching, homography and relative-pose metrics as plain functions, and the training's matching precision.

The functions score one image pair; :mod:`~rdn_kornia.evaluation.protocol` calls each once per pair and averages
the scores in plain code. :class:`MatchingPrecision` is a :class:`torchmetrics.Metric` because training's validation
runs it under DDP, where its sums are synchronised across processes.

Point conventions follow the library (kornia's: the centre of the top-left pixel is ``(0, 0)``, points are
``(x, y)``). A match is *correct* at threshold ``t`` when its keypoint in image 1 lies within ``t`` pixels of where
the ground truth sends its keypoint of image 0.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from kornia.color import rgb_to_grayscale
from kornia.filters import box_blur
from kornia.geometry.linalg import transform_points
from torchmetrics import Metric

from ..geometry import to_pixel_corner

__all__ = [
    "MMA_THRESHOLDS",
    "HOMOGRAPHY_THRESHOLDS",
    "POSE_THRESHOLDS",
    "match_errors",
    "matching_accuracy",
    "flat_region_mask",
    "count_flat_region_correct",
    "match_coverage",
    "corner_error",
    "relative_pose_error",
    "pose_auc",
    "MatchingPrecision",
]

MMA_THRESHOLDS: tuple[float, ...] = tuple(float(t) for t in range(1, 11))
HOMOGRAPHY_THRESHOLDS: tuple[float, ...] = (1.0, 3.0, 5.0)
POSE_THRESHOLDS: tuple[float, ...] = (5.0, 10.0, 20.0)


def _check_matches(points1_matched: torch.Tensor, points1_true: torch.Tensor, valid: torch.Tensor | None) -> None:
    if points1_matched.ndim != 2 or points1_matched.shape[-1] != 2 or points1_matched.shape != points1_true.shape:
        raise ValueError(
            "points1_matched and points1_true must both have shape (N, 2), "
            f"got {tuple(points1_matched.shape)} and {tuple(points1_true.shape)}"
        )
    if valid is not None and valid.shape != points1_matched.shape[:1]:
        raise ValueError(f"valid must have shape ({points1_matched.shape[0]},), got {tuple(valid.shape)}")


def match_errors(
    points1_matched: torch.Tensor, points1_true: torch.Tensor, valid: torch.Tensor | None = None
) -> torch.Tensor:
    """Distances in pixels between matched and true positions in image 1; ``inf`` where ``valid`` is False.

    Args:
        points1_matched: the image-1 keypoint of each match, :math:`(N, 2)`.
        points1_true: where the ground truth sends the match's image-0 keypoint, :math:`(N, 2)`.
        valid: optional mask of the matches that have a ground truth, :math:`(N,)`.

    Returns:
        Errors :math:`(N,)`.
    """
    _check_matches(points1_matched, points1_true, valid)
    errors = (points1_matched.double() - points1_true.double()).norm(dim=-1)
    return errors if valid is None else errors.masked_fill(~valid.bool(), math.inf)


def matching_accuracy(errors: torch.Tensor, thresholds: Sequence[float] = MMA_THRESHOLDS) -> torch.Tensor:
    """Fraction of the matches of one pair with error at most each threshold; 0 for a pair without matches.

    Args:
        errors: match errors of one pair :math:`(N,)`, ``inf`` for a match without ground truth.
        thresholds: thresholds in pixels :math:`(T,)`.

    Returns:
        Accuracies :math:`(T,)` in float64.
    """
    limits = torch.as_tensor(thresholds, dtype=torch.float64, device=errors.device)
    if errors.numel() == 0:
        return torch.zeros_like(limits)
    return (errors.double()[:, None] <= limits[None]).double().mean(dim=0)


def flat_region_mask(image: torch.Tensor, window: int = 9, std_threshold: float = 0.03) -> torch.Tensor:
    """Pixels whose grey ``window`` x ``window`` neighbourhood has a standard deviation below ``std_threshold``.

    Args:
        image: RGB or grey images in [0, 1], :math:`(B, 3, H, W)` or :math:`(B, 1, H, W)`.
        window: side of the square neighbourhood (odd), reflected at the image border.
        std_threshold: standard deviation of the grey values in [0, 1] below which a pixel is flat.

    Returns:
        Boolean mask :math:`(B, H, W)`.

    Example:
        >>> image = torch.zeros(1, 3, 16, 16)
        >>> image[..., 8:] = 1.0  # a vertical edge between two flat halves
        >>> flat_region_mask(image)[0, 0].tolist()[2:14]
        [True, True, False, False, False, False, False, False, False, False, True, True]
    """
    if image.ndim != 4 or image.shape[1] not in (1, 3):
        raise ValueError(f"image must have shape (B, 1, H, W) or (B, 3, H, W), got {tuple(image.shape)}")
    grey = (rgb_to_grayscale(image) if image.shape[1] == 3 else image).double()
    # reflect padding needs a border narrower than the image; replicate covers tiny images
    border = "reflect" if min(grey.shape[-2:]) > window // 2 else "replicate"
    mean = box_blur(grey, window, border_type=border)
    mean_of_squares = box_blur(grey * grey, window, border_type=border)
    variance = (mean_of_squares - mean * mean).clamp(min=0.0)
    return (variance.sqrt() < std_threshold)[:, 0]


def _pixel_indices(points: torch.Tensor, height: int, width: int, cell: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """Row and column of the ``cell`` x ``cell`` block of pixels holding each point (pixel-centre convention)."""
    columns, rows = torch.div(to_pixel_corner(points), cell, rounding_mode="floor").long().unbind(-1)
    return rows.clamp(0, math.ceil(height / cell) - 1), columns.clamp(0, math.ceil(width / cell) - 1)


def count_flat_region_correct(points0: torch.Tensor, correct: torch.Tensor, flat_mask: torch.Tensor) -> int:
    """Number of correct matches whose image-0 keypoint lies on a flat pixel of ``flat_mask``.

    Args:
        points0: image-0 keypoints of the matches :math:`(N, 2)`.
        correct: which matches are correct :math:`(N,)`.
        flat_mask: flat pixels of image 0 :math:`(H, W)`, see :func:`flat_region_mask`.
    """
    rows, columns = _pixel_indices(points0, *flat_mask.shape)
    return int((flat_mask.to(points0.device)[rows, columns] & correct.bool()).sum())


def match_coverage(
    points0: torch.Tensor, correct: torch.Tensor, image_size: tuple[int, int], cell_size: int = 32
) -> float:
    """Fraction of the ``cell_size`` x ``cell_size`` cells of image 0 that hold at least one correct match.

    Cells are anchored at the top-left pixel; the last row and column of cells may be partial and count as cells.

    Args:
        points0: image-0 keypoints of the matches :math:`(N, 2)`.
        correct: which matches are correct :math:`(N,)`.
        image_size: ``(H, W)`` of image 0.
        cell_size: side of a cell in pixels.
    """
    height, width = image_size
    rows, columns = _pixel_indices(points0[correct.bool()], height, width, cell_size)
    cells_per_row = math.ceil(width / cell_size)
    occupied = torch.unique(rows * cells_per_row + columns).numel()
    return occupied / (math.ceil(height / cell_size) * cells_per_row)


def corner_error(H_estimated: torch.Tensor, H_true: torch.Tensor, image_size: tuple[int, int]) -> float:
    """Mean distance in pixels between the four corners of image 0 mapped by the estimated and the true homography.

    The corners are the centres of the corner pixels, as in SuperPoint's and D2-Net's HPatches evaluations.

    Args:
        H_estimated: estimated homography from image 0 to image 1 :math:`(3, 3)`.
        H_true: true homography from image 0 to image 1 :math:`(3, 3)`.
        image_size: ``(H, W)`` of image 0.
    """
    height, width = image_size
    corners = torch.tensor(
        [[0.0, 0.0], [width - 1.0, 0.0], [0.0, height - 1.0], [width - 1.0, height - 1.0]], dtype=torch.float64
    )
    warped_estimated = transform_points(H_estimated.double().cpu()[None], corners[None])[0]
    warped_true = transform_points(H_true.double().cpu()[None], corners[None])[0]
    return float((warped_estimated - warped_true).norm(dim=-1).mean())


def _angle_degrees(cosine: torch.Tensor) -> float:
    return math.degrees(math.acos(float(cosine.clamp(-1.0, 1.0))))


def relative_pose_error(
    R_estimated: torch.Tensor, t_estimated: torch.Tensor, R_true: torch.Tensor, t_true: torch.Tensor
) -> tuple[float, float]:
    """Rotation and translation-direction errors in degrees of an estimated relative pose (LoFTR's definition).

    The translation of an essential matrix has no sign, so its angle error is folded into [0, 90] degrees.

    Args:
        R_estimated: estimated rotation from camera 0 to camera 1 :math:`(3, 3)`.
        t_estimated: estimated translation, any scale, :math:`(3,)` or :math:`(3, 1)`.
        R_true: true rotation :math:`(3, 3)`.
        t_true: true translation :math:`(3,)` or :math:`(3, 1)`.

    Returns:
        ``(rotation_error, translation_error)`` in degrees.
    """
    R_estimated, R_true = R_estimated.double().cpu(), R_true.double().cpu()
    t_estimated, t_true = t_estimated.double().cpu().reshape(3), t_true.double().cpu().reshape(3)
    rotation_error = _angle_degrees((torch.trace(R_estimated.T @ R_true) - 1.0) / 2.0)
    norms = (t_estimated.norm() * t_true.norm()).clamp(min=1e-12)
    translation_error = _angle_degrees((t_estimated @ t_true).abs() / norms)
    return rotation_error, translation_error


def pose_auc(errors: torch.Tensor, thresholds: Sequence[float] = POSE_THRESHOLDS) -> torch.Tensor:
    """Area under the cumulative pose-error curve up to each threshold, normalised to [0, 1] (LoFTR's ``error_auc``).

    Args:
        errors: pose errors in degrees of all pairs :math:`(P,)`, ``inf`` for a failed pair.
        thresholds: thresholds in degrees :math:`(T,)`.

    Returns:
        AUCs :math:`(T,)` in float64; zeros when there are no pairs.
    """
    if errors.numel() == 0:
        return torch.zeros(len(thresholds), dtype=torch.float64)
    sorted_errors = torch.cat([torch.zeros(1, dtype=torch.float64), errors.double().cpu().sort().values])
    recall = torch.linspace(0.0, 1.0, sorted_errors.numel(), dtype=torch.float64)
    aucs = []
    for threshold in thresholds:
        last = int(torch.searchsorted(sorted_errors, torch.tensor(threshold, dtype=torch.float64)))
        x = torch.cat([sorted_errors[:last], torch.tensor([threshold], dtype=torch.float64)])
        y = torch.cat([recall[:last], recall[last - 1 : last]])
        aucs.append(torch.trapezoid(y, x) / threshold)
    return torch.stack(aucs)


class MatchingPrecision(Metric):
    """Fraction of matches within ``threshold`` pixels of the truth, averaged over pairs (one MMA threshold).

    Used for ``val/precision`` during training. Update once per pair with
    ``update(points1_matched (N, 2), points1_true (N, 2), valid (N,) | None)``: the image-1 keypoint each
    (mutual-nearest-neighbour) match chose, and where the ground truth sends its image-0 keypoint. Matches without
    ground truth (``valid`` False, or a non-finite position) are dropped; a pair left without matches counts 0 and
    is counted in :attr:`failures`. The states are sums, so the value is the same on one process and on several
    synchronised ones.

    Args:
        threshold: threshold in pixels.
        kwargs: passed to :class:`torchmetrics.Metric`.

    Example:
        >>> precision = MatchingPrecision(3.0)
        >>> precision.update(torch.tensor([[5.0, 5.0], [9.0, 9.0]]), torch.tensor([[5.0, 7.0], [1.0, 1.0]]))
        >>> float(precision.compute())
        0.5
    """

    is_differentiable = False
    higher_is_better = True
    full_state_update = False

    def __init__(self, threshold: float = 3.0, **kwargs) -> None:
        super().__init__(**kwargs)
        self.threshold = float(threshold)
        self.add_state("total", torch.zeros((), dtype=torch.float64), dist_reduce_fx="sum")
        self.add_state("pairs", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")
        self.add_state("failures", torch.zeros((), dtype=torch.long), dist_reduce_fx="sum")

    def update(
        self, points1_matched: torch.Tensor, points1_true: torch.Tensor, valid: torch.Tensor | None = None
    ) -> None:
        """Add one image pair (shapes as in :func:`match_errors`)."""
        errors = match_errors(points1_matched, points1_true, valid)
        errors = errors[torch.isfinite(errors)]
        self.total += matching_accuracy(errors, (self.threshold,))[0].to(self.total)
        self.pairs += 1
        self.failures += int(errors.numel() == 0)

    def compute(self) -> torch.Tensor:
        """The mean precision over the pairs, a float64 scalar (0 before any update)."""
        return self.total / self.pairs.clamp(min=1)
