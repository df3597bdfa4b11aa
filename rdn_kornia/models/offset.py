"""The learned sub-pixel head: where the true match of an image-0 point lies around its matched image-1 point."""

from __future__ import annotations

import torch
from torch import nn

__all__ = ["OffsetHead"]


class OffsetHead(nn.Module):
    r"""Predicts the offset in pixels from a matched image-1 point ``q`` to the true match of an image-0 point ``p``.

    An MLP on the correlation of ``p``'s descriptor with the descriptors of the 3 x 3 neighbourhood of ``q`` on
    FEN's stride-4 grid (:meth:`~rdn_kornia.models.RDN.neighbourhood`): the correlations relative to ``q``'s, and
    ``q``'s itself (how reliable the match is). Like XFeat*'s offset MLP it is trained beside the descriptors, whose
    correlation surface it shapes; reading correlations only (not the descriptors) keeps it small and hard to
    overfit. The last layer starts near zero, so an untrained head leaves matches about where they are.

    Args:
        hidden: the width of the two hidden layers.

    Shape:
        - query: the descriptor at ``p`` :math:`(M, D)`; neighbours: the descriptors at ``neighbourhood(q, 4)``
          :math:`(M, 9, D)` (unit length).
        - Output: :math:`(M, 2)` offsets ``(dx, dy)`` in pixels, to add to ``q``.

    Example:
        >>> head = OffsetHead()
        >>> head(torch.rand(5, 256), torch.rand(5, 9, 256)).shape
        torch.Size([5, 2])
    """

    #: correlation differences are a few hundredths: this brings them to about unit size
    contrast_scale: float = 16.0

    def __init__(self, hidden: int = 64) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(10, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden),
            nn.ReLU(inplace=True),
            nn.Linear(hidden, 2),
        )
        with torch.no_grad():
            self.mlp[-1].weight.mul_(0.01)
            self.mlp[-1].bias.zero_()

    def forward(self, query: torch.Tensor, neighbours: torch.Tensor) -> torch.Tensor:
        if query.ndim != 2 or neighbours.shape != (query.shape[0], 9, query.shape[1]):
            raise ValueError(
                f"OffsetHead needs query (M, D) and neighbours (M, 9, D), got {tuple(query.shape)} and "
                f"{tuple(neighbours.shape)}"
            )
        correlation = (neighbours * query.unsqueeze(1)).sum(-1)  # (M, 9)
        contrast = (correlation - correlation[:, 4:5]) * self.contrast_scale
        return self.mlp(torch.cat([contrast, correlation[:, 4:5]], dim=-1))
