"""The offset head: its neighbourhood on the stride-4 grid, its input checks, and that it can learn a known offset."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F

from rdn_kornia.geometry import neighbourhood
from rdn_kornia.models import RDN
from rdn_kornia.models.offset import OffsetHead


def test_neighbourhood_is_row_major_and_stays_on_the_grid_inside_the_image() -> None:
    window = neighbourhood(torch.tensor([[10.0, 6.0]]), 4)[0]
    assert window[0].tolist() == [6.0, 2.0] and window[4].tolist() == [10.0, 6.0] and window[5].tolist() == [14.0, 6.0]
    clamped = RDN.neighbourhood(torch.tensor([[2.0, 2.0], [78.0, 62.0]]), (64, 80)).view(2, 9, 2)
    assert clamped[0, 0].tolist() == [2.0, 2.0] and clamped[0, 8].tolist() == [6.0, 6.0]
    assert clamped[1, 8].tolist() == [78.0, 62.0]  # the last grid point of a 64 x 80 image
    assert bool((clamped.remainder(4) == 2).all())


def test_head_refuses_mismatched_shapes() -> None:
    with pytest.raises(ValueError, match="neighbours \\(M, 9, D\\)"):
        OffsetHead()(torch.rand(4, 256), torch.rand(4, 8, 256))


def test_head_learns_the_offset_a_correlation_peak_shows() -> None:
    # descriptors of a 1-D signal sampled 4 px apart around q: the peak lies at the true offset t in (-4, 4)
    torch.manual_seed(0)
    target = (torch.rand(2048, 2) - 0.5) * 6
    grid = neighbourhood(torch.zeros(2048, 2), 4)  # (M, 9, 2)
    similarity = torch.exp(-((grid - target[:, None]) ** 2).sum(-1) / 32)  # a smooth peak at the target
    query = F.normalize(torch.randn(2048, 16), dim=-1)
    noise = F.normalize(torch.randn(2048, 9, 16), dim=-1)
    # unit neighbours whose correlation with the query is exactly `similarity` (< 1)
    orthogonal = F.normalize(noise - (noise * query[:, None]).sum(-1, keepdim=True) * query[:, None], dim=-1)
    neighbours = similarity[..., None] * query[:, None] + (1 - similarity[..., None] ** 2).sqrt() * orthogonal
    head = OffsetHead()
    optimizer = torch.optim.Adam(head.parameters(), 3e-3)
    before = target.norm(dim=-1).mean()
    for _ in range(300):
        loss = F.smooth_l1_loss(head(query, neighbours), target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    after = (head(query, neighbours) - target).norm(dim=-1).mean()
    assert after < 0.3 * before
