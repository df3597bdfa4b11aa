import pytest
import torch
import torch.nn.functional as F

from rdn_kornia.geometry import grid_points
from rdn_kornia.losses import TripletMarginRankingLoss
from rdn_kornia.models import sample_descriptors

SIZE, STRIDE = 64, 8  # an 8 x 8 loss grid


def cell_coded_maps() -> torch.Tensor:
    """A (1, 64, 64, 64) map whose descriptor at a pixel is the one-hot code of its 8x8 cell: cells are orthogonal."""
    cell = torch.arange(SIZE) // STRIDE
    index = cell[:, None] * (SIZE // STRIDE) + cell[None, :]
    return F.one_hot(index, 64).permute(2, 0, 1)[None].float()


def identity_correspondences() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    points = grid_points(SIZE, SIZE, STRIDE)[None]
    return points, points.clone(), torch.ones(1, points.shape[1], dtype=torch.bool)


class DenseLoss(TripletMarginRankingLoss):
    """The loss on dense maps: anchors, positives and grid candidates sampled bilinearly from them."""

    def forward(self, maps0, maps1, points0, points1, valid):
        return super().forward(*self.inputs(maps0, maps1, points0, points1, valid))

    @staticmethod
    def inputs(maps0, maps1, points0, points1, valid):
        """The loss's arguments: descriptors sampled at the points and at the loss grid, then the points."""
        grid = grid_points(*maps0.shape[-2:], STRIDE)
        grid_b = grid[None].expand(maps0.shape[0], -1, -1)
        descriptors = [sample_descriptors(maps, at) for maps, at in ((maps0, points0), (maps1, points1))]
        candidates = [sample_descriptors(maps, grid_b) for maps in (maps0, maps1)]
        return *descriptors, *candidates, points0, points1, grid, valid


def loss_fn(**kwargs) -> DenseLoss:
    return DenseLoss(loss_stride=STRIDE, min_correspondences=16, **kwargs)


def test_zero_when_positives_beat_negatives_by_the_margin():
    maps = cell_coded_maps()
    assert loss_fn()(maps, maps.clone(), *identity_correspondences()) == 0.0


def test_positive_when_a_negative_equals_the_anchor():
    maps0, maps1 = cell_coded_maps(), cell_coded_maps()
    maps1[:, :, 60, 60] = maps0[:, :, 4, 4]  # the far corner cell of image 1 now looks like anchor 0
    points0, points1, valid = identity_correspondences()
    valid[0, 63] = False  # the correspondence whose positive was overwritten
    # anchor 0 gets relu(1 + 0 - 0) = 1, the 62 others 0
    assert loss_fn()(maps0, maps1, points0, points1, valid) == pytest.approx(1.0 / 63.0)


def test_safe_radius_excludes_the_neighbours_of_the_match():
    maps0, maps1 = cell_coded_maps(), cell_coded_maps()
    maps1[:, :, 12, 12] = maps0[:, :, 4, 4]  # one cell from the true match of anchor (4, 4)
    points0, points1, valid = identity_correspondences()
    valid[0, 9] = False  # the correspondence whose positive was overwritten
    assert loss_fn(safe_radius=1)(maps0, maps1, points0, points1, valid) == 0.0
    assert loss_fn(safe_radius=0)(maps0, maps1, points0, points1, valid) == pytest.approx(1.0 / 63.0)


def test_positive_is_sampled_at_subpixel_positions():
    maps = cell_coded_maps()
    points0, points1, valid = identity_correspondences()
    # half-way between two cells the positive mixes both codes: cos = 1/sqrt(2), so d_pos = 2 - sqrt(2), while
    # every negative is orthogonal (distance 2): the term is relu(margin + 2 - sqrt(2) - 2)
    shifted = points1 + torch.tensor([3.5, 0.0])
    loss = DenseLoss(margin=2.0, safe_radius=4, loss_stride=STRIDE, min_correspondences=1)
    value = loss(maps, maps, points0[:, :1], shifted[:, :1], valid[:, :1])
    assert value == pytest.approx(2.0 - 2.0**0.5, abs=1e-5)
    assert loss(maps, maps, points0[:, :1], points1[:, :1] + 8.0, valid[:, :1]) > 0


def test_gradients_reach_both_images():
    maps0 = F.normalize(torch.randn(2, 16, SIZE, SIZE), dim=1).requires_grad_()
    maps1 = F.normalize(torch.randn(2, 16, SIZE, SIZE), dim=1).requires_grad_()
    points0, points1, valid = identity_correspondences()
    loss = loss_fn()(maps0, maps1, points0.expand(2, -1, -1), (points1 + 0.3).expand(2, -1, -1), valid.expand(2, -1))
    loss.backward()
    assert loss > 0 and maps0.grad.abs().sum() > 0 and maps1.grad.abs().sum() > 0


def test_pairs_without_enough_correspondences_contribute_nothing():
    maps0 = F.normalize(torch.randn(2, 16, SIZE, SIZE), dim=1).requires_grad_()
    maps1 = maps0.detach().clone()
    points0, points1, valid = identity_correspondences()
    valid = valid.expand(2, -1).clone()
    valid[1, 10:] = False  # pair 1 keeps 10 < 16 correspondences
    both = loss_fn()(maps0, maps1, points0.expand(2, -1, -1), points1.expand(2, -1, -1), valid)
    first = loss_fn()(maps0[:1], maps1[:1], points0, points1, valid[:1])
    assert torch.allclose(both, first)

    valid[:] = False
    empty = loss_fn()(maps0, maps1, points0.expand(2, -1, -1), points1.expand(2, -1, -1), valid)
    empty.backward()
    assert empty == 0.0 and torch.isfinite(maps0.grad).all()


def dense_matchable(maps0, maps1, points0, points1, valid, **kwargs):
    loss = loss_fn(**kwargs)
    return loss.matchable(loss.pair_terms(*loss.inputs(maps0, maps1, points0, points1, valid)), valid)


def test_matchable_is_false_where_a_negative_is_as_near_as_the_positive():
    maps0, maps1 = cell_coded_maps(), cell_coded_maps()
    maps1[:, :, 60, 60] = maps0[:, :, 4, 4]  # the far corner cell of image 1 now looks like anchor 0
    points0, points1, valid = identity_correspondences()
    valid[0, 63] = False
    matchable, counted = dense_matchable(maps0, maps1, points0, points1, valid)
    assert torch.equal(counted, valid)
    assert not matchable[0, 0] and not matchable[0, 63]  # a tie, and an invalid correspondence
    assert matchable[0, 1:63].all()


def test_matchable_is_defined_only_for_the_pairs_that_count():
    maps = cell_coded_maps().expand(2, -1, -1, -1)
    points0, points1, valid = identity_correspondences()
    valid = valid.expand(2, -1).clone()
    valid[1, 10:] = False  # pair 1 keeps 10 < 16 correspondences
    matchable, counted = dense_matchable(maps, maps, points0.expand(2, -1, -1), points1.expand(2, -1, -1), valid)
    assert counted[0].all() and not counted[1].any()
    assert matchable[0].all() and not matchable[1].any()
