"""RDN as kornia local features: a uniform grid detector, the RDN descriptor, and both as a ``LocalFeature``."""

from __future__ import annotations

from pathlib import Path

import torch
from kornia.core.check import KORNIA_CHECK_LAF
from kornia.feature import LocalFeature, get_laf_center, laf_from_center_scale_ori
from torch import nn

from . import memory
from .checks import check_image
from .geometry import grid_points, grid_shape
from .models import RDN, optimize_for_inference
from .weights import load_rdn

__all__ = ["GRID_STRIDE", "MAX_KEYPOINTS", "DenseGridDetector", "RDNDescriptor", "RDNFeature"]

#: :class:`RDNFeature`'s grid spacing: the largest stride whose worst quantisation error, ``stride / sqrt(2)`` = 2.8 px,
#: stays within the 3-px correctness threshold. On the built-in benchmark the shipped weights reach MMA@3 0.851 at
#: stride 4 against 0.702 at stride 8 (README), above kornia SIFTFeature's 0.841.
GRID_STRIDE = 4
#: :class:`RDNFeature`'s cap on keypoints per image (the grid widens evenly above it): mutual-NN matching of two
#: images then needs at most ``20000**2`` float32 distances (1.6 GB). A 480 x 640 image keeps its full stride-4 grid.
MAX_KEYPOINTS = 20_000


