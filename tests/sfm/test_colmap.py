"""The mapping on a share of the tracks: tracks as components of the matches, and their sampling; the models' one
observation per image."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from rdn_kornia.sfm import (
    drop_repeated_observations,
    match_tracks,
    model_statistics,
    sample_tracks,
    triangulate,
    write_database,
)


def _components(first: np.ndarray, second: np.ndarray, count: int) -> np.ndarray:
    """The reference: a depth-first search labelling each component with its smallest member."""
    neighbours = [[] for _ in range(count)]
    for a, b in zip(first.tolist(), second.tolist()):
        neighbours[a].append(b)
        neighbours[b].append(a)
    label = np.full(count, -1)
    for start in range(count):
        if label[start] >= 0:
            continue
        stack = [start]
        label[start] = start
        while stack:
            node = stack.pop()
            for other in neighbours[node]:
                if label[other] < 0:
                    label[other] = start
                    stack.append(other)
    return label


def test_tracks_are_the_components_of_the_matches():
    first, second = np.array([0, 1, 3]), np.array([1, 2, 4])
    assert match_tracks(first, second, 6).tolist() == [0, 0, 0, 3, 3, 5]  # 5 matched nothing: its own track
    # a long chain matched in shuffled order needs many rounds of propagation
    order = np.random.default_rng(0).permutation(200)
    chain = np.random.default_rng(1).permutation(199)
    assert match_tracks(order[chain], order[chain + 1], 200).tolist() == [0] * 200
    rng = np.random.default_rng(2)
    for _ in range(5):
        first, second = rng.integers(0, 300, 250), rng.integers(0, 300, 250)
        np.testing.assert_array_equal(match_tracks(first, second, 300), _components(first, second, 300))
    assert match_tracks(np.zeros(0, int), np.zeros(0, int), 3).tolist() == [0, 1, 2]
    # a path of 100,000 keypoints in shuffled order, in few rounds (one label step a round would take minutes)
    order = np.random.default_rng(3).permutation(100_000)
    assert (match_tracks(order[:-1], order[1:], 100_000) == 0).all()


def _verified_database(folder: Path, tracks: int, percolated: int = 0) -> Path:
    """Three images, each with one keypoint per track, and every pair's inlier matches joining track k's keypoints
    (keypoints in a different order in each image); images 0 and 1 also match track k's keypoint of image 0 with
    track k + 1's of image 1 for k < ``percolated`` - 1, which joins the first ``percolated`` tracks into one
    component."""
    from PIL import Image

    path = folder / "a.png"
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(path)
    rng = np.random.default_rng(0)
    orders = [rng.permutation(tracks) for _ in range(3)]  # orders[i][k]: track k's keypoint in image i
    keypoints = [rng.uniform(0, 30, (tracks, 2)) for _ in range(3)]
    database = folder / "database.db"
    names = ["a.png", "b.png", "c.png"]
    write_database(database, names, [path] * 3, [(40, 30)] * 3, keypoints, {})
    with pycolmap.Database.open(database) as db:
        for i, j in ((0, 1), (0, 2), (1, 2)):
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            matches = np.stack([orders[i], orders[j]], axis=1)
            if (i, j) == (0, 1):
                joined = max(percolated - 1, 0)
                joins = np.stack([orders[0][:joined], orders[1][1 : joined + 1]], axis=1)
                matches = np.concatenate([matches, joins.reshape(-1, 2)])
            geometry.inlier_matches = matches.astype(np.uint32)
            db.write_two_view_geometry(i + 1, j + 1, geometry)
    return database


def _inliers(database: Path) -> dict[tuple[int, int], np.ndarray]:
    with pycolmap.Database.open(database) as db:
        ids, geometries = db.read_two_view_geometries()
    return {
        pycolmap.pair_id_to_image_pair(pair): np.asarray(geometry.inlier_matches)
        for pair, geometry in zip(ids, geometries)
    }


def test_a_share_of_the_tracks_keeps_whole_tracks(tmp_path):
    database = _verified_database(tmp_path, tracks=2000)
    before = _inliers(database)
    kept = sample_tracks(database, tmp_path / "subset.db", 0.25, seed=3)
    after = _inliers(tmp_path / "subset.db")
    assert set(after) == set(before) and kept == sum(len(matches) for matches in after.values())
    # each track is kept in all three pairs or in none: image 0's keypoints of the kept tracks agree across pairs
    from_01, from_02 = set(after[1, 2][:, 0].tolist()), set(after[1, 3][:, 0].tolist())
    assert from_01 == from_02 and len(after[1, 2]) == len(after[1, 3]) == len(after[2, 3])
    assert 0.2 < len(from_01) / 2000 < 0.3  # a quarter of the tracks (binomial sd 0.01): over the pairs' 100
    for pair, matches in after.items():  # kept matches are the original ones
        assert {tuple(row) for row in matches.tolist()} <= {tuple(row) for row in before[pair].tolist()}
    assert {pair: len(matches) for pair, matches in _inliers(database).items()} == {p: 2000 for p in before}
    assert sample_tracks(database, tmp_path / "all.db", 1.0) == 3 * 2000
    assert sample_tracks(database, tmp_path / "again.db", 0.25, seed=3) == kept  # seeded


def test_a_percolated_component_is_sampled_match_by_match(tmp_path):
    """Dense matches join neighbouring points into one component: not a track, so a share of its matches is kept,
    not all of them or none, while the tracks beside it are kept whole."""
    database = _verified_database(tmp_path, tracks=2000, percolated=1000)
    before = _inliers(database)
    assert len(before[1, 2]) == 2999 and len(before[1, 3]) == 2000
    component = set(before[1, 2][:1000, 0].tolist())  # image 0's keypoints of the percolated tracks
    for seed in (0, 1):
        sample_tracks(database, tmp_path / f"subset{seed}.db", 0.25, min_matches=0, seed=seed)
        after = _inliers(tmp_path / f"subset{seed}.db")
        assert all(0.2 < len(after[pair]) / len(before[pair]) < 0.3 for pair in before)  # binomial sd under 0.02
        from_01, from_02 = (set(after[pair][:, 0].tolist()) for pair in ((1, 2), (1, 3)))
        assert from_01 - component == from_02 - component  # the tracks beside it whole: in both pairs or neither
        assert 0.15 < len(from_02 & component) / 1000 < 0.35  # its matches one by one
        assert len(from_01 & component) != len(from_02 & component)  # not as whole tracks (sd about 20 each)
    sample_tracks(database, tmp_path / "floor.db", 0.01, min_matches=300)
    after = _inliers(tmp_path / "floor.db")
    assert all(300 <= len(matches) < len(before[pair]) for pair, matches in after.items())
    for pair, matches in after.items():  # kept matches are the original ones
        assert {tuple(row) for row in matches.tolist()} <= {tuple(row) for row in before[pair].tolist()}


def test_a_pair_keeps_its_least_matches_in_whole_tracks(tmp_path):
    database = _verified_database(tmp_path, tracks=2000)
    sample_tracks(database, tmp_path / "bare.db", 0.01, min_matches=0)
    assert all(len(matches) < 60 for matches in _inliers(tmp_path / "bare.db").values())  # about 20 a pair
    sample_tracks(database, tmp_path / "floor.db", 0.01, min_matches=300)
    after = _inliers(tmp_path / "floor.db")
    assert all(300 <= len(matches) < 2000 for matches in after.values())
    assert set(after[1, 2][:, 0].tolist()) == set(after[1, 3][:, 0].tolist())  # the added tracks whole too
    sample_tracks(database, tmp_path / "all.db", 0.01, min_matches=5000)  # more than a pair has: all of them
    assert all(len(matches) == 2000 for matches in _inliers(tmp_path / "all.db").values())


def test_sampling_refuses_a_bad_share_and_an_existing_subset(tmp_path):
    database = _verified_database(tmp_path, tracks=10)
    for share in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match=r"share of the tracks to map must be in \(0, 1\]"):
            sample_tracks(database, tmp_path / "subset.db", share)
    with pytest.raises(ValueError, match="least matches a pair keeps must be >= 0"):
        sample_tracks(database, tmp_path / "subset.db", 0.5, min_matches=-1)
    (tmp_path / "subset.db").write_bytes(b"mine")
    with pytest.raises(FileExistsError, match="subset.db exists"):
        sample_tracks(database, tmp_path / "subset.db", 0.5)
    assert (tmp_path / "subset.db").read_bytes() == b"mine"


def test_triangulation_refuses_no_hops(tmp_path):
    database = _verified_database(tmp_path, tracks=10)
    with pytest.raises(ValueError, match="transitivity must be >= 1 hop, got 0"):
        triangulate(pycolmap.Reconstruction(), database, tmp_path, tmp_path / "scratch", transitivity=0)


@pytest.mark.slow
def test_triangulation_leaves_its_model_as_it_is(tmp_path):
    from rdn_kornia.cli import main

    from .scene import write_scene

    images = tmp_path / "images"
    write_scene(images, count=3)
    argv = ["sfm", "--image-dir", str(images), "--output", str(tmp_path / "sfm"), "--no-progress"]
    assert main([*argv, "--mapping-share", "none"]) == 0
    model = pycolmap.Reconstruction(tmp_path / "sfm" / "sparse" / "0")
    before = model.num_points3D()
    result = triangulate(model, tmp_path / "sfm" / "database.db", images, tmp_path / "scratch", transitivity=2)
    assert result is not model and model.num_points3D() == before > 0 and result.num_points3D() > 0


def _model_with_repeats() -> pycolmap.Reconstruction:
    """Three cameras 1 apart along x looking down z, and two 3D points at depth 10: point 1 is seen once in each
    image at its exact projection and a second time in image 2, 3 px off; point 2 once in images 1 and 3, and twice
    in image 2, where the first observation is 2 px off and the second exact."""
    model = pycolmap.Reconstruction()
    model.add_camera_with_trivial_rig(
        pycolmap.Camera(model="SIMPLE_PINHOLE", width=200, height=200, params=[100.0, 100.0, 100.0], camera_id=1)
    )
    points = np.array([[0.0, 0.0, 10.0], [2.0, 1.0, 10.0]])
    for image_id, x in enumerate([0.0, 1.0, 2.0], start=1):
        seen = 100 + 10 * (points[:, :2] - [x, 0.0])  # (2, 2) exact projections
        keypoints = [*seen] if image_id != 2 else [seen[0], seen[0] + [3, 0], seen[1] + [0, 2], seen[1]]
        image = pycolmap.Image(
            name=f"{image_id}.png",
            points2D=pycolmap.Point2DList([pycolmap.Point2D(np.asarray(xy, np.float64)) for xy in keypoints]),
            camera_id=1,
            image_id=image_id,
        )
        model.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pycolmap.Rotation3d(), np.array([-x, 0.0, 0.0])))
    tracks = [[(1, 0), (2, 0), (2, 1), (3, 0)], [(1, 1), (2, 2), (2, 3), (3, 1)]]  # the exact one first, then last
    for xyz, track in zip(points, tracks):
        elements = pycolmap.Track()
        elements.add_elements([pycolmap.TrackElement(image_id, index) for image_id, index in track])
        model.add_point3D(xyz, elements)
    model.update_point_3d_errors()
    return model


def test_a_point_keeps_its_nearest_observation_in_each_image():
    model = _model_with_repeats()
    before = model_statistics(model)
    assert before["mean_track_length"] == 4 and before["mean_track_images"] == 3
    assert before["mean_reprojection_error"] > 0.5  # the 2 and 3 px repeats
    assert drop_repeated_observations(model) == 2
    kept = {
        point.xyz[0]: sorted((element.image_id, element.point2D_idx) for element in point.track.elements)
        for point in model.points3D.values()
    }
    assert kept == {0.0: [(1, 0), (2, 0), (3, 0)], 2.0: [(1, 1), (2, 3), (3, 1)]}  # the exact ones
    statistics = model_statistics(model)
    assert statistics["points3D"] == 2 and statistics["mean_track_length"] == statistics["mean_track_images"] == 3
    assert statistics["mean_reprojection_error"] < 1e-6  # the errors recomputed without the repeats
    assert not model.images[2].points2D[1].has_point3D() and not model.images[2].points2D[2].has_point3D()
    assert drop_repeated_observations(model) == 0
