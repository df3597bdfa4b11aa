from __future__ import annotations

import math

import pytest
import torch
from kornia.feature import DescriptorMatcher, LocalFeature, LocalFeatureMatcher
from kornia.filters import gaussian_blur2d
from kornia.geometry.transform import warp_perspective

from rdn_kornia.evaluation.datasets import HomographyPair, PosePair
from rdn_kornia.evaluation.methods import DenseSIFTLAFDescriptor
from rdn_kornia.evaluation.protocol import (
    HomographyPairScores,
    PosePairScores,
    evaluate_homography,
    score_relative_pose_pair,
    summarise_homography,
    summarise_relative_pose,
)
from rdn_kornia.feature import DenseGridDetector
from rdn_kornia.matching import Matches


def _texture(seed: int = 0) -> torch.Tensor:
    image = torch.rand(1, 3, 64, 80, generator=torch.Generator().manual_seed(seed))
    return gaussian_blur2d(image, (5, 5), (1.0, 1.0))


def _pair(image0: torch.Tensor, image1: torch.Tensor, kind: str = "v", H: torch.Tensor | None = None) -> HomographyPair:
    H = torch.eye(3, dtype=torch.float64) if H is None else H
    return HomographyPair(f"{kind}_seq/1_2", f"{kind}_seq", kind, image0, image1, H)


def _matcher(border: int = 0) -> LocalFeatureMatcher:
    return LocalFeatureMatcher(
        LocalFeature(DenseGridDetector(8, border), DenseSIFTLAFDescriptor()), DescriptorMatcher("mnn")
    )


def test_identical_images_give_mma_one_at_every_threshold() -> None:
    image = _texture()
    result = evaluate_homography([_pair(image, image)], _matcher(), progress=False)
    assert result.summary["mma"]["all"] == {f"{t}": 1.0 for t in range(1, 11)}
    assert result.summary["mma"]["v"] == result.summary["mma"]["all"] and "i" not in result.summary["pairs"]
    assert result.summary["homography"]["all"]["corner_error"] < 1e-3
    assert result.summary["num_matches"]["all"] == result.summary["num_keypoints"]["all"] == 80
    assert result.summary["correct"]["all"] == 80 and result.summary["coverage"]["all"] == 1.0
    assert result.summary["seconds_per_pair"]["all"] == result.scores[0].seconds > 0
    assert result.rows[0]["mma@1"] == 1.0 and result.examples[0].correct.all()
    assert result.examples[0].image0.shape == (1, 3, 64, 80)


def test_a_pair_without_matches_is_a_recorded_failure_not_a_crash() -> None:
    image = _texture()
    result = evaluate_homography(
        [_pair(image, image), _pair(image, image.flip(-1))], _matcher(border=1000), progress=False
    )
    summary = result.summary
    assert summary["failures"]["all"] == 2 and summary["homography"]["all"]["failures"] == 2
    assert set(summary["mma"]["all"].values()) == {0.0}
    assert summary["homography"]["all"]["corner_error"] is None
    assert summary["num_matches"]["all"] == 0.0 and result.rows[1]["corner_error"] is None


