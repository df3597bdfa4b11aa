from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import torch
from kornia.feature import DescriptorMatcher, LocalFeature, LocalFeatureMatcher
from kornia.filters import gaussian_blur2d
from kornia.geometry.transform import warp_perspective

from rdn_kornia.evaluation.command import comparison_markdown, evaluate_methods, headline
from rdn_kornia.evaluation.datasets import HomographyPair, PosePair
from rdn_kornia.evaluation.methods import DenseSIFTLAFDescriptor
from rdn_kornia.evaluation.plots import plot_matches
from rdn_kornia.evaluation.protocol import MatchExample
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


def test_evaluate_methods_on_relative_pose_pairs(tmp_path: Path) -> None:
    K = torch.tensor([[60.0, 0.0, 40.0], [0.0, 60.0, 32.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    T = torch.eye(4, dtype=torch.float64)
    T[0, 3] = 1.0
    image = gaussian_blur2d(torch.rand(1, 3, 64, 80, generator=torch.Generator().manual_seed(3)), (5, 5), (1, 1))
    pairs = [PosePair(f"scene/{k}", "scene", image, image.flip(-1), K, K, T) for k in range(2)]
    methods = dict(list(_methods().items())[:1])
    summaries = evaluate_methods(pairs, methods, tmp_path, {"dataset": "md"}, protocol="relative_pose", progress=False)
    summary = summaries["grid8"]
    assert summary["protocol"] == "relative_pose" and list(summary["auc"]) == ["5", "10", "20"]
    assert summary["pairs"] == 2 and 0 <= summary["failures"] <= 2
    assert (tmp_path / "pose_accuracy.png").read_bytes()[:8] == PNG and (tmp_path / "matches.png").is_file()
    assert headline("grid8", summary).startswith("grid8: pose AUC @5 ")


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


def test_plot_matches_refuses_unbatched_images_naming_the_example(tmp_path: Path) -> None:
    points = torch.zeros(1, 2)
    example = MatchExample("brick/1_2", torch.rand(3, 8, 8), torch.rand(3, 8, 8), points, points, torch.ones(1).bool())
    with pytest.raises(ValueError, match=r"brick/1_2.*\(1, 3, H, W\)"):
        plot_matches([example], tmp_path / "matches.png")
    assert not (tmp_path / "matches.png").exists()
