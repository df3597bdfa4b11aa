from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from kornia.geometry.transform import warp_perspective

from rdn_kornia.evaluation.datasets import (
    HPATCHES_LARGE_SEQUENCES,
    HPatchesSequences,
    MegaDepth1500,
    write_builtin_benchmark,
)
from rdn_kornia.image import read_image, resize_max_side

from .layouts import (
    BUILTIN_OPTIONS,
    MEGADEPTH_K,
    MEGADEPTH_SCENE,
    megadepth_poses,
    translation,
    write_hpatches,
    write_megadepth,
)


@pytest.fixture
def hpatches(tmp_path: Path) -> Path:
    return write_hpatches(
        tmp_path / "hpatches-sequences-release",
        {
            "i_fixture": [np.eye(3)] * 5,
            "v_fixture": [translation(k, 2 * k) for k in range(2, 7)],
            "v_talent": [np.eye(3)] * 5,  # one of the 8 large sequences: left out by default
        },
    )


def test_hpatches_reader_pairs_names_and_homographies(hpatches: Path) -> None:
    dataset = HPatchesSequences(hpatches)
    assert dataset.sequences == ["i_fixture", "v_fixture"]
    assert len(dataset) == 10 and len(HPatchesSequences(hpatches, exclude=())) == 15
    pair = dataset[7]
    assert (pair.name, pair.sequence, pair.kind) == ("v_fixture/1_4", "v_fixture", "v")
    assert pair.image0.shape == (1, 3, 40, 60) and pair.image0.dtype == torch.float32
    assert torch.allclose(pair.H_0to1, torch.from_numpy(translation(4, 8)))
    assert [p.kind for p in dataset] == ["i"] * 5 + ["v"] * 5
    assert "v_talent" in HPATCHES_LARGE_SEQUENCES and len(HPATCHES_LARGE_SEQUENCES) == 8


def test_hpatches_reader_rescales_homographies_with_the_images(hpatches: Path) -> None:
    pair = HPatchesSequences(hpatches, max_size=30)[7]  # 60 x 40 -> 30 x 20: half size
    assert pair.image0.shape == (1, 3, 20, 30)
    # pixel centres: x' = (x + 0.5) / 2 - 0.5, so a shift by (4, 8) pixels becomes (2, 4)
    assert torch.allclose(pair.H_0to1, torch.from_numpy(translation(2, 4)), atol=1e-12)
    # the pixels of read_image(path, max_size), the reader of every command: area interpolation, shrink only
    full = read_image(hpatches / "v_fixture" / "1.ppm")
    assert torch.equal(HPatchesSequences(hpatches, max_size=40)[7].image0, resize_max_side(full, 40)[0])
    assert (pair.image0 - resize_max_side(full, 30)[0]).abs().max() <= 0.5 / 255 + 1e-6  # halved by PIL: 8-bit
    assert torch.equal(HPatchesSequences(hpatches, max_size=100)[7].image0, full)


@pytest.mark.parametrize(
    ("damage", "error", "names"),
    [
        (lambda root: (root / "v_fixture" / "H_1_4").unlink(), FileNotFoundError, "H_1_4"),
        (lambda root: (root / "v_fixture" / "5.ppm").unlink(), FileNotFoundError, "5.ppm"),
        (lambda root: (root / "v_fixture" / "H_1_4").write_text("1 2 3\n"), ValueError, "H_1_4"),
        (lambda root: (root / "v_fixture" / "4.ppm").write_bytes(b"not an image"), ValueError, "4.ppm"),
    ],
)
def test_hpatches_reader_errors_name_the_path(hpatches: Path, damage, error: type, names: str) -> None:
    damage(hpatches)
    with pytest.raises(error, match=names):
        dataset = HPatchesSequences(hpatches)
        dataset[7]


def test_hpatches_reader_refuses_a_folder_without_sequences(tmp_path: Path) -> None:
    (tmp_path / "images").mkdir()
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        HPatchesSequences(tmp_path)
    with pytest.raises(FileNotFoundError, match="missing"):
        HPatchesSequences(tmp_path / "missing")


@pytest.mark.parametrize("pickled", [False, True])
def test_megadepth1500_reader_in_loftr_format(tmp_path: Path, pickled: bool) -> None:
    dataset = MegaDepth1500(write_megadepth(tmp_path, pickled=pickled), max_size=40)
    assert len(dataset) == 2
    pair = dataset[1]
    assert (pair.name, pair.scene) == (f"{MEGADEPTH_SCENE}/1", MEGADEPTH_SCENE)
    assert pair.image0.shape == (1, 3, 30, 40) and pair.image1.shape == (1, 3, 30, 40)  # 80 x 60 at max size 40
    # COLMAP K (corner convention) -> pixel centres (c - 0.5) -> half size: f / 2, (c - 0.5 + 0.5) / 2 - 0.5
    fx, fy, cx, cy = MEGADEPTH_K[0, 0], MEGADEPTH_K[1, 1], MEGADEPTH_K[0, 2], MEGADEPTH_K[1, 2]
    expected_K = torch.tensor([[fx / 2, 0, cx / 2 - 0.5], [0, fy / 2, cy / 2 - 0.5], [0, 0, 1]], dtype=torch.float64)
    assert torch.allclose(pair.K0, expected_K) and torch.allclose(pair.K1, expected_K)
    poses = megadepth_poses()
    assert torch.allclose(pair.T_0to1, torch.from_numpy(poses[2] @ np.linalg.inv(poses[1])))


