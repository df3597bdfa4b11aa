import pytest
import torch
import torch.nn.functional as F

from rdn_kornia.models import HFFM
from rdn_kornia.models.hffm import cell_means, interpolate_axis, lattice_interpolation, sample_upsampled


@pytest.mark.parametrize("size", [(1, 1), (7, 5), (63, 64), (65, 100), (130, 70)])
def test_any_size_from_one_pixel(size):
    out = HFFM(in_dim=16, branch_dim=4, out_dim=8).eval()(torch.rand(2, 16, *size))
    assert out.shape == (2, 8, *size)
    assert torch.allclose(out.norm(dim=1), torch.ones(2, *size), atol=1e-5)


def test_partial_cells_average_what_they_cover():
    """With an identity branch (1x1 conv weight 1, BN at its initial statistics) a cell is the plain mean."""
    hffm = HFFM(in_dim=1, pool_sizes=(64, 8), branch_dim=1, out_dim=1).eval()
    for branch in hffm.branches:
        torch.nn.init.ones_(branch[0].weight)
    d_low = torch.rand(1, 1, 70, 20)
    pooled_64, pooled_8 = hffm.pool(d_low)
    eps = hffm.branches[0][1].eps
    assert pooled_64.shape[-2:] == (2, 1) and pooled_8.shape[-2:] == (9, 3)
    assert torch.allclose(pooled_64[0, 0, 0, 0], d_low[0, 0, :64, :].mean() / (1 + eps) ** 0.5)
    assert torch.allclose(pooled_64[0, 0, 1, 0], d_low[0, 0, 64:, :].mean() / (1 + eps) ** 0.5)  # 6 rows only
    assert torch.allclose(pooled_8[0, 0, 8, 2], d_low[0, 0, 64:, 16:].mean() / (1 + eps) ** 0.5)  # 6 x 4 pixels


@pytest.mark.parametrize("size", [(1, 1), (70, 20), (129, 67), (480, 640)])
def test_cell_means_from_finer_cells_equal_direct_pooling(size):
    image = torch.rand(2, 3, *size)
    sizes = (64, 32, 16, 8, 12)  # 12 is no multiple of 8: pooled from the image itself
    means = cell_means(image, sizes)
    for k in sizes:
        assert torch.allclose(means[k], F.avg_pool2d(image, k, k, ceil_mode=True), atol=1e-6), k


def test_upsampled_samples_equal_interpolation():
    """Each map of several sizes, sampled at every pixel through one grid, equals its bilinear upsampling."""
    pooled = [torch.rand(2, 3, 4, 5), torch.rand(2, 3, 8, 10), torch.rand(2, 3, 1, 1)]
    height, width = 29, 37
    points = torch.stack(torch.meshgrid(torch.arange(width), torch.arange(height), indexing="xy"), -1).reshape(1, -1, 2)
    samples = sample_upsampled(pooled, points.float().expand(2, -1, -1), height, width)
    assert len(samples) == len(pooled)
    for cells, sampled in zip(pooled, samples):
        dense = F.interpolate(cells, (height, width), mode="bilinear", align_corners=False)
        assert torch.allclose(sampled[..., 0], dense.flatten(2), atol=1e-6)


@pytest.mark.parametrize("size", [(3, 3), (29, 37), (70, 130)])
def test_separable_upsampling_on_the_lattice_equals_interpolation(size):
    """Upsampled along x, then along y, at the stride-4 lattice's pixels: the bilinear upsampling's values there."""
    height, width = size
    rows, columns = (height + 1) // 4, (width + 1) // 4  # pixels 4 j + 2 inside the image
    for cells in [torch.rand(2, 3, -(-height // 8), -(-width // 8)), torch.rand(2, 3, 1, 1), torch.rand(2, 3, 5, 2)]:
        along_x = interpolate_axis(cells, 3, *lattice_interpolation(cells.shape[-1], width, columns, cells.device))
        upsampled = interpolate_axis(along_x, 2, *lattice_interpolation(cells.shape[-2], height, rows, cells.device))
        dense = F.interpolate(cells, (height, width), mode="bilinear", align_corners=False)
        torch.testing.assert_close(upsampled, dense[..., 2::4, 2::4], atol=1e-6, rtol=0)


def test_context_reaches_beyond_the_local_window():
    """A change far from a pixel (outside FEN's receptive field, inside its 64-px cell) moves d_high there."""
    hffm = HFFM(in_dim=4, branch_dim=4, out_dim=4).eval()
    d_low = torch.rand(1, 4, 64, 64)
    changed = d_low.clone()
    changed[..., 60:, 60:] += 1.0
    assert not torch.allclose(hffm(d_low)[..., 2, 2], hffm(changed)[..., 2, 2])


def test_the_fusion_width_sets_the_hidden_layer_only():
    hffm = HFFM(in_dim=16, branch_dim=4, out_dim=8, hidden_dim=3).eval()
    assert hffm.fusion[0][0].out_channels == 3 and hffm.fusion[-1].out_channels == 8
    assert hffm(torch.rand(1, 16, 20, 30)).shape == (1, 8, 20, 30)
    with pytest.raises(ValueError, match="hidden_dim"):
        HFFM(in_dim=16, hidden_dim=0)
