"""Images + a pairs file -> hloc's ``features.h5`` and ``matches.h5`` of :class:`~rdn_kornia.RDNMatcher`'s sub-pixel
matches, the way hloc's dense matchers (``hloc/match_dense.py``, LoFTR and others) make them.

``matches.h5`` indexes one keypoint set per image, while RDNMatcher gives each pair its own keypoints (grid points in
image 0, refined sub-pixel points in image 1). So each image's keypoints of all its pairs are merged into one set:

- **Merging** (:func:`merge_keypoints`): an image's matched points, in pair order, become keypoints unless an earlier
  keypoint is closer than ``merge_tolerance`` (original-image pixels); each point then belongs to its nearest
  keypoint, so a match's keypoint is never more than ``merge_tolerance`` from where RDNMatcher put it. Grid points
  that several pairs match are exact duplicates and always merge.
- ``features.h5``: one group per image named in the pairs, holding ``keypoints`` :math:`(N, 2)` float32 in
  original-image pixel-centre coordinates (``keypoints.attrs['uncertainty']``, the mean resize scale, as
  ``extract`` writes it), ``scores`` :math:`(N,)` float32 (the best confidence of the matches that a keypoint
  got) and ``image_size`` ``(W, H)``; no descriptors (dense matchers have none to match later).
- ``matches.h5``: a group :func:`~rdn_kornia.hloc.names_to_pair` ``(name0, name1)`` per pair (once whatever its
  order) with ``matches0`` :math:`(N_0,)` int32 (index into image 1's keypoints, -1 unmatched) and
  ``matching_scores0`` :math:`(N_0,)` float32 (RDNMatcher's confidence, 0 unmatched). Where merging makes
  several matches of a pair share a keypoint, only the most confident of both its keypoints is kept (hloc's rule).
- Both carry the root attribute ``rdn_kornia_settings``: the matcher, ``max_size``, ``merge_tolerance`` and a
  digest of the pairs.

Resuming: the per-pair matches (hloc's intermediate ``keypoints0``, ``keypoints1``, ``scores``) are appended to a
shard beside ``matches`` and merged into ``<matches>.pairs.h5`` as ``match-pairs`` does (:mod:`rdn_kornia.hloc.h5`),
so a killed run keeps the pairs it finished and the next one matches the rest. Since every pair can move an image's
merged keypoints, the two outputs are written only at the end, each beside its target and moved into place (an old
``matches`` is deleted first, so that it never indexes other keypoints); ``<matches>.pairs.h5`` is then deleted. The
merge holds about 8 bytes per match in memory.

Example:
    rdn-kornia match-dense --image-dir images/ --pairs pairs.txt --features feats-dense.h5 --matches matches.h5
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch
from tqdm import tqdm

from ..feature import MAX_KEYPOINTS, RDNFeature
from ..files import atomic_output
from ..geometry import scale_points
from ..image import image_size, read_image
from ..matcher import RDNMatcher
from .h5 import (
    SETTINGS_ATTR,
    check_output,
    completed_names,
    merge_shards,
    names_to_pair,
    new_shard,
    open_h5,
    remove_partials,
    resume_shards,
    settings_json,
    shard_path,
    write_group,
)
from .lock import output_lock
from .match import read_pairs, unique_pairs

__all__ = [
    "DEFAULT_MERGE_TOLERANCE",
    "DENSE_CROSS_SCALE",
    "DENSE_MAX_KEYPOINTS",
    "DENSE_UNCHECKED_BELOW",
    "match_dense",
    "merge_keypoints",
]

#: pixels of the original image: below hloc's 1 px detection noise and about what hloc's finest dense setting
#: (LoFTR, 1 px cells) moves a keypoint, while points farther apart keep their sub-pixel positions
DEFAULT_MERGE_TOLERANCE = 0.5
#: the default matcher's ``MatcherConfig.unchecked_below``: off, the check on every pair, as for ``rdn-kornia sfm``
#: (these matches become tracks)
DENSE_UNCHECKED_BELOW = None
#: the default matcher's grid cap: :data:`~rdn_kornia.feature.MAX_KEYPOINTS`, as for ``rdn-kornia sfm``
#: (:data:`~rdn_kornia.sfm.SFM_MAX_KEYPOINTS`: COLMAP's time grows with the tracks' points and observations)
DENSE_MAX_KEYPOINTS = MAX_KEYPOINTS
#: the default matcher's ``MatcherConfig.cross_scale``: off, every pair at full size, as for ``rdn-kornia sfm``
DENSE_CROSS_SCALE = None

Pair = tuple[str, str]


def merge_keypoints(points: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """One image's keypoints from its matched points in pair order, and the keypoint of each point.

    A point becomes a keypoint unless an earlier keypoint is closer than ``tolerance``; every point is then assigned
    to its nearest keypoint (closer than ``tolerance`` by construction).

    Args:
        points: :math:`(T, 2)`.
        tolerance: in the points' pixels, > 0.

    Returns:
        ``keypoints`` :math:`(N, 2)` float32, some of ``points`` in first-seen order, and ``index`` :math:`(T,)`
        int64 into them.

    Example:
        >>> points = np.array([[0, 0], [0.25, 0], [0.75, 0], [0.4375, 0], [0, 0]], np.float32)
        >>> keypoints, index = merge_keypoints(points, 0.5)
        >>> keypoints.tolist(), index.tolist()
        ([[0.0, 0.0], [0.75, 0.0]], [0, 0, 1, 1, 0])
    """
    points = np.ascontiguousarray(points, np.float32).reshape(-1, 2)
    _, first, inverse = np.unique(points.view(np.int64)[:, 0], return_index=True, return_inverse=True)  # by bits
    rank = np.argsort(first)
    candidates = points[first[rank]]  # in first-seen order: exact duplicates never change which become keypoints
    later, earlier = _close(candidates, candidates, tolerance)
    later, earlier = later[earlier < later], earlier[earlier < later]
    state = np.zeros(len(candidates), np.int8)  # 0 undecided, 1 keypoint, 2 merged; the earliest undecided is
    while (state == 0).any():  # decided at each pass, and in practice chains of close points are short
        merged = np.zeros(len(candidates), bool)
        merged[later[state[earlier] == 1]] = True
        blocked = np.zeros(len(candidates), bool)
        blocked[later[state[earlier] != 2]] = True
        undecided = state == 0
        state[undecided & merged] = 2
        state[undecided & ~merged & ~blocked] = 1
    keypoints = candidates[state == 1]
    query, keypoint = _close(candidates, keypoints, tolerance)
    order = np.lexsort((np.linalg.norm(candidates[query] - keypoints[keypoint], axis=1), query))
    query, keypoint = query[order], keypoint[order]
    nearest = np.diff(query, prepend=-1) != 0  # the first, nearest, keypoint of each candidate
    assigned = np.empty(len(candidates), np.int64)
    assigned[query[nearest]] = keypoint[nearest]
    unique_rank = np.empty_like(rank)
    unique_rank[rank] = np.arange(len(rank))
    return keypoints, assigned[unique_rank[inverse.reshape(-1)]]


def _close(queries: np.ndarray, points: np.ndarray, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """All index pairs ``(q, p)`` of ``queries`` :math:`(M, 2)` and ``points`` :math:`(N, 2)` closer than
    ``tolerance``, searched in the 3 x 3 cells of side ``tolerance`` around each query."""
    if len(queries) == 0 or len(points) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    origin = np.minimum(queries.min(0), points.min(0)).astype(np.float64)
    cells_q, cells_p = (np.floor((array - origin) / tolerance).astype(np.int64) + 1 for array in (queries, points))
    rows = int(max(cells_q[:, 1].max(), cells_p[:, 1].max())) + 2  # cells are >= 1, so every neighbour is >= 0
    keys_q, keys_p = cells_q[:, 0] * rows + cells_q[:, 1], cells_p[:, 0] * rows + cells_p[:, 1]
    order_q, order_p = np.argsort(keys_q), np.argsort(keys_p)
    keys_q, keys_p = keys_q[order_q], keys_p[order_p]  # sorted queries make the binary searches cheap
    found_q, found_p = [], []
    for dx in (-1, 0, 1):  # the cells (x + dx, y - 1), (x + dx, y), (x + dx, y + 1) have consecutive keys
        low = np.searchsorted(keys_p, keys_q + dx * rows - 1)
        count = np.searchsorted(keys_p, keys_q + dx * rows + 1, "right") - low
        starts = np.repeat(low - np.cumsum(count) + count, count)  # minus the candidates of earlier queries
        found_q.append(np.repeat(order_q, count))
        found_p.append(order_p[starts + np.arange(count.sum())])
    found_q, found_p = np.concatenate(found_q), np.concatenate(found_p)
    close = np.linalg.norm(queries[found_q].astype(np.float64) - points[found_p], axis=1) < tolerance
    return found_q[close], found_p[close]


def _matches0(
    index0: np.ndarray, index1: np.ndarray, confidence: np.ndarray, size0: int
) -> tuple[np.ndarray, np.ndarray]:
    """hloc's ``matches0`` :math:`(N_0,)` int32 and ``matching_scores0`` :math:`(N_0,)` float32 of matches between
    keypoints ``index0``, ``index1`` :math:`(M,)`: a match is kept when it is the most confident of both its
    keypoints (hloc's rule for the matches that merging makes share one)."""
    order = np.argsort(-confidence, kind="stable")
    keep = np.zeros(len(order), bool)
    keep[order[np.unique(index0[order], return_index=True)[1]]] = True
    best1 = np.zeros(len(order), bool)
    best1[order[np.unique(index1[order], return_index=True)[1]]] = True
    keep &= best1
    matches0, scores0 = np.full(size0, -1, np.int32), np.zeros(size0, np.float32)
    matches0[index0[keep]], scores0[index0[keep]] = index1[keep], confidence[keep]
    return matches0, scores0


def _image_sizes(image_dir: Path, pairs: Sequence[Pair], pairs_path: Path) -> dict[str, tuple[int, int]]:
    """``(W, H)`` of every image the pairs name, read from the headers; refuses missing and unreadable images."""
    if not image_dir.is_dir():
        raise FileNotFoundError(f"image folder not found: {image_dir}")
    names = sorted({name for pair in pairs for name in pair})
    missing = [name for name in names if not (image_dir / name).is_file()]
    if missing:
        shown = ", ".join(repr(name) for name in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise FileNotFoundError(f"{image_dir} has no file for {len(missing)} image(s) named in {pairs_path}: {shown}")
    return {name: image_size(image_dir / name) for name in names}


def _match_pair(
    matcher: RDNMatcher, image_dir: Path, pair: Pair, sizes: dict[str, tuple[int, int]], max_size: int | None
) -> tuple[dict[str, np.ndarray], dict[str, dict[str, Any]]]:
    """One pair's ``keypoints0``, ``keypoints1`` :math:`(M, 2)` in original-image pixels and ``scores``
    :math:`(M,)`, with each keypoint set's ``uncertainty``."""
    device = next(matcher.parameters()).device
    images = [read_image(image_dir / name, max_size).to(device) for name in pair]
    out = matcher({"image0": images[0], "image1": images[1]})
    arrays, attrs = {}, {}
    for side, (name, image) in enumerate(zip(pair, images)):
        scale = torch.tensor(sizes[name], dtype=torch.float32) / torch.tensor([image.shape[-1], image.shape[-2]])
        arrays[f"keypoints{side}"] = scale_points(out[f"keypoints{side}"].float().cpu(), scale).numpy()
        attrs[f"keypoints{side}"] = {"uncertainty": np.float32(scale.mean().item())}
    arrays["scores"] = out["confidence"].float().cpu().numpy()
    return arrays, attrs


def _write_outputs(
    cache: Path,
    pairs: Sequence[Pair],
    sizes: dict[str, tuple[int, int]],
    tolerance: float,
    settings: str,
    features: Path,
    matches: Path,
    progress: bool,
) -> None:
    """Merge the per-pair matches of ``cache`` into ``features`` and ``matches`` (new files)."""
    places: dict[str, list[tuple[int, int]]] = {}  # image -> its (pair, side)s in pair order
    for index, pair in enumerate(pairs):
        for side, name in enumerate(pair):
            places.setdefault(name, []).append((index, side))
    assigned: dict[tuple[int, int], np.ndarray] = {}
    counts: dict[str, int] = {}
    with open_h5(cache) as source, h5py.File(features, "w") as target:
        groups = [source[names_to_pair(*pair)] for pair in pairs]
        target.attrs[SETTINGS_ATTR] = settings
        for name, where in tqdm(places.items(), desc="merge keypoints", disable=not progress):
            points = [groups[pair][f"keypoints{side}"] for pair, side in where]
            keypoints, index = merge_keypoints(np.concatenate([part[()] for part in points]), tolerance)
            scores = np.full(len(keypoints), -np.inf, np.float32)  # every keypoint is some match's point
            np.maximum.at(scores, index, np.concatenate([groups[pair]["scores"][()] for pair, _ in where]))
            splits = np.cumsum([len(part) for part in points])[:-1]
            assigned.update(zip(where, np.split(index.astype(np.int32), splits)))
            counts[name] = len(keypoints)
            group = target.create_group(name)
            group.create_dataset("keypoints", data=keypoints)
            group["keypoints"].attrs["uncertainty"] = points[0].attrs["uncertainty"]
            group.create_dataset("scores", data=scores)
            group.create_dataset("image_size", data=np.array(sizes[name], np.int64))
        with h5py.File(matches, "w") as file:
            file.attrs[SETTINGS_ATTR] = settings
            for index, (name0, name1) in enumerate(pairs):
                index0, index1 = assigned.pop((index, 0)), assigned.pop((index, 1))
                matches0, scores0 = _matches0(index0, index1, groups[index]["scores"][()], counts[name0])
                group = file.create_group(names_to_pair(name0, name1))
                group.create_dataset("matches0", data=matches0)
                group.create_dataset("matching_scores0", data=scores0)


def match_dense(
    image_dir: str | Path,
    pairs: str | Path,
    features: str | Path,
    matches: str | Path,
    matcher: RDNMatcher | None = None,
    *,
    max_size: int | None = 1024,
    merge_tolerance: float = DEFAULT_MERGE_TOLERANCE,
    overwrite: bool = False,
    progress: bool = True,
) -> tuple[Path, Path]:
    """Match every pair of ``pairs`` with ``matcher`` from the images and write hloc's ``features`` (the merged
    keypoints) and ``matches`` files, as hloc's dense matchers do.

    Outputs written by an earlier run with the same settings and pairs are left as they are; outputs written with
    other settings or pairs, or not by rdn-kornia, are refused unless ``overwrite``, which starts afresh. A killed run
    keeps its finished pairs for the next one (see the module's notes); the outputs are written at the end. A second
    run on a live ``features`` or ``matches`` refuses (:func:`~rdn_kornia.hloc.lock.output_lock`).

    Args:
        image_dir: the folder that the names of ``pairs`` are relative to; names that leave it, absolute or with
            ``'..'``, are refused (:func:`~rdn_kornia.hloc.match.check_image_name`), as are pairs whose keys collide
            (:func:`~rdn_kornia.hloc.match.unique_pairs`).
        pairs: lines ``name0 name1``; a pair is matched once whatever its order.
        features: the features file to write: the merged keypoints.
        matches: the matches file to write.
        matcher: the pair matcher (default :class:`~rdn_kornia.RDNMatcher` of the shipped weights with
            :data:`DENSE_MAX_KEYPOINTS`, :data:`DENSE_UNCHECKED_BELOW` and :data:`DENSE_CROSS_SCALE`), on the device
            to match on.
        max_size: shrink images whose long side exceeds this before matching (hloc's ``resize_max``), as
            :func:`~rdn_kornia.hloc.extract_features`; ``None`` keeps their size.
        merge_tolerance: an image's points closer than this (original-image pixels) to an earlier keypoint merge
            into it (:func:`merge_keypoints`).
        overwrite: replace existing outputs and the per-pair matches of an interrupted run.
        progress: show progress bars.

    Returns:
        ``features`` and ``matches``.
    """
    image_dir, pairs, features, matches = Path(image_dir), Path(pairs), Path(features), Path(matches)
    if max_size is not None and max_size < 1:
        raise ValueError(f"max_size must be a positive number of pixels or None (keep sizes), got {max_size}")
    if not merge_tolerance > 0:
        raise ValueError(f"merge_tolerance must be a positive number of pixels, got {merge_tolerance}")
    if features.resolve() == matches.resolve():
        raise ValueError(f"the features and matches outputs are one file, {features}: choose two")
    pair_list = unique_pairs(read_pairs(pairs), pairs)
    if not pair_list:
        raise ValueError(f"{pairs} holds no pairs")
    sizes = _image_sizes(image_dir, pair_list, pairs)
    if matcher is None:
        feature = RDNFeature.from_pretrained(max_keypoints=DENSE_MAX_KEYPOINTS)
        matcher = RDNMatcher(feature, unchecked_below=DENSE_UNCHECKED_BELOW, cross_scale=DENSE_CROSS_SCALE)
    run = {"matcher": matcher.settings, "max_size": max_size}
    pair_settings = settings_json(run)  # what the per-pair matches depend on
    digest = hashlib.sha256("\n".join(f"{name0} {name1}" for name0, name1 in pair_list).encode()).hexdigest()
    settings = settings_json({**run, "merge_tolerance": merge_tolerance, "pairs": digest})
    cache = matches.with_name(f"{matches.name}.pairs.h5")
    with output_lock(matches), output_lock(features):  # both outputs, and the per-pair matches beside matches
        if not overwrite:
            check_output(features, settings, "features")
            check_output(matches, settings, "matches")
            if features.exists() and matches.exists():
                cache.unlink(missing_ok=True)  # left by a run killed just after it replaced both outputs
                print(f"all {len(pair_list)} pairs of {pairs} are in {matches}: nothing to match")
                return features, matches
        done = set() if overwrite else completed_names(cache, pair_settings, "per-pair matches")
        resume_shards(cache, pair_settings, overwrite)
        remove_partials(features)
        remove_partials(matches)
        todo = [pair for pair in pair_list if names_to_pair(*pair) not in done]
        print(f"matching {len(todo)} of {len(pair_list)} pairs of {pairs}, then merging into {features} and {matches}")
        if todo:
            with new_shard(cache, 0, pair_settings) as file:
                for pair in tqdm(todo, desc="match-dense", disable=not progress):
                    write_group(file, names_to_pair(*pair), *_match_pair(matcher, image_dir, pair, sizes, max_size))
            merge_shards(cache, [shard_path(cache, 0)], pair_settings, keep_output=not overwrite)
        with atomic_output(matches) as matches_partial, atomic_output(features) as features_partial:
            _write_outputs(
                cache, pair_list, sizes, merge_tolerance, settings, features_partial, matches_partial, progress
            )
            matches.unlink(missing_ok=True)  # features is replaced first: an old matches file must not index it
        cache.unlink()
    return features, matches
