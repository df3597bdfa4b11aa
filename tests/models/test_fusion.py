import copy
import io

import pytest
import torch
import torch.nn.functional as F
from torch._dynamo.utils import counters

from rdn_kornia.geometry import grid_points
from rdn_kornia.models import (
    RDN,
    ConvReLU,
    OneDNNConv,
    fold_batch_norm,
    fuse_conv_relu,
    onednn_convolutions,
    optimize_for_inference,
)

from ..markers import needs_bf16, needs_compile

#: the dtypes the fused convolutions compute in: float32 everywhere, bfloat16 where the CPU has its kernels
DTYPES = [torch.float32, pytest.param(torch.bfloat16, marks=needs_bf16)]


def trained_like(rdn: RDN) -> RDN:
    """Non-trivial BatchNorm statistics and affine parameters, as after training."""
    for module in rdn.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            module.running_mean.uniform_(-0.5, 0.5)
            module.running_var.uniform_(0.5, 2.0)
            if module.affine:
                module.weight.data.uniform_(0.5, 1.5)
                module.bias.data.uniform_(-0.2, 0.2)
    return rdn.eval()


def test_folded_network_gives_the_same_descriptors():
    rdn = trained_like(RDN(mchan=1))
    image = torch.rand(2, 3, 45, 61)
    points = torch.rand(2, 30, 2) * torch.tensor([60.0, 44.0])
    with torch.no_grad():
        dense, sparse = rdn(image), rdn.at_points(image, points)
        optimized = optimize_for_inference(rdn)
        assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in optimized.modules())
        assert any(isinstance(m, torch.nn.BatchNorm2d) for m in rdn.modules())  # the original is untouched
        assert torch.allclose(optimized(image), dense, atol=1e-5)
        assert torch.allclose(optimized.at_points(image, points), sparse, atol=1e-5)


def test_fold_batch_norm_changes_the_output_if_statistics_are_ignored():
    rdn = trained_like(RDN(mchan=1))
    image = torch.rand(1, 3, 20, 20)
    with torch.no_grad():
        reference = rdn(image)
        for module in rdn.modules():  # folding must use these statistics, not the defaults
            if isinstance(module, torch.nn.BatchNorm2d):
                module.running_mean.zero_()
                module.running_var.fill_(1.0)
        folded = fold_batch_norm(rdn)(image)
    assert not torch.allclose(folded, reference, atol=1e-3)


@needs_compile
@pytest.mark.parametrize("lattice", [False, True])
def test_compiled_network_gives_the_same_descriptors(lattice):
    rdn = trained_like(RDN(mchan=1, lattice=lattice))
    image = torch.rand(1, 3, 40, 52)
    points = torch.rand(1, 25, 2) * torch.tensor([51.0, 39.0])
    compiled = optimize_for_inference(rdn, compile=True)
    torch._dynamo.reset()  # a cached graph of the other case would not count as a compiled frame
    counters.clear()
    with torch.inference_mode():
        reference = rdn.at_points(image, points)
        assert torch.allclose(compiled.at_points(image, points), reference, atol=1e-5)
        grid = grid_points(40, 52, stride=4)[None]  # a lattice model's inference path: FEN.lattice, not FEN.forward
        assert torch.allclose(compiled.describe(compiled.encode(image), grid), rdn.at_points(image, grid), atol=1e-5)
        assert counters["frames"]["ok"] >= 1 + lattice  # FEN ran compiled on each path (a lattice model has two)
        assert torch.allclose(
            compiled.at_points(image.flip(-1), points), rdn.at_points(image.flip(-1), points), atol=1e-5
        )
    assert compiled.state_dict().keys() == optimize_for_inference(rdn).state_dict().keys()  # saves as the eager one
    copied = copy.deepcopy(compiled)  # runs eager, with its own weights (not the original's compiled nets)
    for parameter in copied.fen.parameters():
        parameter.data.zero_()  # its FEN now gives zeros
    with torch.inference_mode():
        assert not torch.allclose(copied.at_points(image, points), reference, atol=1e-3)
    torch.save(compiled, io.BytesIO())  # pickles


def test_each_relu_is_fused_with_its_convolution_and_the_parameters_stay():
    rdn = trained_like(RDN(mchan=1))
    optimized = optimize_for_inference(rdn)
    fused = [m for m in optimized.modules() if isinstance(m, ConvReLU)]
    assert len(fused) == 6 + 4 + 1  # FEN's ReLU layers, HFFM's four branches and its fusion's first layer
    assert not any(isinstance(m, torch.nn.ReLU) for m in optimized.modules())
    assert optimized.state_dict().keys() == fold_batch_norm(copy.deepcopy(rdn)).state_dict().keys()


def test_every_convolution_of_an_optimized_network_is_one_onednn_primitive():
    rdn = trained_like(RDN(mchan=1, matchability=True))
    optimized = optimize_for_inference(rdn)
    convolutions = [m for m in optimized.modules() if isinstance(m, torch.nn.Conv2d)]
    assert len(convolutions) == len([m for m in rdn.modules() if isinstance(m, torch.nn.Conv2d)])
    assert all(isinstance(m, OneDNNConv) for m in convolutions)
    plain = [m for m in convolutions if not isinstance(m, ConvReLU)]
    assert len(plain) == 3 + 1 + 1  # FEN's three 2x2 layers, the fusion's last and the matchability head's last
    assert optimized.state_dict().keys() == fold_batch_norm(copy.deepcopy(rdn)).state_dict().keys()


