"""RDNMatcher: extract, match and refine an image pair on RDN's grid, with kornia ``LocalFeatureMatcher``'s interface.

Grid keypoints let matching use the grid's structure instead of all-pairs distances (O(N) memory, not O(N^2)):

1. coarse: the descriptors of each ``cell x cell`` block of grid points are averaged and the blocks of the two images
   are matched exhaustively by a kornia ``DescriptorMatcher`` (few blocks, so cheap);
2. guided: every block of image 0 is mapped by a similarity (rotation, zoom, shift) fitted to its ``neighbours``
   nearest coarse matches, robust to wrong ones (their median translation where no similarity fits), and each of its
   grid points is matched against the image-1 grid points of the window that covers where the block's corners land,
   plus ``radius`` grid points of margin (the blocks of one window size are matched together); the same from image 1
   to image 0, and a match is kept when it is mutual (so the true matches of a rotated or zoomed block stay in its
   window, where a translation would move them out);
3. refined: each match's image-1 point moves to a sub-pixel position: by the learned offset head where the weights
   carry one (:meth:`~rdn_kornia.models.RDN.refine`, from the descriptors of its stride-4 grid neighbourhood, which
   need no FEN run off the grid); else to the sub-pixel peak of descriptor similarity by a parabola in x and one in
   y through the similarities of the grid point and its grid neighbours (already described, so nearly free); on
   grids wider than stride 4 (or with ``refine_radius``) then by one through the pixels of a small window around
   that (:class:`~rdn_kornia.refinement.GridMatchRefiner`'s peak fit, reusing image 1's encoded maps; it needs FEN
   at every pixel of image 1: on a stride-4 grid about 1.5-3x the pair's time for 0.02-0.03 more viewpoint MMA@1,
   see ``benchmarks/RESULTS.md``);
4. checked: a refined match is kept when its image-1 point lies within ``max_residual`` pixels of where an affine
   map, fitted by least squares to the matches of the image-0 grid points around it, puts it (refitted once without
   the neighbours it misses by more than :data:`SUPPORT_GATE` pixels), a motion-smoothness test in the spirit of
   GMS: on the real-photo benchmark 1 px raises viewpoint MMA@1 / 3 from 0.495 / 0.780 to 0.669 / 0.892 and keeps
   78 % of the correct matches (``benchmarks/RESULTS.md``, stop 15); the bound grows with the stride on wider grids.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from kornia.feature import DescriptorMatcher
from torch import nn

from .checks import check_image
from .feature import GRID_STRIDE, RDNFeature
from .geometry import coordinate_dtype
from .matching import descriptor_matcher
from .refinement import parabola_offset, window_peaks

__all__ = ["RDNMatcher", "affine_residuals"]

MAX_ZOOM = 4.0  # the most a block's similarity may zoom, up or down (bounds the guided windows)
GUIDANCE = "similarity"  # the guided stage's model of a block's motion, recorded in stored settings
SUPPORT_GATE = 3.0  # pixels (at least the check's bound): neighbours the first fit misses by more leave the second
MIN_SUPPORT = 6  # a match with fewer matched neighbours is not kept by the check


class RDNMatcher(nn.Module):
    r"""Extract RDN on both images' grids, match them coarse-to-fine and refine the matches to sub-pixel positions.

    Called like ``kornia.feature.LocalFeatureMatcher``: ``out = matcher({"image0": image0, "image1": image1})``.

    Args:
        feature: the grid feature (default :meth:`RDNFeature.from_pretrained`).
        matcher: the coarse stage's kornia ``DescriptorMatcher``, or a mode of
            :data:`~rdn_kornia.matching.MATCHER_MODES` (through :func:`~rdn_kornia.matching.descriptor_matcher`).
        cell: the side of a coarse block, in grid points.
        radius: the margin of the guided window around where a block lands, in grid points.
        neighbours: the nearest coarse matches a block's similarity is fitted to (1: the nearest one's translation).
        refine: refine the image-1 keypoints to sub-pixel positions (else they stay on the grid).
        refine_radius: without an offset head, the half-side in pixels of the refinement's second window (0: the
            grid parabola only, which needs no more descriptors; 1: slower, FEN at every pixel of image 1). ``None``
            (default): 0 on a stride-4 grid, where the parabola is within a pixel, 1 on the wider grids of large
            images (stride 12 at 1200 x 1600: 6,148 correct matches against 4,364, ``benchmarks/RESULTS.md``).
        offset_head: refine by the weights' learned offset head where they carry one (else by the parabola fits).
        max_distance: drop matches whose descriptor distance (``sqrt(2 - 2 cos)``, kornia's ``1 - confidence``)
            exceeds this (``None``, the default, keeps every mutual match). Precision against geometry: on the
            built-in benchmark's viewpoint pairs (stop 12, before the neighbours' check) 0.8 raises MMA@3 from 0.856
            to 0.898 but keeps 73 % of the correct matches, covers less of the image (0.75 against 0.91) and lowers
            homography accuracy at 1 px from 0.80 to 0.67.
        max_residual: keep a refined match only where its image-1 point lies within this many pixels of where the
            affine fit to the matches of the ``(2 r + 1) x (2 r + 1)`` image-0 grid points around it puts it (``r =
            consistency_radius``); ``None`` keeps them all. Refined matches only: grid matches stay unchecked. On
            grids wider than stride 4 the bound grows with the stride (3 px at stride 12, 1200 x 1600: 98 % of the
            correct matches kept, precision@3 0.77 -> 0.94, ``benchmarks/RESULTS.md``).
        consistency_radius: the half-side ``r``, in grid points, of the neighbourhood of that fit.
        chunk_size: blocks matched, and matches refined, at once (bounds the memory).

    Shape:
        - Input: ``image0`` :math:`(B, C, H_0, W_0)`, ``image1`` :math:`(B, C, H_1, W_1)` in [0, 1]; optional
          ``mask0`` :math:`(B, 1, H_0, W_0)`, ``mask1`` :math:`(B, 1, H_1, W_1)`.
        - Output: ``keypoints0`` / ``keypoints1`` :math:`(M, 2)`, ``lafs0`` / ``lafs1`` :math:`(1, M, 2, 3)`,
          ``confidence`` :math:`(M,)` (``1 -`` descriptor distance, as kornia's), ``batch_indexes`` :math:`(M,)`.

    Example:
        >>> matcher = RDNMatcher(RDNFeature(mchan=1).eval())
        >>> out = matcher({"image0": torch.rand(1, 3, 64, 64), "image1": torch.rand(1, 3, 64, 64)})
        >>> out["keypoints0"].shape[-1], out["lafs0"].shape[0]
        (2, 1)
    """

    def __init__(
        self,
        feature: RDNFeature | None = None,
        matcher: DescriptorMatcher | str = "mnn",
        cell: int = 4,
        radius: int = 3,
        neighbours: int = 16,
        refine: bool = True,
        refine_radius: int | None = None,
        offset_head: bool = True,
        max_distance: float | None = None,
        max_residual: float | None = 1.0,
        consistency_radius: int = 3,
        chunk_size: int = 256,
    ) -> None:
        super().__init__()
        for name, value, low in (
            ("cell", cell, 1),
            ("radius", radius, 0),
            ("neighbours", neighbours, 1),
            ("refine_radius", 0 if refine_radius is None else refine_radius, 0),
            ("consistency_radius", consistency_radius, 1),
            ("chunk_size", chunk_size, 1),
        ):
            if value < low:
                raise ValueError(f"RDNMatcher {name} must be >= {low}, got {value}")
        self.feature = RDNFeature.from_pretrained() if feature is None else feature
        self.matcher = descriptor_matcher(matcher) if isinstance(matcher, str) else matcher
        self.refine, self.refine_radius = refine, refine_radius if refine else 0
        self.offset_head = refine and offset_head and self.feature.descriptor.has_offset_head
        if max_distance is not None and not 0 < max_distance <= 2:
            raise ValueError(f"RDNMatcher max_distance must be in (0, 2] (unit descriptors) or None: {max_distance}")
        self.cell, self.radius, self.neighbours, self.chunk_size = cell, radius, neighbours, chunk_size
        if max_residual is not None and not max_residual > 0:
            raise ValueError(f"RDNMatcher max_residual must be > 0 pixels or None: {max_residual}")
        self.max_distance, self.max_residual, self.consistency_radius = max_distance, max_residual, consistency_radius

    @torch.inference_mode()
    def forward(self, data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Match each pair ``data["image0"][b]``, ``data["image1"][b]``; the outputs of all pairs, concatenated.

        ``data["mask0"]``, ``data["mask1"]`` :math:`(B, 1, H, W)` (optional) drop the matches whose keypoint lies
        where its image's mask is 0 (the nearest pixel). Unlike ``LocalFeatureMatcher``'s, they act after matching:
        masked grid points still take part in it. Features are always computed here: precomputed ``lafs``,
        ``responses`` or ``descriptors`` are refused; other keys (a data loader's ``K0``, ``depth0``, ...) are ignored.
        """
        if not isinstance(data, dict) or not {"image0", "image1"} <= data.keys():
            keys = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise ValueError(f"RDNMatcher needs a dict with 'image0' and 'image1' (B, C, H, W), got {keys}")
        if precomputed := sorted(key for key in data if key.startswith(("lafs", "responses", "descriptors"))):
            raise ValueError(f"RDNMatcher computes its own features from image0 and image1, got also {precomputed}")
        image0, image1 = data["image0"], data["image1"]
        check_image(image0, "image0")
        check_image(image1, "image1")
        if image0.shape[0] != image1.shape[0]:
            raise ValueError(f"image0 and image1 must hold as many images, got {image0.shape[0]} and {image1.shape[0]}")
        if image0.device != image1.device:
            raise ValueError(f"image0 and image1 must be on one device, got {image0.device} and {image1.device}")
        masks = [_check_mask(data.get(f"mask{i}"), image, f"mask{i}") for i, image in enumerate((image0, image1))]
        pairs = [self.match_pair(image0[b : b + 1], image1[b : b + 1]) for b in range(image0.shape[0])]
        if masks[0] is not None or masks[1] is not None:
            pairs = [_masked(pair, masks[0], masks[1], b) for b, pair in enumerate(pairs)]
        keypoints0, keypoints1, confidence = (torch.cat(parts) for parts in zip(*pairs))
        batch_indexes = torch.cat([torch.full((len(pair[0]),), b, dtype=torch.long) for b, pair in enumerate(pairs)])
        return {
            "keypoints0": keypoints0,
            "keypoints1": keypoints1,
            "lafs0": self.feature.detector.lafs(keypoints0[None], *image0.shape[-2:]),
            "lafs1": self.feature.detector.lafs(keypoints1[None], *image1.shape[-2:]),
            "confidence": confidence,
            "batch_indexes": batch_indexes.to(keypoints0.device),
        }

    def match_pair(self, image0: torch.Tensor, image1: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Keypoints :math:`(M, 2)` in both images and confidences :math:`(M,)` of one pair :math:`(1, C, H, W)`."""
        descriptor = self.feature.descriptor
        points0, points1 = (self.grid(image) for image in (image0, image1))
        maps0 = descriptor.encode(image0)
        radius = self.window_radius(points1)
        maps1 = descriptor.encode(image1, dense=radius > 0)  # refinement windows lie off the grid
        descriptors0 = descriptor.describe(maps0, points0.reshape(1, -1, 2)).reshape(*points0.shape[:2], -1)
        descriptors1 = descriptor.describe(maps1, points1.reshape(1, -1, 2)).reshape(*points1.shape[:2], -1)
        index0, index1, similarity = self.match_grids(descriptors0, points0, descriptors1, points1)
        if self.max_distance is not None:
            kept = similarity >= 1 - self.max_distance**2 / 2  # distance <= max_distance
            index0, index1, similarity = index0[kept], index1[kept], similarity[kept]
        keypoints0, keypoints1 = points0.reshape(-1, 2)[index0], points1.reshape(-1, 2)[index1]
        if self.refine and len(index0):
            flat0 = descriptors0.flatten(0, 1)
            keypoints1 = self._refine(maps1, flat0, index0, similarity, descriptors1, points1, index1, radius)
            if self.max_residual is not None:
                kept = self.consistent(points0, index0, points1, keypoints1)
                keypoints0, keypoints1, similarity = keypoints0[kept], keypoints1[kept], similarity[kept]
        confidence = 1 - (2 - 2 * similarity).clamp(min=0).sqrt()
        dtype = coordinate_dtype(image0.dtype)
        return keypoints0.to(dtype), keypoints1.to(dtype), confidence.to(dtype)

    def match_grids(
        self, descriptors0: torch.Tensor, points0: torch.Tensor, descriptors1: torch.Tensor, points1: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Coarse-to-fine mutual matches of two grids of unit descriptors :math:`(R_i, C_i, D)` at pixels
        :math:`(R_i, C_i, 2)`: flat indices :math:`(M,)` into each grid and the cosine similarities :math:`(M,)`."""
        blocks0, centres0 = self._blocks(descriptors0, points0)
        blocks1, centres1 = self._blocks(descriptors1, points1)
        _, coarse = self.matcher(blocks0, blocks1)
        if len(coarse) == 0:
            empty = torch.zeros(0, dtype=torch.long, device=descriptors0.device)
            return empty, empty, descriptors0.new_zeros(0)
        from0, from1 = centres0[coarse[:, 0]], centres1[coarse[:, 1]]
        # the windows score in bfloat16 where the descriptors were computed in it (twice as fast here, AMX), and the
        # similarities of the matches kept are then recomputed in the descriptors' dtype
        scoring = torch.bfloat16 if self.feature.descriptor.bf16 else descriptors0.dtype
        flat0, flat1 = descriptors0.flatten(0, 1), descriptors1.flatten(0, 1)
        scored0, scored1 = flat0.to(scoring), flat1.to(scoring)
        nearest0 = self._guided(scored0, points0, scored1, points1, from0, from1)
        nearest1 = self._guided(scored1, points1, scored0, points0, from1, from0)
        index0 = torch.arange(len(nearest0), device=nearest0.device)
        mutual = nearest1[nearest0] == index0
        index0, index1 = index0[mutual], nearest0[mutual]
        return index0, index1, _dots(flat0, index0, flat1, index1)

    def _guided(
        self,
        flat0: torch.Tensor,
        points0: torch.Tensor,
        flat1: torch.Tensor,
        points1: torch.Tensor,
        from0: torch.Tensor,
        to1: torch.Tensor,
    ) -> torch.Tensor:
        """For each image-0 grid point, the flat index :math:`(N_0,)` of its nearest image-1 descriptor within the
        window around where the coarse matches ``from0 -> to1`` :math:`(K, 2)` map its block; descriptors of the
        grids :math:`(R_i, C_i, 2)` ``points0`` / ``points1`` flattened row-major, :math:`(R_i C_i, D)`."""
        (rows0, cols0), (rows1, cols1), dim = points0.shape[:2], points1.shape[:2], flat0.shape[-1]
        cell, device, stride1 = self.cell, flat0.device, _stride(points1)
        top, left = torch.arange(0, rows0, cell, device=device), torch.arange(0, cols0, cell, device=device)
        bottom, right = (top + cell - 1).clamp(max=rows0 - 1), (left + cell - 1).clamp(max=cols0 - 1)
        corners = torch.stack([points0[r][:, c] for r in (top, bottom) for c in (left, right)], 2).flatten(0, 1)
        tolerance = cell * float(stride1.max())  # an image-1 block
        landed = torch.cat([self._land(part, from0, to1, tolerance) for part in corners.split(self.chunk_size)])
        landed = (landed - points1[0, 0]) / stride1  # (Nb, 4, 2) in image-1 grid steps
        low = landed.amin(1).round().long() - self.radius  # (Nb, 2) as (column, row)
        limit = torch.tensor([cols1, rows1], device=device)
        sides = torch.minimum(landed.amax(1).round().long() + self.radius - low + 1, limit)
        start = torch.minimum(low.clamp(min=0), limit - sides)
        block = torch.arange(cell, device=device)
        block_y, block_x = (top[:, None] + block).clamp(max=rows0 - 1), (left[:, None] + block).clamp(max=cols0 - 1)
        members = (block_y[:, None, :, None] * cols0 + block_x[None, :, None, :]).flatten(2).flatten(0, 1)  # (Nb, k²)
        nearest1 = torch.empty(rows0 * cols0, dtype=torch.long, device=device)
        # the blocks of one window size share chunks (sizes as one integer: unique over rows is slow)
        kinds, kind = (sides[:, 0] * (rows1 + 1) + sides[:, 1]).unique(return_inverse=True)
        kinds = torch.stack([kinds // (rows1 + 1), kinds % (rows1 + 1)], -1)
        for (width, height), group in zip(kinds.tolist(), kind.argsort(stable=True).split(kind.bincount().tolist())):
            for chunk in group.split(self.chunk_size):  # edge blocks repeat points, with the same answer
                window_x = start[chunk, 0, None] + torch.arange(width, device=device)
                window_y = start[chunk, 1, None] + torch.arange(height, device=device)
                candidates = (window_y[:, :, None] * cols1 + window_x[:, None, :]).flatten(1)  # (n, W) image-1 indices
                indices = members[chunk]
                queries = flat0.index_select(0, indices.flatten()).view(*indices.shape, dim)
                keys = flat1.index_select(0, candidates.flatten()).view(*candidates.shape, dim)
                scores = torch.bmm(queries, keys.transpose(1, 2))  # (n, k², W)
                nearest1[indices] = candidates.gather(1, scores.argmax(dim=-1))
        return nearest1

    def _land(self, corners: torch.Tensor, from0: torch.Tensor, to1: torch.Tensor, tolerance: float) -> torch.Tensor:
        """Where blocks' corners :math:`(N_b, 4, 2)` land in image 1, by a similarity fitted to each block's
        ``neighbours`` nearest coarse matches ``from0 -> to1`` :math:`(K, 2)`, robust to wrong ones: of the
        similarities through two of them, the one of least squared error capped at ``tolerance`` pixels, refitted by
        least squares to the matches within ``tolerance`` of it. By their median translation where there are fewer
        than two, or no similarity zooms by at most ``MAX_ZOOM``."""
        centres = corners.mean(1)
        count = min(self.neighbours, len(from0))
        nearest = torch.cdist(centres, from0).topk(count, largest=False)[1]
        source, target = from0[nearest] - centres[:, None], to1[nearest]  # (Nb, k, 2), source about the centres
        offsets = F.pad(corners - centres[:, None], (0, 1), value=1.0)  # (Nb, 4, 3) homogeneous
        translated = corners + (to1 - from0)[nearest].median(dim=1).values[:, None]
        if count < 2:
            return translated
        # the similarity through two matches, as complex numbers: z = (t_j - t_i) / (s_j - s_i), then t_i - z s_i
        first, second = torch.triu_indices(count, count, 1, device=from0.device)  # (P,) each
        points, targets = torch.view_as_complex(source.contiguous()), torch.view_as_complex(target.contiguous())
        zoom = (targets[:, second] - targets[:, first]) / (points[:, second] - points[:, first])  # (Nb, P)
        shift = targets[:, first] - zoom * points[:, first]
        residual = zoom[..., None] * points[:, None] + shift[..., None] - targets[:, None]  # (Nb, P, k)
        error = (residual * residual.conj()).real  # squared distances
        bounded = _bounded(zoom.abs())  # false where two matches coincide
        cost = error.clamp(max=tolerance**2).sum(-1).masked_fill(~bounded, float("inf"))
        least, best = cost.min(1)
        agree = error[torch.arange(len(best), device=best.device), best] < tolerance**2  # (Nb, k)
        fitted = _similarity(source, target, agree.to(source.dtype))  # (Nb, 2, 3)
        valid = least.isfinite() & _bounded(torch.hypot(fitted[..., 0, 0], fitted[..., 1, 0]))
        return torch.where(valid[:, None, None], offsets @ fitted.transpose(1, 2), translated)

    def _blocks(self, descriptors: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The unit mean descriptors :math:`(N_b, D)` and mean pixels :math:`(N_b, 2)` of the ``cell x cell`` blocks
        of a grid :math:`(R, C, D)`, :math:`(R, C, 2)` (edge blocks hold fewer points)."""
        counts = _block_sums(torch.ones_like(points[..., :1]), self.cell)
        return F.normalize(_block_sums(descriptors, self.cell), dim=-1), _block_sums(points, self.cell) / counts

    def window_radius(self, points1: torch.Tensor) -> int:
        """The refinement's pixel-window half-side for an image-1 grid :math:`(R, C, 2)` (0: none)."""
        if not self.refine or self.offset_head:
            return 0
        if self.refine_radius is None:
            return 0 if float(_stride(points1).max()) <= GRID_STRIDE else 1
        return self.refine_radius

    def _refine(self, maps1, flat0, index0, similarity, descriptors1, points1, index1, radius) -> torch.Tensor:
        """Image-1 keypoints of the matches :math:`(M, 2)` at the sub-pixel peak of similarity to their image-0
        descriptors ``flat0[index0]`` (``flat0`` :math:`(N_0, D)`): a parabola in x and one in y through the
        similarities of the image-1 grid point ``index1`` :math:`(M,)` (``similarity`` :math:`(M,)`) and of its grid
        neighbours on either side, then one through the pixels within ``radius`` of that; or by the offset head."""
        keypoints1 = points1.reshape(-1, 2)[index1]
        if self.offset_head:
            return self.feature.descriptor.refine(maps1, flat0[index0], keypoints1)
        (rows, cols, dim), stride = descriptors1.shape, _stride(points1)
        flat1 = descriptors1.reshape(-1, dim)
        shift = []
        for index, size, step in ((index1 % cols, cols, 1), (index1 // cols, rows, cols)):
            inner = (index > 0) & (index < size - 1)
            before, after = (_dots(flat0, index0, flat1, index1 + sign * step * inner) for sign in (-1, 1))
            shift.append(torch.where(inner, parabola_offset(before, similarity, after), 0.0))
        keypoints1 = keypoints1 + torch.stack(shift, -1) * stride
        if radius == 0:
            return keypoints1
        descriptor = self.feature.descriptor
        return window_peaks(descriptor, maps1, flat0[index0], keypoints1, radius, self.chunk_size)

    def consistent(
        self, points0: torch.Tensor, index0: torch.Tensor, points1: torch.Tensor, keypoints1: torch.Tensor
    ) -> torch.Tensor:
        """Which refined matches :math:`(M,)` pass the neighbours' check: grids :math:`(R_i, C_i, 2)`, the matches'
        flat indices ``index0`` :math:`(M,)` into the image-0 grid and their refined image-1 points :math:`(M, 2)`."""
        limit = self.residual_limit(points1)
        gate = max(limit, SUPPORT_GATE)
        return affine_residuals(points0, index0, keypoints1, self.consistency_radius, gate) <= limit

    def residual_limit(self, points1: torch.Tensor) -> float:
        """The check's bound in pixels for the refined points of an image-1 grid :math:`(R, C, 2)`: ``max_residual``
        on a stride-4 grid, growing with the stride on wider ones, whose refinement is coarser."""
        return self.max_residual * max(float(_stride(points1).max()) / GRID_STRIDE, 1.0)

    def num_keypoints(self, image: torch.Tensor) -> int:
        """The grid points of an image :math:`(B, C, H, W)`: the keypoints this matcher matches."""
        return len(self.feature.detector.keypoints(*image.shape[-2:]))

    def grid(self, image: torch.Tensor) -> torch.Tensor:
        """The grid points of an image as :math:`(R, C, 2)` (the detector's border keeps the grid rectangular)."""
        height, width = image.shape[-2:]
        points = self.feature.detector.keypoints(height, width, image.device)
        if len(points) == 0:
            border = self.feature.detector.border
            raise ValueError(f"no grid keypoint lies on a {height}x{width} image (border {border}): it is too small")
        rows = points[:, 1].unique().numel()
        return points.reshape(rows, -1, 2)


def _check_mask(mask: torch.Tensor | None, image: torch.Tensor, name: str) -> torch.Tensor | None:
    """``mask`` :math:`(B, 1, H, W)` of ``image`` :math:`(B, C, H, W)`, checked (``None`` passes)."""
    if mask is None:
        return None
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(mask).__name__}")
    expected = (image.shape[0], 1, *image.shape[-2:])
    if tuple(mask.shape) != expected:
        raise ValueError(f"{name} must have shape {expected} like its image, got {tuple(mask.shape)}")
    if mask.device != image.device:
        raise ValueError(f"{name} must be on its image's device {image.device}, got {mask.device}")
    return mask


def _masked(pair: tuple, mask0: torch.Tensor | None, mask1: torch.Tensor | None, b: int) -> tuple:
    """One pair's ``(keypoints0, keypoints1, confidence)`` without the matches on a 0 of ``mask0[b]`` or
    ``mask1[b]``."""
    keypoints0, keypoints1, confidence = pair
    keep = torch.ones_like(confidence, dtype=torch.bool)
    for mask, keypoints in ((mask0, keypoints0), (mask1, keypoints1)):
        if mask is not None:
            height, width = mask.shape[-2:]
            x, y = keypoints.round().long().unbind(-1)
            keep &= mask[b, 0, y.clamp(0, height - 1), x.clamp(0, width - 1)] > 0
    return keypoints0[keep], keypoints1[keep], confidence[keep]


def affine_residuals(
    points0: torch.Tensor, index0: torch.Tensor, keypoints1: torch.Tensor, radius: int, gate: float = SUPPORT_GATE
) -> torch.Tensor:
    """How far, in pixels :math:`(M,)` float32, each match's image-1 point :math:`(M, 2)` lies from where an affine map
    fitted to the other matches of the ``(2 radius + 1)^2`` image-0 grid points around it puts it (refitted once
    without the neighbours whose own residual exceeds ``gate`` pixels); ``inf`` with fewer than :data:`MIN_SUPPORT`.

    ``index0`` :math:`(M,)` holds the matches' flat indices into the regular image-0 grid ``points0`` :math:`(R, C, 2)`,
    each at most once. The least-squares sums of every grid point are convolutions of the matched grid with fixed
    kernels, so the check costs a few small convolutions, not a solve per match."""
    rows, cols = points0.shape[:2]
    device = keypoints1.device
    dtype = torch.float32 if device.type == "cpu" else torch.float64  # no TF32 convolutions of pixel sums elsewhere
    steps = torch.arange(-radius, radius + 1, dtype=dtype, device=device)
    dy, dx = torch.meshgrid(steps, steps, indexing="ij")  # neighbour offsets in grid steps: the fit's value at the
    one = torch.ones_like(dx)  # match is the same in any units
    one[radius, radius] = 0  # the match itself is not fitted
    moments = torch.stack([one, dx, dy, dx * dx, dx * dy, dy * dy])[:, None]  # (6, 1, 2 radius + 1, 2 radius + 1)
    # displacements, not positions, keep the sums small
    moved = (keypoints1.to(dtype) - points0.reshape(-1, 2)[index0].to(dtype)).T  # (2, M)
    moved_grid = _scattered(moved, index0, rows * cols)  # (2, R C), zero where nothing matched
    matched = torch.zeros(rows * cols, dtype=dtype, device=device)
    matched[index0] = 1.0
    residuals = None
    for _ in range(2):
        weights = matched.clone()
        if residuals is not None:
            weights[index0] = (residuals <= gate).to(dtype)
        grids = torch.cat([weights[None], weights[None] * moved_grid])
        sums = F.conv2d(grids.view(3, 1, rows, cols), moments, padding=radius).view(3, 6, -1)[..., index0]
        total, sx, sy, sxx, sxy, syy = sums[0]  # (M,) each, the normal matrix [[sxx, sxy, sx], [sxy, syy, sy], ...]
        # the fit's shift, the last row of the inverse normal matrix times the right-hand side (cofactors)
        c_x, c_y, c_1 = sxy * sy - syy * sx, sxy * sx - sxx * sy, sxx * syy - sxy * sxy
        det = sxx * (syy * total - sy * sy) + sxy * (sy * sx - sxy * total) + sx * c_x
        shift = (c_x * sums[1:, 1] + c_y * sums[1:, 2] + c_1 * sums[1:, 0]) / det  # (2, M)
        residuals = (moved - shift).norm(dim=0)
        residuals = residuals.masked_fill((total < MIN_SUPPORT) | ~(det.abs() > 1e-9), float("inf"))
    return residuals.float()


def _scattered(values: torch.Tensor, index: torch.Tensor, length: int) -> torch.Tensor:
    """Values :math:`(K, M)` at flat positions ``index`` :math:`(M,)` of a zero row :math:`(K, length)`."""
    return values.new_zeros(values.shape[0], length).index_copy_(1, index, values)


def _similarity(source: torch.Tensor, target: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The least-squares similarity :math:`(..., 2, 3)` (``[[a, -b, x], [b, a, y]]``, a rotation and zoom then a
    shift) taking points ``source`` to ``target`` :math:`(..., n, 2)`, weighted by ``weights`` :math:`(..., n)`."""
    total = weights.sum(-1, keepdim=True).clamp(min=1e-12)
    mean_source = (weights[..., None] * source).sum(-2) / total
    mean_target = (weights[..., None] * target).sum(-2) / total
    sx, sy = (source - mean_source[..., None, :]).unbind(-1)
    tx, ty = (target - mean_target[..., None, :]).unbind(-1)
    norm = (weights * (sx * sx + sy * sy)).sum(-1).clamp(min=1e-12)
    a, b = (weights * (sx * tx + sy * ty)).sum(-1) / norm, (weights * (sx * ty - sy * tx)).sum(-1) / norm
    rotation = torch.stack([a, -b, b, a], -1).unflatten(-1, (2, 2))
    shift = mean_target - (rotation * mean_source[..., None, :]).sum(-1)
    return torch.cat([rotation, shift[..., None]], -1)


def _bounded(zoom: torch.Tensor) -> torch.Tensor:
    """Whether similarities' zoom factors (any shape; NaN where undefined) are at most ``MAX_ZOOM``, up or down."""
    return (zoom <= MAX_ZOOM) & (zoom >= 1 / MAX_ZOOM)


def _dots(rows0: torch.Tensor, index0: torch.Tensor, rows1: torch.Tensor, index1: torch.Tensor) -> torch.Tensor:
    """``(rows0[index0] * rows1[index1]).sum(-1)`` :math:`(M,)` for rows :math:`(N_i, D)`, by chunks of 4096 rows:
    no :math:`(M, D)` copies, which would be fresh memory to page in at every call."""
    parts = [
        torch.bmm(rows0.index_select(0, part0)[:, None], rows1.index_select(0, part1)[:, :, None]).flatten()
        for part0, part1 in zip(index0.split(4096), index1.split(4096))
    ]
    return torch.cat(parts) if parts else rows0.new_zeros(0)


def _block_sums(grid: torch.Tensor, cell: int) -> torch.Tensor:
    """The sums :math:`(N_b, K)` over the ``cell x cell`` blocks of a grid :math:`(R, C, K)` (zero-padded to whole
    blocks), blocks row-major: rows first, then columns, each a reduction over contiguous memory."""
    rows, cols, size = grid.shape
    if rows % cell or cols % cell:  # F.pad copies the grid even when it pads nothing
        grid = F.pad(grid, (0, 0, 0, -cols % cell, 0, -rows % cell))
    grid = grid.view(-1, cell, grid.shape[1], size).sum(1)
    return grid.view(grid.shape[0], -1, cell, size).sum(2).flatten(0, 1)


def _stride(points: torch.Tensor) -> torch.Tensor:
    """The ``(x, y)`` spacing :math:`(2,)` of a grid :math:`(R, C, 2)` (1 along a side with one point)."""
    rows, cols = points.shape[:2]
    return (points[min(1, rows - 1), min(1, cols - 1)] - points[0, 0]).clamp(min=1)