class DenseGridDetector(nn.Module):
    r"""Keypoints on a uniform grid instead of detected ones: pixel ``stride * i + stride // 2`` in x and y.

    The LAF scale is ``stride`` and the orientation 0. All images of a batch get the same grid; where ``mask`` is 0
    the slot is filled with a zero LAF and response 0 (kornia's padding, dropped by ``LocalFeatureMatcher``).

    Args:
        stride: grid spacing in pixels.
        border: drop grid points closer than this many pixels to the image edge.
        max_keypoints: widen the spacing (in 1-pixel steps) until the grid has at most this many points.

    Shape:
        - Input: :math:`(B, C, H, W)` (only the size is read), mask :math:`(B, 1, H, W)`.
        - Output: LAFs :math:`(B, N, 2, 3)` and responses :math:`(B, N)`.

    Example:
        >>> lafs, responses = DenseGridDetector(stride=8)(torch.rand(2, 3, 32, 64))
        >>> lafs.shape, responses.shape
        (torch.Size([2, 32, 2, 3]), torch.Size([2, 32]))
    """

    def __init__(self, stride: int = 8, border: int = 0, max_keypoints: int | None = None) -> None:
        super().__init__()
        if stride < 1:
            raise ValueError(f"stride must be >= 1, got {stride}")
        if border < 0:
            raise ValueError(f"border must be >= 0, got {border}")
        if max_keypoints is not None and max_keypoints < 1:
            raise ValueError(f"max_keypoints must be >= 1 or None, got {max_keypoints}")
        self.stride = stride
        self.border = border
        self.max_keypoints = max_keypoints

    def effective_stride(self, height: int, width: int) -> int:
        """The spacing used for an image of ``height`` x ``width`` once ``max_keypoints`` is applied."""
        stride = self.stride
        if self.max_keypoints is not None:
            while stride < max(height, width) and _count(grid_shape(height, width, stride)) > self.max_keypoints:
                stride += 1
        return stride

    def keypoints(self, height: int, width: int, device: torch.device | None = None) -> torch.Tensor:
        """The grid ``(x, y)`` of an image of ``height`` x ``width``, :math:`(N, 2)`."""
        points = grid_points(height, width, self.effective_stride(height, width), device=device)
        if self.border > 0:
            inside = (points >= self.border).all(-1)
            inside &= (points[:, 0] <= width - 1 - self.border) & (points[:, 1] <= height - 1 - self.border)
            points = points[inside]
        return points

    def forward(self, image: torch.Tensor, mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        if image.ndim != 4:
            raise ValueError(f"image must have shape (B, C, H, W), got {tuple(image.shape)}")
        batch, _, height, width = image.shape
        points = self.keypoints(height, width, image.device).to(image.dtype if image.is_floating_point() else None)
        centers = points.unsqueeze(0).expand(batch, -1, -1)
        num_points = centers.shape[1]
        scale = centers.new_full((batch, num_points, 1, 1), float(self.effective_stride(height, width)))
        lafs = laf_from_center_scale_ori(centers, scale, centers.new_zeros(batch, num_points, 1))
        responses = centers.new_ones(batch, num_points)
        if mask is not None:
            if mask.shape[0] != batch or mask.shape[-2:] != (height, width) or mask.numel() != batch * height * width:
                raise ValueError(f"mask must have shape ({batch}, 1, {height}, {width}), got {tuple(mask.shape)}")
            index = points[:, 1].long() * width + points[:, 0].long()
            keep = mask.reshape(batch, -1)[:, index] > 0
            lafs = lafs * keep[..., None, None]
            responses = responses * keep
        return lafs, responses


def _count(shape: tuple[int, int]) -> int:
    return shape[0] * shape[1]


class RDNDescriptor(nn.Module):
    r"""RDN descriptors at LAF centres (kornia's descriptor contract: ``descriptor(image, lafs)``).

    Descriptors are computed on the ``at_points`` path: FEN's map plus HFFM's small pooled maps, never the full
    :math:`H \times W \times 256` map. :meth:`dense` gives that map for training and visualisation.

    Args:
        mchan: FEN width multiplier (4 = R2D2 and the paper).
        pool_sizes: HFFM's pooling cell sizes in pixels.
        weights: a checkpoint of this library (exported or a Lightning ``.ckpt``) to load; its ``mchan`` and
            ``pool_sizes`` override the arguments.
        pretrained: load the shipped default weights (trained on the built-in photos, see
            :func:`~rdn_kornia.weights.weights_record`) unless ``weights`` names another file.
        bf16: compute under bfloat16 autocast (descriptors returned as float32): several times faster on CPUs with
            AMX / AVX512-BF16, descriptors within about 2e-2 (see ``benchmarks/RESULTS.md`` for its matching cost).

    Shape:
        - Input: image :math:`(B, 3, H, W)` RGB or :math:`(B, 1, H, W)` grey in [0, 1], LAFs :math:`(B, N, 2, 3)`.
        - Output: :math:`(B, N, 256)`, unit length.

    Example:
        >>> lafs, _ = DenseGridDetector(stride=16)(torch.rand(1, 3, 32, 32))
        >>> RDNDescriptor(mchan=1).eval()(torch.rand(1, 3, 32, 32), lafs).shape
        torch.Size([1, 4, 256])
    """

    def __init__(
        self,
        mchan: int = 4,
        pool_sizes: tuple[int, ...] = (64, 32, 16, 8),
        weights: str | Path | None = None,
        pretrained: bool = False,
        bf16: bool = False,
    ) -> None:
        super().__init__()
        self.bf16 = bf16
        if weights is not None or pretrained:
            self.rdn = load_rdn(weights)
        else:
            self.rdn = RDN(mchan=mchan, pool_sizes=pool_sizes)

    def forward(self, image: torch.Tensor, lafs: torch.Tensor) -> torch.Tensor:
        check_image(image)
        KORNIA_CHECK_LAF(lafs)
        if lafs.shape[0] != image.shape[0]:
            raise ValueError(f"lafs batch size {lafs.shape[0]} differs from the image batch size {image.shape[0]}")
        points = get_laf_center(lafs).to(image.dtype)
        if not self.bf16:
            return self.rdn.at_points(image, points)
        with torch.autocast(image.device.type, dtype=torch.bfloat16):
            return self.rdn.at_points(image, points).float()

    def dense(self, image: torch.Tensor) -> torch.Tensor:
        """Dense descriptors :math:`(B, 256, H, W)` of an image :math:`(B, C, H, W)`."""
        return self.rdn(image)


class RDNFeature(LocalFeature):
    r"""RDN on a uniform grid as one kornia ``LocalFeature``: ``lafs, responses, descriptors = feature(image)``.

    Args:
        stride: grid spacing in pixels (default :data:`GRID_STRIDE`).
        border: grid points closer than this to the edge are dropped.
        max_keypoints: an upper bound on the keypoints per image, the grid is widened evenly above it (default
            :data:`MAX_KEYPOINTS`); ``None`` keeps every grid point.
        mchan: FEN width multiplier.
        pool_sizes: HFFM's pooling cell sizes.
        weights: a checkpoint to load (see :class:`RDNDescriptor`).
        pretrained: load the shipped default weights (see :class:`RDNDescriptor`).

    Example:
        >>> import kornia.feature as KF
        >>> matcher = KF.LocalFeatureMatcher(RDNFeature(mchan=1), KF.DescriptorMatcher("mnn"))
        >>> out = matcher({"image0": torch.rand(1, 3, 64, 64), "image1": torch.rand(1, 3, 64, 64)})
        >>> out["keypoints0"].shape[-1]
        2
    """

    def __init__(
        self,
        stride: int = GRID_STRIDE,
        border: int = 0,
        max_keypoints: int | None = MAX_KEYPOINTS,
        mchan: int = 4,
        pool_sizes: tuple[int, ...] = (64, 32, 16, 8),
        weights: str | Path | None = None,
        pretrained: bool = False,
    ) -> None:
        descriptor = RDNDescriptor(mchan, pool_sizes, weights, pretrained)
        super().__init__(DenseGridDetector(stride, border, max_keypoints), descriptor)

    @classmethod
    def from_pretrained(
        cls,
        weights: str | Path | None = None,
        optimize: bool = True,
        bf16: bool = False,
        compile: bool = False,
        keep_freed_memory: bool = True,
        **detector_kwargs,
    ) -> RDNFeature:
        """RDN with the shipped default weights, or those of a local checkpoint file, in eval mode.

        Nothing is downloaded: the default weights ship inside the package.

        Args:
            weights: ``None`` for the shipped weights, or the path of a checkpoint written by this library
                (exported or a Lightning ``.ckpt``).
            optimize: fold BatchNorm into the convolutions and use channels-last memory
                (:func:`~rdn_kornia.models.optimize_for_inference`): same descriptors, faster, inference only.
            bf16: bfloat16 autocast (see :class:`RDNDescriptor`).
            compile: with ``optimize``, also compile FEN (``optimize_for_inference(..., compile=True)``): same
                descriptors, faster after a compilation of seconds per image size.
            keep_freed_memory: let glibc's ``malloc`` keep freed memory for the next extraction instead of paging
                it in again (:func:`~rdn_kornia.memory.keep_freed_memory`; process-wide, Linux only): 1.3-1.6x
                faster at 480 x 640 on the CPU, resident memory stays near its peak.
            detector_kwargs: ``stride``, ``border``, ``max_keypoints`` of the grid.
        """
        if compile and not optimize:
            raise ValueError("compile=True needs optimize=True (it compiles the optimised network)")
        feature = cls(weights=weights, pretrained=True, **detector_kwargs).eval()
        feature.descriptor.bf16 = bf16
        if optimize:
            feature.descriptor.rdn = optimize_for_inference(feature.descriptor.rdn, compile=compile)
        if keep_freed_memory:
            memory.keep_freed_memory()
        return feature
