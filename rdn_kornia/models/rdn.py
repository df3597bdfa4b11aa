"""RDN, the region-based descriptor network: ``L2(concat(d_low, d_high))``, 256-D per pixel or per keypoint."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ..checks import check_image, check_image_layout, check_points
from ..geometry import grid_points, grid_shape
from .fen import FEN, LATTICE_STRIDE, TILE_SIZE, is_channels_last, lattice_samples
from .hffm import HFFM, interpolate_axis, lattice_interpolation, sample_upsampled, size_tensor
from .matchability import MatchabilityHead

__all__ = ["RDN", "RDNMaps", "sample_descriptors"]


def sample_descriptors(dense: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Bilinear samples of a dense descriptor map at sub-pixel points, re-normalised to unit length.

    Points outside the image take the border value (as ``padding_mode="border"``).

    Args:
        dense: :math:`(B, D, H, W)`.
        points: ``(x, y)`` in pixels, kornia's convention (top-left pixel centre at 0), :math:`(B, N, 2)`.

    Returns:
        :math:`(B, N, D)`.
    """
    height, width = dense.shape[-2:]
    scale = size_tensor(points, max(width - 1, 1), max(height - 1, 1))
    grid = (2.0 * points / scale - 1.0).unsqueeze(2)
    samples = F.grid_sample(dense, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return F.normalize(samples.squeeze(-1).transpose(1, 2), dim=-1)


def _gather_pixels(feature_map: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Pixels ``index`` :math:`(B, K)` (row-major pixel indices) of a map :math:`(B, C, H, W)`, as :math:`(B, K, C)`.

    Reads a channels-last map in its own layout, without copying the map.
    """
    batch, channels = feature_map.shape[:2]
    if is_channels_last(feature_map):
        rows = feature_map.permute(0, 2, 3, 1).reshape(-1, channels)
        offsets = torch.arange(batch, device=index.device).unsqueeze(1) * (rows.shape[0] // batch)
        return rows.index_select(0, (index + offsets).flatten()).view(batch, -1, channels)
    return torch.gather(feature_map.flatten(2), 2, index.unsqueeze(1).expand(-1, channels, -1)).transpose(1, 2)


def _lattice_index(pixels: torch.Tensor, lattice_width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Which integer pixels :math:`(B, K, 2)` lie on FEN's stride-4 lattice (pixels ``4 j + 2``), and their
    row-major index into a lattice map ``lattice_width`` wide (meaningful where on it), both :math:`(B, K)`."""
    x, y = pixels.unbind(-1)
    half = LATTICE_STRIDE // 2
    on_grid = x.remainder(LATTICE_STRIDE).eq(half) & y.remainder(LATTICE_STRIDE).eq(half)
    return on_grid, (y // LATTICE_STRIDE) * lattice_width + x // LATTICE_STRIDE


def _unit_halves(d_low: torch.Tensor, fused: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """RDN's descriptor ``L2(concat(L2(d_low), L2(fused)))`` :math:`(..., 256)` from FEN's and the fusion's outputs
    :math:`(..., 128)`, in float32 even under bfloat16 autocast (whose 8-bit mantissa leaves norms off by 1e-3).

    Two unit halves make a vector of norm sqrt(2), so at inference both are copied into one float32 buffer (``out``
    if given) and each divided there by sqrt(2) times its norm, in one pass.
    """
    if d_low.requires_grad or fused.requires_grad:
        return F.normalize(torch.cat([d_low, F.normalize(fused, dim=-1)], dim=-1).float(), dim=-1)
    if out is None:
        out = d_low.new_empty(*d_low.shape[:-1], d_low.shape[-1] + fused.shape[-1], dtype=torch.float32)
    out[..., : d_low.shape[-1]], out[..., d_low.shape[-1] :] = d_low, fused
    halves = out.unflatten(-1, (2, -1))  # d_low and fused have the same size
    norms = torch.linalg.vector_norm(halves, dim=-1, keepdim=True)
    halves.div_(norms.mul_(math.sqrt(2.0)).clamp_min_(1e-12))
    return out


def _float32(pooled: list[torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """HFFM's branch maps in float32, the dtype in which ``grid_sample`` reads them even under bfloat16 autocast:
    cast once per image rather than in every chunk of every :meth:`RDN.describe` call."""
    return tuple(cells.float() for cells in pooled)


#: pixels per pass of the pointwise head at inference: 4,096 x 256 float32 temporaries are 4 MB, which glibc's malloc
#: serves again from its heap on the next call, where one pass over 19,200 grid points pages in fresh memory each time
_HEAD_CHUNK = 4096


class RDNMaps(NamedTuple):
    r"""What :meth:`RDN.encode` computes once per image batch and :meth:`RDN.describe` reads at any points.

    Attributes:
        d_low: FEN's unit descriptors :math:`(B, 128, H, W)`, or ``None`` where only ``lattice`` was computed.
        pooled: HFFM's branch maps, one per pool size :math:`(B, 32, \lceil H / k \rceil, \lceil W / k \rceil)`,
            float32.
        lattice: FEN at the stride-4 grid only, :math:`(B, 128, H_g, W_g)` (:meth:`FEN.lattice`), when ``d_low`` is
            ``None``.
        image: the image :math:`(B, C, H, W)` as given (grey or RGB) when ``d_low`` is ``None``, to run FEN around
            points off the grid.
        contrast: each image's contrast :math:`(B,)` (:func:`~rdn_kornia.checks.check_image`), from
            :meth:`RDN.encode`'s input check; ``None`` in maps built otherwise.
    """

    d_low: torch.Tensor | None
    pooled: tuple[torch.Tensor, ...]
    lattice: torch.Tensor | None = None
    image: torch.Tensor | None = None
    contrast: torch.Tensor | None = None

    @property
    def size(self) -> tuple[int, int]:
        """The image's ``(H, W)``."""
        height, width = (self.image if self.d_low is None else self.d_low).shape[-2:]
        return height, width


class RDN(nn.Module):
    r"""FEN (low-level, 128-D) + HFFM (context, 128-D) -> 256-D unit descriptors.

    Two paths give the same descriptors: :meth:`forward` builds the dense map; :meth:`encode` runs FEN and HFFM's
    pooling once and :meth:`describe` evaluates the pointwise head only at the pixels around each point that carry
    interpolation weight (on the CPU one at an integer grid point, four at a sub-pixel point; on other devices always
    four, which needs no sync), so it never materialises the :math:`H \times W \times 256` map. At the whole
    stride-4 grid in its order (``grid_points(H, W, 4)``: the default grid of :class:`~rdn_kornia.RDNFeature`
    and :class:`~rdn_kornia.RDNMatcher`), at inference on the CPU, it runs the head over blocks of the lattice's rows,
    with the branches upsampled onto the lattice one axis at a time, instead of gathering pixels: the same values to
    float32 rounding (1e-6), and under bfloat16 autocast to its rounding (1e-3).
    :meth:`at_points` is both in one call. At a point all equal :func:`sample_descriptors` of the dense map.

    With ``lattice`` HFFM pools FEN's output at the stride-4 grid points only (``grid_points(H, W, 4)``, pixels
    ``4 i + 2``; :func:`~rdn_kornia.models.hffm.lattice_cell_means`), in every path. Then :meth:`encode` in eval mode
    runs FEN only on that grid (:meth:`FEN.lattice`), and :meth:`describe` runs FEN in the window around any points
    off the grid; in training mode (or with ``dense=True``) FEN runs at every pixel, as in a dense model.

    Args:
        mchan: FEN width multiplier (4 = R2D2 and the paper).
        pool_sizes: HFFM's pooling cell sizes in pixels (multiples of 4 with ``lattice``).
        tile_size: FEN's tile side in eval mode (see :class:`FEN`); ``None`` never tiles.
        lattice: pool the stride-4 grid samples of FEN's output only; images need a side of at least 3 px.
        fusion_dim: the width of HFFM's pointwise fusion between its two layers (``HFFM(hidden_dim=...)``), which
            sets the cost per described point.
        matchability: add a :class:`~rdn_kornia.models.matchability.MatchabilityHead`, read by
            :meth:`matchability_at`.

    Each public method checks its image and points once (:func:`~rdn_kornia.checks.check_image`); ``name`` is the
    image's or the points' name in the errors, for callers that pass theirs on.

    Example:
        >>> rdn = RDN(mchan=1).eval()
        >>> rdn(torch.rand(1, 3, 32, 48)).shape
        torch.Size([1, 256, 32, 48])
        >>> rdn.at_points(torch.rand(1, 3, 32, 48), torch.tensor([[[3.0, 4.5]]])).shape
        torch.Size([1, 1, 256])
        >>> maps = rdn.encode(torch.rand(1, 3, 32, 48))  # once per image, then any points
        >>> rdn.describe(maps, torch.tensor([[[3.0, 4.5], [10.0, 7.0]]])).shape
        torch.Size([1, 2, 256])
    """

    descriptor_dim: int = 256

    def __init__(
        self,
        mchan: int = 4,
        pool_sizes: tuple[int, ...] = (64, 32, 16, 8),
        tile_size: int | None = TILE_SIZE,
        lattice: bool = False,
        fusion_dim: int = 128,
        matchability: bool = False,
    ) -> None:
        super().__init__()
        self.fen = FEN(mchan=mchan, dim=128, tile_size=tile_size)
        self.hffm = HFFM(in_dim=128, pool_sizes=pool_sizes, out_dim=128, lattice=lattice, hidden_dim=fusion_dim)
        self.matchability = MatchabilityHead(128) if matchability else None

    @property
    def lattice(self) -> bool:
        """Whether HFFM pools the stride-4 grid samples only (see the class)."""
        return self.hffm.lattice

    @property
    def config(self) -> dict:
        """The constructor arguments, stored beside the weights (``matchability`` only where there is a head)."""
        config = {
            "mchan": self.fen.mchan,
            "pool_sizes": list(self.hffm.pool_sizes),
            "lattice": self.lattice,
            "fusion_dim": self.fusion_dim,
        }
        return config if self.matchability is None else {**config, "matchability": True}

    @property
    def fusion_dim(self) -> int:
        """The width of HFFM's fusion between its two layers."""
        return self.hffm.fusion[-1].in_channels

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Dense descriptors.

        Args:
            image: :math:`(B, 3, H, W)` RGB or :math:`(B, 1, H, W)` grey, float in [0, 1].

        Returns:
            :math:`(B, 256, H, W)`, unit length along dim 1.
        """
        self._check_image(image)
        d_low = self.fen(image)
        return F.normalize(torch.cat([d_low, self.hffm(d_low)], dim=1).float(), dim=1)  # float32: see describe

    def encode(self, image: torch.Tensor, dense: bool = False, name: str = "image") -> RDNMaps:
        """FEN's map and HFFM's pooled branches of an image batch, for :meth:`describe`.

        Args:
            image: :math:`(B, 3, H, W)` or :math:`(B, 1, H, W)`, float in [0, 1].
            dense: with ``lattice``, run FEN at every pixel even in eval mode (for many points off the grid, e.g.
                refinement windows); without ``lattice`` FEN always does.
        """
        contrast = self._check_image(image, name)
        if not self.lattice or dense or self.training:
            d_low = self.fen(image)
            return RDNMaps(d_low, _float32(self.hffm.pool(d_low)), contrast=contrast)
        lattice = self.fen.lattice(image)
        pooled = _float32(self.hffm.pool_lattice(lattice, *image.shape[-2:]))
        return RDNMaps(None, pooled, lattice, image, contrast)

    def _check_image(self, image: torch.Tensor, name: str = "image") -> torch.Tensor:
        """:func:`~rdn_kornia.checks.check_image` and the lattice's smallest side; each image's contrast."""
        contrast = check_image(image, name)
        if self.lattice and min(image.shape[-2:]) < 3:
            raise ValueError(
                f"RDN(lattice=True) pools FEN at the stride-4 grid points (pixels 4 i + 2), and an image side under "
                f"3 px has none: got {tuple(image.shape[-2:])}"
            )
        return contrast

    def at_points(self, image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
        """Descriptors at sub-pixel points, without the dense map: ``describe(encode(image), points)``.

        Args:
            image: :math:`(B, 3, H, W)` or :math:`(B, 1, H, W)`, float in [0, 1].
            points: ``(x, y)`` in pixels, :math:`(B, N, 2)`.

        Returns:
            :math:`(B, N, 256)`, equal to ``sample_descriptors(self(image), points)``.
        """
        check_image_layout(image)
        check_points(points, image.shape[0])
        # with lattice, FEN only on the grid when every point is a grid point, else FEN everywhere at once
        dense = self.lattice and not bool(points.remainder(LATTICE_STRIDE).eq(LATTICE_STRIDE // 2).all())
        maps = self.encode(image, dense)
        if points.shape[1] == 0:
            return maps.pooled[0].new_zeros(image.shape[0], 0, self.descriptor_dim)
        return self.describe(maps, points)

    def describe(
        self, maps: RDNMaps, points: torch.Tensor, all_neighbours: bool = False, name: str = "points"
    ) -> torch.Tensor:
        """Descriptors at sub-pixel points from :meth:`encode`'s maps (points outside take the border value).

        Args:
            maps: ``self.encode(image)``.
            points: ``(x, y)`` in pixels, :math:`(B, N, 2)`.
            all_neighbours: evaluate all 4 bilinear neighbours of every point, never skipping those of weight 0 (as
                on other devices than the CPU), and the head in one pass: no data-dependent shapes, for tracing and
                export.

        Returns:
            :math:`(B, N, 256)`, unit length.
        """
        check_points(points, maps.pooled[0].shape[0], name)
        batch, num_points = points.shape[:2]
        if num_points == 0:
            return maps.pooled[0].new_zeros(batch, 0, self.descriptor_dim)
        inference = not self.training and not self._head_grad(self._lattice_map(maps))
        if inference and not all_neighbours and self._whole_lattice(maps, points):
            return self._describe_lattice(maps)
        height, width = maps.size
        # the 4 integer neighbours of each point, clamped as grid_sample's border padding does
        limit = size_tensor(points, width - 1, height - 1)
        points = torch.minimum(points.clamp(min=0), limit)
        corner0 = torch.minimum(points.floor(), limit)
        wx, wy = (points - corner0).unbind(-1)
        corner1 = torch.minimum(corner0 + 1, limit)
        x0, y0, x1, y1 = corner0[..., 0], corner0[..., 1], corner1[..., 0], corner1[..., 1]
        neighbours = torch.stack([corner0, torch.stack([x1, y0], -1), torch.stack([x0, y1], -1), corner1], dim=2)
        weights = torch.stack([(1 - wx) * (1 - wy), wx * (1 - wy), (1 - wx) * wy, wx * wy], dim=2)
        if points.device.type == "cpu" and not all_neighbours:  # elsewhere the test would wait for the device
            # a neighbour that weighs 0 for every point is skipped: grid points are integers and need only their pixel
            used = weights.flatten(0, 1).ne(0).any(0)
            neighbours, weights = neighbours[:, :, used], weights[:, :, used]
        num_used = neighbours.shape[2]
        neighbours = neighbours.reshape(batch, num_used * num_points, 2)

        d_low = self._d_low_at(maps, neighbours.long())  # (B, K, 128); exact beyond float32's 2^24
        if all_neighbours or self._head_grad(d_low):  # export, autograd
            descriptors = self._head(maps, d_low, neighbours)
        else:  # in chunks of pixels written into one buffer: their temporaries stay small enough to be reused
            descriptors = d_low.new_empty(*d_low.shape[:2], self.descriptor_dim, dtype=torch.float32)
            for start in range(0, d_low.shape[1], _HEAD_CHUNK):
                chunk = slice(start, start + _HEAD_CHUNK)
                self._head(maps, d_low[:, chunk], neighbours[:, chunk], out=descriptors[:, chunk])
        if num_used == 1:  # every point on its pixel (weight 1): nothing to interpolate
            return descriptors
        descriptors = descriptors.reshape(batch, num_points, num_used, self.descriptor_dim)
        return F.normalize((descriptors * weights.unsqueeze(-1)).sum(dim=2), dim=-1)

    def _head_grad(self, d_low: torch.Tensor) -> bool:
        """Whether the head's output at FEN's descriptors ``d_low`` needs autograd."""
        head_grad = any(parameter.requires_grad for parameter in self.hffm.parameters())
        return torch.is_grad_enabled() and (d_low.requires_grad or head_grad)

    def _lattice_map(self, maps: RDNMaps) -> torch.Tensor:
        """FEN at the stride-4 grid :math:`(B, 128, H_g, W_g)`: the lattice map, or the dense one's grid pixels."""
        if maps.lattice is not None:
            return maps.lattice
        return lattice_samples(maps.d_low)

    @staticmethod
    def _whole_lattice(maps: RDNMaps, points: torch.Tensor) -> bool:
        """Whether ``points`` :math:`(B, N, 2)` are ``grid_points(H, W, 4)`` in its order for every image, on the CPU
        (elsewhere the test would wait for the device)."""
        height, width = maps.size
        rows, columns = grid_shape(height, width, LATTICE_STRIDE)
        if points.device.type != "cpu" or points.shape[1] != rows * columns:
            return False
        return bool(points.eq(grid_points(height, width, LATTICE_STRIDE, points.device, points.dtype)).all())

    def _describe_lattice(self, maps: RDNMaps) -> torch.Tensor:
        """:meth:`describe` at every point of ``grid_points(H, W, 4)``, in its order, :math:`(B, H_g W_g, 256)`: the
        pooled branches upsampled onto the lattice one axis at a time (the values of :func:`sample_upsampled` there)
        and the head run over blocks of lattice rows, read and written in place instead of gathered."""
        lattice = self._lattice_map(maps)
        batch, channels, rows, columns = lattice.shape
        height, width = maps.size
        # each branch upsampled along x once; along y block by block
        branches = [
            interpolate_axis(cells, 3, *lattice_interpolation(cells.shape[-1], width, columns, cells.device))
            for cells in maps.pooled
        ]
        along_y = [lattice_interpolation(cells.shape[-2], height, rows, cells.device) for cells in maps.pooled]
        width_in = channels + sum(values.shape[1] for values in branches)
        descriptors = lattice.new_empty(batch, rows * columns, self.descriptor_dim, dtype=torch.float32)
        step = max(1, _HEAD_CHUNK // columns)
        for top in range(0, rows, step):
            block = slice(top, min(top + step, rows))
            # (B, rows, columns, C): a channels-last map for the head, rows of pixels for the halves
            features = lattice.new_empty(batch, block.stop - top, columns, width_in, dtype=torch.float32)
            d_low = lattice[:, :, block].permute(0, 2, 3, 1)  # (B, rows, columns, 128)
            features[..., :channels] = d_low
            start = channels
            for values, (first, second, weight) in zip(branches, along_y):
                upsampled = interpolate_axis(values, 2, first[block], second[block], weight[block])
                features[..., start : start + values.shape[1]] = upsampled.permute(0, 2, 3, 1)
                start += values.shape[1]
            fused = self.hffm.fusion(features.permute(0, 3, 1, 2)).permute(0, 2, 3, 1)
            _unit_halves(
                d_low.flatten(1, 2), fused.flatten(1, 2), out=descriptors[:, top * columns : block.stop * columns]
            )
        return descriptors

    def matchability_at(self, maps: RDNMaps, points: torch.Tensor, name: str = "points") -> torch.Tensor:
        """The matchability head's probabilities :math:`(B, N)` at the pixels nearest ``points`` :math:`(B, N, 2)`
        (``(x, y)``, clamped into the image), from :meth:`encode`'s maps.

        Raises:
            ValueError: the network has no matchability head.
        """
        if self.matchability is None:
            raise ValueError("this RDN has no matchability head: its weights were trained without one")
        check_points(points, maps.pooled[0].shape[0], name)
        if points.shape[1] == 0:
            return points.new_zeros(points.shape[:2])
        height, width = maps.size
        pixels = torch.minimum(points.round().clamp(min=0), size_tensor(points, width - 1, height - 1)).long()
        if maps.lattice is not None and 4 * points.shape[1] >= maps.lattice[0, 0].numel():
            on_grid, index = _lattice_index(pixels, maps.lattice.shape[-1])
            if bool(on_grid.all()):  # most of the lattice: the head over the lattice map, no gather of d_low
                logits = self.matchability(maps.lattice).flatten(1)
                return torch.sigmoid(torch.gather(logits, 1, index).float())
        return torch.sigmoid(self.matchability.logits(self._d_low_at(maps, pixels)).float())

    def _head(
        self, maps: RDNMaps, d_low: torch.Tensor, pixels: torch.Tensor, out: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Unit descriptors :math:`(B, K, 256)` at integer pixels :math:`(B, K, 2)` from FEN's there
        :math:`(B, K, 128)` and the pooled maps (written into ``out`` at inference if given)."""
        height, width = maps.size
        branches = [
            samples.squeeze(-1).transpose(1, 2) for samples in sample_upsampled(maps.pooled, pixels, height, width)
        ]
        # rows (B, K, C) viewed as a channels-last (B, C, K, 1) map: the head runs without a layout copy
        features = torch.cat([d_low, *branches], dim=-1).transpose(1, 2).unsqueeze(-1)
        fused = self.hffm.fusion(features).squeeze(-1).transpose(1, 2)  # d_high before its normalisation
        return _unit_halves(d_low, fused, out)

    def _d_low_at(self, maps: RDNMaps, pixels: torch.Tensor) -> torch.Tensor:
        """FEN's descriptors :math:`(B, K, 128)` at integer pixels :math:`(B, K, 2)` inside the image."""
        x, y = pixels.unbind(-1)
        if maps.d_low is not None:
            return _gather_pixels(maps.d_low, y * maps.d_low.shape[-1] + x)
        on_grid, index = _lattice_index(pixels, maps.lattice.shape[-1])
        d_low = _gather_pixels(maps.lattice, index.where(on_grid, 0))
        if bool(on_grid.all()):
            return d_low
        # FEN over the window that holds every pixel off the grid (of any image of the batch)
        off_x, off_y = x[~on_grid], y[~on_grid]
        top, bottom, left, right = int(off_y.min()), int(off_y.max()) + 1, int(off_x.min()), int(off_x.max()) + 1
        window = self.fen.region(maps.image, top, bottom, left, right)
        index = ((y - top) * (right - left) + x - left).where(~on_grid, 0)
        return torch.where(on_grid.unsqueeze(-1), d_low, _gather_pixels(window, index))
