import pytest
import torch

from rdn_kornia.models import FEN, load_r2d2_weights

# (conv index, in, out, kernel) of R2D2's Quad_L2Net at mchan=4, dim=128
R2D2_CONVS = [(0, 3, 32, 3), (3, 32, 32, 3), (6, 32, 64, 3), (9, 64, 64, 3), (12, 64, 128, 3), (15, 128, 128, 3),
              (18, 128, 128, 2), (20, 128, 128, 2), (22, 128, 128, 2)]  # fmt: skip
R2D2_BNS = [(1, 32), (4, 32), (7, 64), (10, 64), (13, 128), (16, 128), (19, 128), (21, 128)]


def r2d2_state_dict() -> dict[str, torch.Tensor]:
    """A state dict in the exact key layout and shapes of R2D2's r2d2_WASF_N16.pt."""
    state = {}
    for index, cin, cout, kernel in R2D2_CONVS:
        state[f"module.ops.{index}.weight"] = torch.randn(cout, cin, kernel, kernel)
        state[f"module.ops.{index}.bias"] = torch.randn(cout)
    for index, channels in R2D2_BNS:
        state[f"module.ops.{index}.running_mean"] = torch.randn(channels)
        state[f"module.ops.{index}.running_var"] = torch.rand(channels) + 0.5
        state[f"module.ops.{index}.num_batches_tracked"] = torch.tensor(1000)
    state["module.clf.weight"], state["module.clf.bias"] = torch.randn(2, 128, 1, 1), torch.randn(2)
    state["module.sal.weight"], state["module.sal.bias"] = torch.randn(1, 128, 1, 1), torch.randn(1)
    return state


@pytest.mark.parametrize("size", [(1, 1), (17, 17), (32, 48), (33, 51), (64, 63)])
def test_output_keeps_resolution(size):
    out = FEN(mchan=1)(torch.rand(2, 3, *size))
    assert out.shape == (2, 128, *size)
    assert torch.allclose(out.norm(dim=1), torch.ones(2, *size), atol=1e-5)


def test_parameter_count_equals_r2d2_layout():
    expected = sum(cout * cin * k * k + cout for _, cin, cout, k in R2D2_CONVS)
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


def test_load_r2d2_checkpoint_skips_heads(tmp_path):
    state = r2d2_state_dict()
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
def test_load_r2d2_checkpoint_refuses_mismatch(tmp_path, edit, message):
    state = r2d2_state_dict()
    edit(state)
    path = tmp_path / "r2d2.pt"
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": state}, path)
    with pytest.raises(ValueError, match=message):
        load_r2d2_weights(FEN(mchan=4), path)


def test_load_r2d2_refuses_other_width(tmp_path):
    path = tmp_path / "r2d2.pt"
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": r2d2_state_dict()}, path)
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


def test_training_mode_never_tiles():
    fen = FEN(mchan=1, tile_size=16).train()
    image = torch.rand(2, 3, 40, 40)
    whole = FEN(mchan=1, tile_size=None).train()
    whole.load_state_dict(fen.state_dict())
    assert torch.allclose(fen(image), whole(image), atol=1e-6)
