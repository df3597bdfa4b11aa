"""RDNTraining through Lightning's public loop: it learns, freezes FEN on request, and refuses bad options."""

import lightning as L
import pytest
import torch
from torch.utils.data import DataLoader

from rdn_kornia.data import HomographyPairDataset
from rdn_kornia.training import RDNTraining


def trainer(tmp_path, **kwargs) -> L.Trainer:
    return L.Trainer(
        accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, default_root_dir=tmp_path, **kwargs,
    )  # fmt: skip


def one_pair(photo, crop_size: int) -> DataLoader:
    return DataLoader(HomographyPairDataset([photo[0]], crop_size=crop_size, pairs_per_epoch=1, max_angle_deg=15.0))


@pytest.mark.slow
def test_overfitting_one_pair_lowers_loss_and_raises_precision(photo, tmp_path):
    """Measured by ``validate`` (eval mode): BatchNorm's running statistics lag behind 40 fast steps."""
    pair = one_pair(photo, 96)
    module = RDNTraining(mchan=1, min_correspondences=32, safe_radius=1)
    before = trainer(tmp_path).validate(module, pair, verbose=False)[0]
    trainer(tmp_path, max_steps=40, limit_val_batches=0).fit(module, pair)
    after = trainer(tmp_path).validate(module, pair, verbose=False)[0]
    assert after["val/loss"] < 0.8 * before["val/loss"]
    assert after["val/precision"] > before["val/precision"] + 0.15


def test_freeze_fen_trains_hffm_only(photo, tmp_path):
    module = RDNTraining(mchan=1, min_correspondences=8, freeze_fen=True)
    fen = {key: value.clone() for key, value in module.rdn.fen.state_dict().items()}  # BatchNorm statistics too
    hffm = {key: value.clone() for key, value in module.rdn.hffm.state_dict().items()}
    trainer(tmp_path, max_steps=2, limit_val_batches=0).fit(module, one_pair(photo, 64))
    assert all(torch.equal(value, fen[key]) for key, value in module.rdn.fen.state_dict().items())
    assert not all(torch.equal(value, hffm[key]) for key, value in module.rdn.hffm.state_dict().items())


def test_r2d2_initialisation(tmp_path, r2d2_state_dict):
    path = tmp_path / "r2d2.pt"
    state = r2d2_state_dict
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": state}, path)
    module = RDNTraining(mchan=4, r2d2_weights=str(path), freeze_fen=True)
    assert torch.equal(module.rdn.fen.ops[0].weight, state["module.ops.0.weight"])


@pytest.mark.parametrize(
    ("options", "named"),
    [
        ({"mchan": 0}, "mchan"),
        ({"margin": 0.0}, "margin"),
        ({"safe_radius": -1}, "safe_radius"),
        ({"loss_stride": 0}, "loss_stride"),
        ({"min_correspondences": 0}, "min_correspondences"),
        ({"precision_threshold": 0.0}, "precision_threshold"),
        ({"pool_sizes": (64, 0)}, "pool_sizes"),
        ({"optimizer": {"class_path": "torch.optim.Adam", "init_args": {"lr": 0.0}}}, "lr"),
        ({"optimizer": {"class_path": "torch.optim.Adam", "init_args": {"lr": 1e-3, "betas": (2.0, 0.9)}}}, "Adam"),
        ({"lr_scheduler": {"class_path": "torch.optim.lr_scheduler.StepLR", "init_args": {"step_size": 0}}}, "step"),
    ],
)
def test_bad_options_are_refused_at_construction(options, named):
    with pytest.raises(ValueError, match=named):
        RDNTraining(**{"mchan": 1, **options})


def test_fine_tuning_starts_from_the_given_weights_with_another_pooling():
    from rdn_kornia.weights import load_rdn

    module = RDNTraining(mchan=1, lattice=True, init_weights="builtin")
    shipped = load_rdn("builtin")
    assert module.rdn.config["lattice"] and not shipped.config["lattice"]
    assert all(torch.equal(a, b) for a, b in zip(module.rdn.state_dict().values(), shipped.state_dict().values()))
    with pytest.raises(ValueError, match="init_weights builtin hold"):
        RDNTraining(mchan=1, pool_sizes=(32, 8), init_weights="builtin")


def test_fine_tuning_a_wider_fen_starts_at_the_narrow_weights_function():
    from rdn_kornia.weights import load_rdn

    torch.manual_seed(0)
    module = RDNTraining(mchan=2, lattice=True, init_weights="realphoto_m1").eval()
    shipped = load_rdn("realphoto_m1").eval()
    assert module.rdn.fen.ops[0].weight.shape[0] == 2 * shipped.fen.ops[0].weight.shape[0]
    hffm, shipped_hffm = module.rdn.hffm.state_dict(), shipped.hffm.state_dict()
    assert all(torch.equal(hffm[key], value) for key, value in shipped_hffm.items())  # HFFM as it was
    image, points = torch.rand(1, 3, 96, 96), torch.rand(1, 40, 2) * 95
    with torch.no_grad():
        cosine = (module.rdn.at_points(image, points) * shipped.at_points(image, points)).sum(-1)
    assert cosine.min() > 0.999
