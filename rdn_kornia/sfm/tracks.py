"""Keypoints that chain across views: each image's matched points of all its pairs merged into one keypoint set.

A pair matcher such as :class:`~rdn_kornia.RDNMatcher` gives every pair its own points: grid points in image 0 and
sub-pixel points in image 1. A mapper needs one keypoint set per image that the matches of all pairs index, so that
the matches of one 3D point in several pairs meet at one keypoint and form a track. The rule (:func:`merge_keypoints`,
as hloc's ``match_dense`` quantises LoFTR's points): every point falls into the square cell of side ``cell`` centred
on the nearest multiple of ``cell`` (so integer grid points sit at cell centres for ``cell`` 1 and for even strides
with ``cell`` 2); all points of one cell become one keypoint, at their mean. Grid points that several pairs match
are identical and always share a keypoint; a sub-pixel point joins the grid point of its cell. Two points of one pair
that fall into one cell make two matches share a keypoint, of which :func:`unique_matches` keeps the most confident.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

__all__ = ["merge_keypoints", "merge_matches", "unique_matches"]


def merge_keypoints(points: np.ndarray, cell: float) -> tuple[np.ndarray, np.ndarray]:
    """One image's keypoints from its matched points of all pairs, and the keypoint of each point.

    Args:
        points: :math:`(T, 2)` pixel positions ``(x, y)``, all pairs' points of one image concatenated.
        cell: the side of a merge cell, in the points' pixels, > 0.

    Returns:
        ``keypoints`` :math:`(N, 2)` float64, the mean of each occupied cell's points, cells in the order of their
        first point; ``index`` :math:`(T,)` int64, the keypoint of each point.

    Example:
        >>> points = np.array([[2.0, 2.0], [10.0, 6.0], [2.3, 1.8], [2.0, 2.0], [9.4, 6.0]])
        >>> keypoints, index = merge_keypoints(points, 1.0)
        >>> keypoints.round(2).tolist(), index.tolist()
        ([[2.1, 1.93], [10.0, 6.0], [9.4, 6.0]], [0, 1, 0, 0, 2])
    """
    if not cell > 0:
        raise ValueError(f"the merge cell must be a positive number of pixels, got {cell}")
    points = np.asarray(points, np.float64).reshape(-1, 2)
    cells = np.round(points / cell).astype(np.int64)
    _, first, inverse = np.unique(cells, axis=0, return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))  # cells numbered in first-seen order
    index = rank[inverse.reshape(-1)]
    counts = np.bincount(index, minlength=len(first))[:, None]
    sums = np.stack([np.bincount(index, points[:, axis], len(first)) for axis in (0, 1)], axis=1)
    return sums / np.maximum(counts, 1), index


def unique_matches(index0: np.ndarray, index1: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """The matches :math:`(M', 2)` int64 of keypoint indices ``index0``, ``index1`` :math:`(M,)` that are the most
    confident of both their keypoints (ties: the earlier match), in their input order.

    Example:
        >>> unique_matches(np.array([0, 0, 1, 2]), np.array([5, 6, 6, 7]), np.array([0.9, 0.5, 0.8, 0.7])).tolist()
        [[0, 5], [1, 6], [2, 7]]
    """
    index0, index1 = np.asarray(index0, np.int64), np.asarray(index1, np.int64)
    order = np.argsort(-np.asarray(confidence, np.float64), kind="stable")
    best0 = np.zeros(len(order), bool)
    best0[order[np.unique(index0[order], return_index=True)[1]]] = True
    best1 = np.zeros(len(order), bool)
    best1[order[np.unique(index1[order], return_index=True)[1]]] = True
    kept = best0 & best1
    return np.stack([index0[kept], index1[kept]], axis=1)


def merge_matches(
    matches: Mapping[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]], num_images: int, cell: float
) -> tuple[list[np.ndarray], dict[tuple[int, int], np.ndarray]]:
    """Per-pair point matches as one keypoint set per image and index matches into them (the module's rule).

    Args:
        matches: per pair ``(i, j)`` of image indices, the points :math:`(M, 2)` in image ``i``, those in image
            ``j`` :math:`(M, 2)` and the confidences :math:`(M,)`.
        num_images: the images, indices ``0 ... num_images - 1``.
        cell: the merge cell's side, in the points' pixels (:func:`merge_keypoints`).

    Returns:
        Per image its keypoints :math:`(N_i, 2)` (:func:`merge_keypoints`; :math:`(0, 2)` if in no pair), and per pair
        its matches :math:`(M', 2)` into them (:func:`unique_matches`).
    """
    parts: list[list[np.ndarray]] = [[] for _ in range(num_images)]  # per image, its points of each of its pairs
    places = {}
    for pair, pair_points in matches.items():
        places[pair] = tuple(len(parts[image]) for image in pair)
        for side, image in enumerate(pair):
            parts[image].append(np.asarray(pair_points[side], np.float64).reshape(-1, 2))
    keypoints, assigned = [], []
    for image_parts in parts:
        merged, index = merge_keypoints(np.concatenate(image_parts) if image_parts else np.zeros((0, 2)), cell)
        keypoints.append(merged)
        assigned.append(np.split(index, np.cumsum([len(part) for part in image_parts])[:-1]))
    merged_matches = {}
    for pair, (place0, place1) in places.items():
        index0, index1 = assigned[pair[0]][place0], assigned[pair[1]][place1]
        merged_matches[pair] = unique_matches(index0, index1, matches[pair][2])
    return keypoints, merged_matches
