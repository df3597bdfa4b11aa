"""Images -> hloc's ``features.h5``, as Lightning ``predict`` so that DDP spreads it over processes, GPUs and nodes."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import h5py
import lightning as L
import numpy as np
import torch
from kornia.feature import get_laf_center
from lightning.pytorch.callbacks import BasePredictionWriter
from lightning.pytorch.utilities import rank_zero_only
from torch import nn
from torch.utils.data import DataLoader, Dataset

from ..geometry import scale_points
from ..image import image_size, list_images, read_image
from .h5 import (
    check_output,
    completed_names,
    merge_shards,
    new_shard,
    resume_shards,
    settings_json,
    shards,
    write_group,
)
from .lock import output_lock, remove_stale_lock

__all__ = ["FeatureExtraction", "ImageFolder", "ShardedFeatureWriter", "extract_features", "feature_settings"]


def feature_settings(feature: nn.Module) -> dict[str, Any]:
    """A feature's ``settings`` dict, what its outputs depend on (e.g. :attr:`~rdn_kornia.RDNFeature.settings`):
    stored in ``features.h5`` and compared when a run resumes, so that one file never mixes two features."""
    settings = getattr(feature, "settings", None)
    if not isinstance(settings, Mapping):
        raise TypeError(
            f"{type(feature).__name__} has no `settings` dict (what its outputs depend on), which extraction stores "
            "to refuse resuming with another feature"
        )
    return dict(settings)


class ImageFolder(Dataset):
    """Images of a folder by their relative names, each ``{'image', 'name', 'image_size'}`` (batch size 1).

    An unreadable image gives ``{'name', 'error'}`` instead of raising: :class:`FeatureExtraction` raises its one-line
    message in the main process, where a data-loader worker's exception would carry the worker's whole traceback.

    Args:
        root: the image folder.
        names: paths relative to ``root`` with ``'/'``.
        max_size: shrink images whose long side exceeds this (hloc's ``resize_max``); ``None`` keeps the size.

    Shape:
        - ``image``: :math:`(1, 3, H', W')` RGB in [0, 1], after resizing.
        - ``image_size``: ``(W, H)`` of the file on disk, int64.
    """

    def __init__(self, root: str | Path, names: Sequence[str], max_size: int | None = None) -> None:
        self.root = Path(root)
        self.names = list(names)
        self.max_size = max_size

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> dict[str, Any]:
        name = self.names[index]
        try:
            image = read_image(self.root / name, self.max_size)
            width, height = image_size(self.root / name)
        except (OSError, ValueError) as error:
            return {"name": name, "error": str(error)}
        return {"image": image, "name": name, "image_size": torch.tensor([width, height], dtype=torch.int64)}


def _one(items: list[dict[str, Any]]) -> dict[str, Any]:
    """The collate function of batch size 1: the item itself, already batched by the reader."""
    return items[0]


class FeatureExtraction(L.LightningModule):
    """A ``LightningModule`` whose ``predict_step`` gives hloc's features of one image.

    Keypoints are mapped back to the original image with hloc's rule ``(kp + 0.5) * original / resized - 0.5``
    per axis, so they are pixel-centre coordinates of the file on disk whatever the resizing.
    """

    def __init__(self, feature: nn.Module) -> None:
        super().__init__()
        self.feature = feature
        self.allow_zero_length_dataloader_with_multiple_devices = True  # a resumed run may have nothing left

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> dict[str, Any]:
        if "error" in batch:
            raise ValueError(batch["error"])
        image = batch["image"]
        lafs, responses, descriptors = self.feature(image)
        original = batch["image_size"].to(lafs.dtype)
        scale = original / lafs.new_tensor([image.shape[-1], image.shape[-2]])
        return {
            "name": batch["name"],
            "keypoints": scale_points(get_laf_center(lafs)[0], scale),
            "descriptors": descriptors[0].T,
            "scores": responses[0],
            "image_size": batch["image_size"],
            "uncertainty": scale.mean(),  # hloc: the detector's noise (1 px) times the mean scale
        }


class ShardedFeatureWriter(BasePredictionWriter):
    """Appends each rank's features to its shard (:func:`~rdn_kornia.hloc.h5.shard_path`), merged into ``output`` at
    the end with :func:`~rdn_kornia.hloc.h5.merge_shards`.

    At ``setup`` rank 0 merges the shards an interrupted run left behind (with ``overwrite`` it deletes them); at
    ``teardown``, after a barrier, it merges this run's shards (with ``overwrite``, without the old output). An image
    predicted twice (a sampler that pads with duplicates) is written once. After an exception the shards stay for the
    next run to merge. Its caller holds the output's lock (:func:`~rdn_kornia.hloc.lock.output_lock`) for
    ``predict``, as :func:`extract_features` does, so that the shards it merges are never those of a live run.

    Args:
        output: the features file.
        settings: the extraction settings as a JSON string, stored on the output and every shard.
        float16: store float arrays as float16 (hloc's ``as_half``).
        overwrite: replace ``output`` instead of completing it.
    """

    def __init__(self, output: str | Path, settings: str, float16: bool = False, overwrite: bool = False) -> None:
        super().__init__(write_interval="batch")
        self.output = Path(output)
        self.settings = settings
        self.float16 = float16
        self.overwrite = overwrite
        self._file: h5py.File | None = None

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if trainer.is_global_zero:
            resume_shards(self.output, self.settings, self.overwrite)
        trainer.strategy.barrier("rdn_kornia_shards_ready")
        self._file = new_shard(self.output, trainer.global_rank, self.settings)

    def write_on_batch_end(
        self,
        trainer: L.Trainer,
        pl_module: L.LightningModule,
        prediction: dict[str, Any],
        batch_indices: Sequence[int] | None,
        batch: Any,
        batch_idx: int,
        dataloader_idx: int,
    ) -> None:
        assert self._file is not None
        if prediction["name"] in self._file:
            return
        arrays = {}
        for key in ("keypoints", "descriptors", "scores", "image_size"):
            value = prediction[key].detach().cpu().numpy()
            arrays[key] = value.astype(np.float16) if self.float16 and value.dtype == np.float32 else value
        uncertainty = np.float32(prediction["uncertainty"].item())
        write_group(self._file, prediction["name"], arrays, {"keypoints": {"uncertainty": uncertainty}})

    def on_exception(self, trainer: L.Trainer, pl_module: L.LightningModule, exception: BaseException) -> None:
        self._close()

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self._file is None:
            return
        self._close()
        trainer.strategy.barrier("rdn_kornia_shards_written")
        if trainer.is_global_zero:
            merge_shards(self.output, shards(self.output), self.settings, keep_output=not self.overwrite)
        trainer.strategy.barrier("rdn_kornia_shards_merged")  # the output is complete when any rank returns

    def _close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def extract_features(
    image_dir: str | Path,
    output: str | Path,
    feature: nn.Module,
    *,
    max_size: int | None = 1024,
    float16: bool = False,
    overwrite: bool = False,
    num_workers: int = 0,
    progress: bool = True,
    **trainer_kwargs: Any,
) -> Path:
    """Write hloc's ``features.h5`` for every image under ``image_dir`` (recursively), as Lightning ``predict``.

    Images already in ``output`` are skipped and never rewritten; an ``output`` written with other settings, or not
    by rdn-kornia, is refused unless ``overwrite``, which starts afresh. The output is replaced in one step at the
    end, so a kill at any moment loses nothing that the next run does not redo. A second run on a live ``output``
    refuses (:func:`~rdn_kornia.hloc.lock.output_lock`). Under ``strategy='ddp'`` Lightning runs this script once
    per process: every process must reach this call with the same arguments.

    Args:
        image_dir: the image folder; names are paths relative to it with ``'/'``.
        output: the features file to write or complete.
        feature: a kornia ``LocalFeature``-like module, ``lafs (1, N, 2, 3), responses (1, N), descriptors
            (1, N, D) = feature(image (1, 3, H, W))``, with a ``settings`` dict (e.g. :class:`~rdn_kornia.RDNFeature`).
        max_size: shrink images whose long side exceeds this before extraction (hloc's ``resize_max``); ``None``
            keeps their size.
        float16: store float arrays as float16 (hloc's ``as_half``).
        overwrite: replace an existing ``output``.
        num_workers: image-decoding workers per process.
        progress: show Lightning's progress bar.
        trainer_kwargs: ``lightning.Trainer`` arguments: ``accelerator``, ``devices``, ``strategy``, ``num_nodes``.

    Returns:
        ``output``.
    """
    if max_size is not None and max_size < 1:
        raise ValueError(f"max_size must be a positive number of pixels or None (keep sizes), got {max_size}")
    image_dir, output = Path(image_dir), Path(output)
    names = [path.relative_to(image_dir).as_posix() for path in list_images(image_dir)]
    settings = settings_json({"feature": feature_settings(feature), "max_size": max_size, "float16": float16})
    nothing = f"all {len(names)} images of {image_dir} are in {output}: nothing to extract"
    if not overwrite and not shards(output) and set(names) <= set(check_output(output, settings, "features")):
        remove_stale_lock(output)  # a run killed after its merge, before it let go of the lock, left it
        _say(nothing)
        return output
    output.parent.mkdir(parents=True, exist_ok=True)
    trainer = L.Trainer(
        logger=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        enable_progress_bar=progress,
        default_root_dir=output.parent,
        callbacks=[ShardedFeatureWriter(output, settings, float16, overwrite)],
        **trainer_kwargs,
    )
    # the trainer knows this process's rank: global rank zero holds the lock from before it reads the output and its
    # shards until the merge of predict's teardown is in place; the other ranks read only
    with output_lock(output) if trainer.is_global_zero else nullcontext():
        done = set() if overwrite else completed_names(output, settings, "features")
        todo = [name for name in names if name not in done]
        leftovers = [] if overwrite else shards(output)
        if not todo and not leftovers:  # a run that ended meanwhile did it all
            _say(nothing)
            return output
        merging = f", merging {len(leftovers)} shard(s) of an interrupted run" if leftovers else ""
        _say(f"extracting {len(todo)} of {len(names)} images of {image_dir} into {output}{merging}")
        if 0 < len(todo) < trainer.world_size:  # Lightning's sampler wants >= 1 image per rank: repeats written once
            todo = (todo * trainer.world_size)[: trainer.world_size]
        dataset = ImageFolder(image_dir, todo, max_size)
        loader = DataLoader(dataset, batch_size=1, num_workers=num_workers, collate_fn=_one)
        trainer.predict(FeatureExtraction(feature), loader, return_predictions=False)
    return output


@rank_zero_only
def _say(message: str) -> None:
    print(message, flush=True)
