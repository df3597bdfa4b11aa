from __future__ import annotations

import torch
from kornia.feature import DescriptorMatcher, LocalFeature, LocalFeatureMatcher
from kornia.filters import gaussian_blur2d

from rdn_kornia.evaluation.datasets import HomographyPair
from rdn_kornia.evaluation.methods import DenseSIFTLAFDescriptor, build_feature
from rdn_kornia.evaluation.protocol import evaluate_homography
from rdn_kornia.feature import DenseGridDetector


def _texture() -> torch.Tensor:
    return gaussian_blur2d(torch.rand(1, 3, 64, 80), (5, 5), (1.0, 1.0))[0]


def _pair(image0: torch.Tensor, image1: torch.Tensor) -> HomographyPair:
    return HomographyPair("seq/1_2", "seq", "v", image0, image1, torch.eye(3, dtype=torch.float64))


def test_identical_images_give_mma_one_at_every_threshold() -> None:
    image = _texture()
    matcher = LocalFeatureMatcher(build_feature("grid_densesift", stride=8), DescriptorMatcher("mnn"))
    result = evaluate_homography([_pair(image, image)], matcher, progress=False)
    assert result.summary["mma"]["all"] == {f"{t}": 1.0 for t in range(1, 11)}
    assert result.summary["mma"]["v"] == result.summary["mma"]["all"] and "i" not in result.summary["pairs"]
    assert result.summary["homography"]["all"]["corner_error"] < 1e-3
    assert result.summary["num_matches"]["all"] == result.summary["num_keypoints"]["all"] == 80
    assert result.summary["coverage"]["all"] == 1.0
    assert result.rows[0]["mma@1"] == 1.0 and result.examples[0].correct.all()


def test_a_pair_without_matches_is_a_recorded_failure_not_a_crash() -> None:
    no_keypoints = LocalFeature(DenseGridDetector(8, border=1000), DenseSIFTLAFDescriptor())
    matcher = LocalFeatureMatcher(no_keypoints, DescriptorMatcher("mnn"))
    image = _texture()
    result = evaluate_homography([_pair(image, image), _pair(image, image.flip(-1))], matcher, progress=False)
    summary = result.summary
    assert summary["failures"]["all"] == 2 and summary["homography"]["all"]["failures"] == 2
    assert set(summary["mma"]["all"].values()) == {0.0}
    assert summary["homography"]["all"]["corner_error"] is None
    assert summary["num_matches"]["all"] == 0.0 and result.rows[1]["corner_error"] is None
