from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from rdn_kornia.evaluation.command import main

from .layouts import BUILTIN_OPTIONS, write_megadepth

MMA_KEYS = [str(t) for t in range(1, 11)]


def _builtin_args(root: Path, output: Path, *extra: str) -> list[str]:
    return [
        "--dataset", "builtin", "--root", str(root), "--output", str(output), "--no-progress",
        "--crop-size", str(BUILTIN_OPTIONS["crop_size"]),
        "--sequences-per-image", str(BUILTIN_OPTIONS["sequences_per_image"]),
        "--builtin-images", *BUILTIN_OPTIONS["names"],
        "--max-size", "128", *extra,
    ]  # fmt: skip


def _check_homography_outputs(folder: Path, method: str) -> dict:
    summary = json.loads((folder / "summary.json").read_text())
    assert summary["run"]["method"] == method and summary["run"]["dataset"] == "builtin"
    for split in ("i", "v", "all"):
        assert list(summary["mma"][split]) == MMA_KEYS
        assert all(0.0 <= value <= 1.0 for value in summary["mma"][split].values())
        assert summary["pairs"][split] == (10 if split == "all" else 5)
    assert {"corner_error", "accuracy@1", "accuracy@3", "accuracy@5", "failures"} <= set(summary["homography"]["all"])
    assert {"num_keypoints", "num_matches", "flat_region_correct", "coverage"} <= set(summary)
    with (folder / "pairs.csv").open() as file:
        rows = list(csv.DictReader(file))
    assert len(rows) == 10 and "mma@3" in rows[0]
    for png in ("mma.png", "matches.png"):
        assert (folder / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return summary


def test_cli_evaluates_rdn_and_both_baselines_on_the_builtin_benchmark(builtin_root: Path, tmp_path: Path) -> None:
    output = tmp_path / "all"
    methods = ["rdn", "kornia_sift", "grid_densesift"]
    args = _builtin_args(builtin_root, output, "--method", *methods, "--random-init", "--mchan", "1")
    assert main([*args, "--max-keypoints", "128"]) == 0
    summaries = {method: _check_homography_outputs(output / method, method) for method in methods}
    assert summaries["rdn"]["run"]["weights"] == "random"
    assert summaries["kornia_sift"]["num_keypoints"]["all"] <= 128
    table = (output / "comparison.md").read_text()
    assert table.startswith("| metric | rdn | kornia_sift | grid_densesift |")
    assert "| mma/all/3 |" in table and "run" not in table
    assert (output / "mma.png").is_file()


def test_cli_refuses_to_overwrite_a_summary(builtin_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    args = _builtin_args(builtin_root, tmp_path, "--method", "grid_densesift", "--max-pairs", "2")
    assert main(args) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["pairs"]["all"] == 2
    before = (tmp_path / "summary.json").read_text()
    assert main(args[:-1] + ["3"]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (tmp_path / "summary.json").read_text() == before
    assert main(args[:-1] + ["3", "--overwrite"]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["pairs"]["all"] == 3


def test_cli_reports_bad_inputs(builtin_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    missing_weights = tmp_path / "missing.ckpt"
    assert main(_builtin_args(builtin_root, tmp_path / "a", "--method", "rdn", "--weights", str(missing_weights))) == 2
    assert str(missing_weights) in capsys.readouterr().err
    missing = tmp_path / "no-hpatches"
    assert main(["--dataset", "hpatches", "--root", str(missing), "--method", "grid_densesift",
                 "--output", str(tmp_path / "b")]) == 2  # fmt: skip
    assert str(missing) in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_cli_evaluates_relative_pose_on_megadepth1500(tmp_path: Path) -> None:
    root = write_megadepth(tmp_path / "megadepth")
    output = tmp_path / "out"
    args = ["--dataset", "megadepth1500", "--root", str(root), "--method", "grid_densesift", "--max-size", "64",
            "--output", str(output), "--no-progress"]  # fmt: skip
    assert main(args) == 0
    summary = json.loads((output / "summary.json").read_text())
    assert list(summary["auc"]) == ["5", "10", "20"] and summary["pairs"] == 2
    assert 0 <= summary["failures"] <= 2
    assert (output / "pose_accuracy.png").is_file() and (output / "matches.png").is_file()
