"""Export to hloc: ``features.h5`` from an image folder and ``matches.h5`` from a pairs file, in hloc's layout.

hloc's pipelines (Aachen Day-Night localisation, SfM) read these files without a patch:

- ``features.h5``: one group per image path relative to the image folder (``'/'`` in a name makes nested groups),
  holding ``keypoints`` :math:`(N, 2)` in pixel-centre coordinates of the *original* image (the centre of the
  top-left pixel is (0, 0); ``keypoints.attrs['uncertainty']`` as hloc writes it), ``descriptors`` :math:`(D, N)`
  (transposed), ``scores`` :math:`(N)` and ``image_size`` ``(W, H)`` of the original image. Float arrays are
  float32, or float16 with ``float16=True`` (hloc's ``as_half``).
- ``matches.h5``: a group ``names_to_pair(name0, name1)`` per pair with ``matches0`` :math:`(N_0)` (index into
  image 1, -1 unmatched; int16 as hloc writes it, int32 when image 1 has more keypoints than int16 can index) and
  ``matching_scores0`` :math:`(N_0)` float16 (cosine similarity of the matched descriptors, 0 unmatched).

Extraction runs as Lightning ``predict``, so ``devices`` / ``strategy='ddp'`` / ``num_nodes`` spread it over
processes, GPUs and nodes; each rank writes ``<output>.rank<R>.h5`` beside the output and rank 0 merges the shards
at the end (with several nodes the output folder must be shared). Both steps resume: what is in the output is
kept and skipped, shards left by an interrupted run are merged first, and an output written with other settings is
refused unless ``overwrite`` (which starts fresh).

Examples:
    rdn-kornia extract --image-dir images/ --output feats-rdn-r1024.h5 --weights rdn.ckpt
    rdn-kornia extract --image-dir images/ --output feats.h5 --weights rdn.ckpt --devices 4 --strategy ddp
    rdn-kornia match-pairs --features feats.h5 --pairs pairs.txt --output matches.h5 --matcher mnn
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import lightning as L
import numpy as np
import torch
import torch.nn.functional as F
from kornia.feature import DescriptorMatcher, get_laf_center
from lightning.pytorch.callbacks import BasePredictionWriter
from lightning.pytorch.utilities import rank_zero_only
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from .data import list_images, read_image
from .feature import GRID_STRIDE, MAX_KEYPOINTS, RDNFeature

__all__ = [
    "FeatureExtraction",
    "ImageFolder",
    "ShardedFeatureWriter",
    "add_extract_arguments",
    "add_match_pairs_arguments",
    "build_feature",
    "extract_features",
    "list_h5_names",
    "main",
    "match_pairs",
    "names_to_pair",
    "read_pairs",
    "resize_max_side",
    "run_extract",
    "run_match_pairs",
]

SETTINGS_ATTR = "rdn_kornia_settings"  # a root attribute: hloc only visits datasets, so it never sees it
_INT16_MAX = int(np.iinfo(np.int16).max)


# ----------------------------------------------------------------------------------------------------------------
# hloc's naming rules and h5 helpers
# ----------------------------------------------------------------------------------------------------------------


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's key of a pair in ``matches.h5``: each name with ``'/'`` replaced by ``'-'``, joined by ``'/'``.

    Example:
        >>> names_to_pair("db/a.jpg", "query/day/b.jpg")
        'db-a.jpg/query-day-b.jpg'
    """
    return f"{name0.replace('/', '-')}/{name1.replace('/', '-')}"


def list_h5_names(file: h5py.File) -> list[str]:
    """The names of the groups that hold datasets (hloc's ``list_h5_names``), sorted: the images of a features file."""
    names: set[str] = set()

    def visit(_: str, item: h5py.HLObject) -> None:
        if isinstance(item, h5py.Dataset):
            names.add(item.parent.name.strip("/"))

    file.visititems(visit)
    return sorted(names)


def _open_h5(path: Path, mode: str) -> h5py.File:
    """``h5py.File`` with errors that name the file (h5py's own say only "unable to open file")."""
    if mode == "r" and not path.is_file():
        raise FileNotFoundError(f"HDF5 file not found: {path}")
    try:
        return h5py.File(path, mode)
    except OSError as error:
        raise ValueError(f"cannot read {path} as an HDF5 file ({error}): corrupt, or open elsewhere?") from error


