"""Benchmark folders written in the real layouts (HPatches, LoFTR's MegaDepth-1500), small enough for a CPU."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
from PIL import Image

BUILTIN_OPTIONS = {"crop_size": 128, "sequences_per_image": 1, "names": ("coffee",)}
"""The tiny built-in benchmark of the tests: one photo, one sequence per split, 128 px (10 pairs)."""


def write_ppm(path: Path, height: int, width: int, seed: int) -> None:
    pixels = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(path)


def write_hpatches(root: Path, sequences: dict[str, list[np.ndarray]], height: int = 40, width: int = 60) -> Path:
    """HPatches layout: ``root/<sequence>/{1..6}.ppm`` and ``H_1_2`` ... ``H_1_6`` (given, one per view)."""
    for index, (sequence, homographies) in enumerate(sequences.items()):
        folder = root / sequence
        folder.mkdir(parents=True)
        for view in range(1, 7):
            write_ppm(folder / f"{view}.ppm", height, width, seed=10 * index + view)
        for view, H in zip(range(2, 7), homographies):
            np.savetxt(folder / f"H_1_{view}", H)
    return root


def translation(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]])


def _object_array(items: list) -> np.ndarray:
    array = np.empty(len(items), dtype=object)
    for index, item in enumerate(items):
        array[index] = item
    return array


MEGADEPTH_SCENE = "0015_0.1_0.3"
MEGADEPTH_K = np.array([[100.0, 0.0, 40.0], [0.0, 110.0, 30.0], [0.0, 0.0, 1.0]])


def megadepth_poses() -> list[np.ndarray]:
    poses = []
    for index in range(3):
        angle = 0.1 * index
        pose = np.eye(4)
        pose[:3, :3] = [[np.cos(angle), 0.0, np.sin(angle)], [0.0, 1.0, 0.0], [-np.sin(angle), 0.0, np.cos(angle)]]
        pose[:3, 3] = [0.5 * index, 0.1 * index, 0.2]
        poses.append(pose)
    return poses


def write_megadepth(root: Path, pickled: bool = False) -> Path:
    """LoFTR's MegaDepth-1500 layout: images under ``Undistorted_SfM``, scene-info files with ``pair_infos``.

    Three 80 x 60 images; index 3 is an image of the scene outside the test pairs (None, as in LoFTR's files).
    """
    images = root / "Undistorted_SfM" / "0015" / "images"
    images.mkdir(parents=True)
    paths = []
    for index in range(3):
        write_ppm(images / f"{index}.jpg", 60, 80, seed=index)
        paths.append(f"Undistorted_SfM/0015/images/{index}.jpg")
    info = {
        "image_paths": _object_array([*paths, None]),
        "depth_paths": _object_array([None] * 4),
        "intrinsics": _object_array([MEGADEPTH_K] * 3 + [None]),
        "poses": _object_array([*megadepth_poses(), None]),
        "pair_infos": _object_array([((0, 1), 0.2, np.zeros((0, 2))), ((1, 2), 0.25, np.zeros((0, 2)))]),
    }
    scene_info = root / "megadepth_test_1500_scene_info"
    scene_info.mkdir()
    if pickled:
        with (scene_info / f"{MEGADEPTH_SCENE}.npz").open("wb") as file:
            pickle.dump(info, file)
    else:
        np.savez(scene_info / f"{MEGADEPTH_SCENE}.npz", **info)
    (scene_info / "megadepth_test_1500.txt").write_text(f"{MEGADEPTH_SCENE}.npz\n")
    return root
