"""RDNTraining through Lightning's public loop: it learns, freezes FEN on request, and refuses bad options."""

import warnings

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


def test_freeze_fen_warns_only_of_a_random_fen():
    with pytest.warns(UserWarning, match="randomly initialised FEN"):
        RDNTraining(mchan=1, freeze_fen=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        RDNTraining(mchan=1, lattice=True, init_weights="realphoto_m1", freeze_fen=True)
    assert not [warning for warning in caught if "randomly initialised" in str(warning.message)]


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
        ({"distill_weight": -1.0}, "distill_weight"),
        ({"matchability": True, "matchability_weight": 0.0}, "matchability_weight"),
        ({"freeze_descriptor": True, "init_weights": "realphoto_m1", "lattice": True}, "matchability=True"),
        ({"freeze_descriptor": True, "matchability": True}, "init_weights"),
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


def test_fine_tuning_with_another_fusion_width_starts_the_fusion_afresh():
    from rdn_kornia.weights import load_rdn

    module = RDNTraining(mchan=1, lattice=True, fusion_dim=64, init_weights="realphoto_m1")
    shipped = load_rdn("realphoto_m1").state_dict()
    state = module.rdn.state_dict()
    assert module.rdn.fusion_dim == 64 and state["hffm.fusion.1.weight"].shape == (128, 64, 1, 1)
    kept = [key for key in shipped if not key.startswith("hffm.fusion.")]
    assert kept and all(torch.equal(state[key], shipped[key]) for key in kept)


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


def test_distillation_compares_with_the_teacher_which_is_neither_trained_nor_saved(photo):
    batch = next(iter(one_pair(photo, 64)))
    same = RDNTraining(mchan=1, lattice=True, init_weights="realphoto_m1", teacher_weights="realphoto_m1").eval()
    assert same._step(batch).distill < 1e-5  # eval mode: the same network gives the same descriptors
    student = RDNTraining(mchan=1, lattice=True, teacher_weights="realphoto_m1", distill_weight=0.5).eval()
    step = student._step(batch)
    assert step.distill > 0.05
    student.__dict__["teacher"] = None
    alone = student._step(batch)
    assert alone.distill is None
    torch.testing.assert_close(step.loss, alone.loss + 0.5 * step.distill)
    assert not any(key.startswith("teacher") for key in student.state_dict())
    assert sum(p.numel() for p in student.parameters()) == sum(p.numel() for p in student.rdn.parameters())


def test_distillation_brings_the_student_towards_the_teacher(photo, tmp_path):
    pair = one_pair(photo, 64)
    batch = next(iter(pair))
    torch.manual_seed(0)
    module = RDNTraining(
        mchan=1, lattice=True, min_correspondences=8, teacher_weights="realphoto_m1", distill_weight=10.0
    )
    with torch.no_grad():  # train mode: BatchNorm's batch statistics, not its running ones that lag 15 steps
        before = module._step(batch).distill
    trainer(tmp_path, max_steps=15, limit_val_batches=0).fit(module, pair)
    with torch.no_grad():
        after = module.train()._step(batch).distill
    assert after < 0.7 * before


def test_freeze_descriptor_trains_the_matchability_head_alone_from_the_weights_descriptors(photo, tmp_path):
    from rdn_kornia.weights import load_rdn

    torch.manual_seed(0)
    module = RDNTraining(
        mchan=1, lattice=True, init_weights="realphoto_m1", matchability=True, freeze_descriptor=True,
        min_correspondences=8, safe_radius=1, optimizer={"class_path": "torch.optim.Adam", "init_args": {"lr": 0.05}},
    )  # fmt: skip
    shipped = load_rdn("realphoto_m1").state_dict()
    head = {key: value.clone() for key, value in module.rdn.matchability.state_dict().items()}
    pair = one_pair(photo, 64)
    with torch.no_grad():
        before = module._step(next(iter(pair))).matchability.loss
    trainer(tmp_path, max_steps=10, limit_val_batches=0).fit(module, pair)
    state = module.rdn.state_dict()
    assert all(torch.equal(state[key], value) for key, value in shipped.items())  # BatchNorm statistics too
    assert not all(torch.equal(value, head[key]) for key, value in module.rdn.matchability.state_dict().items())
    with torch.no_grad():
        step = module._step(next(iter(pair)))
    assert step.matchability.loss < 0.8 * before  # the head learns the pair's matchable points
    assert 0 < step.matchability.targets.mean() < 1 and len(step.matchability.targets) == len(
        step.matchability.probabilities
    )


def test_the_matchability_targets_are_the_losss_matchable_correspondences(photo, tmp_path):
    from rdn_kornia.geometry import grid_points

    module = RDNTraining(mchan=1, lattice=True, matchability=True, min_correspondences=8).eval()
    pair = one_pair(photo, 64)
    batch = next(iter(pair))
    with torch.no_grad():
        step = module._step(batch)
        grid = grid_points(64, 64, module.hparams.loss_stride)
        images = torch.cat([batch["image0"], batch["image1"]])
        points = torch.cat([torch.cat([batch["points0"], grid[None]], 1), torch.cat([batch["points1"], grid[None]], 1)])
        descriptors0, descriptors1 = module.rdn.at_points(images, points).chunk(2)
        m = batch["points0"].shape[1]
        terms = module.loss.pair_terms(
            descriptors0[:, :m], descriptors1[:, :m], descriptors0[:, m:], descriptors1[:, m:],
            batch["points0"], batch["points1"], grid, batch["valid"],
        )  # fmt: skip
        matchable, counted = module.loss.matchable(terms, batch["valid"])
    assert torch.equal(counted, batch["valid"])
    torch.testing.assert_close(step.matchability.targets, torch.cat([matchable[counted]] * 2).float())
    assert 0 < step.matchability.targets.mean() < 1
    metrics = trainer(tmp_path).validate(module, pair, verbose=False)[0]  # the AP that chooses the checkpoint
    assert 0 < metrics["val/matchability_ap"] <= 1 and metrics["val/matchable"] == pytest.approx(
        float(step.matchability.targets.mean()), abs=1e-6
    )


def test_freeze_descriptor_refuses_weights_that_do_not_hold_the_whole_descriptor():
    with pytest.raises(ValueError, match="freeze_descriptor=True keeps the descriptor"):
        RDNTraining(
            mchan=1, lattice=True, fusion_dim=64, init_weights="realphoto_m1", matchability=True,
            freeze_descriptor=True,
        )  # fmt: skip
    with pytest.raises(ValueError, match="freeze_descriptor=True keeps the descriptor"):
        RDNTraining(mchan=1, lattice=False, init_weights="realphoto_m1", matchability=True, freeze_descriptor=True)
