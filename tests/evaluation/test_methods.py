from __future__ import annotations

import pytest
import torch
from kornia.feature import SIFTFeature, laf_from_center_scale_ori
from kornia.filters import gaussian_blur2d

from rdn_kornia.evaluation.methods import (
    METHODS,
    RDN_METHODS,
    DenseSIFTLAFDescriptor,
    GreyPerImage,
    build_feature,
    build_refiner,
)
from rdn_kornia.feature import MAX_KEYPOINTS
from rdn_kornia.matcher import MATCHER_MAX_KEYPOINTS


def _lafs(points: list[tuple[float, float]]) -> torch.Tensor:
    centres = torch.tensor([points], dtype=torch.float32)
    return laf_from_center_scale_ori(centres, torch.full((1, len(points), 1, 1), 8.0), torch.zeros(1, len(points), 1))


def _point_reflection_asymmetry(descriptor: torch.Tensor, bins: int = 8, cells: int = 4) -> float:
    """How far a SIFT descriptor is from the symmetry of a blob centred on it: cell (i, j) at angle a equals cell
    (n-1-i, n-1-j) at angle a + 180 degrees."""
    grid = descriptor.reshape(bins, cells, cells)
    return float((grid - torch.roll(grid.flip(1, 2), bins // 2, dims=0)).norm())


def test_dense_sift_descriptor_is_centred_on_the_keypoint() -> None:
    image = torch.zeros(1, 1, 64, 64)
    image[0, 0, 30, 25] = 1.0
    image = gaussian_blur2d(image, (9, 9), (2.0, 2.0))
    descriptors = DenseSIFTLAFDescriptor()(image, _lafs([(25.0, 30.0), (26.0, 30.0), (25.0, 31.0)]))[0]
    centred, *off_by_one = (_point_reflection_asymmetry(d) for d in descriptors)
    assert centred < 1e-3
    assert min(off_by_one) > 0.3


def test_dense_sift_descriptor_equals_the_dense_map_on_pixel_centred_windows() -> None:
    descriptor = DenseSIFTLAFDescriptor(num_spatial_bins=3, spatial_bin_size=3)  # odd extent: centred on pixels
    assert descriptor.offset == 0
    image = torch.rand(1, 1, 40, 48)
    dense = descriptor.dense(image)
    points = [(0.0, 0.0), (17.0, 9.0), (47.0, 39.0)]
    sampled = descriptor(image, _lafs(points))[0]
    expected = torch.stack([dense[0, :, int(y), int(x)] for x, y in points])
    assert torch.allclose(sampled, torch.nn.functional.normalize(expected, dim=-1), atol=1e-6)


def test_grey_per_image_runs_sift_image_by_image() -> None:
    images = torch.rand(2, 3, 48, 48)
    sift = SIFTFeature(16)
    lafs, responses, descriptors = GreyPerImage(sift)(images)
    assert lafs.shape == (2, 16, 2, 3) and responses.shape == (2, 16) and descriptors.shape == (2, 16, 128)
    grey = (0.299 * images[1, 0] + 0.587 * images[1, 1] + 0.114 * images[1, 2])[None, None]
    assert torch.allclose(lafs[1], sift(grey)[0][0], atol=1e-5)


@pytest.mark.parametrize("method", METHODS)
def test_every_method_is_a_local_feature_on_rgb(method: str) -> None:
    options = {"random_init": True, "mchan": 1} if method in RDN_METHODS else {}
    feature = build_feature(method, max_keypoints=32, **options)
    lafs, responses, descriptors = feature(torch.rand(1, 3, 64, 64))
    assert lafs.shape[:2] == responses.shape == descriptors.shape[:2] and lafs.shape[1] <= 32
    assert torch.allclose(descriptors.norm(dim=-1)[responses > 0], torch.tensor(1.0), atol=1e-4)


def test_build_feature_refuses_bad_requests() -> None:
    with pytest.raises(ValueError, match="unknown method"):
        build_feature("orb")
    with pytest.raises(FileNotFoundError, match="nothere.ckpt"):
        build_feature("rdn", weights="nothere.ckpt")
    with pytest.raises(ValueError, match="takes no weights"):
        build_feature("kornia_sift", weights="x.pt")


def test_the_grid_cap_is_rdn_matchers_for_rdn_and_brute_forces_for_the_other_grids() -> None:
    untrained = {"random_init": True, "mchan": 1}
    assert build_feature("rdn", **untrained).detector.max_keypoints == MATCHER_MAX_KEYPOINTS
    for method in ("rdn_mnn", "rdn_refined"):
        assert build_feature(method, **untrained).detector.max_keypoints == MAX_KEYPOINTS
    assert build_feature("grid_densesift").detector.max_keypoints == MAX_KEYPOINTS
    assert build_feature("rdn", max_keypoints=5000, **untrained).detector.max_keypoints == 5000


def test_only_rdn_refined_gets_a_refiner() -> None:
    feature = build_feature("rdn_refined", random_init=True, mchan=1, stride=8)
    refiner = build_refiner("rdn_refined", feature)
    assert refiner is not None and refiner.descriptor is feature.descriptor
    assert refiner.radius_for(256, 256) == 4  # half the stride: 1024 grid points, under the default cap
    assert refiner.radius_for(2000, 2000) == 7  # thinned to stride 15 (133^2 <= 20000 points)
    assert build_refiner("rdn", feature) is None
