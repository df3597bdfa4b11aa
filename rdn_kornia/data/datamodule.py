"""Lightning data modules for the training sources: homography pairs from photos, MegaDepth (or scenes rendered in
its layout, :mod:`rdn_kornia.data.parallax`), and a mix of several.

Redrawing training pairs every epoch: both datasets draw all randomness from ``(seed, epoch, index)``, and the
training loader's sampler is an :class:`EpochSampler`, whose ``set_epoch`` (which Lightning calls on the train
sampler before every epoch) also sets the dataset's epoch. The data loaders are built once (Lightning caches them
with its default ``reload_dataloaders_every_n_epochs=0``), and nothing has to be added to the model or the
callbacks. Workers are not persistent, so every epoch's workers start from the dataset with its new epoch.
A resumed run builds its loader and starts the first epoch's workers before Lightning calls ``set_epoch``, so
``train_dataloader`` sets the trainer's current epoch itself. Validation loaders keep epoch 0: the same pairs in
every validation.
"""

from __future__ import annotations

import inspect
import math
from pathlib import Path

import lightning
import torch.distributed
from torch.utils.data import ConcatDataset, DataLoader, Dataset, DistributedSampler

from ..image import image_size
from .builtin import builtin_images
from .corpus import corpus_images, is_corpus
from .homography import VAL_FRACTION, HomographyPairDataset, list_images, split_evenly
from .megadepth import MegaDepthPairDataset

__all__ = [
    "EpochSampler",
    "HomographyDataModule",
    "MegaDepthDataModule",
    "MixedDataModule",
    "PAIR_KEYS",
    "PairDataModule",
]

#: what the training step reads from a sample; a mix keeps only these, so that its sources batch together
PAIR_KEYS = ("image0", "image1", "points0", "points1", "valid")


class EpochSampler(DistributedSampler):
    """A shuffling sampler that passes every ``set_epoch`` on to its dataset, so the dataset redraws its pairs.

    It is a :class:`~torch.utils.data.DistributedSampler` so that Lightning keeps it under DDP (each rank takes its
    share of the indices; every rank's dataset draws the same pairs) instead of wrapping it in a sampler that would
    not pass the epoch on. Without an initialised process group it is a plain shuffling sampler over all indices.

    Args:
        dataset: a dataset with a ``set_epoch(epoch)`` method.
        shuffle: whether to visit the indices in a new random order every epoch.
        seed: the seed of the order.
    """

    def __init__(self, dataset: Dataset, shuffle: bool = True, seed: int = 0) -> None:
        distributed = torch.distributed.is_available() and torch.distributed.is_initialized()
        super().__init__(
            dataset,
            num_replicas=None if distributed else 1,
            rank=None if distributed else 0,
            shuffle=shuffle,
            seed=seed,
        )

    def set_epoch(self, epoch: int) -> None:
        super().set_epoch(epoch)
        self.dataset.set_epoch(epoch)


def _check_at_least(**options: tuple[float, float]) -> None:
    """Raise ``ValueError`` naming the first option whose value is below its minimum: ``name=(value, minimum)``."""
    for name, (value, minimum) in options.items():
        if value < minimum:
            raise ValueError(f"{name} must be >= {minimum:g}, got {value}")


def _check_images(paths: list) -> None:
    """Read the header of every image file, so that one that cannot be read fails now, by name, not mid-epoch."""
    for path in paths:
        image_size(path)


