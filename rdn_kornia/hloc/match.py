"""``features.h5`` + a pairs file -> hloc's ``matches.h5``; :func:`match_descriptors` matches one pair."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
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

__all__ = ["match_descriptors", "match_pairs", "read_pairs"]

_INT16_MAX = int(np.iinfo(np.int16).max)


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
    """hloc's rule: a pair is matched once whatever its order, and pairs already ``done`` are skipped."""
    todo: dict[tuple[str, str], None] = {}
    for name0, name1 in pairs:
        if (name1, name0) in todo or {names_to_pair(name0, name1), names_to_pair(name1, name0)} & done:
            continue
        todo[(name0, name1)] = None
    return list(todo)


def _descriptors(file: h5py.File, path: Path, name: str, device: torch.device) -> torch.Tensor:
    """The descriptors :math:`(N, D)` of image ``name``, refusing missing, misshapen and non-finite ones."""
    group = file[name]
    if "descriptors" not in group:
        raise ValueError(f"{path}: image {name!r} has no 'descriptors' dataset")
    descriptors = group["descriptors"][()]
    if descriptors.ndim != 2:
        raise ValueError(f"{path}: image {name!r} has descriptors of shape {descriptors.shape}, expected (D, N)")
    if not np.isfinite(descriptors).all():
        raise ValueError(f"{path}: image {name!r} has non-finite (NaN or Inf) descriptors; extract it again")
    return torch.from_numpy(descriptors).to(device, torch.float32).T


def _check_names(file: h5py.File, path: Path, pairs: Sequence[tuple[str, str]], pairs_path: Path) -> None:
    missing = sorted({name for pair in pairs for name in pair} - set(list_h5_names(file)))
    if missing:
        shown = ", ".join(repr(name) for name in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise ValueError(f"{path} has no features for {len(missing)} image(s) named in {pairs_path}: {shown}")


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
    after a kill at any moment the next run keeps the pairs that the shard holds and matches the rest.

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
    with open_h5(features) as feature_file:
        _check_names(feature_file, features, pair_list, pairs)
        settings = settings_json(
            {
                "matcher": matcher,
                "threshold": match.th if matcher in RATIO_MODES else None,
                # our features carry their settings; any other features file is known by its path and size
                "features": feature_file.attrs.get(SETTINGS_ATTR)
                or {"path": str(features.resolve()), "bytes": features.stat().st_size},
            }
        )
        done = set() if overwrite else completed_names(output, settings, "matches")
        resume_shards(output, settings, overwrite)
        todo = _new_pairs(pair_list, done)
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
