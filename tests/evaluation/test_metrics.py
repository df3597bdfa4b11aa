from __future__ import annotations

import math
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from kornia.geometry.conversions import axis_angle_to_rotation_matrix

from rdn_kornia.evaluation.metrics import (
    FlatRegionCorrectMatches,
    HomographyAccuracy,
    MatchCoverage,
    MatchingPrecision,
    MeanMatchingAccuracy,
    RelativePoseAUC,
    corner_error,
    flat_region_mask,
    match_coverage,
    pose_auc,
    relative_pose_error,
)
from rdn_kornia.evaluation.protocol import estimate_homography, estimate_relative_pose


def _grid(n: int = 10) -> torch.Tensor:
    return torch.stack(torch.meshgrid(torch.arange(n) * 7.0, torch.arange(n) * 5.0, indexing="xy"), -1).reshape(-1, 2)


def test_mma_of_exact_matches_is_one_at_every_threshold() -> None:
    points = _grid()
    mma = MeanMatchingAccuracy()
    mma.update(points, points.clone())
    assert torch.equal(mma.compute(), torch.ones(10, dtype=torch.float64))
    assert int(mma.failures) == 0


def test_mma_of_displaced_matches_is_the_exact_fraction_averaged_over_pairs() -> None:
    truth = _grid(2)  # 4 matches
    shifts = torch.tensor([0.5, 1.5, 2.5, 6.0])
    displaced = truth + torch.stack([shifts * 0.6, shifts * 0.8], -1)  # |shift| along a 3-4-5 direction
    mma = MeanMatchingAccuracy(thresholds=(1.0, 2.0, 3.0, 5.0, 10.0))
    mma.update(displaced, truth)
    expected_first = torch.tensor([1 / 4, 2 / 4, 3 / 4, 3 / 4, 1.0], dtype=torch.float64)
    assert torch.allclose(mma.compute(), expected_first)
    # a second pair of 8 exact matches: the mean is over pairs (not over the 12 matches)
    mma.update(_grid(3)[:8], _grid(3)[:8])
    assert torch.allclose(mma.compute(), (expected_first + 1.0) / 2)


def test_mma_of_a_pair_without_matches_is_zero_and_a_failure() -> None:
    mma = MeanMatchingAccuracy()
    mma.update(torch.zeros(0, 2), torch.zeros(0, 2))
    mma.update(_grid(), _grid())
    assert torch.allclose(mma.compute(), torch.full((10,), 0.5, dtype=torch.float64))
    assert int(mma.failures) == 1 and int(mma.pairs) == 2


def test_mma_drops_matches_without_ground_truth() -> None:
    truth = _grid(2)
    matched = truth + torch.tensor([[0.0, 0.0], [0.0, 0.0], [50.0, 0.0], [50.0, 0.0]])
    mma = MeanMatchingAccuracy(thresholds=(3.0,))
    mma.update(matched, truth, valid=torch.tensor([True, True, True, False]))
    assert torch.allclose(mma.compute(), torch.tensor([2 / 3], dtype=torch.float64))


def test_matching_precision_is_a_scalar_at_its_threshold() -> None:
    truth = _grid(2)
    precision = MatchingPrecision(3.0)
    precision.update(truth + torch.tensor([[0.0, 2.9], [3.1, 0.0], [0.0, 0.0], [10.0, 0.0]]), truth)
    assert precision.compute().ndim == 0
    assert float(precision.compute()) == pytest.approx(0.5)


def test_flat_region_mask_and_flat_correct_matches() -> None:
    image = torch.full((3, 32, 64), 0.5)
    image[:, :, 32:] = (torch.arange(32)[None, :] % 2).float() * torch.ones(3, 32, 1)  # stripes on the right
    flat = flat_region_mask(image)
    assert flat[:, :24].all() and not flat[:, 36:].any()
    points0 = torch.tensor([[5.0, 5.0], [10.0, 20.0], [50.0, 10.0], [6.0, 6.0]])
    truth = points0.clone()
    matched = truth + torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [9.0, 0.0]])  # the last one is wrong
    metric = FlatRegionCorrectMatches(threshold=3.0)
    metric.update(image, points0, matched, truth)
    assert float(metric.compute()) == 2.0  # two correct in the flat half; the striped one is not flat


