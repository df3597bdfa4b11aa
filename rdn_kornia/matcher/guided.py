"""The guided stage: each block of image 0 mapped by a similarity fitted to its nearest coarse matches, and its grid
points matched in the image-1 window where it lands, mutually."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from .grids import dots, grid_stride

__all__ = ["GUIDANCE", "MAX_ZOOM", "GuidedMatcher"]

MAX_ZOOM = 4.0  # the most a block's similarity may zoom, up or down (bounds the guided windows)
GUIDANCE = "similarity"  # this stage's model of a block's motion, recorded in stored settings
#: blocks whose landing is fitted at once: their (256, 120, 16) complex temporaries (16 neighbours) are 4 MB each, and
#: fewer, larger passes spend less time per operation than chunks of ``chunk_size``
_LANDING_CHUNK = 256


class GuidedMatcher(nn.Module):
    r"""Mutual matches of two grids inside the windows that coarse block matches predict.

    Every ``cell x cell`` block of image 0 is mapped by a similarity (rotation, zoom, shift) fitted to its
    ``neighbours`` nearest coarse matches, robust to wrong ones (their median translation where no similarity fits),
    and each of its grid points is matched against the image-1 grid points of the window that covers where the
    block's corners land, plus ``radius`` grid points of margin (the blocks of one window size are matched together);
    the same from image 1 to image 0, and a match is kept when it is mutual. So the true matches of a rotated or
    zoomed block stay in its window, where a translation would move them out; memory is O(N), not O(N^2).

    Args:
        cell: the side of a block, in grid points (the coarse stage's).
        radius: the window's margin, in grid points.
        neighbours: the coarse matches each block's similarity is fitted to.
        chunk_size: blocks matched in their windows at once (bounds the memory).

    Shape:
        - Input: unit descriptors :math:`(R_i, C_i, D)` at pixels :math:`(R_i, C_i, 2)` of each grid, and the coarse
          matches' pixels in both images :math:`(K, 2)`.
        - Output: flat indices :math:`(M,)` into each grid and the matches' cosine similarities :math:`(M,)`.
    """

    def __init__(self, cell: int = 4, radius: int = 3, neighbours: int = 16, chunk_size: int = 64) -> None:
        super().__init__()
        self.cell, self.radius, self.neighbours, self.chunk_size = cell, radius, neighbours, chunk_size

    def forward(
        self,
        descriptors0: torch.Tensor,
        points0: torch.Tensor,
        descriptors1: torch.Tensor,
        points1: torch.Tensor,
        from0: torch.Tensor,
        to1: torch.Tensor,
        scoring: torch.dtype | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``scoring``: the dtype the windows are scored in (the similarities of the matches kept are recomputed in
        the descriptors' dtype); by default the descriptors'."""
        if len(from0) == 0:
            empty = torch.zeros(0, dtype=torch.long, device=descriptors0.device)
            return empty, empty, descriptors0.new_zeros(0)
        scoring = descriptors0.dtype if scoring is None else scoring
        flat0, flat1 = descriptors0.flatten(0, 1), descriptors1.flatten(0, 1)
        scored0, scored1 = flat0.to(scoring), flat1.to(scoring)
        nearest0 = self.nearest(scored0, points0, scored1, points1, from0, to1)
        nearest1 = self.nearest(scored1, points1, scored0, points0, to1, from0)
        index0 = torch.arange(len(nearest0), device=nearest0.device)
        mutual = nearest1[nearest0] == index0
        index0, index1 = index0[mutual], nearest0[mutual]
        return index0, index1, dots(flat0, index0, flat1, index1)

    @torch.no_grad()  # indices only: the buffers' writes would refuse descriptors that require grad
    def nearest(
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
        cell, device, stride1 = self.cell, flat0.device, grid_stride(points1)
        top, left = torch.arange(0, rows0, cell, device=device), torch.arange(0, cols0, cell, device=device)
        bottom, right = (top + cell - 1).clamp(max=rows0 - 1), (left + cell - 1).clamp(max=cols0 - 1)
        corners = torch.stack([points0[r][:, c] for r in (top, bottom) for c in (left, right)], 2).flatten(0, 1)
        tolerance = cell * float(stride1.max())  # an image-1 block
        landed = torch.cat([self.land(part, from0, to1, tolerance) for part in corners.split(_LANDING_CHUNK)])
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
        # the chunks' descriptors are gathered into buffers reused throughout: fresh memory pages in slowly
        largest = int((sides[:, 0] * sides[:, 1]).max())
        query_buffer = flat0.new_empty(self.chunk_size * members.shape[1] * dim)
        key_buffer = flat1.new_empty(self.chunk_size * largest * dim)
        for (width, height), group in zip(kinds.tolist(), kind.argsort(stable=True).split(kind.bincount().tolist())):
            for chunk in group.split(self.chunk_size):  # edge blocks repeat points, with the same answer
                window_x = start[chunk, 0, None] + torch.arange(width, device=device)
                window_y = start[chunk, 1, None] + torch.arange(height, device=device)
                candidates = (window_y[:, :, None] * cols1 + window_x[:, None, :]).flatten(1)  # (n, W) image-1 indices
                indices = members[chunk]
                queries = _gathered(flat0, indices, query_buffer)
                keys = _gathered(flat1, candidates, key_buffer)
                scores = torch.bmm(queries, keys.transpose(1, 2))  # (n, k², W)
                nearest1[indices] = candidates.gather(1, scores.argmax(dim=-1))
        return nearest1

    def land(self, corners: torch.Tensor, from0: torch.Tensor, to1: torch.Tensor, tolerance: float) -> torch.Tensor:
        """Where blocks' corners :math:`(N_b, 4, 2)` land in image 1, by a similarity fitted to each block's
        ``neighbours`` nearest coarse matches ``from0 -> to1`` :math:`(K, 2)`, robust to wrong ones: of the
        similarities through two of them, the one of least squared error capped at ``tolerance`` pixels, refitted by
        least squares to the matches within ``tolerance`` of it. By their median translation where there are fewer
        than two, or no similarity zooms by at most :data:`MAX_ZOOM`."""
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


def _gathered(rows: torch.Tensor, indices: torch.Tensor, buffer: torch.Tensor) -> torch.Tensor:
    """``rows[indices]`` :math:`(n, m, D)` of rows :math:`(N, D)` at indices :math:`(n, m)`, written into the front of
    ``buffer`` (flat, at least :math:`n m D` long)."""
    size = (*indices.shape, rows.shape[-1])
    return torch.index_select(rows, 0, indices.flatten(), out=buffer[: math.prod(size)].view(-1, size[-1])).view(size)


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
