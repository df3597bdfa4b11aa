"""Data modules: batches in the sample contract's shapes, disjoint splits, training pairs redrawn every epoch."""

from __future__ import annotations

import lightning
import pytest
import torch

from rdn_kornia.data.datamodule import EpochSampler, HomographyDataModule, MegaDepthDataModule, MixedDataModule
from rdn_kornia.data.homography import HomographyPairDataset, list_images
from rdn_kornia.data.megadepth import MegaDepthPairDataset

CROP, STRIDE, BATCH = 64, 8, 2
ANCHORS = (CROP // STRIDE) ** 2


def check_batch(batch: dict[str, torch.Tensor], homography: bool) -> None:
    assert batch["image0"].shape == batch["image1"].shape == (BATCH, 3, CROP, CROP)
    assert batch["image0"].dtype == batch["image1"].dtype == torch.float32
    assert batch["points0"].shape == batch["points1"].shape == (BATCH, ANCHORS, 2)
    assert batch["points0"].dtype == batch["points1"].dtype == torch.float32
    assert batch["valid"].shape == (BATCH, ANCHORS) and batch["valid"].dtype == torch.bool
    assert batch["valid"].any()
    assert ("H_0to1" in batch) == homography
    if homography:
        assert batch["H_0to1"].shape == (BATCH, 3, 3) and batch["H_0to1"].dtype == torch.float32


def test_builtin_homography_batches() -> None:
    datamodule = HomographyDataModule(crop_size=CROP, loss_stride=STRIDE, batch_size=BATCH, train_pairs=4, val_pairs=2)
    datamodule.setup("fit")
    assert isinstance(datamodule.train_dataloader().sampler, EpochSampler)
    check_batch(next(iter(datamodule.train_dataloader())), homography=True)
    val_batches = list(datamodule.val_dataloader())
    assert len(val_batches) == 1
    check_batch(val_batches[0], homography=True)
    again = HomographyDataModule(crop_size=CROP, loss_stride=STRIDE, batch_size=BATCH, train_pairs=4, val_pairs=2)
    again.setup("fit")
    assert torch.equal(next(iter(again.val_dataloader()))["image1"], val_batches[0]["image1"])


def test_folder_split_is_disjoint_and_complete(image_folder) -> None:
    datamodule = HomographyDataModule(str(image_folder), crop_size=CROP, batch_size=1, train_pairs=2, val_pairs=1)
    datamodule.setup("fit")
    train, val = datamodule.train_set.images, datamodule.val_set.images
    assert len(val) == 1 and len(train) == 2
    assert not set(train) & set(val)
    assert sorted(train + val) == list_images(image_folder)
    assert next(iter(datamodule.val_dataloader()))["image0"].shape == (1, 3, CROP, CROP)


def test_folder_with_one_image_cannot_be_split(tmp_path, image_folder) -> None:
    single = tmp_path / "single"
    single.mkdir()
    (image_folder / "top.png").rename(single / "only.png")
    with pytest.raises(ValueError, match="at least 2 images"):
        HomographyDataModule(str(single)).setup("fit")


class _RecordingModule(lightning.LightningModule):
    """Trains nothing; records the homographies of every training batch, per epoch."""

    def __init__(self) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.seen: dict[int, list[torch.Tensor]] = {}

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        self.seen.setdefault(self.current_epoch, []).append(batch["H_0to1"].clone())
        return (self.weight * batch["image1"].mean()).sum()

    def configure_optimizers(self) -> torch.optim.Optimizer:
        return torch.optim.SGD(self.parameters(), lr=0.0)


def fit(
    tmp_path, epochs: int, num_workers: int, resume_from=None
) -> tuple[dict[int, torch.Tensor], HomographyDataModule]:
    """Train the recording module on 4 pairs; return its homographies per epoch (4, 3, 3) and the data module."""
    datamodule = HomographyDataModule(
        crop_size=32, loss_stride=8, batch_size=2, num_workers=num_workers, train_pairs=4, val_pairs=2
    )
    module = _RecordingModule()
    trainer = lightning.Trainer(
        max_epochs=epochs, limit_val_batches=0, logger=False, enable_checkpointing=False, enable_progress_bar=False,
        enable_model_summary=False, accelerator="cpu", default_root_dir=tmp_path,
    )  # fmt: skip
    trainer.fit(module, datamodule=datamodule, ckpt_path=resume_from)
    if resume_from is None:
        trainer.save_checkpoint(tmp_path / f"epochs{epochs}.ckpt")
    return {epoch: torch.cat(batches) for epoch, batches in module.seen.items()}, datamodule


@pytest.mark.parametrize("num_workers", [0, pytest.param(1, marks=pytest.mark.slow)])  # 1: a worker process
def test_training_pairs_are_redrawn_every_epoch_under_a_trainer(tmp_path, num_workers: int) -> None:
    homographies, datamodule = fit(tmp_path, 2, num_workers)
    assert set(homographies) == {0, 1} and homographies[0].shape == (4, 3, 3)
    matches = (homographies[0][:, None] - homographies[1][None]).abs().amax((-2, -1)) < 1e-6
    assert not matches.any()  # no pair of epoch 0 comes back in epoch 1, not even in another order
    assert datamodule.train_set.epoch == 1 and datamodule.val_set.epoch == 0


@pytest.mark.slow
def test_a_resumed_run_draws_the_pairs_of_its_epoch(tmp_path) -> None:
    straight, _ = fit(tmp_path, 2, num_workers=1)
    fit(tmp_path, 1, num_workers=1)
    resumed, _ = fit(tmp_path, 2, num_workers=1, resume_from=tmp_path / "epochs1.ckpt")
    assert set(resumed) == {1}
    torch.testing.assert_close(resumed[1], straight[1])


def test_megadepth_batches(plane_scene, tmp_path) -> None:
    scene_list = tmp_path / "valid_scenes.txt"
    scene_list.write_text(plane_scene.name + "\n")
    datamodule = MegaDepthDataModule(
        str(plane_scene.root), [plane_scene.name], str(scene_list), crop_size=CROP, loss_stride=STRIDE,
        batch_size=BATCH, pairs_per_scene=4, val_pairs_per_scene=2,
    )  # fmt: skip
    datamodule.setup("fit")
    assert len(datamodule.train_set) == 4 and len(datamodule.val_set) == 2
    check_batch(next(iter(datamodule.train_dataloader())), homography=False)
    check_batch(next(iter(datamodule.val_dataloader())), homography=False)
    sampler = datamodule.train_dataloader().sampler
    sampler.set_epoch(3)
    assert datamodule.train_set.epoch == 3


def mixed_sources(plane_scene, crop: int = CROP, stride: int = STRIDE) -> list[dict]:
    megadepth = {"root": str(plane_scene.root), "train_scenes": [plane_scene.name], "val_scenes": [plane_scene.name],
                 "crop_size": crop, "loss_stride": stride, "pairs_per_scene": 3, "val_pairs_per_scene": 1}  # fmt: skip
    homography = {"crop_size": crop, "loss_stride": stride, "train_pairs": 5, "val_pairs": 2}
    return [
        {"class_path": "rdn_kornia.data.MegaDepthDataModule", "init_args": megadepth},
        {"class_path": "rdn_kornia.data.HomographyDataModule", "init_args": homography},
    ]


def test_a_mix_batches_its_sources_together_and_redraws_each(plane_scene) -> None:
    """The mix holds each source's pairs (its ratio), batches samples of both kinds together (the homography's extra
    key dropped), and passes every epoch on to each source."""
    datamodule = MixedDataModule(mixed_sources(plane_scene), loss_stride=STRIDE, batch_size=BATCH)
    datamodule.setup("fit")
    assert len(datamodule.train_set) == 3 + 5 and len(datamodule.val_set) == 1 + 2
    megadepth, homography = datamodule.train_set.datasets
    assert isinstance(megadepth, MegaDepthPairDataset) and isinstance(homography, HomographyPairDataset)
    mixed = datamodule.train_set[2], datamodule.train_set[3]
    assert torch.equal(mixed[0]["image0"], megadepth[2]["image0"]) and torch.equal(
        mixed[1]["image0"], homography[0]["image0"]
    )
    batch = next(iter(torch.utils.data.DataLoader(datamodule.train_set, batch_size=BATCH, sampler=[2, 3])))
    check_batch(batch, homography=False)
    datamodule.train_dataloader().sampler.set_epoch(4)
    assert megadepth.epoch == homography.epoch == 4


def test_a_mix_refuses_sources_that_do_not_stack(plane_scene) -> None:
    sources = mixed_sources(plane_scene)
    sources[1]["init_args"]["crop_size"] = 2 * CROP
    with pytest.raises(ValueError, match="crop_size differ"):
        MixedDataModule(sources, loss_stride=STRIDE)
    with pytest.raises(ValueError, match="loss_stride"):
        MixedDataModule(mixed_sources(plane_scene), loss_stride=2 * STRIDE)
    with pytest.raises(ValueError, match=r"sources\[1\].*not one of"):
        MixedDataModule([mixed_sources(plane_scene)[0], {"class_path": "os.system", "init_args": {}}])
    with pytest.raises(ValueError, match=r"sources\[0\] \(HomographyDataModule\).*crop"):
        MixedDataModule([{"class_path": "HomographyDataModule", "init_args": {"crop": 3}}])
    loader = mixed_sources(plane_scene)
    loader[0]["init_args"]["num_workers"] = 2
    with pytest.raises(ValueError, match=r"sources\[0\] \(MegaDepthDataModule\) sets num_workers: batching"):
        MixedDataModule(loader, loss_stride=STRIDE)
    typed = mixed_sources(plane_scene)
    typed[1]["init_args"]["crop_size"] = "64"
    with pytest.raises(ValueError, match="crop_size must be an integer"):
        MixedDataModule(typed, loss_stride=STRIDE)
    with pytest.raises(ValueError, match="at least one source"):
        MixedDataModule([])
