"""Sub-pixel refinement of grid matches, composable after any kornia matcher."""

from __future__ import annotations

import torch
from torch import nn

from .checks import check_image, check_image_layout, check_points
from .feature import GRID_STRIDE, RDNDescriptor, RDNFeature
from .geometry import coordinate_dtype, neighbourhood
from .models import RDNMaps

__all__ = ["GridMatchRefiner", "parabola_offset", "subpixel_peak", "window_peaks"]


class GridMatchRefiner(nn.Module):
    r"""Move each match's image-1 keypoint to where image 1's descriptors best fit the image-0 descriptor.

    Grid keypoints quantise matches to the grid: the true position of a match lies anywhere within half a stride of
    the image-1 grid point. For a match ``(p, q)``, the refiner scores the descriptors of image 1 at every pixel of
    a ``(2 radius + 1)^2`` window around ``q`` by cosine similarity to the descriptor of image 0 at ``p``, takes the
    best pixel and fits a parabola through it and its neighbours in x and in y (sub-pixel, at most half a pixel).

    Args:
        descriptor: the descriptor module that described the images (``feature.descriptor`` of an
            :class:`~rdn_kornia.RDNFeature`).
        radius: the half-side of the search window in pixels (about half the grid stride; the default is half of
            :data:`~rdn_kornia.feature.GRID_STRIDE`).
        feature: the :class:`~rdn_kornia.RDNFeature` that gave image 1's points; when given, the radius is half
            the stride of the grid they come from (:meth:`RDNFeature.spacing <rdn_kornia.RDNFeature.spacing>`:
            wider where ``max_keypoints`` widened the grid), and ``radius`` is ignored.
        chunk_size: matches scored at once, which bounds the memory to ``chunk_size * (2 radius + 1)^2``
            descriptors.

    Shape:
        - image0, image1: :math:`(1, C, H, W)`; keypoints0, keypoints1: :math:`(M, 2)`.
        - Output: refined keypoints1 :math:`(M, 2)`.

    Example:
        >>> refiner = GridMatchRefiner(RDNDescriptor(mchan=1).eval(), radius=2)
        >>> image0, image1 = torch.rand(1, 3, 32, 32), torch.rand(1, 3, 32, 32)
        >>> refiner(image0, image1, torch.rand(5, 2) * 31, torch.rand(5, 2) * 31).shape
        torch.Size([5, 2])
    """

    def __init__(
        self,
        descriptor: RDNDescriptor,
        radius: int = GRID_STRIDE // 2,
        chunk_size: int = 256,
        feature: RDNFeature | None = None,
    ) -> None:
        super().__init__()
        if radius < 1:
            raise ValueError(f"radius must be >= 1, got {radius}")
        if chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {chunk_size}")
        self.descriptor = descriptor
        self.radius = radius
        self.chunk_size = chunk_size
        self.feature = feature

    def radius_for(self, height: int, width: int) -> int:
        """The window's half-side for an image 1 of ``height`` x ``width``."""
        if self.feature is None:
            return self.radius
        return max(1, self.feature.spacing(height, width) // 2)

    @torch.inference_mode()
    def forward(
        self, image0: torch.Tensor, image1: torch.Tensor, keypoints0: torch.Tensor, keypoints1: torch.Tensor
    ) -> torch.Tensor:
        for name, image in (("image0", image0), ("image1", image1)):
            check_image_layout(image, name)
            if image.shape[0] != 1:
                raise ValueError(f"{name} must hold one image (1, C, H, W), got {tuple(image.shape)}")
        if keypoints0.shape != keypoints1.shape or keypoints0.ndim != 2 or keypoints0.shape[-1] != 2:
            raise ValueError(
                "keypoints0 and keypoints1 must both be (M, 2), "
                f"got {tuple(keypoints0.shape)} and {tuple(keypoints1.shape)}"
            )
        for name, keypoints in (("keypoints0", keypoints0), ("keypoints1", keypoints1)):
            check_points(keypoints[None], 1, name)
        if keypoints0.shape[0] == 0:
            check_image(image0, "image0")
            check_image(image1, "image1")
            return keypoints1.clone()
        maps0 = self.descriptor.encode(image0, name="image0")
        queries = self.descriptor.describe(maps0, keypoints0[None].to(coordinate_dtype(image0.dtype)))[0]
        maps1 = self.descriptor.encode(image1, dense=True, name="image1")  # the windows are mostly off the grid
        radius = self.radius_for(*image1.shape[-2:])
        return window_peaks(self.descriptor, maps1, queries, keypoints1, radius, self.chunk_size)


def window_peaks(
    descriptor: RDNDescriptor,
    maps1: RDNMaps,
    queries: torch.Tensor,
    centres: torch.Tensor,
    radius: int,
    chunk_size: int,
) -> torch.Tensor:
    """The sub-pixel peaks :math:`(M, 2)` of similarity to ``queries`` :math:`(M, D)` over the pixels within
    ``radius`` of ``centres`` :math:`(M, 2)` (rounded, kept inside image 1), described from image 1's ``maps1``
    (:func:`subpixel_peak`), ``chunk_size`` windows at a time; a peak on image 1's edge is not shifted past it."""
    height, width = maps1.size
    limit = centres.new_tensor([width - 1, height - 1])
    refined = []
    for start in range(0, len(centres), chunk_size):
        window = neighbourhood(centres[start : start + chunk_size].round(), radius=radius)  # (m, K, 2)
        window = torch.minimum(window.clamp(min=0), limit)
        candidates = descriptor.describe(maps1, window.reshape(1, -1, 2)).reshape(*window.shape[:2], -1)
        similarity = (candidates * queries[start : start + chunk_size, None]).sum(-1)
        refined.append(subpixel_peak(similarity, window, 2 * radius + 1))
    # a peak on an edge column or row can have its own repeat as a neighbour: no shift past the edge
    return torch.minimum(torch.cat(refined).clamp(min=0), limit)


def subpixel_peak(similarity: torch.Tensor, window: torch.Tensor, side: int) -> torch.Tensor:
    """The sub-pixel maximum of each row of scores :math:`(m, K)` over a ``side x side`` window of positions
    :math:`(m, K, 2)` (row-major): the best position moved by a parabola fit in x and in y (at most half a step),
    :math:`(m, 2)`."""
    best = similarity.argmax(dim=1)
    position = window[torch.arange(len(best)), best]
    scores = similarity.reshape(-1, side, side)
    row, col = best // side, best % side
    shift = []
    for index, along_x in ((col, True), (row, False)):
        inner = (index > 0) & (index < side - 1)
        low, high = (index - 1).clamp(min=0), (index + 1).clamp(max=side - 1)
        rows = torch.arange(len(best))
        if along_x:
            before, centre, after = scores[rows, row, low], scores[rows, row, col], scores[rows, row, high]
        else:
            before, centre, after = scores[rows, low, col], scores[rows, row, col], scores[rows, high, col]
        shift.append(torch.where(inner, parabola_offset(before, centre, after), 0.0))
    return position + torch.stack(shift, dim=-1)


def parabola_offset(before: torch.Tensor, centre: torch.Tensor, after: torch.Tensor) -> torch.Tensor:
    """The peak of the parabola through the scores at steps -1, 0, +1 (any equal shapes), in steps from 0, clamped to
    half a step; 0 where the scores do not curve down."""
    curvature = before - 2 * centre + after
    delta = torch.where(curvature < 0, 0.5 * (before - after) / curvature.clamp(max=-1e-12), 0.0)
    return delta.clamp(-0.5, 0.5)
