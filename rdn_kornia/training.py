"""Training RDN with the triplet margin ranking loss: the LightningModule, its checkpoints, and ``rdn-kornia fit``.

``rdn-kornia fit / validate / test / predict`` run :class:`RDNLightningCLI`; its shared defaults (seed, checkpoints,
learning-rate monitor, Adam and StepLR) are listed by ``rdn-kornia fit --print_config``, and each ``conf/*.yaml`` only
says what differs.
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import os
import signal
import sys
import threading
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any, NamedTuple, NoReturn

import jsonargparse
import lightning as L
import torch
import torch.nn.functional as F
from kornia.feature import match_mnn
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint, ProgressBar, TQDMProgressBar
from lightning.pytorch.cli import LightningCLI, LRSchedulerTypeTuple, instantiate_class
from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger
from lightning.pytorch.plugins.io import TorchCheckpointIO
from lightning.pytorch.utilities.exceptions import SIGTERMException
from lightning.pytorch.utilities.rank_zero import rank_zero_info
from torchmetrics.classification import BinaryAveragePrecision

from .data.datamodule import PairDataModule
from .evaluation.metrics import MatchingPrecision
from .files import atomic_output
from .geometry import grid_points
from .losses import TripletMarginRankingLoss
from .models import RDN, load_r2d2_weights
from .models.fen import widen_fen
from .weights import load_rdn, read_checkpoint

__all__ = [
    "ADAM",
    "STEP_LR",
    "AtomicCheckpointIO",
    "BadRunInput",
    "CONFIG_IMPORTS",
    "RDNLightningCLI",
    "RDNTraining",
    "RunCheckpoint",
    "lightning_main",
]

#: the packages whose classes a config's ``class_path`` may name (callbacks, loggers, optimizers, data modules)
CONFIG_IMPORTS = ("rdn_kornia", "lightning", "torch.optim", "torch.utils.data")

#: the default optimizer (the paper's): Adam at learning rate 1e-3
ADAM = {"class_path": "torch.optim.Adam", "init_args": {"lr": 1e-3}}
#: the default schedule (the paper's): the learning rate halves every 10 epochs
STEP_LR = {"class_path": "torch.optim.lr_scheduler.StepLR", "init_args": {"step_size": 10, "gamma": 0.5}}


class StepOutput(NamedTuple):
    """What one training / evaluation step computes (see :meth:`RDNTraining._step`)."""

    loss: torch.Tensor
    anchors: torch.Tensor
    candidates1: torch.Tensor
    grid: torch.Tensor
    distill: torch.Tensor | None = None
    matchability: MatchabilityTerms | None = None


class MatchabilityTerms(NamedTuple):
    """The matchability head's loss, and its probabilities and targets :math:`(K,)` at the correspondences that count
    (both images')."""

    loss: torch.Tensor
    probabilities: torch.Tensor
    targets: torch.Tensor


class RDNTraining(L.LightningModule):
    """RDN trained on image pairs with known correspondences (MegaDepth or homography pairs).

    Batches follow the pair contract of :mod:`rdn_kornia.data`: ``image0``, ``image1`` :math:`(B, 3, S, S)`,
    ``points0``, ``points1`` :math:`(B, M, 2)` and ``valid`` :math:`(B, M)`. Logged: ``train/loss``, ``val/loss``
    and ``val/precision`` (mutual-NN matching of the loss grids, a match being correct within
    ``precision_threshold`` pixels; ``test/...`` likewise); with ``matchability`` also ``train/matchability``,
    ``val/matchability`` (the head's binary cross-entropy), ``val/matchability_ap`` (its average precision) and
    ``val/matchable`` (the share of matchable correspondences, the AP of a head that knows nothing).

    Args:
        mchan: FEN width multiplier (4 = R2D2 and the paper).
        pool_sizes: HFFM's pooling cell sizes.
        lattice: HFFM pools FEN's stride-4 grid samples only, so that inference runs FEN on that grid alone
            (:class:`~rdn_kornia.models.RDN`); training still runs FEN at every pixel.
        fusion_dim: the width of HFFM's pointwise fusion between its two layers (the cost per described point).
        init_weights: RDN weights to start from (a shipped name such as ``"builtin"``, or a file of this library):
            fine-tuning; their ``pool_sizes`` must be this model's and ``mchan`` this model's or a divisor of it (a
            narrower FEN is widened to compute the same function, :func:`~rdn_kornia.models.fen.widen_fen`);
            ``lattice`` may differ (the same parameters, another pooling); with another ``fusion_dim`` the fusion
            starts afresh and the rest from the weights; their matchability head is dropped without
            ``matchability``.
        r2d2_weights: an R2D2 checkpoint to initialise FEN from (the paper's recipe).
        teacher_weights: RDN weights (as ``init_weights``) whose descriptors this model also learns to reproduce:
            distillation, e.g. into a narrower FEN. The teacher is frozen in eval mode and never saved with the model.
        distill_weight: the weight of the distillation term, the mean ``1 - cos`` between this model's and the
            teacher's descriptors at every point the triplet loss reads (both images), added to the triplet loss.
        freeze_fen: train HFFM only; FEN also keeps its BatchNorm statistics.
        matchability: add RDN's matchability head (:class:`~rdn_kornia.models.matchability.MatchabilityHead`),
            trained with binary cross-entropy to tell, at each correspondence of both images, whether it is
            matchable: its positive nearer than the hardest negative of either image
            (:meth:`TripletMarginRankingLoss.matchable <rdn_kornia.losses.TripletMarginRankingLoss.matchable>`).
            ``init_weights`` without a head start it afresh.
        matchability_weight: the weight of that cross-entropy in the loss.
        freeze_descriptor: train the matchability head only: FEN and HFFM are those of ``init_weights`` (which must
            hold this model's whole network but the head: the same ``mchan``, ``fusion_dim`` and ``lattice``), frozen
            in eval mode and run without autograd. Without it the head's loss also trains FEN.

    The head reads FEN's half of the descriptor at each correspondence (bilinear at its sub-pixel position,
    normalised), where :meth:`RDN.matchability_at <rdn_kornia.models.RDN.matchability_at>` reads ``d_low`` at the
    nearest pixel: the same vector at grid points, an interpolation of it between them.
        margin: the triplet margin.
        safe_radius: negatives closer than this many loss-grid cells to the true match are ignored.
        loss_stride: the spacing of anchors and negative candidates in pixels.
        min_correspondences: pairs with fewer valid correspondences are skipped.
        precision_threshold: the correctness threshold of the validation matching precision, in pixels.
        optimizer: ``{"class_path", "init_args"}`` of a ``torch.optim`` optimizer (default :data:`ADAM`); under
            ``rdn-kornia fit`` it is the ``optimizer`` group of the config.
        lr_scheduler: the same for a scheduler stepped every epoch (default :data:`STEP_LR`); the config's
            ``lr_scheduler`` group.

    Raises:
        ValueError: an option out of its range, or an optimizer / scheduler that cannot be built (the message names
            the option).
    """

    def __init__(
        self,
        mchan: int = 4,
        pool_sizes: tuple[int, ...] = (64, 32, 16, 8),
        lattice: bool = False,
        fusion_dim: int = 128,
        init_weights: str | None = None,
        r2d2_weights: str | None = None,
        teacher_weights: str | None = None,
        distill_weight: float = 1.0,
        freeze_fen: bool = False,
        matchability: bool = False,
        matchability_weight: float = 1.0,
        freeze_descriptor: bool = False,
        margin: float = 1.0,
        safe_radius: int = 4,
        loss_stride: int = 8,
        min_correspondences: int = 128,
        precision_threshold: float = 3.0,
        optimizer: dict | None = None,
        lr_scheduler: dict | None = None,
    ) -> None:
        super().__init__()
        if mchan < 1:
            raise ValueError(f"mchan must be >= 1, got {mchan}")
        if not precision_threshold > 0:
            raise ValueError(f"precision_threshold must be > 0 pixels, got {precision_threshold}")
        if not distill_weight >= 0:
            raise ValueError(f"distill_weight must be >= 0, got {distill_weight}")
        if not matchability_weight > 0:
            raise ValueError(f"matchability_weight must be > 0, got {matchability_weight}")
        if freeze_descriptor and not (matchability and init_weights):
            raise ValueError(
                "freeze_descriptor=True trains the matchability head alone: it needs matchability=True and the "
                "init_weights whose descriptors it scores"
            )
        _check_optimizer(optimizer or ADAM, lr_scheduler or STEP_LR)
        self.save_hyperparameters()
        self.rdn = RDN(
            mchan=mchan, pool_sizes=tuple(pool_sizes), lattice=lattice, fusion_dim=fusion_dim, matchability=matchability
        )
        if init_weights is not None:
            start, fresh = self._start_from(init_weights)
            if freeze_descriptor and (set(fresh) - {"matchability."} or start.lattice != lattice):
                raise ValueError(
                    f"freeze_descriptor=True keeps the descriptor of init_weights {init_weights}, but this model "
                    f"differs from them ({self.rdn.config} against {start.config}): give their mchan, fusion_dim "
                    "and lattice"
                )
        if r2d2_weights is not None:
            load_r2d2_weights(self.rdn.fen, r2d2_weights)
        if freeze_fen:
            if r2d2_weights is None and init_weights is None:
                warnings.warn(
                    "freeze_fen=True without init_weights or r2d2_weights freezes a randomly initialised FEN",
                    stacklevel=2,
                )
            self.rdn.fen.requires_grad_(False).eval()  # Lightning keeps the modes it finds when fit starts
        if freeze_descriptor:
            self.rdn.fen.requires_grad_(False).eval()
            self.rdn.hffm.requires_grad_(False).eval()
        # a plain attribute, not a submodule: the teacher stays out of the state dict and the optimizer
        self.__dict__["teacher"] = (
            None if teacher_weights is None else load_rdn(teacher_weights).eval().requires_grad_(False)
        )
        self.loss = TripletMarginRankingLoss(margin, safe_radius, loss_stride, min_correspondences)
        self.val_precision = MatchingPrecision(precision_threshold)
        self.test_precision = MatchingPrecision(precision_threshold)
        self.val_matchability_ap = BinaryAveragePrecision() if matchability else None

    def _start_from(self, init_weights: str) -> tuple[RDN, tuple[str, ...]]:
        """Load ``init_weights`` into the network; a narrower FEN is widened to this ``mchan`` (:func:`widen_fen`).
        Returns the network read from them and the prefixes of the parameters not loaded from it."""
        start = load_rdn(init_weights)
        wider = start.config["mchan"] != self.rdn.config["mchan"]
        if start.config["pool_sizes"] != self.rdn.config["pool_sizes"] or (
            wider and self.rdn.config["mchan"] % start.config["mchan"]
        ):
            raise ValueError(
                f"init_weights {init_weights} hold {start.config}, this model is {self.rdn.config} (mchan may be a "
                "multiple of theirs)"
            )
        if wider:
            widen_fen(start.fen, self.rdn.fen)
        # not loaded from the weights: a widened FEN (set above), a fusion of another width, a matchability head they
        # lack (both left as built)
        fresh = (("fen.",) if wider else ()) + (("hffm.fusion.",) if start.fusion_dim != self.rdn.fusion_dim else ())
        fresh += ("matchability.",) if start.matchability is None else ()
        state = {key: value for key, value in start.state_dict().items() if not key.startswith(fresh)}
        missing, _ = self.rdn.load_state_dict(state, strict=False)
        expected = {key for key in missing if key.startswith(fresh)}
        if set(missing) - expected:
            raise ValueError(f"init_weights {init_weights} lack {sorted(set(missing) - expected)}")
        return start, fresh

    def train(self, mode: bool = True) -> RDNTraining:
        super().train(mode)
        if self.hparams.freeze_fen or self.hparams.freeze_descriptor:
            self.rdn.fen.eval()  # a frozen FEN keeps the BatchNorm statistics it was trained with
        if self.hparams.freeze_descriptor:
            self.rdn.hffm.eval()
        return self

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """Dense descriptors :math:`(B, 256, H, W)`."""
        return self.rdn(image)

    def _step(self, batch: dict[str, torch.Tensor]) -> StepOutput:
        """The loss, the anchors :math:`(B, M, D)`, image 1's grid descriptors :math:`(B, G, D)` and the grid.

        Only the descriptors the loss reads are computed (the ``at_points`` path): FEN runs densely, the HFFM head
        at the anchors, the warped positions and the loss grid.
        """
        image0, image1 = batch["image0"], batch["image1"]
        points0, points1, valid = batch["points0"], batch["points1"], batch["valid"]
        batch_size, num_points = points0.shape[:2]
        grid = grid_points(*image0.shape[-2:], self.hparams.loss_stride, device=image0.device)[None]
        grid = grid.expand(batch_size, -1, -1)
        images = torch.cat([image0, image1])
        points = torch.cat([torch.cat([points0, grid], 1), torch.cat([points1, grid], 1)])
        with torch.no_grad() if self.hparams.freeze_descriptor else nullcontext():
            descriptors = self.rdn.at_points(images, points)
        descriptors0, descriptors1 = descriptors.chunk(2)
        anchors, candidates0 = descriptors0[:, :num_points], descriptors0[:, num_points:]
        positives, candidates1 = descriptors1[:, :num_points], descriptors1[:, num_points:]
        terms = self.loss.pair_terms(anchors, positives, candidates0, candidates1, points0, points1, grid[0], valid)
        step = StepOutput(self.loss.reduce(terms, anchors, positives), anchors, candidates1, grid[0])
        if self.rdn.matchability is not None:
            matchability = self._matchability(descriptors, num_points, *self.loss.matchable(terms, valid))
            step = step._replace(loss=step.loss + self.hparams.matchability_weight * matchability.loss)
            step = step._replace(matchability=matchability)
        if self.teacher is not None:
            distill = self._distillation(images, points, descriptors)
            step = step._replace(loss=step.loss + self.hparams.distill_weight * distill, distill=distill)
        return step

    def _matchability(
        self, descriptors: torch.Tensor, num_points: int, matchable: torch.Tensor, counted: torch.Tensor
    ) -> MatchabilityTerms:
        """The head's terms at the correspondences (the first ``num_points`` of each image's ``descriptors``
        :math:`(2B, N, 256)`): both images' points share their correspondence's target."""
        d_low = F.normalize(descriptors[:, :num_points, : descriptors.shape[-1] // 2], dim=-1)  # FEN's half, unit
        counted = torch.cat([counted, counted])
        logits = self.rdn.matchability.logits(d_low)[counted]
        targets = torch.cat([matchable, matchable])[counted].float()
        loss = F.binary_cross_entropy_with_logits(logits, targets) if len(targets) else logits.sum() * 0.0
        return MatchabilityTerms(loss, torch.sigmoid(logits.detach()), targets)

    def _distillation(self, images: torch.Tensor, points: torch.Tensor, descriptors: torch.Tensor) -> torch.Tensor:
        """The mean ``1 - cos`` between ``descriptors`` :math:`(B, N, D)` and the teacher's at ``points``."""
        self.teacher.to(images.device)
        with torch.no_grad():
            target = self.teacher.at_points(images, points)
        return (1 - (descriptors * target).sum(-1)).mean()

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        step = self._step(batch)
        self.log("train/loss", step.loss, prog_bar=True, batch_size=batch["image0"].shape[0])
        if step.distill is not None:
            self.log("train/distill", step.distill, batch_size=batch["image0"].shape[0])
        if step.matchability is not None and len(step.matchability.targets):
            self.log("train/matchability", step.matchability.loss, batch_size=len(step.matchability.targets))
        return step.loss

    def _evaluate(self, batch: dict[str, torch.Tensor], stage: str, precision: MatchingPrecision) -> None:
        """Loss and mutual-NN matching precision of the anchors against image 1's grid, logged as ``stage/...``."""
        loss, anchors, candidates1, grid, distill, matchability = self._step(batch)
        batch_size = batch["image0"].shape[0]
        self.log(f"{stage}/loss", loss, prog_bar=True, batch_size=batch_size, sync_dist=True)
        if distill is not None:
            self.log(f"{stage}/distill", distill, batch_size=batch_size, sync_dist=True)
        if matchability is not None and len(matchability.targets):
            count = len(matchability.targets)
            self.log(f"{stage}/matchability", matchability.loss, batch_size=count, sync_dist=True)
            self.log(f"{stage}/matchable", matchability.targets.mean(), batch_size=count, sync_dist=True)
            if stage == "val":
                self.val_matchability_ap.update(matchability.probabilities, matchability.targets.long())
                self.log("val/matchability_ap", self.val_matchability_ap)
        for b, pairs in enumerate(self._matches(anchors, candidates1)):
            pairs = pairs[batch["valid"][b, pairs[:, 0]]]  # only matches whose anchor has a ground truth
            precision.update(grid[pairs[:, 1]], batch["points1"][b, pairs[:, 0]])
        self.log(f"{stage}/precision", precision, prog_bar=True)

    @staticmethod
    def _matches(anchors: torch.Tensor, candidates1: torch.Tensor) -> list[torch.Tensor]:
        return [match_mnn(anchors[b], candidates1[b])[1] for b in range(anchors.shape[0])]

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        self._evaluate(batch, "val", self.val_precision)

    def test_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        self._evaluate(batch, "test", self.test_precision)

    def predict_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> list[dict[str, torch.Tensor]]:
        """Mutual-NN matches of each pair: ``points0`` :math:`(K, 2)` and the matched grid points ``points1``."""
        _, anchors, candidates1, grid, *_ = self._step(batch)
        return [
            {"points0": batch["points0"][b, pairs[:, 0]], "points1": grid[pairs[:, 1]]}
            for b, pairs in enumerate(self._matches(anchors, candidates1))
        ]

    def configure_optimizers(self) -> dict:
        """``hparams.optimizer`` over the trainable parameters, ``hparams.lr_scheduler`` stepped every epoch."""
        optimizer = instantiate_class([p for p in self.parameters() if p.requires_grad], self.hparams.optimizer or ADAM)
        scheduler = instantiate_class(optimizer, self.hparams.lr_scheduler or STEP_LR)
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": scheduler, "interval": "epoch"}}


def _check_optimizer(optimizer: dict, lr_scheduler: dict) -> None:
    """Build both on a dummy parameter, so that a bad setting fails now with its option's name, not mid-``fit``."""
    lr = optimizer.get("init_args", {}).get("lr")
    if lr is not None and not lr > 0:
        raise ValueError(f"optimizer lr must be > 0, got {lr}")
    try:
        built = instantiate_class([torch.nn.Parameter(torch.zeros(1))], optimizer)
    except (ValueError, TypeError) as error:
        raise ValueError(f"optimizer {optimizer.get('class_path')}: {error}") from error
    try:
        instantiate_class(built, lr_scheduler)
    except (ValueError, TypeError) as error:
        raise ValueError(f"lr_scheduler {lr_scheduler.get('class_path')}: {error}") from error
    step_size = lr_scheduler.get("init_args", {}).get("step_size")
    if step_size is not None and step_size < 1:
        raise ValueError(f"lr_scheduler step_size must be >= 1 epoch, got {step_size}")


class AtomicCheckpointIO(TorchCheckpointIO):
    """``torch.save`` to a temporary file beside the target, then ``os.replace``: a process killed while writing
    ``last.ckpt`` leaves the previous ``last.ckpt`` whole (:func:`~rdn_kornia.files.atomic_output`).

    ``rdn-kornia fit`` uses it unless the config names ``trainer.plugins``; elsewhere pass
    ``Trainer(plugins=[AtomicCheckpointIO()])``. Local paths only.
    """

    def save_checkpoint(self, checkpoint: dict[str, Any], path: str | Path, storage_options: Any = None) -> None:
        if storage_options is not None:
            raise TypeError(f"{type(self).__name__} takes no storage_options, got {storage_options!r}")
        with atomic_output(path) as partial:
            torch.save(checkpoint, partial)


class RunCheckpoint(ModelCheckpoint):
    """``ModelCheckpoint`` that keeps a run's checkpoints in one place, never overwrites another run's, and keeps
    ``last.ckpt`` at the latest validated state (with ``save_last``), whether or not it was the best.

    Without ``dirpath`` the checkpoints go to ``<trainer.default_root_dir>/checkpoints`` (not the logger's versioned
    folder), so ``--ckpt_path last`` finds them when resuming. A new ``fit`` into a folder that already holds
    checkpoints is refused: resume it with ``--ckpt_path last`` or choose another ``--trainer.default_root_dir``.

    A fit that Lightning stops for SIGTERM (at the end of a batch, where the state is whole; SIGINT too under
    ``rdn-kornia fit``, see :class:`RDNLightningCLI`) writes ``last.ckpt`` there at the step it reached, so that
    ``--ckpt_path last`` loses no step (:attr:`signal_checkpoint`). A fit stopped by any other exception saves what
    ``save_on_exception`` says, as in ``ModelCheckpoint``.
    """

    #: the ``(path, global step)`` of the checkpoint written when a signal stopped the fit, else ``None``
    signal_checkpoint: tuple[Path, int] | None = None

    def directory(self, trainer: L.Trainer) -> Path:
        """The folder of this run's checkpoints (``dirpath``, or ``<default_root_dir>/checkpoints``)."""
        if self.dirpath is None:
            self.dirpath = os.path.realpath(os.path.join(trainer.default_root_dir, "checkpoints"))
        return Path(self.dirpath)

    def last_checkpoint(self, trainer: L.Trainer) -> Path | None:
        """The newest ``last*.ckpt`` of :meth:`directory` (what ``--ckpt_path last`` resumes), or ``None``."""
        candidates = [Path(path) for path in self._find_last_checkpoints(trainer) if Path(path).is_file()]
        return max(candidates, key=lambda path: path.stat().st_mtime, default=None)

    def refuse_earlier_run(self, trainer: L.Trainer, ckpt_path: str | Path | None) -> None:
        """Raise ``FileExistsError`` when a fit that does not resume (``ckpt_path`` None) would write beside the
        checkpoints of an earlier run."""
        earlier = sorted(self.directory(trainer).glob("*.ckpt"))
        if ckpt_path is None and earlier:
            raise FileExistsError(
                f"{self.dirpath} already holds checkpoints of an earlier run ({earlier[0].name}, ...): resume it "
                "with --ckpt_path last, or start a new run with another --trainer.default_root_dir"
            )

    def _find_last_checkpoints(self, trainer: L.Trainer) -> set[str]:
        self.directory(trainer)
        return super()._find_last_checkpoints(trainer)

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        self.directory(trainer)
        super().setup(trainer, pl_module, stage)

    def on_fit_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        # here, unlike in setup, trainer.ckpt_path tells whether this fit resumes
        self.refuse_earlier_run(trainer, trainer.ckpt_path)
        super().on_fit_start(trainer, pl_module)

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        self._save_latest(trainer, self._should_save_on_train_epoch_end(trainer))

    def on_validation_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        super().on_validation_end(trainer, pl_module)
        self._save_latest(trainer, not self._should_save_on_train_epoch_end(trainer))

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        if not isinstance(exception, SIGTERMException):
            super().on_exception(trainer, pl_module, exception)
        elif not (trainer.sanity_checking or trainer.fast_dev_run or trainer.global_step == 0):
            candidates = self._monitor_candidates(trainer)
            if self.save_last:
                self._save_last_checkpoint(trainer, candidates)
            else:  # the steps are not lost either way
                self.last_model_path = self.format_checkpoint_name(candidates, self.CHECKPOINT_NAME_LAST)
                self._save_checkpoint(trainer, self.last_model_path)
            self.signal_checkpoint = Path(self.last_model_path), trainer.global_step

    def _save_latest(self, trainer: L.Trainer, due: bool) -> None:
        """Write ``last.ckpt`` where Lightning saves (``due``) if it did not: from 2.5 on it writes it only when a best
        checkpoint was written at the same step, so after the last improvement it kept an old state, which
        ``--ckpt_path last`` resumed and the run's end lost."""
        if due and self.save_last and not self._should_skip_saving_checkpoint(trainer):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))


class BadRunInput(ValueError):
    """An option, data folder, image or checkpoint that :class:`RDNLightningCLI` refused before the run started."""


@contextmanager
def _bad_input() -> Iterator[None]:
    """Turn the ``OSError`` / ``ValueError`` of a check into :class:`BadRunInput`; a message of many lines (jsonargparse
    wraps a constructor's one-line error in one) gives way to the error it was raised from."""
    try:
        yield
    except (OSError, ValueError) as error:
        cause = error
        while "\n" in str(cause) and isinstance(cause.__cause__ or cause.__context__, (OSError, ValueError)):
            cause = cause.__cause__ or cause.__context__
        raise BadRunInput(" ".join(str(cause).split())) from error


class RDNLightningCLI(LightningCLI):
    """LightningCLI for :class:`RDNTraining` and any ``LightningDataModule`` (by class_path), with shared defaults.

    What every config shares is set here, so a config says only what differs (``--print_config`` shows it all):

    - ``seed_everything: 0``; the ``optimizer`` and ``lr_scheduler`` groups (default :data:`ADAM` and
      :data:`STEP_LR`; e.g. ``--optimizer.lr 1e-4`` or ``--lr_scheduler.step_size 1``), handed to the model;
    - the ``checkpoint`` group, a :class:`RunCheckpoint` keeping ``last.ckpt`` and the best by ``val/precision``;
      the ``lr_monitor`` group (a ``LearningRateMonitor`` per epoch);
    - checkpoints written crash-safely (:class:`AtomicCheckpointIO`); a progress bar refreshed every
      ``trainer.log_every_n_steps``; without a ``trainer.logger``, CSV (and TensorBoard when installed) logs under
      ``trainer.default_root_dir``, a new ``version_N`` folder per run.

    The loss grid is one setting: ``model.loss_stride`` is linked to ``data.init_args.loss_stride``. Before a
    subcommand runs, the options, the data (for this package's data modules) and ``--ckpt_path`` are checked; what
    fails raises :class:`BadRunInput` naming the option or file. Options are never abbreviated (``--model.lr`` is
    unknown, not ``--model.lr_scheduler``), and a command line that does not parse raises ``argparse.ArgumentError``
    (jsonargparse's ``exit_on_error=False``).

    ``fit`` stops cleanly for SIGTERM (Lightning's own handling: at the end of a batch) and SIGINT alike, saves
    ``last.ckpt`` at the step reached (:class:`RunCheckpoint`) and exits with status 128 + the signal's number (143
    for SIGTERM, 130 for SIGINT), so that a scheduler that preempts the job sees it stopped and ``--ckpt_path last``
    resumes it. A second SIGINT interrupts at once, without saving.
    """

    def __init__(self, args: Sequence[str] | None = None, run: bool = True, **kwargs: Any) -> None:
        kwargs = {
            "subclass_mode_data": True,
            "seed_everything_default": 0,
            "save_config_kwargs": {"overwrite": False},
            "auto_configure_optimizers": False,
            **kwargs,
            "parser_kwargs": {"allow_abbrev": False, "exit_on_error": False, **kwargs.get("parser_kwargs", {})},
        }
        super().__init__(RDNTraining, L.LightningDataModule, args=args, run=run, **kwargs)

    def add_arguments_to_parser(self, parser) -> None:
        parser.link_arguments("model.loss_stride", "data.init_args.loss_stride")
        parser.add_optimizer_args((torch.optim.Optimizer,), link_to="model.optimizer")
        parser.add_lr_scheduler_args(LRSchedulerTypeTuple, link_to="model.lr_scheduler")
        parser.add_lightning_class_args(RunCheckpoint, "checkpoint")
        parser.add_lightning_class_args(LearningRateMonitor, "lr_monitor")
        parser.set_defaults(
            {
                "optimizer": ADAM,
                "lr_scheduler": STEP_LR,
                "checkpoint.save_last": True,
                "checkpoint.monitor": "val/precision",
                "checkpoint.mode": "max",
                "lr_monitor.logging_interval": "epoch",
            }
        )

    def parse_arguments(self, parser, args) -> None:
        super().parse_arguments(parser, args)
        # before LightningCLI itself reads the hyperparameters in --ckpt_path
        subcommand = self.config.get("subcommand")
        ckpt_path = self.config[subcommand].get("ckpt_path") if subcommand else None
        if ckpt_path not in (None, "best", "last", "hpc"):
            with _bad_input():
                _check_lightning_checkpoint(ckpt_path)

    def instantiate_classes(self) -> None:
        with _bad_input():
            super().instantiate_classes()

    def instantiate_trainer(self, **kwargs) -> L.Trainer:
        config = self.config_init[self.subcommand] if self.subcommand else self.config_init
        trainer_config = config.get("trainer", {})
        if trainer_config.get("logger") in (None, True):
            root = trainer_config.get("default_root_dir") or "."
            loggers = [CSVLogger(root, name="csv")]
            if importlib.util.find_spec("tensorboard") or importlib.util.find_spec("tensorboardX"):
                loggers.append(TensorBoardLogger(root, name="tensorboard"))
            kwargs.setdefault("logger", loggers)
        if not trainer_config.get("plugins"):
            kwargs.setdefault("plugins", [AtomicCheckpointIO()])
        callbacks = list(trainer_config.get("callbacks") or [])
        refresh = trainer_config.get("log_every_n_steps")
        if refresh and trainer_config.get("enable_progress_bar") is not False:
            if not any(isinstance(callback, ProgressBar) for callback in callbacks):
                kwargs.setdefault("callbacks", [*callbacks, TQDMProgressBar(refresh_rate=refresh)])
        return super().instantiate_trainer(**kwargs)

    def before_fit(self) -> None:
        self._check_run("fit")

    def fit(self, **kwargs: Any) -> None:
        """``trainer.fit`` (LightningCLI runs a subcommand through the method of its name where there is one), stopped
        by SIGTERM or SIGINT as the class says."""
        try:
            with _sigint_stops_like_sigterm() as received:
                self.trainer.fit(**kwargs)
        except SIGTERMException:
            self._exit_stopped(signal.Signals(received[0]) if received else signal.SIGTERM)
        except SystemExit as stop:  # Lightning turns a KeyboardInterrupt into exit status 1
            if isinstance(stop.__context__, KeyboardInterrupt):
                self._exit_stopped(signal.SIGINT)
            raise

    def _exit_stopped(self, signum: signal.Signals) -> NoReturn:
        """Say what a stopped fit saved, then exit with status 128 + ``signum``."""
        saved = [
            callback.signal_checkpoint
            for callback in self.trainer.checkpoint_callbacks
            if isinstance(callback, RunCheckpoint) and callback.signal_checkpoint is not None
        ]
        if self.trainer.is_global_zero:
            outcome = (
                f"saved {saved[0][0]} at step {saved[0][1]}; resume with --ckpt_path last"
                if saved
                else "nothing saved (before the first step, or interrupted mid-step)"
            )
            print(f"rdn-kornia fit: stopped by {signum.name}: {outcome}", file=sys.stderr)
        raise SystemExit(128 + signum) from None

    def before_validate(self) -> None:
        self._check_run("validate")

    def before_test(self) -> None:
        self._check_run("test")

    def before_predict(self) -> None:
        self._check_run("predict")

    def _check_run(self, stage: str) -> None:
        """Refuse a crop smaller than HFFM's largest cell, a new fit over an earlier run, ``--ckpt_path last``
        with nothing to resume, and (for this package's data modules) a data folder or image that cannot be read."""
        with _bad_input():
            crop_size = getattr(self.datamodule, "crop_size", None)
            largest_cell = max(self.model.hparams.pool_sizes)
            if crop_size is not None and crop_size < largest_cell:
                raise ValueError(
                    f"the data's crop_size {crop_size} is smaller than the largest pooling cell "
                    f"(--model.pool_sizes {list(self.model.hparams.pool_sizes)}): give a crop of at least "
                    f"{largest_cell} px or smaller cells"
                )
            ckpt_path = self.config[self.subcommand].get("ckpt_path")
            checkpoint = self.trainer.checkpoint_callback
            if isinstance(checkpoint, RunCheckpoint):
                if stage == "fit":
                    checkpoint.refuse_earlier_run(self.trainer, ckpt_path)
                if ckpt_path == "last":
                    ckpt_path = checkpoint.last_checkpoint(self.trainer)
                    if ckpt_path is None:
                        raise FileNotFoundError(
                            f"--ckpt_path last: {checkpoint.directory(self.trainer)} holds no last.ckpt to resume "
                            "(start a new run without --ckpt_path)"
                        )
            if isinstance(self.datamodule, PairDataModule):
                self.datamodule.setup(stage)


@contextmanager
def _sigint_stops_like_sigterm() -> Iterator[list[int]]:
    """Inside the block the first SIGINT that arrives while a ``Trainer`` runs goes to the SIGTERM handler Lightning
    installed for the run, so the run stops at the end of a batch with its state whole; the signal is appended to
    the list yielded, and a second SIGINT interrupts at once. Before the run installs its handler SIGINT interrupts
    as usual; where SIGINT is ignored (a background job), or off the main thread, nothing changes."""
    received: list[int] = []
    previous = signal.getsignal(signal.SIGINT)
    if previous is signal.SIG_IGN or threading.current_thread() is not threading.main_thread():
        yield received
        return

    def stop(signum: int, frame: Any) -> None:
        lightning_handler = signal.getsignal(signal.SIGTERM)
        signal.signal(signal.SIGINT, previous)
        if not callable(lightning_handler):  # no run yet: SIGINT as before
            (previous if callable(previous) else signal.default_int_handler)(signum, frame)
            return
        received.append(signum)
        rank_zero_info("SIGINT: stopping at the end of this batch (SIGINT again stops at once, without saving)")
        lightning_handler(signum, frame)

    signal.signal(signal.SIGINT, stop)
    try:
        yield received
    finally:
        signal.signal(signal.SIGINT, previous)


def _check_lightning_checkpoint(path: str | Path) -> None:
    """Refuse a ``--ckpt_path`` that is missing, not loadable with ``weights_only=True``, or not Lightning's."""
    checkpoint = read_checkpoint(path, what="--ckpt_path checkpoint")
    if "state_dict" not in checkpoint or "pytorch-lightning_version" not in checkpoint:
        raise ValueError(
            f"--ckpt_path {path} is not a Lightning checkpoint of a fit (exported RDN weights resume nothing; "
            "give a checkpoints/*.ckpt file)"
        )


@contextmanager
def _config_imports_restricted() -> Iterator[None]:
    """jsonargparse imports only :data:`CONFIG_IMPORTS` inside the block; its earlier settings come back after."""
    from jsonargparse._common import parsing_settings  # the settings have a setter but no getter

    keys = ("import_path_verdicts", "import_paths_enforced")
    saved = {key: copy.deepcopy(parsing_settings[key]) for key in keys if key in parsing_settings}
    jsonargparse.set_parsing_settings(import_path_denylist=["*"], import_path_allowlist=list(CONFIG_IMPORTS))
    try:
        yield
    finally:
        parsing_settings.update(saved)


def lightning_main(args: Sequence[str]) -> None:
    """Run a LightningCLI subcommand (``fit --config conf/quickstart.yaml`` ...).

    A :class:`BadRunInput` or a command line that does not parse becomes ``error: <message>`` (one line) on stderr
    and exit status 2; any other error keeps its traceback; a fit stopped by a signal exits as
    :class:`RDNLightningCLI` says. While it runs, a config's ``class_path`` may only name classes of
    :data:`CONFIG_IMPORTS` (jsonargparse's import allowlist, restored afterwards), so a downloaded config cannot run
    code.
    """
    with _config_imports_restricted(), warnings.catch_warnings():
        # the args below are the rdn-kornia command line itself, not a second set of arguments
        warnings.filterwarnings("ignore", message="LightningCLI's args parameter is intended")
        try:
            RDNLightningCLI(args=list(args))
        except BadRunInput as error:
            print(f"error: {error}", file=sys.stderr)
            raise SystemExit(2) from None
        except argparse.ArgumentError as error:
            command = f"rdn-kornia {args[0]} --help" if args else "rdn-kornia fit --help"
            print(f"error: {' '.join(str(error).split())} ({command} lists the options)", file=sys.stderr)
            raise SystemExit(2) from None