def _refuse_other_settings(file: h5py.File, path: Path, settings: str, what: str) -> None:
    """Resuming appends to ``file``: refuse when it holds results computed with other settings."""
    stored = file.attrs.get(SETTINGS_ATTR)
    if stored is None and not list_h5_names(file):
        return
    if stored != settings:
        raise FileExistsError(
            f"{path} holds {what} written with other settings ({stored if stored is not None else 'unknown'}); "
            f"this run asks for {settings}. Pass --overwrite (overwrite=True) to start it afresh, or choose another "
            "output"
        )


# ----------------------------------------------------------------------------------------------------------------
# extract: images -> features.h5
# ----------------------------------------------------------------------------------------------------------------


def resize_max_side(image: torch.Tensor, resize_max: int | None) -> torch.Tensor:
    """Shrink an image :math:`(C, H, W)` so its long side is ``resize_max``, with hloc's size rule; never enlarge."""
    height, width = image.shape[-2:]
    if not resize_max or max(height, width) <= resize_max:
        return image
    scale = resize_max / max(height, width)
    size = (max(1, int(round(height * scale))), max(1, int(round(width * scale))))
    return F.interpolate(image[None], size=size, mode="area")[0]


class ImageFolder(Dataset):
    """Images of a folder by their relative names, each ``{'image', 'name', 'original_size'}``.

    Args:
        root: the image folder.
        names: paths relative to ``root`` with ``'/'``.
        resize_max: shrink images whose long side exceeds this (hloc's ``resize_max``); ``None`` keeps the size.

    Shape:
        - ``image``: :math:`(3, H', W')` RGB in [0, 1], after resizing.
        - ``original_size``: ``(W, H)`` before resizing, int64.
    """

    def __init__(self, root: str | Path, names: Sequence[str], resize_max: int | None = None) -> None:
        self.root = Path(root)
        self.names = list(names)
        self.resize_max = resize_max

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> dict[str, Any]:
        name = self.names[index]
        image = read_image(self.root / name)
        height, width = image.shape[-2:]
        return {
            "image": resize_max_side(image, self.resize_max),
            "name": name,
            "original_size": torch.tensor([width, height], dtype=torch.int64),
        }


class FeatureExtraction(L.LightningModule):
    """A ``LightningModule`` whose ``predict_step`` gives hloc's features of one image (batch size 1).

    Keypoints are mapped back to the original image with hloc's rule ``(kp + 0.5) * original / resized - 0.5``
    per axis, so they are pixel-centre coordinates of the file on disk whatever the resizing.
    """

    def __init__(self, feature: RDNFeature) -> None:
        super().__init__()
        self.feature = feature
        self.allow_zero_length_dataloader_with_multiple_devices = True  # a resumed run may have nothing left

    def predict_step(self, batch: dict[str, Any], batch_idx: int) -> dict[str, Any]:
        image = batch["image"]
        if image.shape[0] != 1:
            raise ValueError(f"extraction runs with batch size 1 (images differ in size), got {tuple(image.shape)}")
        lafs, responses, descriptors = self.feature(image)
        original_size = batch["original_size"][0]
        scale = original_size.to(lafs.dtype) / lafs.new_tensor([image.shape[-1], image.shape[-2]])
        keypoints = (get_laf_center(lafs)[0] + 0.5) * scale - 0.5
        return {
            "name": batch["name"][0],
            "keypoints": keypoints,
            "descriptors": descriptors[0].T,
            "scores": responses[0],
            "image_size": original_size,
            "uncertainty": scale.mean(),  # hloc: the detector's noise (1 px) times the mean scale
        }


def _shards(output: Path) -> list[Path]:
    return sorted(output.parent.glob(f"{output.name}.rank*.h5"))


