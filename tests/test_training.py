import torch
from kornia.feature import match_mnn

from rdn_kornia.data import HomographyPairDataset
from rdn_kornia.training import RDNTraining


def precision_at_3px(module: RDNTraining, batch: dict) -> float:
    with torch.no_grad():
        _, anchors, candidates1, grid = module._step(batch)
    _, pairs = match_mnn(anchors[0], candidates1[0])
    pairs = pairs[batch["valid"][0, pairs[:, 0]]]
    errors = (grid[pairs[:, 1]] - batch["points1"][0, pairs[:, 0]]).norm(dim=-1)
    return float((errors <= 3.0).float().mean())


def test_overfitting_one_pair_lowers_loss_and_raises_precision(photo):
    """Measured in train mode (batch statistics): BatchNorm's running statistics lag behind 40 fast steps."""
    dataset = HomographyPairDataset([photo[0]], crop_size=96, pairs_per_epoch=1, max_angle_deg=15.0)
    batch = {key: value[None] for key, value in dataset[0].items()}
    module = RDNTraining(mchan=1, min_correspondences=32, safe_radius=1)
    optimizer = torch.optim.Adam(module.parameters(), lr=1e-3)
    with torch.no_grad():
        loss_before = float(module._step(batch)[0])
    precision_before = precision_at_3px(module, batch)
    for _ in range(40):
        loss = module._step(batch)[0]
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        loss_after = float(module._step(batch)[0])
    precision_after = precision_at_3px(module, batch)
    assert loss_after < 0.3 * loss_before
    assert precision_after > precision_before + 0.2


def test_freeze_fen_trains_hffm_only(tmp_path):
    module = RDNTraining(mchan=1, freeze_fen=True)
    optimizer = module.configure_optimizers()["optimizer"]
    trained = {id(p) for group in optimizer.param_groups for p in group["params"]}
    assert all(id(p) not in trained for p in module.rdn.fen.parameters())
    assert all(id(p) in trained for p in module.rdn.hffm.parameters())
    module.train()
    assert not module.rdn.fen.training and module.rdn.hffm.training


def test_lr_is_halved_every_step_epochs():
    module = RDNTraining(mchan=1, lr=1e-3, lr_step_epochs=10, lr_gamma=0.5)
    scheduler = module.configure_optimizers()["lr_scheduler"]["scheduler"]
    rates = []
    for _ in range(25):
        rates.append(scheduler.get_last_lr()[0])
        scheduler.optimizer.step()
        scheduler.step()
    assert rates[0] == rates[9] == 1e-3 and rates[10] == rates[19] == 5e-4 and rates[20] == 2.5e-4


def test_r2d2_initialisation(tmp_path, r2d2_state_dict):
    path = tmp_path / "r2d2.pt"
    state = r2d2_state_dict
    torch.save({"net": "Quad_L2Net_ConfCFS()", "state_dict": state}, path)
    module = RDNTraining(mchan=4, r2d2_weights=str(path), freeze_fen=True)
    assert torch.equal(module.rdn.fen.ops[0].weight, state["module.ops.0.weight"])
