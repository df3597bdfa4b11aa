"""The refinement stage: each match's image-1 point moved to the sub-pixel peak of descriptor similarity."""

from __future__ import annotations

import torch
from torch import nn

from ..feature import GRID_STRIDE, RDNDescriptor
from ..models import RDNMaps
from ..refinement import parabola_offset, window_peaks
from .grids import dots, grid_stride

__all__ = ["SubpixelRefiner"]


class SubpixelRefiner(nn.Module):
    r"""Move matched image-1 grid points to the sub-pixel peak of similarity to their image-0 descriptors.

    First by a parabola in x and one in y through the similarities of the grid point and its grid neighbours on
    either side (already described, so nearly free); then, with a pixel window (``window_radius > 0``), by one
    through the pixels of that window around the result (:func:`~rdn_kornia.refinement.window_peaks`, reusing image
    1's encoded maps; it needs FEN at every pixel of image 1).

    Args:
        refine_radius: the pixel window's half-side; ``None``: 0 on a stride-4 grid, where the parabola is within a
            pixel, 1 on the wider grids of large images.
        chunk_size: windows scored at once (bounds the memory).

    Shape:
        - Input: image-0 descriptors :math:`(N_0, D)` and the matches' indices ``index0`` :math:`(M,)` into them,
          their similarities :math:`(M,)`, image 1's grid descriptors :math:`(R, C, D)` at pixels :math:`(R, C, 2)`
          and the matches' flat indices ``index1`` :math:`(M,)` into that grid.
        - Output: the refined image-1 points :math:`(M, 2)`.
    """

    def __init__(self, refine_radius: int | None = None, chunk_size: int = 256) -> None:
        super().__init__()
        self.refine_radius, self.chunk_size = refine_radius, chunk_size

    def window_radius(self, stride: float) -> int:
        """The pixel window's half-side for an image-1 grid of spacing ``stride`` pixels, its wider one (0: none)."""
        if self.refine_radius is None:
            return 0 if stride <= GRID_STRIDE else 1
        return self.refine_radius

    def forward(
        self,
        descriptor: RDNDescriptor,
        maps1: RDNMaps,
        flat0: torch.Tensor,
        index0: torch.Tensor,
        similarity: torch.Tensor,
        descriptors1: torch.Tensor,
        points1: torch.Tensor,
        index1: torch.Tensor,
    ) -> torch.Tensor:
        """``maps1``: image 1's :meth:`~rdn_kornia.RDNDescriptor.encode` maps by ``descriptor``, dense where
        :meth:`window_radius` is positive."""
        keypoints1 = points1.reshape(-1, 2)[index1]
        (rows, cols, dim), stride = descriptors1.shape, grid_stride(points1)
        flat1 = descriptors1.reshape(-1, dim)
        shift = []
        for index, size, step in ((index1 % cols, cols, 1), (index1 // cols, rows, cols)):
            inner = (index > 0) & (index < size - 1)
            before, after = (dots(flat0, index0, flat1, index1 + sign * step * inner) for sign in (-1, 1))
            shift.append(torch.where(inner, parabola_offset(before, similarity, after), 0.0))
        keypoints1 = keypoints1 + torch.stack(shift, -1) * stride
        radius = self.window_radius(float(stride.max()))
        if radius == 0:
            return keypoints1
        return window_peaks(descriptor, maps1, flat0[index0], keypoints1, radius, self.chunk_size)
