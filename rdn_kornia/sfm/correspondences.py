"""An image set's correspondences for a mapper: one keypoint set per image and the matches of each pair indexing them.

Two ways to make them, one per kind of matcher:

- :func:`dense_correspondences`, for :class:`~rdn_kornia.RDNMatcher`, which makes its own points per pair: each
  image's grid is described once (``features``), each pair's grids matched, refined and checked as the matcher
  does, and each image's points of all pairs merged into one keypoint set
  (:func:`~rdn_kornia.sfm.tracks.merge_matches`), so that tracks chain (``matches``).
- :func:`sparse_correspondences`, for a kornia ``LocalFeatureMatcher`` (a detector-descriptor such as XFeat and a
  ``DescriptorMatcher``): each image's features are extracted once (``features``), and each pair's descriptors
  matched (``matches``); keypoints are shared by construction.

Keypoints are in kornia's convention (the centre of the top-left pixel is ``(0, 0)``) in pixels of the image file
(images are shrunk to ``max_size`` for the network and the points mapped back with hloc's rule).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from kornia.feature import LocalFeatureMatcher, get_laf_center, laf_is_filled
from tqdm import tqdm

from ..geometry import scale_points
from ..image import image_size, read_image
from ..matcher import GridDescription, RDNMatcher
from .tracks import merge_matches

__all__ = ["Correspondences", "dense_correspondences", "sparse_correspondences"]

Pair = tuple[int, int]
#: images kept decoded while matching: exhaustive pairs come in rows (0, 1), (0, 2), ..., so image 0 stays
_DECODED_IMAGES = 8


@dataclass
class Correspondences:
    """Keypoints and matches of an image set.

    Attributes:
        keypoints: per image, :math:`(N_i, 2)` float64 in pixels of its file, kornia's pixel-centre convention.
        matches: per pair ``(i, j)`` of image indices, :math:`(M, 2)` int64 indices into ``keypoints[i]`` and
            ``keypoints[j]``, each keypoint in at most one match of the pair.
        seconds: the time of the ``features`` and ``matches`` stages.
    """

    keypoints: list[np.ndarray]
    matches: dict[Pair, np.ndarray]
    seconds: dict[str, float] = field(default_factory=dict)


def _device(module: torch.nn.Module) -> torch.device:
    return next(iter(module.parameters()), torch.empty(0)).device


def _reader(paths: Sequence[Path], max_size: int | None, device: torch.device):
    """The image of an index, :math:`(1, 3, H, W)` on ``device``, and the scale ``(W, H)`` of file over it."""

    @lru_cache(maxsize=_DECODED_IMAGES)
    def read(index: int) -> tuple[torch.Tensor, torch.Tensor]:
        image = read_image(paths[index], max_size)
        scale = torch.tensor(image_size(paths[index]), dtype=torch.float64) / torch.tensor(image.shape[:1:-1])
        return image.to(device), scale

    return read


def dense_correspondences(
    matcher: RDNMatcher,
    paths: Sequence[Path],
    pairs: Sequence[Pair],
    max_size: int | None = 1024,
    cell: float = 1.0,
    progress: bool = True,
) -> Correspondences:
    """Match each pair with ``matcher`` and merge each image's points into one keypoint set.

    Each image is described once and its grid descriptors kept for all its pairs (grid points x 256 floats per
    image in memory), and each pair's grids are matched from them. A refinement with a pixel window
    (``MatcherConfig.refine_radius``; by default on grids wider than stride 4) needs FEN at every pixel of the image
    refined into, so such pairs are matched from their images by ``matcher`` itself. Both give ``matcher``'s
    matches.

    A grid point's matches into all the images it is matched into share its exact position, so they chain into
    one track without any merging (so every pair is matched at full size: ``MatcherConfig.cross_scale`` is not
    applied here); with ``MatcherConfig.both_ways`` each pair's matches hold both images' grid
    points, so that every image seeds tracks into all its pairs' images, not only into those after it in the pair
    list.

    Args:
        matcher: the pair matcher, on the device to match on.
        paths: the image files.
        pairs: distinct index pairs into ``paths``; image ``i`` of ``(i, j)`` is the matcher's ``image0``.
        max_size: shrink images whose long side exceeds this before matching; ``None`` keeps their size.
        cell: the merge cell's side in pixels of the shrunk images, which the matcher's precision is in
            (:func:`~rdn_kornia.sfm.tracks.merge_keypoints`).
        progress: show progress bars.
    """
    if len({frozenset(pair) for pair in pairs}) != len(pairs):
        raise ValueError("a pair is listed twice (in either order): give each pair of images once")
    if matcher.config.cross_scale is not None:  # the same feature, every pair at full size
        matcher = RDNMatcher(matcher.feature, matcher.config, cross_scale=None)
    start = time.perf_counter()
    read = _reader(paths, max_size, _device(matcher))
    used = sorted({index for pair in pairs for index in pair})
    scales = {index: torch.ones(2, dtype=torch.float64) for index in range(len(paths))}
    grids: dict[int, GridDescription] = {}
    with torch.inference_mode():
        pixels = {index: matcher.needs_pixels(matcher.grid(read(index)[0])) for index in used}
        both_ways = matcher.config.both_ways
        from_images = {(i, j) for i, j in pairs if pixels[j] or (both_ways and pixels[i])}
        described = {index for pair in pairs if pair not in from_images for index in pair}
        for index in tqdm(used, desc="describe", unit="image", disable=not progress):
            image, scales[index] = read(index)
            if index in described:
                grids[index] = matcher.describe(image)._replace(maps=None)  # the grids alone: small
        extracted = time.perf_counter()
        found: dict[Pair, tuple[np.ndarray, ...]] = {}
        for pair in tqdm(pairs, desc="match pairs", unit="pair", disable=not progress):
            if pair in from_images:
                matched = matcher.match_pair(read(pair[0])[0], read(pair[1])[0])
            else:
                matched = matcher.match_described(grids[pair[0]], grids[pair[1]])
            found[pair] = tuple(part.double().cpu().numpy() for part in matched)
    keypoints, matches = merge_matches(found, len(paths), cell)
    keypoints = [
        scale_points(torch.from_numpy(points), scales[index]).numpy() for index, points in enumerate(keypoints)
    ]
    seconds = {"features": extracted - start, "matches": time.perf_counter() - extracted}
    return Correspondences(keypoints, matches, seconds)


def sparse_correspondences(
    matcher: LocalFeatureMatcher,
    paths: Sequence[Path],
    pairs: Sequence[Pair],
    max_size: int | None = 1024,
    progress: bool = True,
) -> Correspondences:
    """Extract ``matcher.local_feature`` once per image and match each pair's descriptors with ``matcher.matcher``.

    Args:
        matcher: a detector-descriptor (``lafs, responses, descriptors = local_feature(image)``, e.g.
            :class:`~rdn_kornia.evaluation.xfeat.XFeatFeature`) and a ``DescriptorMatcher``, on one device.
        paths, pairs, max_size, progress: as :func:`dense_correspondences`.
    """
    start = time.perf_counter()
    read = _reader(paths, max_size, _device(matcher))
    keypoints, descriptors = [], []
    with torch.inference_mode():
        for index in tqdm(range(len(paths)), desc="extract", unit="image", disable=not progress):
            image, scale = read(index)
            lafs, _, features = matcher.local_feature(image)
            filled = laf_is_filled(lafs)[0]
            centres = get_laf_center(lafs)[0][filled].double().cpu()
            keypoints.append(scale_points(centres, scale).numpy())
            descriptors.append(features[0][filled])
        extracted = time.perf_counter()
        matches = {}
        for i, j in tqdm(pairs, desc="match pairs", unit="pair", disable=not progress):
            _, indices = matcher.matcher(descriptors[i], descriptors[j])
            matches[(i, j)] = indices.long().cpu().numpy().reshape(-1, 2)
    seconds = {"features": extracted - start, "matches": time.perf_counter() - extracted}
    return Correspondences(keypoints, matches, seconds)