def test_megadepth1500_reader_errors_name_the_path(tmp_path: Path) -> None:
    root = write_megadepth(tmp_path)
    (root / "Undistorted_SfM" / "0015" / "images" / "2.jpg").unlink()
    with pytest.raises(FileNotFoundError, match="2.jpg"):
        MegaDepth1500(root)
    np.savez(root / "megadepth_test_1500_scene_info" / f"{MEGADEPTH_SCENE}.npz", image_paths=np.array(["x"]))
    with pytest.raises(ValueError, match=f"{MEGADEPTH_SCENE}.npz.*pair_infos"):
        MegaDepth1500(root)
    with pytest.raises(FileNotFoundError, match="elsewhere"):
        MegaDepth1500(root, scene_info=root / "elsewhere")


def test_megadepth1500_max_size_only_shrinks(tmp_path: Path) -> None:
    """max_size means what it means everywhere: 80 x 60 images stay as they are, and K only changes convention."""
    pair = MegaDepth1500(write_megadepth(tmp_path), max_size=840)[0]
    assert pair.image0.shape == (1, 3, 60, 80)
    expected_K = torch.from_numpy(MEGADEPTH_K).clone()
    expected_K[:2, 2] -= 0.5
    assert torch.equal(pair.K0, expected_K)
    assert MegaDepth1500(tmp_path, max_size=None)[0].image0.shape == (1, 3, 60, 80)


def test_builtin_benchmark_layout_content_and_idempotence(builtin_root: Path) -> None:
    dataset = HPatchesSequences(builtin_root, exclude=())
    assert dataset.sequences == ["i_builtin_coffee_0", "v_builtin_coffee_0"]
    assert len(dataset) == 10
    for pair in dataset:
        assert pair.image0.shape == pair.image1.shape == (1, 3, 128, 128)
        # the view is the reference seen through H: warp the reference and compare where it has content
        warped = warp_perspective(pair.image0, pair.H_0to1[None].float(), (128, 128), align_corners=True)[0]
        inside = warp_perspective(torch.ones(1, 1, 128, 128), pair.H_0to1[None].float(), (128, 128))[0, 0] > 0.99
        a, b = warped[:, inside].flatten(), pair.image1[0][:, inside].flatten()
        correlation = torch.corrcoef(torch.stack([a, b]))[0, 1]
        assert inside.float().mean() > 0.2 and correlation > 0.8, (pair.name, float(correlation))
    assert all(torch.allclose(p.H_0to1, torch.eye(3, dtype=torch.float64)) for p in dataset if p.kind == "i")
    assert not any(torch.allclose(p.H_0to1, torch.eye(3, dtype=torch.float64)) for p in dataset if p.kind == "v")

    stamp = {path: path.stat().st_mtime_ns for path in builtin_root.rglob("*")}
    write_builtin_benchmark(builtin_root, seed=0, **BUILTIN_OPTIONS)  # same configuration: nothing rewritten
    assert stamp == {path: path.stat().st_mtime_ns for path in builtin_root.rglob("*")}
    with pytest.raises(FileExistsError, match="another configuration"):
        write_builtin_benchmark(builtin_root, seed=1, **BUILTIN_OPTIONS)
    assert json.loads((builtin_root / "builtin_benchmark.json").read_text())["seed"] == 0


def test_builtin_benchmark_is_reproducible_in_any_subset_and_never_writes_into_foreign_folders(tmp_path: Path) -> None:
    options = {**BUILTIN_OPTIONS, "crop_size": 48}
    first = write_builtin_benchmark(tmp_path / "a", seed=3, **options)
    second = write_builtin_benchmark(tmp_path / "b", seed=3, **{**options, "names": ("brick", "coffee")})
    assert (first / "v_builtin_coffee_0" / "H_1_3").read_text() == (second / "v_builtin_coffee_0" / "H_1_3").read_text()
    view = Path("v_builtin_coffee_0") / "6.ppm"
    assert (first / view).read_bytes() == (second / view).read_bytes()
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        write_builtin_benchmark(foreign, **options)
    assert [path.name for path in foreign.iterdir()] == ["notes.txt"]
    with pytest.raises(ValueError, match="astronaut"):
        write_builtin_benchmark(tmp_path / "c", names=("astronaut",))  # a training photo
