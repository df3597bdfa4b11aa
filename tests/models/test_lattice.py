"""FEN on the stride-4 grid only (the à trous equivalence) and RDN(lattice=True), which pools that grid."""

import warnings

import pytest
import torch

from rdn_kornia.geometry import grid_points, grid_shape
from rdn_kornia.models import FEN, HFFM, RDN, optimize_for_inference, sample_descriptors
from rdn_kornia.models.hffm import lattice_cell_means, sample_upsampled
from rdn_kornia.weights import load_rdn

SIZES = [(3, 3), (5, 6), (6, 5), (31, 33), (34, 37), (64, 64), (65, 66), (70, 45)]


def trained_like(module: torch.nn.Module) -> torch.nn.Module:
    """Non-trivial BatchNorm statistics, as after training (the grid path must apply them as the dense one)."""
    torch.manual_seed(0)
    for norm in [m for m in module.modules() if isinstance(m, torch.nn.BatchNorm2d)]:
        norm.running_mean.uniform_(-0.5, 0.5)
        norm.running_var.uniform_(0.5, 2.0)
        if norm.affine:
            norm.weight.data.uniform_(0.5, 1.5)
            norm.bias.data.uniform_(-0.2, 0.2)
    return module.eval()


def at_grid(dense: torch.Tensor) -> torch.Tensor:
    """A dense map :math:`(B, C, H, W)` read at ``grid_points(H, W, 4)``, :math:`(B, C, N)`."""
    points = grid_points(*dense.shape[-2:], 4).long()
    return dense[..., points[:, 1], points[:, 0]]


@pytest.fixture(scope="module")
def fen() -> FEN:
    return trained_like(FEN(mchan=1, tile_size=None))


@pytest.mark.parametrize("size", SIZES)
def test_lattice_equals_dense_fen_at_every_grid_point(fen, size):
    image = torch.rand(2, 3, *size)
    with torch.no_grad():
        dense, lattice = fen(image), fen.lattice(image)
    assert lattice.shape == (2, 128, *grid_shape(*size, 4))
    # row-major order of the lattice is grid_points' order: entry (i, j) is pixel (4 j + 2, 4 i + 2)
    assert (lattice.flatten(2) - at_grid(dense)).abs().max() < 1e-5


def test_lattice_of_an_image_without_grid_points_is_empty(fen):
    assert fen.lattice(torch.rand(1, 3, 2, 9)).shape == (1, 128, 0, 2)


@pytest.mark.parametrize("tile_size", [16, 30, 64])
def test_tiled_lattice_and_region_equal_the_whole_image(fen, tile_size):
    image = torch.rand(1, 3, 101, 75)
    with torch.no_grad():
        dense, whole = fen(image), fen.lattice(image)
        fen.tile_size = tile_size
        tiled, region = fen.lattice(image), fen.region(image, 7, 93, 30, 31)
        fen.tile_size = None
    assert torch.allclose(tiled, whole, atol=1e-6)
    assert torch.allclose(region, dense[..., 7:93, 30:31], atol=1e-6)


def test_folded_channels_last_lattice_equals_dense(fen):
    optimized = optimize_for_inference(fen)
    image = torch.rand(1, 1, 45, 58).contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        assert (optimized.lattice(image).flatten(2) - at_grid(fen(image))).abs().max() < 1e-5


def test_shipped_weights_give_the_same_fen_at_grid_points():
    rdn = load_rdn("builtin").eval()
    image = torch.rand(1, 3, 62, 81)
    with torch.no_grad():
        assert (rdn.fen.lattice(image).flatten(2) - at_grid(rdn.fen(image))).abs().max() < 1e-5


def test_lattice_cell_means_average_the_grid_samples_in_each_cell():
    height, width = 70, 17  # the last 64-row cell covers rows 64-69, its grid rows 66; 17 columns end in 16
    dense = torch.rand(1, 2, height, width)
    means = lattice_cell_means(dense[..., 2::4, 2::4], (64, 8), height, width)
    assert means[64].shape[-2:] == (2, 1) and means[8].shape[-2:] == (9, 3)
    assert torch.allclose(means[64][..., 0, 0], dense[..., 2:64:4, 2::4].mean((-2, -1)))
    assert torch.allclose(means[64][..., 1, 0], dense[..., 66, 2::4].mean(-1))
    assert torch.allclose(means[8][..., 8, 1], dense[..., 66, [10, 14]].mean(-1))
    # column 16 holds no grid point: its 1-pixel cell repeats the cell before it
    assert torch.equal(means[8][..., 2], means[8][..., 1])


def test_lattice_pool_sizes_must_be_multiples_of_4():
    with pytest.raises(ValueError, match="multiples of 4, got \\(64, 10\\)"):
        HFFM(pool_sizes=(64, 10), lattice=True)