class PairDataModule(lightning.LightningDataModule):
    """The loaders every data module here shares (``crop_size`` and ``loss_stride`` kept for the training CLI's
    checks); subclasses say what their two datasets are in :meth:`datasets`."""

    def __init__(self, crop_size: int, loss_stride: int, batch_size: int, num_workers: int, seed: int) -> None:
        _check_at_least(
            crop_size=(crop_size, loss_stride), loss_stride=(loss_stride, 1), batch_size=(batch_size, 1),
            num_workers=(num_workers, 0),
        )  # fmt: skip
        super().__init__()
        self.crop_size = crop_size
        self.loss_stride = loss_stride
        self.batch_size = batch_size
        self.num_workers = num_workers
        self.seed = seed
        self.train_set: Dataset | None = None
        self.val_set: Dataset | None = None

    def datasets(self) -> tuple[Dataset, Dataset]:
        """The (training, validation) datasets, built once in :meth:`setup`."""
        raise NotImplementedError

    def setup(self, stage: str | None = None) -> None:
        if self.train_set is None:
            self.train_set, self.val_set = self.datasets()

    def train_dataloader(self) -> DataLoader:
        sampler = EpochSampler(self.train_set, shuffle=True, seed=self.seed)
        if self.trainer is not None:
            sampler.set_epoch(self.trainer.current_epoch)
        return DataLoader(
            self.train_set,
            batch_size=self.batch_size,
            sampler=sampler,
            num_workers=self.num_workers,
            persistent_workers=False,
        )

    def test_dataloader(self) -> DataLoader:
        """The validation pairs: held-out images (or scenes), fixed draws."""
        return self.val_dataloader()

    def predict_dataloader(self) -> DataLoader:
        return self.val_dataloader()

    def val_dataloader(self) -> DataLoader:
        return DataLoader(self.val_set, batch_size=self.batch_size, shuffle=False, num_workers=self.num_workers)


class HomographyDataModule(PairDataModule):
    """Homography pairs (:class:`~rdn_kornia.data.homography.HomographyPairDataset`) for training and validation.

    Without ``image_dir`` it uses the built-in photos' fixed split (:mod:`rdn_kornia.data.builtin`). With a folder,
    its images (found recursively) are split once: ``val_fraction`` of them, evenly spaced in sorted order, are
    the validation images, the others train. A corpus folder (``rdn-kornia corpus``, :mod:`rdn_kornia.data.corpus`)
    gives only its train-split photographs (:func:`~rdn_kornia.data.corpus.corpus_images`): its test photos, which
    the real-photo benchmark is made of, are never trained or validated on.

    Args:
        image_dir: a folder of photos, or ``None`` for the built-in photos.
        crop_size: the side of both views.
        loss_stride: the spacing of the anchor grid.
        batch_size: pairs per batch.
        num_workers: data loader worker processes.
        train_pairs: training pairs per epoch.
        val_pairs: validation pairs (the same every time).
        val_fraction: the share of a folder's images that validate.
        seed: the seed of all draws (validation stays at epoch 0, so its pairs are fixed).
        photometric: whether each view gets a random photometric change.
        illumination: the probability, per view, that the change is the strong one: exposure, gamma, colour cast,
            noise, blur, JPEG or night (:func:`~rdn_kornia.data.illumination.illumination_change`).
        max_angle_deg: see :func:`~rdn_kornia.data.homography.random_homography`.
        min_scale: the smallest zoom factor.
        max_scale: the largest zoom factor.
        perspective: see :func:`~rdn_kornia.data.homography.random_homography`.
        max_corner_shift: see :func:`~rdn_kornia.data.homography.random_homography`.
        max_translation: see :func:`~rdn_kornia.data.homography.random_homography`.
    """

    def __init__(
        self,
        image_dir: str | None = None,
        crop_size: int = 256,
        loss_stride: int = 8,
        batch_size: int = 1,
        num_workers: int = 0,
        train_pairs: int = 1000,
        val_pairs: int = 60,
        val_fraction: float = VAL_FRACTION,
        seed: int = 0,
        photometric: bool = True,
        illumination: float = 0.0,
        max_angle_deg: float = 30.0,
        min_scale: float = 0.7,
        max_scale: float = 1.4,
        perspective: float = 0.2,
        max_corner_shift: float = 0.05,
        max_translation: float = 0.1,
    ) -> None:
        super().__init__(crop_size, loss_stride, batch_size, num_workers, seed)
        _check_at_least(train_pairs=(train_pairs, 1), val_pairs=(val_pairs, 1))
        if not 0 < val_fraction < 1:
            raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
        self.save_hyperparameters()

    def datasets(self) -> tuple[HomographyPairDataset, HomographyPairDataset]:
        hp = self.hparams
        if hp.image_dir is None:
            train_images = [image for _, image in builtin_images("train")]
            val_images = [image for _, image in builtin_images("val")]
        else:
            paths = corpus_images(hp.image_dir) if is_corpus(hp.image_dir) else list_images(hp.image_dir)
            _check_images(paths)
            train_images, val_images = split_evenly(paths, hp.val_fraction, hp.image_dir)

        def dataset(images: list, pairs: int) -> HomographyPairDataset:
            return HomographyPairDataset(
                images,
                crop_size=hp.crop_size,
                loss_stride=hp.loss_stride,
                pairs_per_epoch=pairs,
                seed=hp.seed,
                photometric=hp.photometric,
                illumination=hp.illumination,
                max_angle_deg=hp.max_angle_deg,
                scale_range=(hp.min_scale, hp.max_scale),
                perspective=hp.perspective,
                max_corner_shift=hp.max_corner_shift,
                max_translation=hp.max_translation,
            )

        return dataset(train_images, hp.train_pairs), dataset(val_images, hp.val_pairs)