def test_coverage_counts_cells_with_a_correct_match_in_pixel_centre_convention() -> None:
    # 64 x 96 image: 2 x 3 cells of 32 px; pixel 31 is the last of cell 0, so x = 31.4 is in cell 0, 31.6 in cell 1
    points0 = torch.tensor([[31.4, 0.0], [31.6, 0.0], [80.0, 40.0], [70.0, 10.0]])
    correct = torch.tensor([True, True, True, False])
    assert match_coverage(points0, correct, (64, 96)) == pytest.approx(3 / 6)
    assert match_coverage(points0[:1], correct[:1], (64, 96)) == pytest.approx(1 / 6)
    metric = MatchCoverage(threshold=3.0)
    metric.update(points0, points0 + torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [5.0, 0.0]]), points0, (64, 96))
    assert float(metric.compute()) == pytest.approx(3 / 6)


def _homography() -> torch.Tensor:
    return torch.tensor([[0.9, 0.1, 5.0], [-0.05, 1.1, -3.0], [1e-4, 2e-4, 1.0]], dtype=torch.float64)


def test_homography_accuracy_of_the_true_homography_is_zero_error() -> None:
    metric = HomographyAccuracy()
    metric.update(_homography(), _homography(), (48, 64))
    result = metric.compute()
    assert float(result["corner_error"]) == pytest.approx(0.0, abs=1e-9)
    assert torch.equal(result["accuracy"], torch.ones(3, dtype=torch.float64))


