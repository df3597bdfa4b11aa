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
    MatchingPrecision,
    corner_error,
    count_flat_region_correct,
    flat_region_mask,
    match_coverage,
    match_errors,
    matching_accuracy,
    pose_auc,
    relative_pose_error,
)
from rdn_kornia.evaluation.protocol import estimate_homography, estimate_relative_pose


def _grid(n: int = 10) -> torch.Tensor:
    return torch.stack(torch.meshgrid(torch.arange(n) * 7.0, torch.arange(n) * 5.0, indexing="xy"), -1).reshape(-1, 2)


def test_match_errors_are_distances_and_infinite_without_ground_truth() -> None:
    truth = _grid(2)
    matched = truth + torch.tensor([[3.0, 4.0], [0.0, 0.0], [0.0, -2.0], [1.0, 1.0]])
    errors = match_errors(matched, truth, valid=torch.tensor([True, True, True, False]))
    assert errors.dtype == torch.float64
    assert errors.tolist() == [5.0, 0.0, 2.0, math.inf]
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        match_errors(matched, truth[:3])


def test_matching_accuracy_is_the_exact_fraction_at_each_threshold() -> None:
    shifts = torch.tensor([0.5, 1.5, 2.5, 6.0])
    errors = match_errors(_grid(2) + torch.stack([shifts * 0.6, shifts * 0.8], -1), _grid(2))  # 3-4-5 direction
    accuracy = matching_accuracy(errors, (1.0, 2.0, 3.0, 5.0, 10.0))
    assert torch.allclose(accuracy, torch.tensor([1 / 4, 2 / 4, 3 / 4, 3 / 4, 1.0], dtype=torch.float64))
    assert torch.equal(matching_accuracy(torch.zeros(0), (1.0, 3.0)), torch.zeros(2, dtype=torch.float64))
    assert matching_accuracy(torch.tensor([math.inf, 0.0]), (3.0,)).tolist() == [0.5]  # no ground truth = wrong


def test_matching_precision_averages_over_pairs_and_drops_matches_without_ground_truth() -> None:
    truth = _grid(2)
    precision = MatchingPrecision(3.0)
    precision.update(truth + torch.tensor([[0.0, 2.9], [3.1, 0.0], [0.0, 0.0], [10.0, 0.0]]), truth)  # 1/2
    assert precision.compute().ndim == 0 and float(precision.compute()) == pytest.approx(0.5)
    matched = truth + torch.tensor([[0.0, 0.0], [0.0, 0.0], [50.0, 0.0], [50.0, 0.0]])
    precision.update(matched, truth, valid=torch.tensor([True, True, True, False]))  # 2/3, not 2/4
    assert float(precision.compute()) == pytest.approx((1 / 2 + 2 / 3) / 2)  # a mean over pairs, not matches
    precision.update(torch.zeros(0, 2), torch.zeros(0, 2))
    assert float(precision.compute()) == pytest.approx((1 / 2 + 2 / 3) / 3) and int(precision.failures) == 1


def test_flat_region_mask_and_flat_correct_matches() -> None:
    image = torch.full((2, 3, 32, 64), 0.5)
    image[0, :, :, 32:] = (torch.arange(32)[None, :] % 2).float() * torch.ones(3, 32, 1)  # stripes on the right
    flat = flat_region_mask(image)
    assert flat.shape == (2, 32, 64) and flat[1].all()  # each image of the batch apart
    assert flat[0, :, :24].all() and not flat[0, :, 36:].any()
    points0 = torch.tensor([[5.0, 5.0], [10.0, 20.0], [50.0, 10.0], [6.0, 6.0]])
    correct = torch.tensor([True, True, True, False])
    assert count_flat_region_correct(points0, correct, flat[0]) == 2  # the striped one is not flat
    assert count_flat_region_correct(points0, correct, flat[1]) == 3
    with pytest.raises(ValueError, match=r"\(B, 3, H, W\)"):
        flat_region_mask(image[0])


def test_coverage_counts_cells_with_a_correct_match_in_pixel_centre_convention() -> None:
    # 64 x 96 image: 2 x 3 cells of 32 px; pixel 31 is the last of cell 0, so x = 31.4 is in cell 0, 31.6 in cell 1
    points0 = torch.tensor([[31.4, 0.0], [31.6, 0.0], [80.0, 40.0], [70.0, 10.0]])
    correct = torch.tensor([True, True, True, False])
    assert match_coverage(points0, correct, (64, 96)) == pytest.approx(3 / 6)
    assert match_coverage(points0[:1], correct[:1], (64, 96)) == pytest.approx(1 / 6)
    assert match_coverage(points0[3:], correct[3:], (64, 96)) == 0.0


def _homography() -> torch.Tensor:
    return torch.tensor([[0.9, 0.1, 5.0], [-0.05, 1.1, -3.0], [1e-4, 2e-4, 1.0]], dtype=torch.float64)


def test_corner_error_of_the_true_and_of_a_shifted_homography() -> None:
    assert corner_error(_homography(), _homography(), (48, 64)) == pytest.approx(0.0, abs=1e-9)
    shifted = torch.tensor([[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64) @ _homography()
    assert corner_error(shifted, _homography(), (48, 64)) == pytest.approx(2.0)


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


def test_essential_matrix_pose_on_synthetic_two_view_geometry_is_accurate() -> None:
    views = _two_views()
    noise = torch.randn(views["points1"].shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    pose = estimate_relative_pose(views["points0"], views["points1"] + 0.1 * noise, views["K0"], views["K1"])
    assert pose is not None
    rotation_error, translation_error = relative_pose_error(*pose, views["R"], views["t"])
    assert max(rotation_error, translation_error) < 1.0
    assert estimate_relative_pose(views["points0"][:5], views["points1"][:5], views["K0"], views["K1"]) is None


# ---- one process vs two (torchmetrics sync over torch.distributed, gloo on localhost) ----


def _pairs(num_pairs: int = 5) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Random pair updates, deliberately with different numbers of matches (and one empty pair)."""
    generator = torch.Generator().manual_seed(0)
    pairs = []
    for index in range(num_pairs):
        count = 0 if index == 2 else 10 + 7 * index
        truth = torch.rand(count, 2, generator=generator) * 60
        pairs.append((truth + torch.randn(count, 2, generator=generator) * 3, truth))
    return pairs


def _sync_worker(rank: int, world_size: int, port: int, out_dir: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world_size)
    try:
        precision = MatchingPrecision(3.0)
        for index, pair in enumerate(_pairs()):
            if index % world_size == rank:  # ranks get 3 and 2 pairs
                precision.update(*pair)
        torch.save(precision.compute(), Path(out_dir) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.mark.slow
def test_matching_precision_agrees_between_one_process_and_two(tmp_path: Path) -> None:
    single = MatchingPrecision(3.0)
    for pair in _pairs():
        single.update(*pair)
    mp.spawn(_sync_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True)
    for rank in range(2):
        assert torch.allclose(torch.load(tmp_path / f"rank{rank}.pt", weights_only=True), single.compute())
    alone = MatchingPrecision(3.0)  # and the split really is partial: one rank alone gives another value
    for pair in _pairs()[::2]:
        alone.update(*pair)
    assert not torch.allclose(alone.compute(), single.compute())
