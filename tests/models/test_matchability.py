"""The matchability head: the probabilities RDN reads at points are the head's on FEN's map, in every path."""

import pytest
import torch

from rdn_kornia.models import RDN, optimize_for_inference
from rdn_kornia.models.matchability import MatchabilityHead
from rdn_kornia.weights import load_rdn, save_rdn


def network(lattice: bool = True) -> RDN:
    torch.manual_seed(0)
    rdn = RDN(mchan=1, lattice=lattice, matchability=True).eval()
    with torch.no_grad():  # a last layer that spreads the logits
        rdn.matchability[-1].weight.mul_(200.0)
    return rdn


def expected(rdn: RDN, image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """The head on the dense FEN map, read at the points' nearest pixels."""
    with torch.no_grad():
        logits = rdn.matchability(rdn.fen(image))[:, 0]
    x, y = points.round().long().unbind(-1)
    return torch.sigmoid(logits[torch.arange(len(image))[:, None], y, x])


def test_the_head_reads_rows_as_it_reads_maps():
    head = MatchabilityHead(8, 4)
    rows = torch.randn(2, 5, 8)
    maps = rows.transpose(1, 2).unsqueeze(-1).contiguous()
    torch.testing.assert_close(head.logits(rows), head(maps)[:, 0, :, 0])


@pytest.mark.parametrize("lattice", [True, False])
def test_probabilities_at_grid_and_sub_pixel_points_are_the_heads_on_fens_map(lattice):
    rdn = network(lattice)
    image = torch.rand(2, 3, 40, 56)
    grid = torch.tensor([[[2.0, 2.0], [10.0, 6.0], [54.0, 38.0]]]).expand(2, -1, -1)
    off_grid = torch.tensor([[[3.4, 7.6], [20.0, 11.0], [0.2, 39.0]]]).expand(2, -1, -1)
    with torch.no_grad():
        for points in (grid, off_grid):
            for dense in (False, True):
                got = rdn.matchability_at(rdn.encode(image, dense), points)
                torch.testing.assert_close(got, expected(rdn, image, points), atol=1e-5, rtol=0)
    probabilities = expected(rdn, image, grid)
    assert probabilities.logit().max() - probabilities.logit().min() > 1.0  # not one constant


def test_every_lattice_point_at_once_reads_the_head_over_the_lattice_map():
    from rdn_kornia.geometry import grid_points

    rdn = network()
    image = torch.rand(2, 3, 40, 56)
    points = grid_points(40, 56, 4)[None].expand(2, -1, -1)  # pixels 4 j + 2, FEN's lattice
    with torch.no_grad():
        maps = rdn.encode(image)
        assert maps.lattice is not None
        torch.testing.assert_close(rdn.matchability_at(maps, points), expected(rdn, image, points), atol=1e-5, rtol=0)


def test_points_outside_take_the_nearest_pixel_inside():
    rdn = network()
    image = torch.rand(1, 3, 40, 56)
    with torch.no_grad():
        maps = rdn.encode(image, dense=True)
        outside = rdn.matchability_at(maps, torch.tensor([[[-5.0, -3.0], [70.0, 50.0]]]))
        inside = rdn.matchability_at(maps, torch.tensor([[[0.0, 0.0], [55.0, 39.0]]]))
    torch.testing.assert_close(outside, inside)


def test_the_optimised_network_gives_the_same_probabilities():
    rdn = network()
    fast = optimize_for_inference(rdn)
    image, points = torch.rand(1, 3, 48, 48), torch.tensor([[[2.0, 2.0], [26.0, 14.0], [46.0, 46.0]]])
    with torch.no_grad():
        torch.testing.assert_close(
            fast.matchability_at(fast.encode(image), points), rdn.matchability_at(rdn.encode(image), points),
            atol=1e-5, rtol=0,
        )  # fmt: skip


def test_a_network_without_the_head_refuses_and_stores_no_key(tmp_path):
    plain = RDN(mchan=1, lattice=True).eval()
    assert "matchability" not in plain.config
    with pytest.raises(ValueError, match="no matchability head"):
        plain.matchability_at(plain.encode(torch.rand(1, 3, 32, 32)), torch.zeros(1, 1, 2))
    assert load_rdn(save_rdn(plain, tmp_path / "plain.pt")).matchability is None


def test_the_head_is_saved_and_loaded_with_the_weights(tmp_path):
    rdn = network()
    loaded = load_rdn(save_rdn(rdn, tmp_path / "scored.pt"))
    assert loaded.config["matchability"] is True
    assert all(torch.equal(a, b) for a, b in zip(rdn.state_dict().values(), loaded.state_dict().values()))