@pytest.fixture(scope="module")
def rdn() -> RDN:
    return trained_like(RDN(mchan=1, lattice=True))


def test_lattice_is_in_the_config_and_loads_the_same_weights():
    default = RDN(mchan=1)
    assert default.config == {"mchan": 1, "pool_sizes": [64, 32, 16, 8], "lattice": False, "fusion_dim": 128}
    lattice = RDN(**{**default.config, "lattice": True})
    assert lattice.config["lattice"] and lattice.state_dict().keys() == default.state_dict().keys()
    lattice.load_state_dict(default.state_dict())


def test_lattice_pooling_reads_only_the_grid_samples(rdn):
    default = RDN(mchan=1).eval()
    default.load_state_dict(rdn.state_dict())
    d_low = torch.rand(1, 128, 40, 50)
    off_grid = d_low.clone()
    off_grid[..., 3::4, :] = 0.0
    with torch.no_grad():
        pooled = rdn.hffm.pool(d_low)
        for branch, same, other in zip(pooled, rdn.hffm.pool(off_grid), default.hffm.pool(d_low)):
            assert torch.equal(branch, same)
            assert not torch.allclose(branch, other, atol=1e-4)


@pytest.mark.parametrize("size", [(40, 56), (67, 33), (66, 65)])
def test_lattice_at_points_equals_the_dense_map(rdn, size):
    height, width = size
    image = torch.rand(2, 3, height, width)
    grid = grid_points(height, width, 4).expand(2, -1, -1)
    subpixel = torch.rand(2, 30, 2) * torch.tensor([width - 1.0, height - 1.0])
    outside = torch.tensor([[[-3.0, 2.0], [width + 4.0, height - 1.5]]]).expand(2, -1, -1)
    mixed = torch.cat([grid[:, :20], subpixel, subpixel.round(), outside], dim=1)
    with torch.no_grad():
        dense = rdn(image)
        maps = rdn.encode(image)
        assert maps.d_low is None and maps.lattice is not None  # eval mode: FEN on the grid only
        for points in (grid, mixed):
            expected = sample_descriptors(dense, points)
            assert (rdn.at_points(image, points) - expected).abs().max() < 1e-5
            assert (rdn.describe(maps, points) - expected).abs().max() < 1e-5
            assert (rdn.describe(rdn.encode(image, dense=True), points) - expected).abs().max() < 1e-5
            assert (rdn.describe(maps, points, all_neighbours=True) - expected).abs().max() < 1e-5


def test_lattice_training_step_has_gradients_at_subpixel_points():
    rdn = RDN(mchan=1, lattice=True).train()
    image = torch.rand(2, 3, 48, 48)
    points = torch.rand(2, 50, 2) * 47
    descriptors = rdn.at_points(image, points)
    descriptors.sum().backward()
    for name, module in (("fen", rdn.fen), ("hffm branches", rdn.hffm.branches), ("fusion", rdn.hffm.fusion)):
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters()), name


def test_lattice_folded_network_gives_the_same_descriptors(rdn):
    image = torch.rand(1, 3, 45, 61)
    points = torch.cat([grid_points(45, 61, 4)[None], torch.rand(1, 20, 2) * torch.tensor([60.0, 44.0])], dim=1)
    with torch.no_grad():
        expected = rdn.at_points(image, points)
        assert (optimize_for_inference(rdn).at_points(image, points) - expected).abs().max() < 1e-5


def test_lattice_refuses_images_without_grid_points(rdn):
    with pytest.raises(ValueError, match="lattice=True.*under 3 px.*\\(2, 40\\)"):
        rdn.at_points(torch.rand(1, 3, 2, 40), torch.zeros(1, 1, 2))
    with pytest.raises(ValueError, match="lattice=True"):
        rdn(torch.rand(1, 3, 40, 1))


def test_sampling_traces_with_dynamic_image_sizes():
    """The image size is read from shapes, so a traced graph (as ONNX export uses) works at other sizes."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)
        traced = torch.jit.trace(sample_descriptors, (torch.rand(1, 4, 10, 12), torch.rand(1, 5, 2) * 9))
        upsample = torch.jit.trace(
            lambda p, x: sample_upsampled([p], x, x.shape[1], x.shape[1] + 3)[0],
            (torch.rand(1, 2, 3, 4), torch.rand(1, 5, 2) * 4),
        )
    dense, points = torch.rand(1, 4, 20, 30), torch.rand(1, 5, 2) * 19
    assert torch.allclose(traced(dense, points), sample_descriptors(dense, points))
    pooled, points = torch.rand(1, 2, 3, 4), torch.rand(1, 9, 2) * 8
    assert torch.allclose(upsample(pooled, points), sample_upsampled([pooled], points, 9, 12)[0])
