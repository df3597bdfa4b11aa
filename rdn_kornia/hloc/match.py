"""``features.h5`` + a pairs file -> hloc's ``matches.h5``; :func:`match_descriptors` matches one pair."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from contextlib import ExitStack
from pathlib import Path

import h5py
import numpy as np
import torch
from kornia.feature import DescriptorMatcher
from tqdm import tqdm

from ..matching import RATIO_MODES, descriptor_matcher
from .h5 import (
    SETTINGS_ATTR,
    completed_names,
    list_h5_names,
    merge_shards,
    names_to_pair,
    new_shard,
    open_h5,
    resume_shards,
    settings_json,
    shard_path,
    write_group,
)
from .lock import output_lock

__all__ = ["check_image_name", "match_descriptors", "match_pairs", "read_pairs", "unique_pairs"]

_INT16_MAX = int(np.iinfo(np.int16).max)


def read_pairs(path: str | Path) -> list[tuple[str, str]]:
    """Pairs of image names from lines ``name0 name1`` (blank lines and ``#`` comments skipped).

    Refuses what is not a regular UTF-8 text file (a FIFO, a folder, binary data) and names that do not stay inside
    the image folder (:func:`check_image_name`), each naming the file and the line.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"pairs file not found: {path}")
    if not path.is_file():
        raise ValueError(f"pairs file {path} is not a regular file (a FIFO, a folder or a device?)")
    try:
        text = path.read_bytes().decode()
    except UnicodeDecodeError as error:
        raise ValueError(f"pairs file {path} is not UTF-8 text (byte {error.start}: {error.reason})") from None
    pairs = []
    for number, line in enumerate(text.splitlines(), start=1):
        if "\0" in line:
            raise ValueError(f"{path}:{number}: a NUL byte: the pairs file is binary, not 'name0 name1' lines")
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = line.split()
        if len(fields) != 2:
            raise ValueError(f"{path}:{number}: expected 'name0 name1', got {line!r}")
        for name in fields:
            check_image_name(name, f"{path}:{number}")
        pairs.append((fields[0], fields[1]))
    return pairs


def check_image_name(name: str, where: str) -> None:
    """Refuse an image name that is not a path inside the image folder as :func:`~rdn_kornia.hloc.extract_features`
    writes it: relative, with ``'/'``, without ``'.'``, ``'..'`` or empty parts (``where`` starts the message).

    Example:
        >>> check_image_name("db/a.jpg", "pairs.txt:1")
        >>> check_image_name("../a.jpg", "pairs.txt:1")
        Traceback (most recent call last):
        ValueError: pairs.txt:1: image name '../a.jpg' leaves the image folder or is not in its normal form (names \
are relative paths with '/', without '.', '..' or empty parts)
    """
    if any(part in ("", ".", "..") for part in name.split("/")):
        raise ValueError(
            f"{where}: image name {name!r} leaves the image folder or is not in its normal form (names are relative "
            "paths with '/', without '.', '..' or empty parts)"
        )


def unique_pairs(pairs: Iterable[tuple[str, str]], source: str | Path) -> list[tuple[str, str]]:
    """Each pair once whatever its order (hloc's rule), in first-seen order; refuses two pairs of ``source`` that
    hloc's :func:`~rdn_kornia.hloc.names_to_pair` maps to one ``matches.h5`` key, in either order (``'q/x.jpg'`` and
    ``'q-x.jpg'``): one group would be written for both, or found for the other.

    Example:
        >>> unique_pairs([("a.jpg", "b.jpg"), ("b.jpg", "a.jpg"), ("a.jpg", "c.jpg")], "pairs.txt")
        [('a.jpg', 'b.jpg'), ('a.jpg', 'c.jpg')]
    """
    kept: dict[str, tuple[str, str]] = {}
    for name0, name1 in pairs:
        key = min(names_to_pair(name0, name1), names_to_pair(name1, name0))
        first = kept.setdefault(key, (name0, name1))
        if first not in ((name0, name1), (name1, name0)):
            raise ValueError(
                f"{source}: pairs '{first[0]} {first[1]}' and '{name0} {name1}' have one key in matches.h5, {key!r} "
                "or its reverse (hloc's names_to_pair writes '/' as '-'): rename one of the images"
            )
    return list(kept.values())


