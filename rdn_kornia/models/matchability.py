"""The matchability head: how likely a grid point's descriptor is to find its true match, read from FEN's."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["MatchabilityHead"]


class MatchabilityHead(nn.Sequential):
    r"""A pointwise score per pixel from FEN's unit descriptor ``d_low`` there (1x1 conv, ReLU, 1x1 conv): the logit
    of the probability that the point's RDN descriptor is nearer its true match than any other point of the other
    image (R2D2's reliability in spirit; trained by :class:`~rdn_kornia.training.RDNTraining` with
    ``matchability=True``).

    It reads ``d_low`` only, not the context half, so that it can rank every point of FEN's lattice before the
    pointwise fusion runs at the points kept.

    Args:
        in_dim: channels of ``d_low``.
        hidden_dim: channels between the two convolutions.

    Shape:
        - Input: :math:`(B, in\_dim, H, W)`.
        - Output: logits :math:`(B, 1, H, W)`.
    """

    def __init__(self, in_dim: int = 128, hidden_dim: int = 32) -> None:
        super().__init__(nn.Conv2d(in_dim, hidden_dim, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden_dim, 1, 1))

    def logits(self, rows: torch.Tensor) -> torch.Tensor:
        """Logits :math:`(B, K)` of descriptors given as rows :math:`(B, K, in\\_dim)`."""
        # rows viewed as a channels-last (B, C, K, 1) map: no layout copy
        return self(rows.transpose(1, 2).unsqueeze(-1)).flatten(1)