def _merge_shards(output: Path, shards: Sequence[Path], settings: str) -> None:
    """Copy every image of ``shards`` that ``output`` lacks into it (the first copy wins), then delete the shards."""
    with _open_h5(output, "a") as target:
        target.attrs[SETTINGS_ATTR] = settings
        for shard in shards:
            try:
                source = h5py.File(shard, "r")
            except OSError as error:  # killed while writing: its images were not counted as done, so they are redone
                print(f"discarding unreadable shard {shard} of an interrupted run ({error})")
                shard.unlink()
                continue
            with source:
                for name in list_h5_names(source):
                    if name not in target:
                        source.copy(source[name], target, name=name)
            shard.unlink()


class ShardedFeatureWriter(BasePredictionWriter):
    """Writes each rank's features to ``<output>.rank<R>.h5`` and merges the shards into ``output`` at the end.

    At ``setup`` rank 0 merges shards an interrupted run left behind (or, with ``overwrite``, deletes them and the
    output); at ``teardown``, after a barrier, it merges this run's shards. An image predicted twice (a sampler that
    pads with duplicates) is written once.

    Args:
        output: the features file.
        settings: the extraction settings as a JSON string, stored on the output and every shard.
        float16: store float arrays as float16 (hloc's ``as_half``).
        overwrite: delete ``output`` and all shards at ``setup``.
    """

    def __init__(self, output: str | Path, settings: str, float16: bool = False, overwrite: bool = False) -> None:
        super().__init__(write_interval="batch")
        self.output = Path(output)
        self.settings = settings
        self.float16 = float16
        self.overwrite = overwrite
        self._file: h5py.File | None = None

    def shard(self, rank: int) -> Path:
        return self.output.with_name(f"{self.output.name}.rank{rank}.h5")

    def setup(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        if trainer.is_global_zero:
            if self.overwrite:
                for path in [self.output, *_shards(self.output)]:
                    path.unlink(missing_ok=True)
            elif _shards(self.output):
                _merge_shards(self.output, _shards(self.output), self.settings)
        trainer.strategy.barrier("rdn_kornia_shards_ready")
        self._file = h5py.File(self.shard(trainer.global_rank), "w")
        self._file.attrs[SETTINGS_ATTR] = self.settings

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
        name = prediction["name"]
        if name in self._file:
            return
        group = self._file.create_group(name)
        for key in ("keypoints", "descriptors", "scores", "image_size"):
            value = prediction[key].detach().cpu().numpy()
            if self.float16 and value.dtype == np.float32:
                value = value.astype(np.float16)
            group.create_dataset(key, data=value)
        group["keypoints"].attrs["uncertainty"] = np.float32(prediction["uncertainty"].item())
        self._file.flush()  # what is flushed survives a crash: the next run merges it

    def teardown(self, trainer: L.Trainer, pl_module: L.LightningModule, stage: str) -> None:
        if self._file is None:
            return
        self._file.close()
        self._file = None
        trainer.strategy.barrier("rdn_kornia_shards_written")
        if trainer.is_global_zero:
            _merge_shards(self.output, _shards(self.output), self.settings)
        trainer.strategy.barrier("rdn_kornia_shards_merged")  # the output is complete when any rank returns


def build_feature(
    weights: str | Path | None = None,
    random_init: int | None = None,
    stride: int = GRID_STRIDE,
    max_keypoints: int | None = MAX_KEYPOINTS,
) -> RDNFeature:
    """RDN with the shipped weights or a checkpoint's, or (``random_init=mchan``) an untrained one, seeded so that
    every process builds the same, with a printed warning."""
    if random_init is None:
        return RDNFeature.from_pretrained(weights, stride=stride, max_keypoints=max_keypoints)
    mchan = random_init
    _say(f"using an untrained RDN (mchan={mchan}); its descriptors are not meaningful")
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        return RDNFeature(stride=stride, max_keypoints=max_keypoints, mchan=mchan).eval()


def _settings(feature: RDNFeature, resize_max: int | None, float16: bool) -> str:
    """What the features depend on, as canonical JSON: the weights' digest, the grid, the resizing, the dtype."""
    digest = hashlib.sha256()
    for key, value in sorted(feature.descriptor.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    detector = feature.detector
    settings = {
        "weights_sha256": digest.hexdigest()[:16],
        "rdn": feature.descriptor.rdn.config,
        "stride": detector.stride,
        "border": detector.border,
        "max_keypoints": detector.max_keypoints,
        "resize_max": resize_max or None,
        "float16": float16,
    }
    return json.dumps(settings, sort_keys=True)


def _completed_names(output: Path, settings: str) -> set[str]:
    """Images already in ``output`` or in shards of an interrupted run; refuses files with other settings."""
    done: set[str] = set()
    if output.exists():
        with _open_h5(output, "r") as file:
            _refuse_other_settings(file, output, settings, "features")
            done.update(list_h5_names(file))
    for shard in _shards(output):
        try:
            file = h5py.File(shard, "r")
        except OSError:
            continue  # unreadable: rank 0 discards it at setup and its images are extracted again
        with file:
            _refuse_other_settings(file, shard, settings, "features of an interrupted run")
            done.update(list_h5_names(file))
    return done


def extract_features(
    image_dir: str | Path,
    output: str | Path,
    feature: RDNFeature | None = None,
    *,
    weights: str | Path | None = None,
    random_init: int | None = None,
    stride: int = GRID_STRIDE,
    max_keypoints: int | None = MAX_KEYPOINTS,
    resize_max: int | None = 1024,
    float16: bool = False,
    overwrite: bool = False,
    num_workers: int = 0,
    **trainer_kwargs: Any,
) -> Path:
    """Write hloc's ``features.h5`` for every image under ``image_dir`` (recursively), as Lightning ``predict``.

    Images already in ``output`` are skipped and never rewritten; an ``output`` written with other settings is
    refused unless ``overwrite``, which starts afresh. Under ``strategy='ddp'`` Lightning runs this script once per
    process: every process must reach this call with the same arguments.

    Args:
        image_dir: the image folder; names are paths relative to it with ``'/'``.
        output: the features file to write or complete.
        feature: the feature to run; by default :func:`build_feature` of ``weights`` (``None``: the shipped ones),
            ``random_init``, ``stride`` and ``max_keypoints``.
        resize_max: shrink images whose long side exceeds this before extraction; ``None`` or 0 keeps them.
        float16: store float arrays as float16 (hloc's ``as_half``).
        overwrite: replace an existing ``output``.
        num_workers: image-decoding workers per process.
        trainer_kwargs: ``lightning.Trainer`` arguments: ``accelerator``, ``devices``, ``strategy``, ``num_nodes``.

    Returns:
        ``output``.
    """
    image_dir, output = Path(image_dir), Path(output)
    names = [path.relative_to(image_dir).as_posix() for path in list_images(image_dir)]
    if feature is None:
        feature = build_feature(weights, random_init, stride, max_keypoints)
    settings = _settings(feature, resize_max, float16)
    done = set() if overwrite else _completed_names(output, settings)
    todo = [name for name in names if name not in done]
    leftovers = [] if overwrite else _shards(output)
    if not todo and not overwrite and not leftovers:
        _say(f"all {len(names)} images of {image_dir} are in {output}: nothing to extract")
        return output
    merging = f", merging {len(leftovers)} shard(s) of an interrupted run" if leftovers else ""
    _say(f"extracting {len(todo)} of {len(names)} images of {image_dir} into {output}{merging}")
    output.parent.mkdir(parents=True, exist_ok=True)
    trainer = L.Trainer(
        logger=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        default_root_dir=output.parent,
        callbacks=[ShardedFeatureWriter(output, settings, float16, overwrite)],
        **trainer_kwargs,
    )
    if 0 < len(todo) < trainer.world_size:  # Lightning's sampler wants >= 1 image per rank: repeats are written once
        todo = (todo * trainer.world_size)[: trainer.world_size]
    loader = DataLoader(ImageFolder(image_dir, todo, resize_max), batch_size=1, num_workers=num_workers)
    trainer.predict(FeatureExtraction(feature), loader, return_predictions=False)
    return output


@rank_zero_only
def _say(message: str) -> None:
    print(message, flush=True)


# ----------------------------------------------------------------------------------------------------------------
# match-pairs: features.h5 + pairs.txt -> matches.h5
# ----------------------------------------------------------------------------------------------------------------


def read_pairs(path: str | Path) -> list[tuple[str, str]]:
    """Pairs of image names from lines ``name0 name1`` (blank lines and ``#`` comments skipped)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pairs file not found: {path}")
    pairs = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 2:
            raise ValueError(f"{path}:{number}: expected 'name0 name1', got {line!r}")
        pairs.append((fields[0], fields[1]))
    return pairs


def _new_pairs(pairs: Sequence[tuple[str, str]], done: h5py.File) -> list[tuple[str, str]]:
    """hloc's rule: a pair is matched once whatever its order, and pairs already in ``done`` are skipped."""
    seen: set[tuple[str, str]] = set()
    todo = []
    for name0, name1 in pairs:
        if (name0, name1) in seen or (name1, name0) in seen:
            continue
        seen.add((name0, name1))
        if names_to_pair(name0, name1) not in done and names_to_pair(name1, name0) not in done:
            todo.append((name0, name1))
    return todo


def _descriptors(features: h5py.File, path: Path, name: str, device: torch.device) -> torch.Tensor:
    group = features[name]
    if "descriptors" not in group:
        raise ValueError(f"{path}: image {name!r} has no 'descriptors' dataset")
    return torch.from_numpy(group["descriptors"][()]).to(device, torch.float32).T


@torch.inference_mode()
def match_pairs(
    features: str | Path,
    pairs: str | Path,
    output: str | Path,
    matcher: str = "mnn",
    threshold: float = 0.9,
    overwrite: bool = False,
    device: str | torch.device | None = None,
) -> Path:
    """Match the descriptors of ``features`` for every pair of ``pairs`` into hloc's ``matches.h5``.

    Pairs already in ``output`` (in either order) are skipped; an ``output`` written with another matcher or
    features file is refused unless ``overwrite``, which starts afresh.

    Args:
        features: hloc's ``features.h5`` (from :func:`extract_features` or any hloc extractor).
        pairs: lines ``name0 name1``.
        output: the matches file to write or complete.
        matcher: ``'mnn'`` (mutual nearest neighbours) or ``'smnn'`` (mutual and ratio test), kornia's
            ``DescriptorMatcher``.
        threshold: the ratio threshold of ``'smnn'``.
        overwrite: replace an existing ``output``.
        device: where to match; CUDA when available by default.

    Returns:
        ``output``.
    """
    if matcher not in ("mnn", "smnn"):
        raise ValueError(f"matcher must be 'mnn' or 'smnn', got {matcher!r}")
    features, output = Path(features), Path(output)
    if output.resolve() == features.resolve():
        raise ValueError(f"the matches output {output} is the features file: choose another --output")
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    pair_list = read_pairs(pairs)
    match = DescriptorMatcher(matcher, threshold)
    with _open_h5(features, "r") as feature_file:
        available = set(list_h5_names(feature_file))
        missing = sorted({name for pair in pair_list for name in pair} - available)
        if missing:
            shown = ", ".join(repr(name) for name in missing[:5]) + (" ..." if len(missing) > 5 else "")
            raise ValueError(f"{features} has no features for {len(missing)} image(s) named in {pairs}: {shown}")
        settings = json.dumps(
            {
                "matcher": matcher,
                "threshold": threshold if matcher == "smnn" else None,
                "features": feature_file.attrs.get(SETTINGS_ATTR),
            },
            sort_keys=True,
        )
        if overwrite:
            output.unlink(missing_ok=True)
        output.parent.mkdir(parents=True, exist_ok=True)
        with _open_h5(output, "a") as match_file:
            _refuse_other_settings(match_file, output, settings, "matches")
            match_file.attrs[SETTINGS_ATTR] = settings
            todo = _new_pairs(pair_list, match_file)
            print(f"matching {len(todo)} of {len(pair_list)} pairs of {pairs} into {output}")
            for name0, name1 in tqdm(todo, desc="match-pairs"):
                desc0 = _descriptors(feature_file, features, name0, device)
                desc1 = _descriptors(feature_file, features, name1, device)
                _, indices = match(desc0, desc1)
                index_dtype = np.int16 if len(desc1) <= _INT16_MAX else np.int32
                matches0 = np.full(len(desc0), -1, dtype=index_dtype)
                scores0 = np.zeros(len(desc0), dtype=np.float16)
                if len(indices):
                    similarity = (desc0[indices[:, 0]] * desc1[indices[:, 1]]).sum(-1)
                    matches0[indices[:, 0].cpu().numpy()] = indices[:, 1].cpu().numpy()
                    scores0[indices[:, 0].cpu().numpy()] = similarity.cpu().numpy()
                group = match_file.create_group(names_to_pair(name0, name1))
                group.create_dataset("matches0", data=matches0)
                group.create_dataset("matching_scores0", data=scores0)
    return output


# ----------------------------------------------------------------------------------------------------------------
# command line
# ----------------------------------------------------------------------------------------------------------------


def _devices(value: str) -> int | str:
    return int(value) if value.isdigit() else value


def add_extract_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--image-dir", required=True, help="image folder, searched recursively")
    parser.add_argument("--output", required=True, help="hloc features file (.h5) to write or complete")
    parser.add_argument("--weights", help="an RDN checkpoint (.ckpt of a fit, or an exported .pt); default: shipped")
    parser.add_argument("--random-init", type=int, metavar="MCHAN", help="an untrained RDN of this width instead")
    parser.add_argument("--stride", type=int, default=GRID_STRIDE, help="grid spacing in pixels (of the resized image)")
    parser.add_argument(
        "--max-keypoints", type=int, default=MAX_KEYPOINTS, help="at most this many keypoints per image (wider grid)"
    )
    parser.add_argument("--resize-max", type=int, default=1024, help="shrink the long side to this; 0 keeps sizes")
    parser.add_argument("--float16", action="store_true", help="store keypoints, descriptors, scores as float16")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --output instead of resuming")
    parser.add_argument("--num-workers", type=int, default=2, help="image-decoding workers per process")
    parser.add_argument("--accelerator", default="auto", help="cpu, gpu, auto ... (Lightning)")
    parser.add_argument("--devices", type=_devices, default=1, help="devices per node (Lightning): 2, auto, 0,1")
    parser.add_argument("--strategy", default="auto", help="auto or ddp (Lightning)")
    parser.add_argument("--num-nodes", type=int, default=1, help="nodes (Lightning); the output folder must be shared")


def run_extract(args: argparse.Namespace) -> int:
    extract_features(
        args.image_dir,
        args.output,
        weights=args.weights,
        random_init=args.random_init,
        stride=args.stride,
        max_keypoints=args.max_keypoints,
        resize_max=args.resize_max,
        float16=args.float16,
        overwrite=args.overwrite,
        num_workers=args.num_workers,
        accelerator=args.accelerator,
        devices=args.devices,
        strategy=args.strategy,
        num_nodes=args.num_nodes,
    )
    return 0


def add_match_pairs_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--features", required=True, help="hloc features file (.h5)")
    parser.add_argument("--pairs", required=True, help="text file of 'name0 name1' lines")
    parser.add_argument("--output", required=True, help="hloc matches file (.h5) to write or complete")
    parser.add_argument("--matcher", choices=("mnn", "smnn"), default="mnn")
    parser.add_argument("--threshold", type=float, default=0.9, help="ratio threshold of smnn")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing --output instead of resuming")
    parser.add_argument("--device", help="cpu, cuda, cuda:1 ... (default: cuda when available)")


def run_match_pairs(args: argparse.Namespace) -> int:
    match_pairs(args.features, args.pairs, args.output, args.matcher, args.threshold, args.overwrite, args.device)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rdn_kornia.export extract|match-pairs ...`` (the same as ``rdn-kornia extract|match-pairs``)."""
    parser = argparse.ArgumentParser(prog="python -m rdn_kornia.export", description=__doc__.split("\n\n")[0])
    commands = parser.add_subparsers(dest="command", required=True)
    add_extract_arguments(commands.add_parser("extract", help="features.h5 of an image folder"))
    add_match_pairs_arguments(commands.add_parser("match-pairs", help="matches.h5 of a pairs file"))
    args = parser.parse_args(argv)
    return {"extract": run_extract, "match-pairs": run_match_pairs}[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