@torch.inference_mode()
def match_descriptors(
    descriptors0: torch.Tensor, descriptors1: torch.Tensor, matcher: DescriptorMatcher
) -> tuple[np.ndarray, np.ndarray]:
    """hloc's ``matches0`` and ``matching_scores0`` of one pair.

    Args:
        descriptors0: :math:`(N_0, D)`.
        descriptors1: :math:`(N_1, D)`, on the same device.
        matcher: e.g. :func:`~rdn_kornia.matching.descriptor_matcher` ``("mnn")``.

    Returns:
        ``matches0`` :math:`(N_0)`: the index into image 1, -1 unmatched; int16 as hloc writes it, int32 when image 1
        has more keypoints than int16 can index. ``matching_scores0`` :math:`(N_0)` float16: the dot product of the
        matched descriptors (their cosine similarity when unit length, as RDN's), 0 unmatched.

    Example:
        >>> descriptors = torch.nn.functional.normalize(torch.randn(5, 8), dim=-1)
        >>> matches0, scores0 = match_descriptors(descriptors, descriptors.flip(0), descriptor_matcher("mnn"))
        >>> matches0.tolist(), matches0.dtype
        ([4, 3, 2, 1, 0], dtype('int16'))
    """
    _, indices = matcher(descriptors0, descriptors1)
    matches0 = np.full(len(descriptors0), -1, dtype=np.int16 if len(descriptors1) <= _INT16_MAX else np.int32)
    scores0 = np.zeros(len(descriptors0), dtype=np.float16)
    if len(indices):
        index0, index1 = indices[:, 0], indices[:, 1]
        matches0[index0.cpu().numpy()] = index1.cpu().numpy()
        scores0[index0.cpu().numpy()] = (descriptors0[index0] * descriptors1[index1]).sum(-1).cpu().numpy()
    return matches0, scores0


def _new_pairs(pairs: Iterable[tuple[str, str]], done: set[str]) -> list[tuple[str, str]]:
    """The pairs whose key is not ``done`` in either order."""
    return [pair for pair in pairs if not {names_to_pair(*pair), names_to_pair(*pair[::-1])} & done]


def _descriptors(file: h5py.File, path: Path, name: str, device: torch.device) -> torch.Tensor:
    """The descriptors :math:`(N, D)` of image ``name`` (checked by :func:`_check_features`), refusing non-finite
    ones."""
    descriptors = file[name]["descriptors"][()]
    if not np.isfinite(descriptors).all():
        raise ValueError(f"{path}: image {name!r} has non-finite (NaN or Inf) descriptors; extract it again")
    return torch.from_numpy(descriptors).to(device, torch.float32).T


