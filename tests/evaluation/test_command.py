from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch
from kornia.feature import DescriptorMatcher, LocalFeature, LocalFeatureMatcher
from kornia.filters import gaussian_blur2d
from kornia.geometry.transform import warp_perspective

from rdn_kornia.evaluation.command import comparison_markdown, evaluate_methods, headline
from rdn_kornia.evaluation.datasets import HomographyPair, PosePair
from rdn_kornia.evaluation.methods import DenseSIFTLAFDescriptor
from rdn_kornia.feature import DenseGridDetector

PNG = b"\x89PNG\r\n\x1a\n"
RUN = {"dataset": "synthetic", "matcher": {"mode": "mnn", "threshold": None}}


def _homography_pairs() -> list[HomographyPair]:
    """Two illumination pairs (same geometry, darker) and two viewpoint pairs (shifts), images (1, 3, 64, 80)."""
    pairs = []
    for index in range(2):
        image = gaussian_blur2d(
            torch.rand(1, 3, 64, 80, generator=torch.Generator().manual_seed(index)), (5, 5), (1, 1)
        )
        shift = torch.tensor([[1.0, 0.0, 8.0 * index], [0.0, 1.0, 8.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
        shifted = warp_perspective(image, shift[None].float(), (64, 80))
        pairs.append(HomographyPair(f"i_{index}/1_2", f"i_{index}", "i", image, image * 0.8, torch.eye(3).double()))
        pairs.append(HomographyPair(f"v_{index}/1_2", f"v_{index}", "v", image, shifted, shift))
    return pairs


def _methods() -> dict[str, tuple[LocalFeatureMatcher, None]]:
    """Two cheap methods: dense SIFT on grids of 8 and 16 pixels."""
    return {
        f"grid{stride}": (LocalFeatureMatcher(LocalFeature(DenseGridDetector(stride), DenseSIFTLAFDescriptor()),
                                              DescriptorMatcher("mnn")), None)
        for stride in (8, 16)
    }  # fmt: skip


@pytest.mark.slow
def test_evaluate_methods_writes_every_file_and_reports_the_splits_apart(tmp_path: Path) -> None:
    summaries = evaluate_methods(_homography_pairs(), _methods(), tmp_path, RUN, num_examples=2, progress=False)
    assert list(summaries) == ["grid8", "grid16"]
    for method, summary in summaries.items():
        folder = tmp_path / method
        assert json.loads((folder / "summary.json").read_text()) == summary
        assert summary["run"] == {**RUN, "method": method} and summary["pairs"] == {"i": 2, "v": 2, "all": 4}
        assert {"correct", "seconds_per_pair"} <= set(summary) and summary["seconds_per_pair"]["all"] > 0
        with (folder / "pairs.csv").open() as file:
            rows = list(csv.DictReader(file))
        assert [row["kind"] for row in rows] == ["i", "v", "i", "v"] and {"mma@3", "correct", "seconds"} <= set(rows[0])
        for png in ("mma.png", "matches.png"):
            assert (folder / png).read_bytes()[:8] == PNG
        line = headline(method, summary)
        assert line.startswith(f"{method}: v MMA@1/3/5 ") and " | i MMA@1/3/5 " in line and "s/pair" in line
    assert summaries["grid8"]["mma"]["i"]["1"] == 1.0  # the grid matches identical geometry exactly
    assert (tmp_path / "mma.png").read_bytes()[:8] == PNG
    table = (tmp_path / "comparison.md").read_text()
    assert table.index("## illumination (i)") < table.index("## viewpoint (v)") < table.index("## all")
    assert table.split("## viewpoint")[0].count("\n| grid8 | 1.000 |") == 1  # MMA@1 of the i split
    assert "| metric | grid8 | grid16 |" in table and "run" not in table.split("## every metric")[1]


def test_evaluate_methods_refuses_an_existing_summary_unless_overwrite(tmp_path: Path) -> None:
    methods = dict(list(_methods().items())[:1])
    pairs = _homography_pairs()
    evaluate_methods(pairs[:2], methods, tmp_path, RUN, progress=False)
    before = (tmp_path / "summary.json").read_text()
    with pytest.raises(FileExistsError, match=str(tmp_path / "summary.json")):
        evaluate_methods(pairs, methods, tmp_path, RUN, progress=False)
    assert (tmp_path / "summary.json").read_text() == before
    evaluate_methods(pairs, methods, tmp_path, RUN, progress=False, overwrite=True)
    assert json.loads((tmp_path / "summary.json").read_text())["pairs"]["all"] == 4
    assert not list(tmp_path.glob(".*.partial"))  # atomic writes leave no temporary file
    with pytest.raises(ValueError, match="protocol"):
        evaluate_methods(pairs, methods, tmp_path / "x", RUN, protocol="pose")
    with pytest.raises(ValueError, match="at least one method"):
        evaluate_methods(pairs, {}, tmp_path / "x", RUN)
    assert not (tmp_path / "x").exists()


def _two_plane_views(seed: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Two views (1, 3, 64, 96) of a textured strip at depth 1.5 before a textured wall at depth 3, rendered exactly.

    Camera 1 is camera 0 moved 0.4 along x (focal 60 px), so the strip moves 16 px and the wall 8 px: whole steps
    of the 8-pixel grid, which the grid method then matches exactly, and two depths make the essential matrix
    unique. Columns 32..63 of image 0 see the strip; in image 1 it hides part of the wall.
    """
    height, width, near, far = 64, 96, 16, 8
    generator = torch.Generator().manual_seed(seed)
    strip, wall = gaussian_blur2d(torch.rand(2, 3, height, width + near, generator=generator), (5, 5), (1, 1)).split(1)
    columns = torch.arange(width)

    def view(strip_at: int, wall_at: int) -> torch.Tensor:
        on_strip = (columns + strip_at >= 32) & (columns + strip_at < 64)
        return torch.where(on_strip, strip[..., strip_at : strip_at + width], wall[..., wall_at : wall_at + width])

    return view(0, 0), view(near, far)


def _camera_moved(direction: tuple[float, float, float]) -> torch.Tensor:
    """``T_0to1`` of a camera moved along ``direction`` without turning: ``X_1 = X_0 - direction``."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, 3] = -torch.tensor(direction, dtype=torch.float64)
    return T


def test_evaluate_methods_on_relative_pose_pairs(tmp_path: Path) -> None:
    K = torch.tensor([[60.0, 0.0, 48.0], [0.0, 60.0, 32.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    image0, image1 = _two_plane_views()
    off = math.radians(3.0)
    true, off_3, off_90 = (0.4, 0.0, 0.0), (0.4 * math.cos(off), 0.0, 0.4 * math.sin(off)), (0.0, 0.4, 0.0)
    pairs = [
        PosePair("scene/exact", "scene", image0, image1, K, K, _camera_moved(true)),
        # the same views under a truth 3 degrees off, and one 90 degrees off: known pose errors of 3 and 90
        PosePair("scene/3deg", "scene", image0, image1, K, K, _camera_moved(off_3)),
        PosePair("scene/90deg", "scene", image0, image1, K, K, _camera_moved(off_90)),
        # 16 x 16 crops hold 4 grid points: too few matches for an essential matrix, a failure
        PosePair("scene/tiny", "scene", image0[..., :16, :16], image1[..., :16, :16], K, K, _camera_moved(true)),
    ]
    methods = dict(list(_methods().items())[:1])
    summaries = evaluate_methods(pairs, methods, tmp_path, {"dataset": "md"}, protocol="relative_pose", progress=False)
    summary = summaries["grid8"]
    with (tmp_path / "pairs.csv").open() as file:
        rows = {row["pair"]: row for row in csv.DictReader(file)}
    errors = {name: float(row["pose_error"]) for name, row in rows.items() if row["pose_error"]}
    assert list(rows) == [pair.name for pair in pairs] and list(errors) == ["scene/exact", "scene/3deg", "scene/90deg"]
    assert errors["scene/exact"] < 0.01 and abs(errors["scene/3deg"] - 3.0) < 0.01
    assert abs(errors["scene/90deg"] - 90.0) < 0.01 and float(rows["scene/exact"]["rotation_error"]) < 0.01
    precision = {name: float(row["epipolar_precision"]) for name, row in rows.items()}
    assert precision["scene/exact"] == 1.0 and precision["scene/90deg"] == 0.0  # every match off the wrong lines
    assert summary["protocol"] == "relative_pose" and summary["pairs"] == 4 and summary["failures"] == 1
    # LoFTR's AUC by hand: the recall rises linearly to 1/4 at the exact pair's error, to 2/4 at the 3-degree
    # pair's, and stays there up to any threshold (the other two lie beyond 20 degrees)
    exact, three = errors["scene/exact"], errors["scene/3deg"]
    expected = {t: (exact / 8 + 3 * (three - exact) / 8 + (t - three) / 2) / t for t in (5, 10, 20)}
    assert list(summary["auc"]) == ["5", "10", "20"]
    assert [summary["auc"][f"{t}"] for t in expected] == pytest.approx(list(expected.values()), abs=1e-6)
    assert summary["auc"]["5"] == pytest.approx(0.5 - 3.0 / 40, abs=1e-3)  # 0.425: not the fraction below 5 degrees
    assert (tmp_path / "pose_accuracy.png").read_bytes()[:8] == PNG and (tmp_path / "matches.png").is_file()
    assert headline("grid8", summary).startswith("grid8: pose AUC @5 0.425, @10 0.46")  # 0.4625 rounds either way


def _split(mma1: float, pairs: int) -> dict:
    return {
        "pairs": pairs, "mma": {"1": mma1, "3": 0.5, "5": 0.75},
        "homography": {"accuracy@1": 0.25, "accuracy@3": 0.5, "accuracy@5": 1.0, "corner_error": None},
        "correct": 12.25, "flat_region_correct": 3.0, "coverage": 0.5, "num_keypoints": 4096.0,
        "num_matches": 100.5, "seconds_per_pair": 0.125,
    }  # fmt: skip


def test_comparison_markdown_has_one_row_per_method_in_each_split_table() -> None:
    def summary(splits: dict) -> dict:
        keys = _split(0.0, 0)
        return {"protocol": "homography", **{key: {s: v[key] for s, v in splits.items()} for key in keys}}

    summaries = {
        "a": summary({"v": _split(0.125, 3), "all": _split(0.25, 3)}),
        "b": summary({"i": _split(1.0, 2), "v": _split(0.5, 3), "all": _split(0.75, 5)}),
    }
    text = comparison_markdown(summaries)
    sections = {part.split("\n")[0]: part for part in text.split("## ")[1:]}
    assert list(sections) == ["illumination (i), 2 pairs", "viewpoint (v), 3 pairs", "all, 3/5 pairs", "every metric"]
    row = "| 0.500 | 0.750 | 0.250 | 0.500 | 1.000 | 12.2 | 3.0 | 0.500 | 4096 | 100.5 | 0.125 |"
    assert sections["viewpoint (v), 3 pairs"].count(row) == 2
    assert "| a | 0.125 " in sections["viewpoint (v), 3 pairs"] and "| a |" not in sections["illumination (i), 2 pairs"]
    assert "| mma/v/1 | 0.1250 | 0.5000 |" in sections["every metric"]
