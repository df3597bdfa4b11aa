"""MegaDepth pairs on a synthetic scene in D2-Net's layout: geometry, rejection rules, pair selection, bad files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rdn_kornia.data.megadepth import MegaDepthPairDataset, depth_correspondences, interpolate_depth


def sample_of_pair(dataset: MegaDepthPairDataset, pair: tuple[int, int]) -> dict[str, torch.Tensor]:
    index = [(i, j) for _, i, j in dataset.pairs].index(pair)
    return dataset[index]


def full_width_dataset(scene, **kwargs) -> MegaDepthPairDataset:
    """Crops as wide as the images and taller than them: crop offsets are 0, so crop and image pixels coincide."""
    return MegaDepthPairDataset(scene.root, [scene.name], crop_size=128, loss_stride=8, pairs_per_scene=2, **kwargs)


def test_interpolate_depth_needs_all_four_neighbours() -> None:
    depth = torch.full((6, 8), 2.0)
    depth[2, 3] = 0.0
    depth[4, 5] = 6.0
    # on a pixel, beside the hole, on a pixel next to it, between known pixels, on the 6, next to it, corner, outside
    points = torch.tensor(
        [[3.0, 1.0], [3.5, 1.5], [2.0, 2.0], [4.5, 2.5], [5.0, 4.0], [4.5, 3.5], [7.0, 5.0], [7.5, 5.0]]
    )
    values, valid = interpolate_depth(depth, points)
    assert valid.tolist() == [True, False, True, True, True, True, True, False]
    torch.testing.assert_close(values[valid], torch.tensor([2.0, 2.0, 2.0, 6.0, 3.0, 2.0]))


def test_pixel_corner_convention_of_the_intrinsics() -> None:
    """COLMAP's K acts on pixel-corner coordinates: doubling K maps kornia's p to 2 p + 0.5, not to 2 p."""
    K0 = torch.tensor([[50.0, 0.0, 20.0], [0.0, 50.0, 15.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K1 = torch.diag(torch.tensor([2.0, 2.0, 1.0], dtype=torch.float64)) @ K0
    depth0 = torch.full((30, 40), 3.0, dtype=torch.float64)
    depth1 = torch.full((60, 80), 3.0, dtype=torch.float64)
    points0 = torch.tensor([[0.0, 0.0], [10.0, 7.0], [19.5, 14.5], [33.0, 21.0]], dtype=torch.float64)
    points1, valid = depth_correspondences(points0, depth0, depth1, K0, K1, torch.eye(4, dtype=torch.float64))
    assert valid.all()
    torch.testing.assert_close(points1, 2 * points0 + 0.5)


def test_correspondences_follow_the_geometry(plane_scene) -> None:
    dataset = full_width_dataset(plane_scene)
    assert {(i, j) for _, i, j in dataset.pairs} == {(0, 1), (1, 0)}
    sample = sample_of_pair(dataset, (0, 1))
    assert sample["image0"].shape == sample["image1"].shape == (3, 128, 128)
    assert sample["points0"].shape == sample["points1"].shape == (256, 2) and sample["valid"].shape == (256,)
    points0, points1, valid = sample["points0"], sample["points1"], sample["valid"]
    expected = torch.from_numpy(plane_scene.expected_points1(points0.double().numpy())).float()
    torch.testing.assert_close(points1[valid], expected[valid], atol=1e-3, rtol=0)

    # Every anchor that sees the plane inside both images (96 x 128 pixels) must be kept ...
    seen = (points0[:, 1] <= 95) & (expected[:, 0] >= 0) & (expected[:, 0] <= 127)
    seen &= (expected[:, 1] >= 0) & (expected[:, 1] <= 95)
    assert seen.sum() > 100
    assert torch.equal(valid, seen)
    # ... and the padding below the 96 image rows has no correspondence.
    assert not valid[points0[:, 1] > 95].any()
    assert (sample["image0"][:, 96:] == 0).all()

    reverse = sample_of_pair(dataset, (1, 0))
    back = torch.from_numpy(plane_scene.project(0, plane_scene.ray_hit(1, reverse["points0"].double().numpy())[0]))
    torch.testing.assert_close(reverse["points1"][reverse["valid"]], back.float()[reverse["valid"]], atol=1e-3, rtol=0)


def test_crops_centre_on_a_shared_point_and_show_the_same_place(plane_scene, sample_at) -> None:
    dataset = MegaDepthPairDataset(plane_scene.root, [plane_scene.name], crop_size=48, loss_stride=4,
                                   pairs_per_scene=2)  # fmt: skip
    for epoch in range(3):
        dataset.set_epoch(epoch)
        for index in range(len(dataset)):
            sample = dataset[index]
            valid = sample["valid"]
            assert valid.float().mean() > 0.3  # both crops around one shared point overlap a lot
            colours0 = sample_at(sample["image0"], sample["points0"][valid])
            colours1 = sample_at(sample["image1"], sample["points1"][valid])
            assert (colours0 - colours1).abs().mean() < 0.03


def test_crops_centre_on_the_shared_point(plane_scene) -> None:
    """With depth known only in a small patch of image 0, both crops must centre on a correspondence from it."""
    from PIL import Image

    height, width = plane_scene.height, plane_scene.width
    y, x = np.mgrid[0:height, 0:width]
    ramp = np.stack([2 * x, 2 * y, np.full_like(x, 128)], axis=-1).astype(np.uint8)  # the colour tells the pixel
    for camera in range(2):
        Image.fromarray(ramp).save(plane_scene.image_path(camera), quality=100)
    depth0 = plane_scene.read_depth(0)
    patch = np.zeros_like(depth0)
    patch[30:39, 40:49] = 1.0
    plane_scene.write_depth(0, depth0 * patch)
    candidates0 = np.array([[x, y] for y in (30, 34, 38) for x in (42, 46)], float)  # the grid 4 i + 2 in the patch
    candidates1 = plane_scene.expected_points1(candidates0)

    crop = 48
    dataset = MegaDepthPairDataset(plane_scene.root, [plane_scene.name], crop_size=crop, loss_stride=4,
                                   pairs_per_scene=2)  # fmt: skip
    for epoch in range(3):
        dataset.set_epoch(epoch)
        sample = sample_of_pair(dataset, (0, 1))
        centre0 = (sample["image0"][:2, 0, 0] * 255 / 2).numpy() + crop // 2
        centre1 = (sample["image1"][:2, 0, 0] * 255 / 2).numpy() + crop // 2
        pick = np.abs(candidates0 - centre0).max(-1).argmin()
        assert np.abs(candidates0[pick] - centre0).max() <= 1.0
        assert np.abs(candidates1[pick] - centre1).max() <= 1.5  # rounded to a pixel, read through JPEG


def test_unknown_depth_is_rejected(plane_scene) -> None:
    baseline = sample_of_pair(full_width_dataset(plane_scene), (0, 1))
    depth0 = plane_scene.read_depth(0)
    depth0[16:41, 16:57] = 0.0
    plane_scene.write_depth(0, depth0)
    sample = sample_of_pair(full_width_dataset(plane_scene), (0, 1))
    x, y = sample["points0"].unbind(-1)
    hole = (x >= 16) & (x <= 56) & (y >= 16) & (y <= 40)
    assert baseline["valid"][hole].sum() > 10
    assert not sample["valid"][hole].any()
    assert torch.equal(sample["valid"][~hole], baseline["valid"][~hole])


def test_depth_inconsistent_points_are_rejected(plane_scene) -> None:
    baseline = sample_of_pair(full_width_dataset(plane_scene), (0, 1))
    depth1 = plane_scene.read_depth(1)
    depth1[30:61, 40:81] += 0.3  # something in front of the plane, seen by camera 1 only
    plane_scene.write_depth(1, depth1)
    sample = sample_of_pair(full_width_dataset(plane_scene), (0, 1))
    x1, y1 = baseline["points1"].unbind(-1)  # where each anchor truly lands
    occluded = (x1 >= 40) & (x1 <= 80) & (y1 >= 30) & (y1 <= 60) & baseline["valid"]
    clear = ((x1 < 39) | (x1 > 81) | (y1 < 29) | (y1 > 61)) & baseline["valid"]
    assert occluded.sum() > 5
    assert not sample["valid"][occluded].any()
    assert sample["valid"][clear].all()


def write_scene_info(path, overlap: np.ndarray, scale_ratio: np.ndarray, missing: tuple[int, ...] = ()) -> None:
    count = len(overlap)
    paths = np.array([None if k in missing else f"Undistorted_SfM/x/images/{k}.jpg" for k in range(count)], object)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        image_paths=paths,
        depth_paths=paths,
        intrinsics=np.tile(np.eye(3), (count, 1, 1)),
        poses=np.tile(np.eye(4), (count, 1, 1)),
        overlap_matrix=overlap,
        scale_ratio_matrix=scale_ratio,
        angles=np.zeros((count, count)),
        n_points3D=np.zeros(count),
        points3D_id_to_2D=np.array([{} for _ in range(count)], object),
        points3D_id_to_ndepth=np.array([{} for _ in range(count)], object),
    )


def test_pair_selection_follows_overlap_and_scale_ratio(tmp_path) -> None:
    overlap = np.array(
        [
            [1.0, 0.8, 0.3, 0.6, 0.95],
            [0.7, 1.0, 0.5, -1.0, 0.6],
            [0.2, 0.55, 1.0, 0.9, 0.9],
            [0.6, -1.0, 0.9, 1.0, 0.7],
            [0.95, 0.6, 0.9, 0.7, 1.0],
        ]
    )
    scale_ratio = np.ones((5, 5))
    scale_ratio[2, 3] = 3.0
    write_scene_info(tmp_path / "scene_info" / "s.npz", overlap, scale_ratio, missing=(4,))
    # overlap in [0.5, 0.9], scale ratio <= 2, no image with itself, none with image 4 (no files)
    expected = {(0, 1), (0, 3), (1, 0), (1, 2), (2, 1), (3, 0), (3, 2)}

    def dataset(pairs_per_scene: int, seed: int = 0) -> MegaDepthPairDataset:
        return MegaDepthPairDataset(tmp_path, ["s"], min_overlap=0.5, max_overlap=0.9, max_scale_ratio=2.0,
                                    pairs_per_scene=pairs_per_scene, seed=seed)  # fmt: skip

    every = dataset(len(expected))
    assert sorted((i, j) for _, i, j in every.pairs) == sorted(expected)
    assert {name for name, _, _ in every.pairs} == {"s"}
    many = dataset(30)
    assert len(many) == 30 and {(i, j) for _, i, j in many.pairs} <= expected
    few = dataset(3)
    assert len(set(few.pairs)) == 3 and {(i, j) for _, i, j in few.pairs} <= expected

    # training redraws per epoch; the same seed and epoch (validation: epoch 0) always give the same pairs
    epoch0 = few.pairs
    assert dataset(3).pairs == epoch0
    draws = []
    for epoch in range(1, 6):
        few.set_epoch(epoch)
        draws.append(few.pairs)
    assert any(draw != epoch0 for draw in draws)
    few.set_epoch(0)
    assert few.pairs == epoch0


def test_scene_list_file(plane_scene, tmp_path) -> None:
    scene_list = tmp_path / "train_scenes.txt"
    scene_list.write_text(f"{plane_scene.name}\n\n")
    assert len(MegaDepthPairDataset(plane_scene.root, scene_list, pairs_per_scene=2, crop_size=64)) == 2
    with pytest.raises(FileNotFoundError, match="valid_scenes.txt"):
        MegaDepthPairDataset(plane_scene.root, tmp_path / "valid_scenes.txt")


def test_missing_scene_info_names_the_file_or_is_skipped(plane_scene) -> None:
    with pytest.raises(FileNotFoundError, match="scene_info/9999.npz"):
        MegaDepthPairDataset(plane_scene.root, [plane_scene.name, "9999"], crop_size=64)
    with pytest.warns(UserWarning, match="9999.npz"):
        dataset = MegaDepthPairDataset(plane_scene.root, [plane_scene.name, "9999"], crop_size=64, skip_missing=True)
    assert dataset.skipped == 1 and len(dataset) == 100


def test_corrupt_scene_info_names_the_file(plane_scene) -> None:
    (plane_scene.root / "scene_info" / "0000.npz").write_bytes(b"not a zip archive")
    with pytest.raises(ValueError, match="0000.npz"):
        MegaDepthPairDataset(plane_scene.root, [plane_scene.name], crop_size=64)


@pytest.mark.parametrize("damage", ["missing image", "missing depth", "corrupt depth", "depth without /depth"])
def test_bad_files_name_the_file(plane_scene, damage: str) -> None:
    dataset = full_width_dataset(plane_scene)
    if damage == "missing image":
        bad = plane_scene.image_path(1)
        bad.unlink()
    elif damage == "missing depth":
        bad = plane_scene.depth_path(1)
        bad.unlink()
    elif damage == "corrupt depth":
        bad = plane_scene.depth_path(1)
        bad.write_bytes(b"\x89HDF\r\n garbage, not an HDF5 file")
    else:
        import h5py

        bad = plane_scene.depth_path(1)
        with h5py.File(bad, "w") as file:
            file.create_dataset("disparity", data=np.ones((96, 128), np.float32))
    with pytest.raises((FileNotFoundError, ValueError), match=bad.name):
        dataset[0]


def test_skip_missing_warns_counts_and_replaces_the_pair(tmp_path, make_plane_scene) -> None:
    good = make_plane_scene(tmp_path / "md", "0000")
    broken = make_plane_scene(tmp_path / "md", "0001")
    broken.depth_path(0).write_bytes(b"corrupt")
    dataset = MegaDepthPairDataset(good.root, ["0000", "0001"], crop_size=64, pairs_per_scene=2, skip_missing=True)
    broken_index = [name for name, _, _ in dataset.pairs].index("0001")
    with pytest.warns(UserWarning, match="0000.h5"):
        sample = dataset[broken_index]
    assert dataset.skipped >= 1
    assert sample["image0"].shape == (3, 64, 64) and sample["valid"].any()
    strict = MegaDepthPairDataset(good.root, ["0000", "0001"], crop_size=64, pairs_per_scene=2)
    with pytest.raises(ValueError, match="0001/dense0/depths/0000.h5"):
        strict[broken_index]
