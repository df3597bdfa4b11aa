"""D2-Net's triplet margin ranking loss without the detection-score weighting, on RDN's full-resolution maps."""

from __future__ import annotations

import torch
from torch import nn

from .geometry import grid_points
from .models import sample_descriptors

__all__ = ["TripletMarginRankingLoss"]


class TripletMarginRankingLoss(nn.Module):
    r"""Mean over correspondences of :math:`\max(0, m + d(a, p) - \min(d(a, n_1), d(p, n_0)))`, :math:`d = 2 - 2\cos`.

    Anchors ``a`` are descriptors of image 0 at ``points0``, positives ``p`` those of image 1 sampled bilinearly at
    ``points1``. Negative candidates are the descriptors on the stride-``loss_stride`` grid of each image; the
    hardest one in image 1 is sought outside a Chebyshev radius of ``safe_radius`` grid cells around ``points1``,
    the hardest one in image 0 outside that radius around ``points0`` (D2-Net's rule, counted in our grid's cells).
    A pair with fewer than ``min_correspondences`` valid correspondences contributes nothing; a batch without any
    usable pair gives a zero loss that still back-propagates.

    Args:
        margin: the margin ``m``.
        safe_radius: the exclusion radius in grid cells.
        loss_stride: the spacing of the negative candidates in pixels.
        min_correspondences: the minimum of valid correspondences for a pair to count.

    Shape:
        - descriptors0, descriptors1: :math:`(B, D, H, W)`, unit length along D.
        - points0, points1: :math:`(B, M, 2)` pixel positions ``(x, y)``; valid: :math:`(B, M)`.
        - Output: a scalar.
    """

    def __init__(
        self, margin: float = 1.0, safe_radius: int = 4, loss_stride: int = 8, min_correspondences: int = 128
    ) -> None:
        super().__init__()
        self.margin = margin
        self.safe_radius = safe_radius
        self.loss_stride = loss_stride
        self.min_correspondences = min_correspondences

    def forward(
        self,
        descriptors0: torch.Tensor,
        descriptors1: torch.Tensor,
        points0: torch.Tensor,
        points1: torch.Tensor,
        valid: torch.Tensor,
    ) -> torch.Tensor:
        losses = [
            self.pair_loss(descriptors0[b], descriptors1[b], points0[b][valid[b]], points1[b][valid[b]])
            for b in range(descriptors0.shape[0])
            if int(valid[b].sum()) >= self.min_correspondences
        ]
        if not losses:
            return (descriptors0.sum() + descriptors1.sum()) * 0.0
        return torch.stack(losses).mean()

    def pair_loss(
        self, descriptors0: torch.Tensor, descriptors1: torch.Tensor, points0: torch.Tensor, points1: torch.Tensor
    ) -> torch.Tensor:
        """The loss of one pair: descriptors :math:`(D, H, W)`, valid correspondences :math:`(K, 2)`."""
        anchors = sample_descriptors(descriptors0[None], points0[None])[0]
        positives = sample_descriptors(descriptors1[None], points1[None])[0]
        positive_distance = 2.0 - 2.0 * (anchors * positives).sum(-1)
        negative1 = self._hardest_negative(anchors, descriptors1, points1)
        negative0 = self._hardest_negative(positives, descriptors0, points0)
        return torch.relu(self.margin + positive_distance - torch.minimum(negative0, negative1)).mean()

    def _hardest_negative(self, queries: torch.Tensor, descriptors: torch.Tensor, exclude_around: torch.Tensor):
        """Smallest distance from each query :math:`(K, D)` to the grid of ``descriptors`` outside the safe radius."""
        height, width = descriptors.shape[-2:]
        candidates_xy = grid_points(height, width, self.loss_stride, device=descriptors.device)
        index = (candidates_xy[:, 1] * width + candidates_xy[:, 0]).long()
        candidates = descriptors.flatten(1)[:, index]  # (D, G)
        distance = 2.0 - 2.0 * queries @ candidates
        cells = (exclude_around[:, None, :] - candidates_xy[None]).abs().amax(-1) / self.loss_stride
        # 4.0 is above the largest possible distance (2 - 2cos <= 4), so excluded candidates are never the minimum
        return distance.masked_fill(cells <= self.safe_radius, 4.0 + 1.0).amin(dim=1)
