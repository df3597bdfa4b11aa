"""RDN's loss: D2-Net's triplet margin ranking loss without the detection-score weighting."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["TripletMarginRankingLoss"]


class TripletMarginRankingLoss(nn.Module):
    r"""Mean over correspondences of :math:`\max(0, m + d(a, p) - \min(d(a, n_1), d(p, n_0)))`, :math:`d = 2 - 2\cos`.

    Anchors ``a`` are descriptors of image 0 at ``points0``, positives ``p`` those of image 1 at ``points1`` (sampled
    bilinearly by the caller). Negative candidates are the descriptors at the loss grid ``grid`` of each image (pixel
    spacing ``loss_stride``); the hardest one in image 1 is sought outside a Chebyshev radius of ``safe_radius`` grid
    cells around ``points1``, the hardest one in image 0 outside that radius around ``points0`` (D2-Net's rule,
    counted in our grid's cells). A pair with fewer than ``min_correspondences`` valid correspondences contributes
    nothing; a batch without any usable pair gives a zero loss that still back-propagates.

    The caller samples the descriptors (e.g. :meth:`~rdn_kornia.models.RDN.at_points`, or
    :func:`~rdn_kornia.models.sample_descriptors` of dense maps) so that only the ``M + G`` descriptors of each
    image are computed, never all-pairs distances of the full-resolution map.

    Args:
        margin: the margin ``m``.
        safe_radius: the exclusion radius in grid cells.
        loss_stride: the grid spacing in pixels (the unit of ``safe_radius``).
        min_correspondences: the minimum of valid correspondences for a pair to count.

    Raises:
        ValueError: ``margin <= 0``, ``safe_radius < 0``, ``loss_stride < 1`` or ``min_correspondences < 1``.

    Shape:
        - anchors, positives: :math:`(B, M, D)`, unit length; candidates0, candidates1: :math:`(B, G, D)`.
        - points0, points1: :math:`(B, M, 2)` pixel positions ``(x, y)``; grid: :math:`(G, 2)`; valid: :math:`(B, M)`.
        - Output: a scalar.
    """

    def __init__(
        self, margin: float = 1.0, safe_radius: int = 4, loss_stride: int = 8, min_correspondences: int = 128
    ) -> None:
        if not margin > 0:
            raise ValueError(f"margin must be > 0, got {margin}")
        minimums = {
            "safe_radius": (safe_radius, 0),
            "loss_stride": (loss_stride, 1),
            "min_correspondences": (min_correspondences, 1),
        }
        for name, (value, minimum) in minimums.items():
            if value < minimum:
                raise ValueError(f"{name} must be >= {minimum}, got {value}")
        super().__init__()
        self.margin = margin
        self.safe_radius = safe_radius
        self.loss_stride = loss_stride
        self.min_correspondences = min_correspondences

    def forward(
        self,
        anchors: torch.Tensor,
        positives: torch.Tensor,
        candidates0: torch.Tensor,
        candidates1: torch.Tensor,
        points0: torch.Tensor,
        points1: torch.Tensor,
        grid: torch.Tensor,
        valid: torch.Tensor,
    ) -> torch.Tensor:
        terms = self.pair_terms(anchors, positives, candidates0, candidates1, points0, points1, grid, valid)
        return self.reduce(terms, anchors, positives)

    def pair_terms(
        self,
        anchors: torch.Tensor,
        positives: torch.Tensor,
        candidates0: torch.Tensor,
        candidates1: torch.Tensor,
        points0: torch.Tensor,
        points1: torch.Tensor,
        grid: torch.Tensor,
        valid: torch.Tensor,
    ) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
        """Per pair that counts (same arguments as :meth:`forward`): its index, ``d(a, p)`` and the hardest
        negative's distance of its valid correspondences :math:`(K,)`, for :meth:`reduce` and :meth:`matchable`."""
        terms = []
        for b in range(anchors.shape[0]):
            keep = valid[b]
            if int(keep.sum()) < self.min_correspondences:
                continue
            anchor, positive = anchors[b][keep], positives[b][keep]
            positive_distance = 2.0 - 2.0 * (anchor * positive).sum(-1)
            negative1 = self._hardest_negative(anchor, candidates1[b], grid, points1[b][keep])
            negative0 = self._hardest_negative(positive, candidates0[b], grid, points0[b][keep])
            terms.append((b, positive_distance, torch.minimum(negative0, negative1)))
        return terms

    def reduce(
        self, terms: list[tuple[int, torch.Tensor, torch.Tensor]], anchors: torch.Tensor, positives: torch.Tensor
    ) -> torch.Tensor:
        """The loss of :meth:`pair_terms`: the mean over pairs of their mean hinge; without any pair a zero that
        still back-propagates to ``anchors`` and ``positives``."""
        losses = [torch.relu(self.margin + positive - negative).mean() for _, positive, negative in terms]
        if not losses:
            return (anchors.sum() + positives.sum()) * 0.0
        return torch.stack(losses).mean()

    @staticmethod
    def matchable(
        terms: list[tuple[int, torch.Tensor, torch.Tensor]], valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Which correspondences are matchable: the positive nearer than the hardest negative of both images.

        Args:
            terms: :meth:`pair_terms` of the correspondences.
            valid: their :math:`(B, M)` mask, as given to :meth:`pair_terms`.

        Returns:
            two :math:`(B, M)` bool masks: matchable, and where that is defined (valid correspondences of the pairs
            that count).
        """
        matchable, counted = torch.zeros_like(valid, dtype=torch.bool), torch.zeros_like(valid, dtype=torch.bool)
        for b, positive, negative in terms:
            counted[b] = valid[b]
            matchable[b, valid[b]] = (positive < negative).detach()
        return matchable, counted

    def _hardest_negative(
        self, queries: torch.Tensor, candidates: torch.Tensor, grid: torch.Tensor, exclude_around: torch.Tensor
    ) -> torch.Tensor:
        """Smallest distance from each query :math:`(K, D)` to the candidates :math:`(G, D)` outside the radius."""
        distance = 2.0 - 2.0 * queries @ candidates.T
        cells = (exclude_around[:, None, :] - grid[None]).abs().amax(-1) / self.loss_stride
        # 5 is above the largest possible distance (2 - 2cos <= 4), so excluded candidates are never the minimum
        return distance.masked_fill(cells <= self.safe_radius, 5.0).amin(dim=1)