def test_an_optimized_network_gives_the_same_bits_with_one_thread_and_with_two():
    """``F.conv2d`` takes another kernel with one thread than with two, whose float sums round otherwise; the
    threads that ``load_adapted_threads`` chooses must not change a descriptor or a matchability score."""
    optimized = optimize_for_inference(trained_like(RDN(mchan=1, lattice=True, matchability=True)))
    image = torch.rand(1, 3, 160, 224, generator=torch.Generator().manual_seed(0))
    grid = grid_points(160, 224, 4).unsqueeze(0)
    off_grid = torch.tensor([[[3.3, 7.1], [100.5, 80.25]]])
    threads = torch.get_num_threads()
    outputs = []
    try:
        for count in (1, 2):
            torch.set_num_threads(count)
            with torch.inference_mode():
                maps = optimized.encode(image)
                outputs.append(
                    [
                        optimized.describe(maps, grid),
                        optimized.describe(maps, off_grid),
                        optimized.matchability_at(maps, grid),
                    ]
                )
    finally:
        torch.set_num_threads(threads)
    for one, two in zip(*outputs):
        assert torch.equal(one, two)


@pytest.mark.parametrize("dtype", DTYPES)
def test_onednn_convolution_equals_the_convolution(dtype):
    conv = torch.nn.Conv2d(8, 16, 3, padding=2, dilation=2)
    wrapped = onednn_convolutions(torch.nn.Sequential(copy.deepcopy(conv)))[0]
    assert type(wrapped) is OneDNNConv
    image = torch.randn(2, 8, 23, 30).contiguous(memory_format=torch.channels_last)
    bf16 = dtype == torch.bfloat16
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        expected, output = conv(image), wrapped(image)
    assert output.dtype == expected.dtype == dtype
    assert expected.lt(0).any() and (output.float() - expected.float()).abs().max() < (2e-2 if bf16 else 1e-5)


class _Kept(torch.nn.Sequential):
    """A module type that ``onednn_convolutions`` is told to skip."""


def test_onednn_convolutions_skip_what_they_are_told_to_and_what_onednn_cannot_pad():
    kept, reflected, same = (
        _Kept(torch.nn.Conv2d(3, 4, 1)),
        torch.nn.Conv2d(4, 4, 3, padding=1),
        torch.nn.Conv2d(4, 4, 3),
    )
    reflected.padding_mode, same.padding = "reflect", "same"
    network = onednn_convolutions(torch.nn.Sequential(kept, torch.nn.Conv2d(4, 4, 1), reflected, same), (_Kept,))
    assert [type(m) for m in network] == [_Kept, OneDNNConv, torch.nn.Conv2d, torch.nn.Conv2d]
    assert type(kept[0]) is torch.nn.Conv2d
    assert type(onednn_convolutions(kept, (_Kept,))[0]) is torch.nn.Conv2d  # the module itself is skipped too


@needs_compile
def test_a_compiled_network_leaves_the_fusion_to_inductor():
    rdn = trained_like(RDN(mchan=1))
    optimized = optimize_for_inference(rdn, compile=True)
    assert not any(isinstance(m, ConvReLU) for m in optimized.modules())
    assert all(type(m) is torch.nn.Conv2d for m in optimized.fen.modules() if isinstance(m, torch.nn.Conv2d))
    assert all(type(m) is OneDNNConv for m in optimized.hffm.modules() if isinstance(m, torch.nn.Conv2d))


@pytest.mark.parametrize("dtype", DTYPES)
def test_fused_convolution_equals_convolution_then_relu(dtype):
    bf16 = dtype == torch.bfloat16
    conv = torch.nn.Conv2d(8, 16, 3, padding=2, dilation=2)
    fused = fuse_conv_relu(torch.nn.Sequential(copy.deepcopy(conv), torch.nn.ReLU()))[0]
    assert isinstance(fused, ConvReLU)
    image = torch.randn(2, 8, 23, 30).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        expected = torch.relu(conv(image))
        strided = torch.relu(F.conv2d(image, conv.weight, conv.bias, 2, 1, 1))
        output, lattice = fused(image), fused.convolve(image, 2, 1, 1)
    assert output.dtype == expected.dtype == (torch.bfloat16 if bf16 else torch.float32)
    tolerance = 2e-2 if bf16 else 1e-5
    assert (output.float() - expected.float()).abs().max() < tolerance
    assert (lattice.float() - strided.float()).abs().max() < tolerance
    assert expected.eq(0).any() and output.eq(0).any()  # the ReLU acted
    image.requires_grad_(True)
    fused(image).sum().backward()  # with gradients: conv2d then ReLU, differentiable
    assert image.grad is not None and image.grad.abs().sum() > 0


@pytest.mark.parametrize("dtype", DTYPES)
def test_fused_convolution_follows_changes_of_its_weights(dtype):
    fused = fuse_conv_relu(torch.nn.Sequential(torch.nn.Conv2d(3, 4, 1), torch.nn.ReLU()))[0]
    image = torch.rand(1, 3, 5, 5)
    bf16 = dtype == torch.bfloat16
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        before = fused(image)
    with torch.no_grad():
        fused.weight.neg_()
        fused.bias.fill_(-10.0)
    with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        after = fused(image)
    assert before.gt(0).any() and not after.gt(0).any()  # negated filters, negative bias: all clipped to 0


@pytest.mark.parametrize("dtype", DTYPES)
def test_a_network_optimised_under_inference_mode_runs(dtype):
    """Parameters created under inference_mode are inference tensors (no version counter): still usable."""
    rdn = trained_like(RDN(mchan=1, lattice=True))
    image = torch.rand(1, 3, 40, 52)
    with torch.inference_mode():
        optimized = optimize_for_inference(rdn)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
            descriptors = optimized.at_points(image, torch.tensor([[[2.0, 6.0], [10.0, 14.0]]]))
    assert descriptors.shape == (1, 2, 256) and descriptors.isfinite().all()
