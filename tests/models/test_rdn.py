import pytest
import torch

from rdn_kornia.models import RDN, sample_descriptors

from ..markers import needs_bf16


@pytest.fixture(scope="module", params=[128, 40], ids=["fusion128", "fusion40"])
def rdn(request) -> RDN:
    torch.manual_seed(0)
    return RDN(mchan=1, fusion_dim=request.param).eval()


@pytest.mark.parametrize("size", [(1, 1), (9, 13), (70, 45)])
def test_dense_descriptors_are_unit_norm(rdn, size):
    with torch.no_grad():
        dense = rdn(torch.rand(2, 3, *size))
    assert dense.shape == (2, 256, *size)
    assert torch.allclose(dense.norm(dim=1), torch.ones(2, *size), atol=1e-5)


@pytest.mark.parametrize("size", [(40, 56), (67, 33)])
def test_at_points_equals_sampled_dense_map(rdn, size):
    height, width = size
    image = torch.rand(2, 3, height, width)
    subpixel = torch.rand(2, 40, 2) * torch.tensor([width - 1.0, height - 1.0])
    integer = subpixel.round()
    outside = torch.tensor([[[-3.0, 2.0], [width + 4.0, height - 1.5]]]).expand(2, -1, -1)
    points = torch.cat([subpixel, integer, outside], dim=1)
    with torch.no_grad():
        dense = rdn(image)
        sparse = rdn.at_points(image, points)
    assert sparse.shape == (2, 82, 256)
    assert torch.allclose(sparse, sample_descriptors(dense, points), atol=1e-5)
    assert torch.allclose(sparse.norm(dim=-1), torch.ones(2, 82), atol=1e-5)
    # at an integer pixel the descriptor is exactly the dense map's
    index = integer[0].long()
    assert torch.allclose(sparse[0, 40:80], dense[0, :, index[:, 1], index[:, 0]].T, atol=1e-6)
    # only the neighbours that carry weight are evaluated: 1 for integer points, 2 for points sub-pixel in x only
    with torch.no_grad():
        assert torch.allclose(rdn.at_points(image, integer), sparse[:, 40:80], atol=1e-6)
        half = torch.stack([subpixel[..., 0], integer[..., 1]], dim=-1)
        assert torch.allclose(rdn.at_points(image, half), sample_descriptors(dense, half), atol=1e-5)


@pytest.mark.parametrize("points_per_pixel", [1, 4])  # grid points, sub-pixel points
def test_the_head_in_chunks_equals_one_pass(rdn, monkeypatch, points_per_pixel):
    """At inference the head runs over chunks of pixels (rdn._HEAD_CHUNK), with grad in one pass: same values."""
    import rdn_kornia.models.rdn as rdn_module

    image = torch.rand(2, 3, 40, 56)
    points = torch.rand(2, 50, 2) * torch.tensor([55.0, 39.0])
    points = points if points_per_pixel == 4 else points.round()
    with torch.no_grad():
        one_pass = rdn.at_points(image, points)
    monkeypatch.setattr(rdn_module, "_HEAD_CHUNK", 7)  # 50 or 200 pixels in chunks of 7, the last one short
    with torch.no_grad():
        chunked = rdn.at_points(image, points)
    torch.testing.assert_close(chunked, one_pass, atol=1e-6, rtol=0)
    with_grad = rdn.at_points(image.requires_grad_(), points)
    assert with_grad.requires_grad
    torch.testing.assert_close(with_grad.detach(), one_pass, atol=1e-6, rtol=0)