def test_homography_accuracy_of_a_shifted_homography_and_of_a_failure() -> None:
    shifted = torch.tensor([[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64) @ _homography()
    assert corner_error(shifted, _homography(), (48, 64)) == pytest.approx(2.0)
    metric = HomographyAccuracy()
    metric.update(shifted, _homography(), (48, 64))
    metric.update(None, _homography(), (48, 64))
    result = metric.compute()
    assert float(result["corner_error"]) == pytest.approx(2.0)  # the failure is left out of the mean
    assert torch.allclose(result["accuracy"], torch.tensor([0.0, 0.5, 0.5], dtype=torch.float64))
    assert int(result["failures"]) == 1


def test_ransac_homography_from_exact_correspondences_recovers_it() -> None:
    points0 = _grid() * 0.8
    points1 = torch.from_numpy(
        ((_homography() @ torch.cat([points0.double(), torch.ones(100, 1, dtype=torch.float64)], 1).T).T).numpy()
    )
    points1 = points1[:, :2] / points1[:, 2:]
    outliers = torch.rand(20, 2, dtype=torch.float64) * 60
    estimate = estimate_homography(torch.cat([points0.double(), outliers]), torch.cat([points1, outliers.flip(0)]))
    assert estimate is not None
    assert corner_error(estimate, _homography(), (48, 64)) < 1e-3
    assert estimate_homography(points0[:4], points1[:4]) is None  # too few matches


def test_pose_auc_of_known_errors() -> None:
    # sorted errors 0 | 1, 3, inf: recall steps of 1/3; the area up to 5 is 1/6 + 1 + 2 * 2/3 = 2.5
    auc = pose_auc(torch.tensor([3.0, math.inf, 1.0]), (5.0, 10.0, 20.0))
    assert torch.allclose(auc, torch.tensor([2.5 / 5, (35 / 6) / 10, (75 / 6) / 20], dtype=torch.float64))
    assert torch.allclose(pose_auc(torch.zeros(4)), torch.ones(3, dtype=torch.float64))


def test_relative_pose_error_ignores_the_sign_and_scale_of_the_translation() -> None:
    R = axis_angle_to_rotation_matrix(torch.tensor([[0.0, 0.2, 0.0]], dtype=torch.float64))[0]
    t = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    assert relative_pose_error(R, -3 * t, R, t) == pytest.approx((0.0, 0.0), abs=1e-5)
    rotation_error, translation_error = relative_pose_error(torch.eye(3, dtype=torch.float64), t, R, t)
    assert rotation_error == pytest.approx(math.degrees(0.2))
    assert translation_error == pytest.approx(0.0, abs=1e-5)


def _two_views(num_points: int = 200) -> dict[str, torch.Tensor]:
    """3D points in front of two cameras with known R, t (X1 = R X0 + t), projected with known intrinsics."""
    generator = torch.Generator().manual_seed(0)
    points3d = torch.rand(num_points, 3, generator=generator, dtype=torch.float64) * torch.tensor([4.0, 3.0, 4.0])
    points3d += torch.tensor([-2.0, -1.5, 4.0], dtype=torch.float64)
    R = axis_angle_to_rotation_matrix(torch.tensor([[0.02, -0.15, 0.05]], dtype=torch.float64))[0]
    t = torch.tensor([0.8, 0.05, 0.1], dtype=torch.float64)
    K0 = torch.tensor([[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]], dtype=torch.float64)
    K1 = torch.tensor([[450.0, 0.0, 300.0], [0.0, 460.0, 250.0], [0.0, 0.0, 1.0]], dtype=torch.float64)

    def project(K: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        x = X @ K.T
        return x[:, :2] / x[:, 2:]

    return {
        "points0": project(K0, points3d),
        "points1": project(K1, points3d @ R.T + t),
        "K0": K0,
        "K1": K1,
        "R": R,
        "t": t,
    }


def test_relative_pose_auc_on_synthetic_two_view_geometry() -> None:
    views = _two_views()
    noise = torch.randn(views["points1"].shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    pose = estimate_relative_pose(views["points0"], views["points1"] + 0.1 * noise, views["K0"], views["K1"])
    assert pose is not None
    rotation_error, translation_error = relative_pose_error(*pose, views["R"], views["t"])
    assert max(rotation_error, translation_error) < 1.0
    metric = RelativePoseAUC()
    metric.update(*pose, views["R"], views["t"])
    metric.update(None, None, views["R"], views["t"])  # a failure: infinite error
    auc = metric.compute()
    assert auc[0] > 0.4 and auc[2] > 0.47 and auc[2] <= 0.5
    assert int(metric.failures) == 1
    assert estimate_relative_pose(views["points0"][:5], views["points1"][:5], views["K0"], views["K1"]) is None


# ---- one process vs two (torchmetrics sync over torch.distributed, gloo on localhost) ----


def _metrics() -> dict:
    return {
        "mma": MeanMatchingAccuracy(),
        "precision": MatchingPrecision(3.0),
        "flat": FlatRegionCorrectMatches(),
        "coverage": MatchCoverage(),
        "homography": HomographyAccuracy(),
        "pose": RelativePoseAUC(),
    }


def _pairs(num_pairs: int = 5) -> list[dict]:
    """Random pair updates, deliberately with different numbers of matches (and one empty pair)."""
    generator = torch.Generator().manual_seed(0)
    pairs = []
    for index in range(num_pairs):
        count = 0 if index == 2 else 10 + 7 * index
        points0 = torch.rand(count, 2, generator=generator) * 60
        truth = points0 + 3
        matched = truth + torch.randn(count, 2, generator=generator) * 3
        H = torch.eye(3, dtype=torch.float64)
        H_estimated = None if index == 3 else H + torch.randn(3, 3, generator=generator, dtype=torch.float64) * 0.01
        R = axis_angle_to_rotation_matrix(torch.randn(1, 3, generator=generator, dtype=torch.float64) * 0.05)[0]
        image = torch.rand(3, 48, 64, generator=generator) * (0.05 if index % 2 else 1.0)
        pairs.append(
            {
                "image": image,
                "points0": points0,
                "matched": matched,
                "truth": truth,
                "H_estimated": H_estimated,
                "H": H,
                "R": R,
                "t": torch.tensor([1.0, 0.1 * index, 0.0], dtype=torch.float64),
            }
        )
    return pairs


def _update(metrics: dict, pair: dict) -> None:
    metrics["mma"].update(pair["matched"], pair["truth"])
    metrics["precision"].update(pair["matched"], pair["truth"])
    metrics["flat"].update(pair["image"], pair["points0"], pair["matched"], pair["truth"])
    metrics["coverage"].update(pair["points0"], pair["matched"], pair["truth"], (48, 64))
    metrics["homography"].update(pair["H_estimated"], pair["H"], (48, 64))
    metrics["pose"].update(torch.eye(3, dtype=torch.float64), pair["t"], pair["R"], pair["t"])


def _computed(metrics: dict) -> dict:
    return {name: metric.compute() for name, metric in metrics.items()}


def _sync_worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world_size)
    try:
        metrics = _metrics()
        for index, pair in enumerate(_pairs()):
            if index % world_size == rank:  # ranks get 3 and 2 pairs: uneven list states are gathered too
                _update(metrics, pair)
        torch.save(_computed(metrics), Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _assert_same(a: object, b: object) -> None:
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for key in a:
            _assert_same(a[key], b[key])
    else:
        assert torch.allclose(torch.as_tensor(a).double(), torch.as_tensor(b).double(), equal_nan=True), (a, b)


def test_metrics_agree_between_one_process_and_two(tmp_path: Path) -> None:
    single = _metrics()
    for pair in _pairs():
        _update(single, pair)
    expected = _computed(single)
    mp.spawn(_sync_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    for rank in range(2):
        _assert_same(torch.load(tmp_path / f"rank{rank}.pt", weights_only=True), expected)
    # and the split really is partial: one rank alone gives other values
    alone = _metrics()
    for pair in _pairs()[::2]:
        _update(alone, pair)
    assert not torch.allclose(_computed(alone)["mma"], expected["mma"])
