import pytest
import torch

from rdn_kornia.models import FEN, load_r2d2_weights
from rdn_kornia.models.fen import widen_fen


@pytest.mark.parametrize("size", [(1, 1), (17, 17), (32, 48), (33, 51), (64, 63)])
def test_output_keeps_resolution(size):
    out = FEN(mchan=1)(torch.rand(2, 3, *size))
    assert out.shape == (2, 128, *size)
    assert torch.allclose(out.norm(dim=1), torch.ones(2, *size), atol=1e-5)


def test_parameter_count_equals_r2d2_layout(r2d2_state_dict):
    parameters = [key for key in r2d2_state_dict if key.startswith("module.ops.") and key.endswith(("weight", "bias"))]
    expected = sum(r2d2_state_dict[key].numel() for key in parameters)
    assert expected == 484000
    assert sum(p.numel() for p in FEN(mchan=4).parameters()) == expected


def test_batch_norm_has_no_affine_parameters():
    norms = [m for m in FEN(mchan=1).modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert len(norms) == 8 and all(not m.affine for m in norms)


def test_grey_input_equals_repeated_rgb():
    fen = FEN(mchan=1).eval()
    grey = torch.rand(1, 1, 20, 24)
    assert torch.allclose(fen(grey), fen(grey.repeat(1, 3, 1, 1)), atol=1e-6)


def test_receptive_field_is_51_pixels():
    fen = FEN(mchan=1).eval()
    image = torch.rand(1, 3, 121, 121)
    changed = image.clone()
    changed[..., 60, 60] += 0.5
    with torch.no_grad():
        diff = (fen(image) - fen(changed)).abs().sum(dim=1)[0]
    rows = torch.nonzero(diff.sum(dim=1) > 0).flatten()
    assert rows.max() - rows.min() + 1 == FEN.receptive_field


def test_load_r2d2_checkpoint_skips_heads(tmp_path, r2d2_state_dict):
    state = r2d2_state_dict
    path = tmp_path / "r2d2.pt"
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": state}, path)
    fen = load_r2d2_weights(FEN(mchan=4), path)
    assert torch.equal(fen.ops[15].weight, state["module.ops.15.weight"])
    assert torch.equal(fen.ops[21].running_var, state["module.ops.21.running_var"])


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.update({"module.ops.24.weight": torch.zeros(1)}), "unexpected keys \\['ops.24.weight'\\]"),
        (lambda s: s.pop("module.ops.9.bias"), "missing keys \\['ops.9.bias'\\]"),
        (lambda s: s.update({"module.ops.12.weight": torch.zeros(64, 64, 3, 3)}), "ops.12.weight: file \\(64, 64"),
    ],
)
def test_load_r2d2_checkpoint_refuses_mismatch(tmp_path, edit, message, r2d2_state_dict):
    state = r2d2_state_dict
    edit(state)
    path = tmp_path / "r2d2.pt"
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": state}, path)
    with pytest.raises(ValueError, match=message):
        load_r2d2_weights(FEN(mchan=4), path)


def test_load_r2d2_refuses_other_width(tmp_path, r2d2_state_dict):
    path = tmp_path / "r2d2.pt"
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": r2d2_state_dict}, path)
    with pytest.raises(ValueError, match="mchan=2"):
        load_r2d2_weights(FEN(mchan=2), path)


def test_load_r2d2_missing_or_corrupt_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothere.pt"):
        load_r2d2_weights(FEN(mchan=1), tmp_path / "nothere.pt")
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="corrupt.pt"):
        load_r2d2_weights(FEN(mchan=1), corrupt)


@pytest.mark.parametrize("tile_size", [16, 40, 64])
def test_tiled_output_equals_whole_image(tile_size):
    fen = FEN(mchan=1, tile_size=None).eval()
    image = torch.rand(1, 3, 101, 75)
    with torch.no_grad():
        whole = fen(image)
        fen.tile_size = tile_size
        tiled = fen(image)
    assert torch.allclose(tiled, whole, atol=1e-5)


@pytest.mark.parametrize("channels_last", [False, True])
def test_tiled_output_keeps_the_networks_memory_layout(channels_last):
    fen = FEN(mchan=1, tile_size=32).eval()
    image = torch.rand(1, 3, 70, 50)
    if channels_last:
        fen, image = fen.to(memory_format=torch.channels_last), image.contiguous(memory_format=torch.channels_last)
    with torch.no_grad():
        tiled = fen(image)
    assert tiled.is_contiguous(memory_format=torch.channels_last if channels_last else torch.contiguous_format)
    assert tiled.is_contiguous() != channels_last


def test_training_mode_never_tiles():
    fen = FEN(mchan=1, tile_size=16).train()
    image = torch.rand(2, 3, 40, 40)
    whole = FEN(mchan=1, tile_size=None).train()
    whole.load_state_dict(fen.state_dict())
    assert torch.allclose(fen(image), whole(image), atol=1e-6)


def test_inference_normalises_in_place_to_the_same_descriptors():
    fen = FEN(mchan=1).eval()
    image = torch.rand(1, 3, 30, 41)
    with torch.no_grad():
        inference = fen(image)
    training = fen(image)  # parameters require grad: F.normalize, differentiable
    assert training.requires_grad and not inference.requires_grad
    assert torch.allclose(inference, training, atol=1e-6)
    assert torch.allclose(inference.norm(dim=1), torch.ones(1, 30, 41), atol=1e-5)


def test_widened_fen_computes_the_narrow_function():
    torch.manual_seed(0)
    narrow = FEN(mchan=1)
    narrow.train()(torch.rand(2, 3, 32, 32))  # BatchNorm statistics that are not the defaults
    narrow.eval()
    image = torch.rand(1, 3, 45, 38)
    with torch.no_grad():
        exact = widen_fen(narrow, FEN(mchan=3).eval(), noise=0.0)
        torch.testing.assert_close(exact(image), narrow(image), atol=1e-5, rtol=0)
        torch.testing.assert_close(exact.lattice(image), narrow.lattice(image), atol=1e-5, rtol=0)
        noisy = widen_fen(narrow, FEN(mchan=2).eval())
        difference = (noisy(image) - narrow(image)).abs().amax()
    assert 0 < difference < 0.05  # the copies differ, the function nearly not
    assert noisy.ops[0].weight.shape == (16, 3, 3, 3)
    with pytest.raises(ValueError, match="multiple"):
        widen_fen(FEN(mchan=2), FEN(mchan=3))
