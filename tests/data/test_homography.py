"""Homography pairs: geometry against hand computation and pixel content, masking, determinism, photo sources."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rdn_kornia.data.builtin import BUILTIN_TRAIN, BUILTIN_VAL, builtin_images
from rdn_kornia.data.homography import (
    HomographyPairDataset,
    homography_correspondences,
    list_images,
    random_homography,
    sample_homography_pair,
)
from rdn_kornia.geometry import grid_points

ALL_BUILTIN = {
    "astronaut", "brick", "camera", "chelsea", "coffee", "coins", "grass", "gravel", "hubble_deep_field",
    "immunohistochemistry", "moon", "page", "retina", "rocket", "text",
}  # fmt: skip


def apply_by_hand(H: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    homogeneous = np.concatenate([points.double().numpy(), np.ones((len(points), 1))], axis=1) @ H.double().numpy().T
    return torch.from_numpy(homogeneous[:, :2] / homogeneous[:, 2:])


def test_builtin_split_is_disjoint_and_complete() -> None:
    assert not set(BUILTIN_TRAIN) & set(BUILTIN_VAL)
    assert set(BUILTIN_TRAIN) | set(BUILTIN_VAL) == ALL_BUILTIN
    assert len(BUILTIN_VAL) >= 2
    val = builtin_images("val")
    assert [name for name, _ in val] == list(BUILTIN_VAL)
    assert [name for name, _ in builtin_images("train")] == list(BUILTIN_TRAIN)
    for _, image in val:
        assert image.dtype == torch.float32 and image.ndim == 3 and image.shape[0] == 3
        assert 0.0 <= float(image.min()) and float(image.max()) <= 1.0
    with pytest.raises(ValueError, match="split"):
        builtin_images("test")


def test_default_dataset_uses_builtin_training_photos_only() -> None:
    dataset = HomographyPairDataset(crop_size=64, pairs_per_epoch=2)
    train = [image for _, image in builtin_images("train")]
    assert len(dataset.images) == len(train)
    # every photo is at least 64 px, so the dataset keeps the cached tensors themselves: identity tells them apart
    assert all(photo is original for photo, original in zip(dataset.images, train))
    assert not any(any(photo is image for _, image in builtin_images("val")) for photo in dataset.images)


def test_random_homography_identity_without_change() -> None:
    H = random_homography(
        64, 80, torch.Generator().manual_seed(0), max_angle_deg=0.0, scale_range=(1.0, 1.0), perspective=0.0,
        max_corner_shift=0.0, max_translation=0.0,
    )  # fmt: skip
    torch.testing.assert_close(H / H[2, 2], torch.eye(3), atol=1e-5, rtol=0)


def test_random_homography_respects_bounds() -> None:
    size = 100
    corners = torch.tensor([[0.0, 0.0], [99.0, 0.0], [99.0, 99.0], [0.0, 99.0]])
    centre = torch.tensor([49.5, 49.5])
    for seed in range(20):
        H = random_homography(
            size,
            size,
            torch.Generator().manual_seed(seed),
            max_angle_deg=10.0,
            scale_range=(0.9, 1.1),
            perspective=0.0,
            max_corner_shift=0.0,
            max_translation=0.0,
        )
        warped = apply_by_hand(H, corners).float()
        radius = (warped - centre).norm(dim=-1) / (corners - centre).norm(dim=-1)
        assert ((radius > 0.9 - 1e-4) & (radius < 1.1 + 1e-4)).all()
        angle = torch.atan2(*(warped[1] - warped[0]).flip(0).unbind())
        assert abs(float(angle)) <= np.radians(10.0) + 1e-4


def test_pair_geometry_is_exact_on_a_coordinate_photo(coordinate_image: torch.Tensor) -> None:
    """image0 is a crop of the photo, and image1(q) shows the photo at crop offset + H^-1 q, for every pixel q."""
    crop = 64
    image0, image1, H = sample_homography_pair(coordinate_image, crop, torch.Generator().manual_seed(3), False)
    scale = torch.tensor([159.0, 119.0])
    x0, y0 = (image0[:2, 0, 0] * scale).round().tolist()
    expected_crop = coordinate_image[:, int(y0) : int(y0) + crop, int(x0) : int(x0) + crop]
    torch.testing.assert_close(image0, expected_crop)

    pixels1 = grid_points(crop, crop, 1)
    source = apply_by_hand(torch.linalg.inv(H.double()), pixels1).float() + torch.tensor([x0, y0])
    shown = image1[:2].flatten(1).T * scale  # the photo coordinates each pixel of image1 shows
    inside = ((source >= 0) & (source <= scale)).all(-1)
    assert inside.float().mean() > 0.3
    torch.testing.assert_close(shown[inside], source[inside], atol=2e-3, rtol=0)


def test_dataset_points1_are_H_applied_by_hand_and_match_pixels(smooth_image: torch.Tensor, sample_at) -> None:
    dataset = HomographyPairDataset([smooth_image], crop_size=64, loss_stride=8, pairs_per_epoch=4, photometric=False)
    for index in range(len(dataset)):
        sample = dataset[index]
        torch.testing.assert_close(sample["points0"], grid_points(64, 64, 8))
        by_hand = apply_by_hand(sample["H_0to1"], sample["points0"]).float()
        torch.testing.assert_close(sample["points1"], by_hand, atol=1e-3, rtol=0)
        valid = sample["valid"]
        assert valid.sum() > 10
        colours0 = sample_at(sample["image0"], sample["points0"][valid])
        colours1 = sample_at(sample["image1"], sample["points1"][valid])
        assert (colours0 - colours1).abs().mean() < 0.02  # a half-pixel error gives 0.03 to 0.05


def test_out_of_view_points_are_masked() -> None:
    shift = torch.tensor([[1.0, 0.0, 20.0], [0.0, 1.0, -10.0], [0.0, 0.0, 1.0]])
    points0 = grid_points(64, 64, 8)
    points1, valid = homography_correspondences(shift, points0, 64, 64)
    torch.testing.assert_close(points1, points0 + torch.tensor([20.0, -10.0]))
    assert torch.equal(valid, (points0[:, 0] + 20 <= 63) & (points0[:, 1] - 10 >= 0))

    dataset = HomographyPairDataset([torch.rand(3, 100, 100)], crop_size=64, pairs_per_epoch=8, max_translation=0.3)
    masked = 0
    for index in range(len(dataset)):
        sample = dataset[index]
        x, y = sample["points1"].unbind(-1)
        assert torch.equal(sample["valid"], (x >= 0) & (x <= 63) & (y >= 0) & (y <= 63))
        masked += int((~sample["valid"]).sum())
    assert masked > 0


def test_samples_are_deterministic_per_seed_index_and_epoch(smooth_image: torch.Tensor) -> None:
    def dataset(seed: int) -> HomographyPairDataset:
        return HomographyPairDataset([smooth_image, smooth_image.flip(-1)], crop_size=48, pairs_per_epoch=4, seed=seed)

    first, again, other = dataset(0), dataset(0), dataset(1)
    global_state = torch.get_rng_state()
    a, b = first[1], again[1]
    assert torch.equal(torch.get_rng_state(), global_state)  # the photometric change leaves torch's RNG alone
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["H_0to1"], first[3]["H_0to1"])
    assert not torch.equal(a["H_0to1"], other[1]["H_0to1"])
    first.set_epoch(1)
    assert not torch.equal(a["image1"], first[1]["image1"])
    first.set_epoch(0)
    assert torch.equal(a["image1"], first[1]["image1"])


def test_photometric_change_stays_in_range(smooth_image: torch.Tensor) -> None:
    generator = torch.Generator().manual_seed(0)
    plain0, plain1, H = sample_homography_pair(smooth_image, 64, torch.Generator().manual_seed(0), False)
    changed0, changed1, H_changed = sample_homography_pair(smooth_image, 64, generator, True)
    torch.testing.assert_close(H, H_changed)  # same geometry: the photometric draws come after it
    assert (changed0 - plain0).abs().mean() > 1e-3
    for image in (changed0, changed1):
        assert image.min() >= 0.0 and image.max() <= 1.0


def test_strong_illumination_changes_views_within_range_and_keeps_the_mild_pairs(smooth_image: torch.Tensor) -> None:
    def pair(illumination: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return sample_homography_pair(smooth_image, 64, torch.Generator().manual_seed(3), True, illumination)

    mild, unchanged, strong = (
        pair(0.0),
        sample_homography_pair(smooth_image, 64, torch.Generator().manual_seed(3)),
        pair(1.0),
    )
    for a, b in zip(mild, unchanged):
        assert torch.equal(a, b)  # illumination=0 draws nothing extra: pairs seeded before the option are the same
    torch.testing.assert_close(strong[2], mild[2])  # the geometry comes first
    assert (strong[1] - mild[1]).abs().mean() > 1e-2
    for image in strong[:2]:
        assert image.min() >= 0.0 and image.max() <= 1.0
    with pytest.raises(ValueError, match="illumination must be a probability"):
        pair(1.5)
    with pytest.raises(ValueError, match="illumination must be a probability"):
        HomographyPairDataset([smooth_image], crop_size=48, illumination=-0.1)


def test_small_photo_is_enlarged_to_the_crop() -> None:
    image0, image1, _ = sample_homography_pair(torch.rand(3, 40, 50), 64, torch.Generator().manual_seed(0))
    assert image0.shape == image1.shape == (3, 64, 64)


def test_folder_is_searched_recursively(image_folder) -> None:
    found = list_images(image_folder)
    assert [path.relative_to(image_folder).as_posix() for path in found] == [
        "a/b/deep.JPEG",
        "a/middle.jpg",
        "top.png",
    ]
    dataset = HomographyPairDataset(image_folder, crop_size=64, pairs_per_epoch=3)
    for index in range(3):
        sample = dataset[index]
        assert sample["image0"].shape == (3, 64, 64) and sample["valid"].dtype == torch.bool


def test_missing_or_empty_folder_names_the_path(tmp_path) -> None:
    missing = tmp_path / "nowhere"
    with pytest.raises(FileNotFoundError, match="nowhere"):
        HomographyPairDataset(missing)
    empty = tmp_path / "empty_photos"
    (empty / "sub").mkdir(parents=True)
    (empty / "sub" / "readme.txt").write_text("no images")
    with pytest.raises(ValueError, match="empty_photos"):
        HomographyPairDataset(str(empty))