class MegaDepthDataModule(PairDataModule):
    """MegaDepth pairs (:class:`~rdn_kornia.data.megadepth.MegaDepthPairDataset`) for training and validation.

    Args:
        root: the MegaDepth root.
        train_scenes: a scene list file (D2-Net's ``train_scenes.txt``) or scene names.
        val_scenes: a scene list file (D2-Net's ``valid_scenes.txt``) or scene names.
        scene_info_dir: the folder of scene infos; default ``<root>/scene_info``.
        crop_size: the side of both crops.
        loss_stride: the spacing of the anchor grid.
        batch_size: pairs per batch.
        num_workers: data loader worker processes.
        pairs_per_scene: training pairs per scene and epoch.
        val_pairs_per_scene: validation pairs per scene (the same every time).
        min_overlap: the smallest overlap of a pair.
        max_overlap: the largest overlap of a pair.
        max_scale_ratio: the largest scale ratio of a pair (``inf``: no limit).
        max_depth_error: the depth consistency threshold in SfM units.
        seed: the seed of all draws (validation stays at epoch 0, so its pairs are fixed).
        skip_missing: warn about and skip missing or unreadable files instead of raising.
    """

    def __init__(
        self,
        root: str,
        train_scenes: str | list[str],
        val_scenes: str | list[str],
        scene_info_dir: str | None = None,
        crop_size: int = 256,
        loss_stride: int = 8,
        batch_size: int = 1,
        num_workers: int = 0,
        pairs_per_scene: int = 100,
        val_pairs_per_scene: int = 100,
        min_overlap: float = 0.5,
        max_overlap: float = 1.0,
        max_scale_ratio: float = math.inf,
        max_depth_error: float = 0.05,
        seed: int = 0,
        skip_missing: bool = False,
    ) -> None:
        super().__init__(crop_size, loss_stride, batch_size, num_workers, seed)
        _check_at_least(pairs_per_scene=(pairs_per_scene, 1), val_pairs_per_scene=(val_pairs_per_scene, 1))
        if not Path(root).is_dir():
            raise FileNotFoundError(f"MegaDepth root folder not found: {root}")
        self.save_hyperparameters()

    def datasets(self) -> tuple[MegaDepthPairDataset, MegaDepthPairDataset]:
        hp = self.hparams

        def dataset(scenes: str | list[str], pairs: int) -> MegaDepthPairDataset:
            return MegaDepthPairDataset(
                hp.root,
                scenes,
                scene_info_dir=hp.scene_info_dir,
                min_overlap=hp.min_overlap,
                max_overlap=hp.max_overlap,
                max_scale_ratio=hp.max_scale_ratio,
                pairs_per_scene=pairs,
                crop_size=hp.crop_size,
                loss_stride=hp.loss_stride,
                max_depth_error=hp.max_depth_error,
                seed=hp.seed,
                skip_missing=hp.skip_missing,
            )

        return dataset(hp.train_scenes, hp.pairs_per_scene), dataset(hp.val_scenes, hp.val_pairs_per_scene)


class _ConcatPairs(ConcatDataset):
    """Datasets one after the other, every sample cut to :data:`PAIR_KEYS`, ``set_epoch`` passed to each."""

    def set_epoch(self, epoch: int) -> None:
        for dataset in self.datasets:
            dataset.set_epoch(epoch)

    def __getitem__(self, index: int) -> dict:
        sample = super().__getitem__(index)
        return {key: sample[key] for key in PAIR_KEYS}


