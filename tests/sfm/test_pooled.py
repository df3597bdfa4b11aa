"""Pooling several methods' correspondences side by side: each member keeps its keypoints and its own tracks.

:func:`~rdn_kornia.sfm.pooled.map_correspondences` and :func:`~rdn_kornia.sfm.pooled.sift_correspondences` run in
the pose benchmark's end-to-end build (``tests/evaluation/test_posebench.py``).
"""

from __future__ import annotations

import numpy as np
import pytest

from rdn_kornia.sfm import Correspondences
from rdn_kornia.sfm.pooled import member_of_keypoints, pool_correspondences


def _points(count: int, value: float) -> np.ndarray:
    """``count`` keypoints (count, 2) whose x is ``value + row``, so that each tells its member and index apart."""
    return np.stack([value + np.arange(count, dtype=np.float64), np.zeros(count)], axis=1)


@pytest.fixture
def members() -> list[Correspondences]:
    """Three images described by three members: member 1 has no keypoint in image 1 and no match of pair (0, 1);
    member 2 alone matches pair (1, 2)."""
    first = Correspondences(
        [_points(3, 0.0), _points(2, 0.0), _points(4, 0.0)],
        {(0, 1): np.array([[0, 1], [2, 0]]), (0, 2): np.array([[1, 3]])},
        {"features": 1.0, "matches": 2.0},
    )
    second = Correspondences(
        [_points(2, 100.0), np.zeros((0, 2)), _points(1, 100.0)], {(0, 2): np.array([[1, 0]])}, {"features": 0.5}
    )
    third = Correspondences(
        [_points(1, 200.0), _points(3, 200.0), _points(2, 200.0)],
        {(0, 1): np.array([[0, 2]]), (1, 2): np.array([[2, 1], [0, 0]])},
        {"features": 0.25, "matches": 0.125},
    )
    return [first, second, third]


def test_pooled_keypoints_are_the_members_in_order_with_offsets(members: list[Correspondences]):
    pooled, offsets = pool_correspondences(members)
    assert [offset.tolist() for offset in offsets] == [[0, 3, 5, 6], [0, 2, 2, 5], [0, 4, 5, 7]]
    for image, offset in enumerate(offsets):
        assert pooled.keypoints[image].dtype == np.float64
        for index, member in enumerate(members):
            np.testing.assert_array_equal(
                pooled.keypoints[image][offset[index] : offset[index + 1]], member.keypoints[image]
            )
    assert pooled.seconds == {"features": 1.75, "matches": 2.125}


def test_pooled_matches_point_at_the_same_keypoints_as_the_members(members: list[Correspondences]):
    pooled, offsets = pool_correspondences(members)
    assert pooled.matches[(0, 1)].tolist() == [[0, 1], [2, 0], [5, 4]]  # member 2's (0, 2) shifted by (5, 2)
    assert pooled.matches[(0, 2)].tolist() == [[1, 3], [4, 4]]  # member 1's (1, 0) shifted by (3, 4)
    assert pooled.matches[(1, 2)].tolist() == [[4, 6], [2, 5]]  # member 2 alone: shifted by (2, 5)
    for (i, j), matches in pooled.matches.items():  # every pooled match joins one member's own keypoints
        for a, b in matches:
            member = member_of_keypoints(offsets[i], np.array([a]))[0]
            assert member_of_keypoints(offsets[j], np.array([b]))[0] == member
            original = members[member].matches[(i, j)]
            assert [a - offsets[i][member], b - offsets[j][member]] in original.tolist()
            np.testing.assert_array_equal(pooled.keypoints[i][a], members[member].keypoints[i][a - offsets[i][member]])


def test_member_of_keypoints_at_the_boundaries_and_past_an_empty_member():
    offsets = np.array([0, 3, 3, 5])  # member 1 has no keypoints
    assert member_of_keypoints(offsets, np.array([0, 2, 3, 4])).tolist() == [0, 0, 2, 2]
    assert member_of_keypoints(offsets, np.array([], np.int64)).shape == (0,)


def test_pooling_refuses_no_members_and_members_of_other_image_sets(members: list[Correspondences]):
    with pytest.raises(ValueError, match="at least one member"):
        pool_correspondences([])
    shorter = Correspondences(members[0].keypoints[:2], {})
    with pytest.raises(ValueError, match=r"the same images, got \[3, 2\]"):
        pool_correspondences([members[0], shorter])


def test_one_member_pools_to_itself(members: list[Correspondences]):
    pooled, offsets = pool_correspondences(members[:1])
    assert all(np.array_equal(a, b) for a, b in zip(pooled.keypoints, members[0].keypoints))
    assert {pair: matches.tolist() for pair, matches in pooled.matches.items()} == {
        pair: matches.tolist() for pair, matches in members[0].matches.items()
    }
    assert [offset.tolist() for offset in offsets] == [[0, 3], [0, 2], [0, 4]]