@pytest.mark.parametrize("lattice", [False, True])
@pytest.mark.parametrize("dense", [False, True])
@pytest.mark.parametrize("size", [(40, 56), (67, 33), (5, 70), (70, 6)])  # 10 x 14, 17 x 8, 1 x 17, 17 x 1 grids
def test_the_whole_stride_4_grid_equals_the_same_points_otherwise(lattice, dense, size, monkeypatch):
    """grid_points(H, W, 4) in its order take the head over lattice rows in blocks (the last one short): the values
    of the same points described one by one (another order), of the dense map, and with autograd."""
    import rdn_kornia.models.rdn as rdn_module
    from rdn_kornia.geometry import grid_points

    torch.manual_seed(0)
    rdn = RDN(mchan=1, lattice=lattice).eval()
    image = torch.rand(2, 3, *size)
    points = grid_points(*size, 4).expand(2, -1, -1)
    order = torch.randperm(points.shape[1])
    monkeypatch.setattr(rdn_module, "_HEAD_CHUNK", 45)  # blocks of 3, 5, 2 and 45 rows: 3 + 3 + 3 + 1, 5 + 5 + 5 + 2
    calls = []
    whole_lattice = RDN._describe_lattice
    monkeypatch.setattr(RDN, "_describe_lattice", lambda self, maps: calls.append(1) or whole_lattice(self, maps))
    with torch.no_grad():
        maps = rdn.encode(image, dense=dense)
        grid = rdn.describe(maps, points)
        shuffled = rdn.describe(maps, points[:, order])
        expected = sample_descriptors(rdn(image), points)
    assert len(calls) == 1  # the grid in its order, not the shuffled points
    torch.testing.assert_close(grid[:, order], shuffled, atol=1e-6, rtol=0)
    torch.testing.assert_close(grid, expected, atol=1e-5, rtol=0)
    with_grad = rdn.describe(rdn.encode(image), points)  # the head's weights need gradients
    (with_grad * torch.randn_like(with_grad)).sum().backward()
    assert rdn.hffm.fusion[-1].weight.grad.abs().sum() > 0
    torch.testing.assert_close(with_grad.detach(), grid, atol=1e-5, rtol=0)
    with torch.no_grad():  # training mode: BatchNorm's batch statistics depend on the blocks, so never the lattice path
        rdn.train().describe(rdn.encode(image), points)
    assert len(calls) == 1


@needs_bf16
def test_the_whole_stride_4_grid_under_bfloat16_autocast():
    """Under bf16 autocast the lattice path's upsampling weights round differently from grid_sample's by float32
    ulps, which bfloat16's rounding of the fusion's inputs can magnify: equal to bf16 precision."""
    from rdn_kornia.geometry import grid_points

    torch.manual_seed(0)
    rdn = RDN(mchan=1, lattice=True).eval()
    image = torch.rand(1, 3, 33, 47)
    points = grid_points(33, 47, 4)[None]
    order = torch.randperm(points.shape[1])
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        maps = rdn.encode(image)
        grid, shuffled = rdn.describe(maps, points), rdn.describe(maps, points[:, order])
    assert grid.dtype == torch.float32
    torch.testing.assert_close(grid[:, order], shuffled, atol=3e-3, rtol=0)


def test_subpixel_descriptor_differs_from_nearest_pixel(rdn):
    image = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        a, b = rdn.at_points(image, torch.tensor([[[10.0, 10.0], [10.5, 10.0]]]))[0]
    assert not torch.allclose(a, b, atol=1e-3)


def test_zero_points_give_empty_descriptors(rdn):
    assert rdn.at_points(torch.rand(2, 3, 16, 16), torch.zeros(2, 0, 2)).shape == (2, 0, 256)


@pytest.mark.parametrize(
    ("image", "error", "message"),
    [
        (torch.rand(3, 16, 16), ValueError, "rank 3"),
        (torch.rand(1, 2, 16, 16), ValueError, "1 \\(grey\\) or 3 \\(RGB\\) channels, got 2"),
        (torch.randint(0, 255, (1, 3, 16, 16), dtype=torch.uint8), TypeError, "dtype torch.uint8"),
        (torch.rand(1, 3, 0, 16), ValueError, "empty"),
        (torch.full((1, 3, 16, 16), float("nan")), ValueError, "NaN or Inf"),
    ],
)
def test_bad_images_are_refused(rdn, image, error, message):
    with pytest.raises(error, match=message):
        rdn(image)
    with pytest.raises(error, match=message):
        rdn.at_points(image, torch.zeros(1, 1, 2))


def test_bad_points_are_refused(rdn):
    with pytest.raises(ValueError, match="shape \\(1, N, 2\\)"):
        rdn.at_points(torch.rand(1, 3, 16, 16), torch.zeros(1, 5, 3))