def test_summary_and_rows_come_from_the_same_scores_split_by_kind() -> None:
    """An illumination pair (same geometry) and a viewpoint pair (a shift by one grid cell): the summary of each
    split is the mean of its rows, and ``all`` the mean of both."""
    image = _texture(1)
    shift = torch.tensor([[1.0, 0.0, 8.0], [0.0, 1.0, 8.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    shifted = warp_perspective(image, shift[None].float(), (64, 80))
    pairs = [_pair(image, (image * 0.7).clamp(0, 1), "i"), _pair(image, shifted, "v", shift)]
    result = evaluate_homography(pairs, _matcher(), progress=False)
    summary, rows = result.summary, {row["kind"]: row for row in result.rows}
    assert list(summary["pairs"]) == ["i", "v", "all"] and summary["pairs"] == {"i": 1, "v": 1, "all": 2}
    for key in ("correct", "flat_region_correct", "coverage"):
        for split in ("i", "v"):
            assert summary[key][split] == rows[split][key]
        assert summary[key]["all"] == pytest.approx((rows["i"][key] + rows["v"][key]) / 2)
    assert summary["mma"]["v"]["3"] == rows["v"]["mma@3"] and summary["correct"]["v"] > 0
    assert summary["num_matches"]["all"] == pytest.approx((rows["i"]["num_matches"] + rows["v"]["num_matches"]) / 2)


def _scores(kind: str, mma: float, corner: float | None, correct: int, failed: bool = False) -> HomographyPairScores:
    return HomographyPairScores(
        name=f"{kind}/1_2", kind=kind, num_keypoints0=100, num_keypoints1=60, num_matches=50,
        mma=(mma,) * 10, corner_error=corner, correct=correct, flat_region_correct=correct // 2,
        coverage=0.25, seconds=0.5, failed=failed,
    )  # fmt: skip


def test_summarise_homography_of_known_scores() -> None:
    scores = [_scores("v", 0.5, 2.0, 10), _scores("v", 0.0, None, 0, failed=True), _scores("i", 1.0, 0.5, 40)]
    summary = summarise_homography(scores)
    assert summary["protocol"] == "homography" and summary["pairs"] == {"i": 1, "v": 2, "all": 3}
    assert summary["mma"]["v"]["3"] == 0.25 and summary["mma"]["all"]["3"] == pytest.approx(0.5)
    # the failed estimation is out of the corner mean but wrong at every threshold
    assert summary["homography"]["v"] == {
        "corner_error": 2.0, "accuracy@1": 0.0, "accuracy@3": 0.5, "accuracy@5": 0.5, "failures": 1,
    }  # fmt: skip
    assert summary["homography"]["all"]["corner_error"] == 1.25
    assert summary["homography"]["all"]["accuracy@1"] == pytest.approx(1 / 3)
    assert summary["correct"] == {"i": 40.0, "v": 5.0, "all": pytest.approx(50 / 3)}
    assert summary["num_keypoints"]["all"] == 80.0 and summary["failures"] == {"i": 0, "v": 1, "all": 1}
    assert summarise_homography([]) == {"protocol": "homography", **{key: {} for key in summary if key != "protocol"}}


def test_rows_write_missing_values_as_none() -> None:
    row = _scores("v", 0.0, None, 0, failed=True).row()
    assert row["corner_error"] is None and list(row)[:2] == ["pair", "kind"] and "mma@10" in row
    pose = PosePairScores("s/0", "s", 10, 10, 0, math.inf, math.inf, 0.0, 0, 0, 0.1)
    assert pose.row()["pose_error"] is None and pose.pose_error == math.inf


def test_relative_pose_pair_scores_and_summary() -> None:
    # camera 1 = camera 0 moved along x; points on a plane at depth 5, matched exactly
    K = torch.tensor([[100.0, 0.0, 40.0], [0.0, 100.0, 30.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = 1.0
    generator = torch.Generator().manual_seed(0)
    X = torch.cat([torch.rand(60, 2, generator=generator, dtype=torch.float64) * 4 - 2, torch.full((60, 1), 5.0)], 1)
    X[:, 2] += torch.rand(60, generator=generator, dtype=torch.float64)  # not a plane: the essential matrix is unique
    project = lambda points: (points @ K.T)[:, :2] / points[:, 2:]  # noqa: E731
    points1 = project(X + T[:3, 3])
    points1[:10, 1] += 15.0  # off the (horizontal) epipolar lines: wrong
    matches = Matches(project(X).float(), points1.float(), 60, 70)
    image = torch.zeros(1, 3, 60, 80)
    image[..., 40:] = torch.rand(1, 3, 60, 40, generator=generator)  # flat left of column 36 (a 9-px window)
    pair = PosePair("s/0", "s", image, image, K, K, T)
    scores, correct = score_relative_pose_pair(pair, matches, seconds=0.25)
    assert correct.tolist() == [False] * 10 + [True] * 50 and scores.epipolar_precision == 50 / 60
    assert scores.pose_error < 1.0 and scores.num_matches == 60 and scores.correct == 50
    in_flat_half = (matches.points0[10:, 0] + 0.5).floor() <= 35
    assert scores.flat_region_correct == int(in_flat_half.sum()) and 0 < scores.flat_region_correct < 50
    failed = PosePairScores("s/1", "s", 10, 10, 0, math.inf, math.inf, 0.0, 0, 0, 0.75)
    summary = summarise_relative_pose([scores, failed])
    assert summary["pairs"] == 2 and summary["failures"] == 1 and summary["seconds_per_pair"] == 0.5
    assert summary["epipolar_precision@0.0001"] == 25 / 60 and summary["num_keypoints"] == 37.5
    assert summary["correct"] == 25.0 and summary["flat_region_correct"] == scores.flat_region_correct / 2
    assert 0.4 < summary["auc"]["20"] <= 0.5  # one perfect pair of two