def _check_features(file: h5py.File, path: Path, pairs: Sequence[tuple[str, str]], pairs_path: Path) -> None:
    """Before anything is written: refuse images of ``pairs`` that ``file`` lacks, that have no descriptors or
    misshapen ones, and pairs whose two images have descriptors of different sizes."""
    missing = sorted({name for pair in pairs for name in pair} - set(list_h5_names(file)))
    if missing:
        shown = ", ".join(repr(name) for name in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise ValueError(f"{path} has no features for {len(missing)} image(s) named in {pairs_path}: {shown}")
    sizes = {}
    for name in sorted({name for pair in pairs for name in pair}):
        group = file[name]
        if "descriptors" not in group:
            raise ValueError(f"{path}: image {name!r} has no 'descriptors' dataset")
        shape = group["descriptors"].shape
        if len(shape) != 2:
            raise ValueError(f"{path}: image {name!r} has descriptors of shape {shape}, expected (D, N)")
        sizes[name] = shape[0]
    for name0, name1 in pairs:
        if sizes[name0] != sizes[name1]:
            raise ValueError(
                f"{path}: the pair '{name0} {name1}' of {pairs_path} cannot be matched: {name0!r} has "
                f"{sizes[name0]}-D descriptors, {name1!r} {sizes[name1]}-D (extracted by two features?)"
            )


def match_pairs(
    features: str | Path,
    pairs: str | Path,
    output: str | Path,
    matcher: str = "mnn",
    threshold: float | None = None,
    overwrite: bool = False,
    device: str | torch.device | None = None,
    progress: bool = True,
) -> Path:
    """Match the descriptors of ``features`` for every pair of ``pairs`` into hloc's ``matches.h5``.

    Pairs already in ``output`` (in either order) are skipped; an ``output`` written with another matcher or
    features file, or not by rdn-kornia, is refused unless ``overwrite``, which starts afresh. New pairs go to a
    shard beside ``output`` that is merged into it in one step at the end (:func:`~rdn_kornia.hloc.h5.merge_shards`):
    after a kill at any moment the next run keeps the pairs that the shard holds and matches the rest. Bad input
    (names, colliding pair keys, descriptors of two sizes in a pair) is refused before anything is written, and a
    second run on a live ``output`` refuses (:func:`~rdn_kornia.hloc.lock.output_lock`).

    Args:
        features: hloc's ``features.h5`` (from :func:`~rdn_kornia.hloc.extract_features` or any hloc extractor).
        pairs: lines ``name0 name1``.
        output: the matches file to write or complete.
        matcher: a mode of :data:`~rdn_kornia.matching.MATCHER_MODES`, kornia's ``DescriptorMatcher``.
        threshold: the ratio threshold of ``smnn`` / ``snn`` (``None``: the default); refused for ``mnn`` / ``nn``.
        overwrite: replace an existing ``output``.
        device: where to match; CUDA when available by default.
        progress: show a progress bar.

    Returns:
        ``output``.
    """
    features, output, pairs = Path(features), Path(output), Path(pairs)
    if output.resolve() == features.resolve():
        raise ValueError(f"the matches output {output} is the features file: choose another output")
    match = descriptor_matcher(matcher, threshold)
    device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    pair_list = read_pairs(pairs)
    unique = unique_pairs(pair_list, pairs)
    with open_h5(features) as feature_file, ExitStack() as locked:
        _check_features(feature_file, features, unique, pairs)
        settings = settings_json(
            {
                "matcher": matcher,
                "threshold": match.th if matcher in RATIO_MODES else None,
                # our features carry their settings; any other features file is known by its path and size
                "features": feature_file.attrs.get(SETTINGS_ATTR)
                or {"path": str(features.resolve()), "bytes": features.stat().st_size},
            }
        )
        locked.enter_context(output_lock(output))  # until the merge is in place, before the output is read
        done = set() if overwrite else completed_names(output, settings, "matches")
        resume_shards(output, settings, overwrite)
        todo = _new_pairs(unique, done)
        if not todo and output.exists() and not overwrite:
            print(f"all {len(pair_list)} pairs of {pairs} are in {output}: nothing to match")
            return output
        print(f"matching {len(todo)} of {len(pair_list)} pairs of {pairs} into {output}")
        with new_shard(output, 0, settings) as file:
            for name0, name1 in tqdm(todo, desc="match-pairs", disable=not progress):
                descriptors0 = _descriptors(feature_file, features, name0, device)
                descriptors1 = _descriptors(feature_file, features, name1, device)
                matches0, scores0 = match_descriptors(descriptors0, descriptors1, match)
                write_group(file, names_to_pair(name0, name1), {"matches0": matches0, "matching_scores0": scores0})
        merge_shards(output, [shard_path(output, 0)], settings, keep_output=not overwrite)
    return output