class MixedDataModule(PairDataModule):
    """The pairs of several data modules in one stream, for example rendered 3D scenes and homographies of photos.

    Each source keeps its own pairs per epoch (the mix is their ratio), its own validation pairs and its own
    ``seed`` for its draws; batches are drawn across all of them in the order of the mix's ``seed``. Batching and
    workers are the mix's: a source that sets ``batch_size`` or ``num_workers`` is refused.

    The sources are given as ``{"class_path": ..., "init_args": {...}}`` and built at :meth:`setup`, not by the
    training CLI: a data module built while LightningCLI builds the mix would record the mix's hyperparameters as
    its own.

    Args:
        sources: the data modules' classes and arguments (:class:`HomographyDataModule`,
            :class:`MegaDepthDataModule`), all with the same ``crop_size``, and with ``loss_stride``, so that their
            samples stack.
        loss_stride: the spacing of the anchor grid (the training CLI links it to the model's).
        batch_size: pairs per batch.
        num_workers: data loader worker processes.
        seed: the seed of the training order.

    Raises:
        ValueError: no sources, a source that is not one of this module's data modules, sources whose crop sizes
            differ, or one whose anchor stride is not ``loss_stride``.
    """

    def __init__(
        self,
        sources: list[dict],
        loss_stride: int = 8,
        batch_size: int = 1,
        num_workers: int = 0,
        seed: int = 0,
    ) -> None:
        if not sources:
            raise ValueError("MixedDataModule needs at least one source")
        arguments = [_source_arguments(source, index) for index, source in enumerate(sources)]
        crops = sorted({bound["crop_size"] for _, bound in arguments})
        if len(crops) > 1:
            raise ValueError(f"the sources' crop_size differ: {crops}; their samples must be the same size")
        strides = [bound["loss_stride"] for _, bound in arguments]
        if any(stride != loss_stride for stride in strides):
            raise ValueError(
                f"the sources' loss_stride {strides} must all be the mix's (and the model's) {loss_stride}"
            )
        super().__init__(crops[0], loss_stride, batch_size, num_workers, seed)
        self.save_hyperparameters()
        self._arguments = arguments

    def datasets(self) -> tuple[Dataset, Dataset]:
        pairs = [data_class(**bound).datasets() for data_class, bound in self._arguments]
        return _ConcatPairs([train for train, _ in pairs]), _ConcatPairs([val for _, val in pairs])


_SOURCES = {"HomographyDataModule": HomographyDataModule, "MegaDepthDataModule": MegaDepthDataModule}


def _source_arguments(source: dict, index: int) -> tuple[type, dict]:
    """The data module class that ``{"class_path": ..., "init_args": {...}}`` names and all its arguments, the
    defaults filled in; errors name ``sources[index]``."""
    if not isinstance(source, dict) or not isinstance(source.get("class_path"), str):
        raise ValueError(f"sources[{index}] must be {{'class_path': ..., 'init_args': {{...}}}}, got {source!r}")
    name = source["class_path"].rsplit(".", 1)[-1]
    if name not in _SOURCES or source["class_path"] not in (name, f"rdn_kornia.data.{name}", f"{__name__}.{name}"):
        raise ValueError(f"sources[{index}]: {source['class_path']} is not one of {sorted(_SOURCES)}")
    try:
        bound = inspect.signature(_SOURCES[name]).bind(**source.get("init_args", {}))
    except TypeError as error:
        raise ValueError(f"sources[{index}] ({name}): {error}") from error
    bound.apply_defaults()
    arguments = dict(bound.arguments)
    loader = sorted({"batch_size", "num_workers"} & set(source.get("init_args", {})))
    if loader:
        options = ", ".join(loader)
        raise ValueError(f"sources[{index}] ({name}) sets {options}: batching and workers are the mix's options")
    for key in ("crop_size", "loss_stride"):
        if not isinstance(arguments[key], int):
            raise ValueError(f"sources[{index}] ({name}): {key} must be an integer, got {arguments[key]!r}")
    return _SOURCES[name], arguments
