"""The keypoint merge that makes tracks chain, and the dense path: its per-image grids match as match_pair does."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from skimage import data

from rdn_kornia import RDNFeature, RDNMatcher
from rdn_kornia.feature import build_rdn_feature
from rdn_kornia.sfm import dense_correspondences, merge_keypoints, merge_matches, unique_matches


def test_merge_gives_one_index_to_the_points_of_a_cell_across_pairs():
    grid = np.array([[2.0, 2.0], [6.0, 2.0], [2.0, 6.0]])  # image B's grid points, as image 0 of pair (B, C)
    refined = grid + np.array([[0.3, -0.2], [-0.45, 0.1], [0.6, 0.0]])  # B as image 1 of (A, B): sub-pixel points
    keypoints, index = merge_keypoints(np.concatenate([grid, grid, refined]), cell=1.0)  # two pairs hit the grid
    assert index[:3].tolist() == index[3:6].tolist() == [0, 1, 2]  # identical grid points: one keypoint
    assert index[6:8].tolist() == [0, 1]  # within the grid point's cell: the same keypoint, the track chains
    assert index[8] == 3  # 0.6 px off crosses into the next cell: a keypoint of its own
    np.testing.assert_allclose(keypoints[0], (2 * grid[0] + refined[0]) / 3)  # the mean of the cell's points
    np.testing.assert_allclose(keypoints[3], refined[2])


def test_merge_cell_is_centred_on_its_multiples():
    _, index = merge_keypoints(np.array([[3.1, 4.0], [4.9, 4.0], [5.1, 4.0]]), cell=2.0)  # cells [3, 5), [5, 7)
    assert index.tolist() == [0, 0, 1]
    with pytest.raises(ValueError, match="positive"):
        merge_keypoints(np.zeros((1, 2)), cell=0.0)


def test_unique_matches_keeps_the_most_confident_of_each_keypoint():
    index0, index1 = np.array([0, 0, 1, 2, 3]), np.array([5, 6, 6, 7, 7])
    kept = unique_matches(index0, index1, np.array([0.5, 0.9, 0.8, 0.7, 0.6]))
    assert kept.tolist() == [[0, 6], [2, 7]]  # (1, 6) loses 6 to (0, 6); (0, 5) loses 0 to it; (3, 7) loses 7
    assert unique_matches(np.zeros(0), np.zeros(0), np.zeros(0)).shape == (0, 2)


def _shifted_pairs() -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Three views A, B, C of a scene that moves left by 4.3 px from A to B and 8 px from A to C: each pair's
    image-0 points on a stride-4 grid, matched to themselves shifted in image 1 (sub-pixel where the shift is)."""
    axis = np.arange(2.0, 40.0, 4.0)
    grid = np.stack(np.meshgrid(axis, axis), -1).reshape(-1, 2)
    offsets = [0.0, 4.3, 8.0]
    pairs = [(0, 1), (0, 2), (1, 2)]
    return {(i, j): (grid, grid - [offsets[j] - offsets[i], 0.0], np.ones(len(grid))) for i, j in pairs}


@pytest.mark.parametrize(("cell", "chains"), [(1.0, True), (0.01, False)])
def test_merged_matches_chain_across_pairs(cell: float, chains: bool):
    keypoints, matches = merge_matches(_shifted_pairs(), 3, cell)
    ab, ac, bc = matches[(0, 1)], matches[(0, 2)], matches[(1, 2)]
    closed = sum((ac == [a, bc[bc[:, 0] == b][0, 1]]).all(axis=1).any() for a, b in ab if b in bc[:, 0])
    if chains:  # B's sub-pixel points joined B's grid points: A -> B -> C meets A -> C
        assert closed >= 0.8 * len(ab) and [len(points) for points in keypoints] == [100, 110, 110]
    else:  # no merge: B's sub-pixel points and its grid points are separate keypoints, no track has 3 views
        assert closed == 0 and [len(points) for points in keypoints] == [100, 200, 200]


@pytest.fixture(scope="module")
def views(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """Two 128 x 96 crops of the astronaut, shifted by (6, 3) px, on disk."""
    photo = data.astronaut()
    folder = tmp_path_factory.mktemp("views")
    paths = [folder / "a.png", folder / "b.png"]
    Image.fromarray(photo[100:196, 150:278]).save(paths[0])
    Image.fromarray(photo[103:199, 156:284]).save(paths[1])
    return paths


@pytest.fixture(scope="module")
def feature() -> RDNFeature:
    return build_rdn_feature(random_init=1)


@pytest.mark.parametrize("refine_radius", [0, 1])  # 1: pixel windows, the pairs matched by match_pair
def test_dense_correspondences_are_in_file_pixels(views: list[Path], feature: RDNFeature, refine_radius: int):
    matcher = RDNMatcher(feature, max_residual=None, refine_radius=refine_radius)
    found = dense_correspondences(matcher, views, [(0, 1)], max_size=64, progress=False)  # images read at half size
    assert set(found.seconds) == {"features", "matches"} and len(found.matches[(0, 1)]) > 0
    grid = (matcher.grid(torch.zeros(1, 3, 48, 64)).reshape(-1, 2).double() + 0.5) * 2 - 0.5  # in file pixels
    assert {tuple(point) for point in found.keypoints[0].tolist()} <= {tuple(point) for point in grid.tolist()}
    assert (found.matches[(0, 1)].max(0) < [len(found.keypoints[0]), len(found.keypoints[1])]).all()


@pytest.mark.parametrize("refine_radius", [0, 1])  # 1: the pairs matched from their images, both refined into
def test_both_ways_seeds_tracks_from_every_image(views: list[Path], feature: RDNFeature, refine_radius: int):
    one_way, both_ways = (
        dense_correspondences(
            RDNMatcher(feature, max_residual=None, refine_radius=refine_radius, both_ways=both),
            views,
            [(0, 1)],
            max_size=64,
            progress=False,
        )
        for both in (False, True)
    )
    grid = RDNMatcher(feature).grid(torch.zeros(1, 3, 48, 64)).reshape(-1, 2).double()
    grid = {tuple(point) for point in ((grid + 0.5) * 2 - 0.5).tolist()}  # in file pixels
    # one way, image 0 holds grid points only; both ways, image 1's grid is matched into it too: sub-pixel points
    off_grid = [
        sum(tuple(point) not in grid for point in found.keypoints[0].tolist()) for found in (one_way, both_ways)
    ]
    assert off_grid[0] == 0 and off_grid[1] > 10  # measured: 23 (the rest fall into grid points' cells)
    assert list(both_ways.matches) == [(0, 1)] and len(both_ways.matches[(0, 1)]) > len(one_way.matches[(0, 1)])
    matches = both_ways.matches[(0, 1)]
    assert all(len(np.unique(matches[:, side])) == len(matches) for side in (0, 1))  # each keypoint matched once
    with pytest.raises(ValueError, match="twice"):
        dense_correspondences(RDNMatcher(feature), views, [(0, 1), (1, 0)], max_size=64, progress=False)
