"""Training RDN with the triplet margin ranking loss, as a LightningModule."""

from __future__ import annotations

import os
import warnings
from pathlib import Path

import lightning as L
import torch
from kornia.feature import match_mnn
from lightning.pytorch.callbacks import ModelCheckpoint

from .evaluation.metrics import MatchingPrecision
from .geometry import grid_points
from .losses import TripletMarginRankingLoss
from .models import RDN, load_r2d2_weights

__all__ = ["RDNTraining", "RunCheckpoint"]


class RDNTraining(L.LightningModule):
    """RDN trained on image pairs with known correspondences (MegaDepth or homography pairs).

    Batches follow the pair contract of :mod:`rdn_kornia.data`: ``image0``, ``image1`` :math:`(B, 3, S, S)`,
    ``points0``, ``points1`` :math:`(B, M, 2)` and ``valid`` :math:`(B, M)`. Logged: ``train/loss``, ``val/loss``
    and ``val/precision@3`` (mutual-NN matching of the loss grids, a match being correct within
    ``precision_threshold`` pixels).

    Args:
        mchan: FEN width multiplier (4 = R2D2 and the paper).
        pool_sizes: HFFM's pooling cell sizes.
        r2d2_weights: an R2D2 checkpoint to initialise FEN from (the paper's recipe).
        freeze_fen: train HFFM only; FEN also keeps its BatchNorm statistics.
        lr: Adam's learning rate.
        lr_step_epochs: the learning rate is multiplied by ``lr_gamma`` every this many epochs.
        lr_gamma: the decay factor (the paper halves it every 10 epochs).
        margin: the triplet margin.
        safe_radius: negatives closer than this many loss-grid cells to the true match are ignored.
        loss_stride: the spacing of anchors and negative candidates in pixels.
        min_correspondences: pairs with fewer valid correspondences are skipped.
        precision_threshold: the correctness threshold of the validation matching precision, in pixels.
    """

    def __init__(
        self,
        mchan: int = 4,
        pool_sizes: tuple[int, ...] = (64, 32, 16, 8),
        r2d2_weights: str | None = None,
        freeze_fen: bool = False,
        lr: float = 1e-3,
        lr_step_epochs: int = 10,
        lr_gamma: float = 0.5,
        margin: float = 1.0,
        safe_radius: int = 4,
        loss_stride: int = 8,
        min_correspondences: int = 128,
        precision_threshold: float = 3.0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.rdn = RDN(mchan=mchan, pool_sizes=tuple(pool_sizes))
        if r2d2_weights is not None:
            load_r2d2_weights(self.rdn.fen, r2d2_weights)
        if freeze_fen:
            if r2d2_weights is None:
                warnings.warn("freeze_fen=True without r2d2_weights freezes a randomly initialised FEN", stacklevel=2)
            self.rdn.fen.requires_grad_(False)
        self.loss = TripletMarginRankingLoss(margin, safe_radius, loss_stride, min_correspondences)
        self.val_precision = MatchingPrecision(precision_threshold)
        self.test_precision = MatchingPrecision(precision_threshold)

    def train(self, mode: bool = True) -> RDNTraining:
        super().train(mode)
        if self.hparams.freeze_fen:
            self.rdn.fen.eval()  # a frozen FEN keeps the BatchNorm statistics it was trained with
        return self

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Dense descriptors :math:`(B, 256, H, W)`."""
        return self.rdn(image)

    def _step(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The loss, plus the anchors :math:`(B, M, D)`, image 1's grid descriptors :math:`(B, G, D)` and the grid.

        Only the descriptors the loss reads are computed (the ``at_points`` path): FEN runs densely, the HFFM head
        at the anchors, the warped positions and the loss grid.
        """
        image0, image1 = batch["image0"], batch["image1"]
        batch_size, num_points = batch["points0"].shape[:2]
        grid = grid_points(*image0.shape[-2:], self.hparams.loss_stride, device=image0.device)
        grids = grid[None].expand(batch_size, -1, -1)
        points = torch.cat([torch.cat([batch["points0"], grids], 1), torch.cat([batch["points1"], grids], 1)])
        descriptors0, descriptors1 = self.rdn.at_points(torch.cat([image0, image1]), points).chunk(2)
        anchors, candidates0 = descriptors0.split([num_points, grid.shape[0]], dim=1)
        positives, candidates1 = descriptors1.split([num_points, grid.shape[0]], dim=1)
        loss = self.loss(
            anchors, positives, candidates0, candidates1, batch["points0"], batch["points1"], grid, batch["valid"]
        )
        return loss, anchors, candidates1, grid

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        loss = self._step(batch)[0]
        self.log("train/loss", loss, prog_bar=True, batch_size=batch["image0"].shape[0])
        return loss

    def _evaluate(self, batch: dict[str, torch.Tensor], stage: str, precision: MatchingPrecision) -> None:
        """Loss and mutual-NN matching precision of the anchors against image 1's grid, logged as ``stage/...``."""
        loss, anchors, candidates1, grid = self._step(batch)
        self.log(f"{stage}/loss", loss, prog_bar=True, batch_size=batch["image0"].shape[0], sync_dist=True)
        for b, pairs in enumerate(self._matches(anchors, candidates1)):
            pairs = pairs[batch["valid"][b, pairs[:, 0]]]  # only matches whose anchor has a ground truth
            precision.update(grid[pairs[:, 1]], batch["points1"][b, pairs[:, 0]])
        self.log(f"{stage}/precision@{self.hparams.precision_threshold:g}", precision, prog_bar=True)

    @staticmethod
    def _matches(anchors: torch.Tensor, candidates1: torch.Tensor) -> list[torch.Tensor]:
        return [match_mnn(anchors[b], candidates1[b])[1] for b in range(anchors.shape[0])]

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        self._evaluate(batch, "val", self.val_precision)

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        self._evaluate(batch, "test", self.test_precision)

    def predict_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> list[dict[str, torch.Tensor]]:
        """Mutual-NN matches of each pair: ``points0`` :math:`(K, 2)` and the matched grid points ``points1``."""
        _, anchors, candidates1, grid = self._step(batch)
        return [
            {"points0": batch["points0"][b, pairs[:, 0]], "points1": grid[pairs[:, 1]]}
            for b, pairs in enumerate(self._matches(anchors, candidates1))
        ]

    def configure_optimizers(self):
        optimizer = torch.optim.Adam([p for p in self.parameters() if p.requires_grad], lr=self.hparams.lr)
        scheduler = torch.optim.lr_scheduler.StepLR(optimizer, self.hparams.lr_step_epochs, self.hparams.lr_gamma)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}


class RunCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` that keeps a run's checkpoints in one place and never overwrites another run's.

    Without ``dirpath`` the checkpoints go to ``<trainer.default_root_dir>/checkpoints`` (not the logger's versioned
    folder), so ``--ckpt_path last`` finds them when resuming. A new ``fit`` into a folder that already holds
    checkpoints is refused: resume it with ``--ckpt_path last`` or choose another ``--trainer.default_root_dir``.
    """

    def _default_dirpath(self, trainer: L.Trainer) -> None:
        if self.dirpath is None:
            self.dirpath = os.path.realpath(os.path.join(trainer.default_root_dir, "checkpoints"))

    def _find_last_checkpoints(self, trainer: L.Trainer) -> set[str]:
        self._default_dirpath(trainer)
        return super()._find_last_checkpoints(trainer)

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self._default_dirpath(trainer)
        super().setup(trainer, pl_module, stage)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # here, unlike in setup, trainer.ckpt_path tells whether this fit resumes
        earlier = sorted(Path(self.dirpath).glob("*.ckpt"))
        if trainer.ckpt_path is None and earlier:
            raise FileExistsError(
                f"{self.dirpath} already holds checkpoints of an earlier run ({earlier[0].name}, ...): resume it "
                "with --ckpt_path last, or start a new run with another --trainer.default_root_dir"
            )
        super().on_fit_start(trainer, pl_module)
