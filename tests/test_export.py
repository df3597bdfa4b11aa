"""hloc export: features.h5 / matches.h5 in hloc's layout, resizing, resuming, refusing, shards and 2-process DDP."""

import os
import subprocess
import sys
from pathlib import Path

import h5py
import lightning as L
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image
from torch.utils.data import DataLoader

from rdn_kornia import RDN, RDNFeature, save_rdn
from rdn_kornia.data import read_image
from rdn_kornia.export import (
    FeatureExtraction,
    ImageFolder,
    ShardedFeatureWriter,
    extract_features,
    list_h5_names,
    main,
    match_pairs,
    names_to_pair,
)

QUIET = {"accelerator": "cpu", "enable_progress_bar": False}


def save(photo: torch.Tensor, path: Path, x: int, y: int, width: int, height: int) -> torch.Tensor:
    """Write the crop ``photo[y:y+height, x:x+width]`` to ``path`` (format from the suffix) and return it (3, H, W)."""
    crop = photo[0, :, y : y + height, x : x + width]
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray((crop.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)).save(path)
    return read_image(path)


@pytest.fixture(scope="module")
def weights(tmp_path_factory) -> Path:
    torch.manual_seed(0)
    return save_rdn(RDN(mchan=1), tmp_path_factory.mktemp("weights") / "rdn.pt")


@pytest.fixture
def images(tmp_path, photo) -> Path:
    """A folder with a PNG, a PPM in a subfolder (names with '/') and a file that is not an image."""
    root = tmp_path / "images"
    save(photo, root / "a.png", 200, 180, 128, 96)
    save(photo, root / "sub" / "b.ppm", 120, 60, 96, 64)
    (root / "notes.txt").write_text("not an image")
    return root


def extract(images: Path, output: Path, weights: Path, **kwargs) -> Path:
    return extract_features(images, output, weights=weights, **{"resize_max": None, "stride": 8, **QUIET, **kwargs})


def read(path: Path) -> dict[str, dict[str, np.ndarray]]:
    with h5py.File(path, "r") as file:
        return {name: {key: value[()] for key, value in file[name].items()} for name in list_h5_names(file)}


def test_features_h5_has_hlocs_layout(images, tmp_path, weights):
    output = extract(images, tmp_path / "features.h5", weights)
    feature = RDNFeature.from_pretrained(weights, stride=8)
    with h5py.File(output, "r") as file:
        assert list_h5_names(file) == ["a.png", "sub/b.ppm"]
        assert isinstance(file["sub"]["b.ppm"], h5py.Group)  # '/' nests groups, as hloc reads them
        for name, (width, height) in (("a.png", (128, 96)), ("sub/b.ppm", (96, 64))):
            group = file[name]
            assert sorted(group) == ["descriptors", "image_size", "keypoints", "scores"]
            keypoints, descriptors = group["keypoints"][()], group["descriptors"][()]
            num = (height // 8) * (width // 8)
            assert keypoints.shape == (num, 2) and keypoints.dtype == np.float32
            assert descriptors.shape == (256, num) and descriptors.dtype == np.float32  # D x N
            assert group["scores"].shape == (num,) and group["scores"].dtype == np.float32
            assert group["image_size"][()].tolist() == [width, height]  # (W, H)
            assert group["keypoints"].attrs["uncertainty"] == pytest.approx(1.0)
            ys, xs = np.meshgrid(np.arange(height // 8) * 8 + 4, np.arange(width // 8) * 8 + 4, indexing="ij")
            np.testing.assert_array_equal(keypoints, np.stack([xs.ravel(), ys.ravel()], -1))
            with torch.inference_mode():
                _, _, expected = feature(read_image(images / name)[None])
            np.testing.assert_allclose(descriptors, expected[0].T.numpy(), atol=1e-6)


def test_resize_max_maps_keypoints_back_to_original_pixel_centres(tmp_path, photo, weights):
    root = tmp_path / "images"
    image = save(photo, root / "even.png", 200, 180, 128, 96)  # x0.5 exactly: 64 x 48
    save(photo, root / "odd.png", 100, 300, 130, 75)  # 64 x round(36.92) = 37: per-axis scales differ
    features = read(extract(root, tmp_path / "features.h5", weights, resize_max=64))

    # a resized pixel (8i + 4) covers original pixels 16i + 8 and 16i + 9: its centre is 16i + 8.5
    ys, xs = np.meshgrid(np.arange(6) * 16 + 8.5, np.arange(8) * 16 + 8.5, indexing="ij")
    np.testing.assert_array_equal(features["even.png"]["keypoints"], np.stack([xs.ravel(), ys.ravel()], -1))
    assert features["even.png"]["image_size"].tolist() == [128, 96]
    small = F.interpolate(image[None], size=(48, 64), mode="area")
    with torch.inference_mode():
        _, _, expected = RDNFeature.from_pretrained(weights, stride=8)(small)
    np.testing.assert_allclose(features["even.png"]["descriptors"], expected[0].T.numpy(), atol=1e-6)

    grid_y, grid_x = np.meshgrid(np.arange(5) * 8 + 4, np.arange(8) * 8 + 4, indexing="ij")
    expected = np.stack([(grid_x.ravel() + 0.5) * 130 / 64 - 0.5, (grid_y.ravel() + 0.5) * 75 / 37 - 0.5], -1)
    np.testing.assert_allclose(features["odd.png"]["keypoints"], expected, rtol=1e-6)
    assert features["odd.png"]["image_size"].tolist() == [130, 75]


def test_float16_stores_float_arrays_as_half(images, tmp_path, weights):
    full = read(extract(images, tmp_path / "f32.h5", weights))
    half = read(extract(images, tmp_path / "f16.h5", weights, float16=True))
    for name in full:
        for key in ("keypoints", "descriptors", "scores"):
            assert half[name][key].dtype == np.float16
            np.testing.assert_allclose(half[name][key], full[name][key], atol=2e-3)
        assert half[name]["image_size"].tolist() == full[name]["image_size"].tolist()
        assert np.issubdtype(half[name]["image_size"].dtype, np.integer)


def test_second_extract_adds_only_new_images(images, tmp_path, photo, weights, capsys):
    output = extract(images, tmp_path / "features.h5", weights)
    with h5py.File(output, "a") as file:
        file["a.png"].attrs["marker"] = "first run"  # a recomputed group would lose it
    before = read(output)
    save(photo, images / "sub" / "deeper" / "c.jpg", 50, 50, 64, 64)
    capsys.readouterr()
    extract(images, output, weights)
    assert "extracting 1 of 3 images" in capsys.readouterr().out
    after = read(output)
    assert sorted(after) == ["a.png", "sub/b.ppm", "sub/deeper/c.jpg"]
    for name in before:
        for key in before[name]:
            assert after[name][key].tobytes() == before[name][key].tobytes()
    with h5py.File(output, "r") as file:
        assert file["a.png"].attrs["marker"] == "first run"
    content = output.read_bytes()
    extract(images, output, weights)
    assert "nothing to extract" in capsys.readouterr().out and output.read_bytes() == content


def test_refuses_to_overwrite_without_overwrite(images, tmp_path, weights):
    output = extract(images, tmp_path / "features.h5", weights)
    content = output.read_bytes()
    with pytest.raises(FileExistsError, match="other settings"):
        extract(images, output, weights, stride=16)  # resuming would mix two grids in one file
    assert output.read_bytes() == content
    extract(images, output, weights, stride=16, overwrite=True)
    assert read(output)["a.png"]["keypoints"].shape == (48, 2)  # (96 / 16) * (128 / 16): afresh, stride 16

    other = tmp_path / "other.h5"
    other.write_text("not HDF5")
    with pytest.raises(ValueError, match="other.h5"):
        extract(images, other, weights)
    assert other.read_text() == "not HDF5"

    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png sub/b.ppm\n")
    matches = match_pairs(output, pairs, tmp_path / "matches.h5")
    content = matches.read_bytes()
    with pytest.raises(FileExistsError, match="other settings"):
        match_pairs(output, pairs, matches, matcher="smnn")
    assert matches.read_bytes() == content
    match_pairs(output, pairs, matches, matcher="smnn", overwrite=True)


def test_matches_h5_layout_and_pair_names_with_slashes(images, tmp_path, weights):
    features = extract(images, tmp_path / "features.h5", weights)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("# retrieval\nsub/b.ppm a.png\n\na.png sub/b.ppm\nsub/b.ppm a.png\n")  # one pair, thrice
    matches = match_pairs(features, pairs, tmp_path / "matches.h5")
    assert names_to_pair("sub/b.ppm", "a.png") == "sub-b.ppm/a.png"
    with h5py.File(matches, "r") as file:
        assert list(file) == ["sub-b.ppm"] and list(file["sub-b.ppm"]) == ["a.png"]  # nested, only one order
        group = file["sub-b.ppm"]["a.png"]
        matches0, scores0 = group["matches0"][()], group["matching_scores0"][()]
    n0, n1 = 8 * 12, 12 * 16
    assert matches0.shape == (n0,) and matches0.dtype == np.int16  # hloc writes int16
    assert scores0.shape == (n0,) and scores0.dtype == np.float16
    matched = matches0 > -1
    assert matched.any() and (matches0[~matched] == -1).all() and matches0.max() < n1
    assert (scores0[matched] > 0).all() and (scores0[~matched] == 0).all()
    assert len(set(matches0[matched].tolist())) == matched.sum()  # mutual: one-to-one


def test_match_pairs_on_a_shifted_copy_follows_the_shift(tmp_path, photo, weights):
    root = tmp_path / "images"
    save(photo, root / "view.png", 150, 100, 128, 128)
    save(photo, root / "shifted.png", 166, 108, 128, 128)  # shifted(x, y) = view(x + 16, y + 8)
    features = extract(root, tmp_path / "features.h5", weights)
    (tmp_path / "pairs.txt").write_text("view.png shifted.png\n")
    args = ["--features", str(features), "--pairs", str(tmp_path / "pairs.txt"), "--matcher", "smnn"]
    assert main(["match-pairs", *args, "--output", str(tmp_path / "matches.h5")]) == 0
    with h5py.File(tmp_path / "matches.h5", "r") as file, h5py.File(features, "r") as feats:
        matches0 = file[names_to_pair("view.png", "shifted.png")]["matches0"][()]
        keypoints0, keypoints1 = feats["view.png"]["keypoints"][()], feats["shifted.png"]["keypoints"][()]
    matched = np.flatnonzero(matches0 > -1)
    shifts = keypoints0[matched] - keypoints1[matches0[matched]]
    values, counts = np.unique(shifts, axis=0, return_counts=True)
    assert len(matched) >= 50
    assert values[counts.argmax()].tolist() == [16.0, 8.0]
    assert counts.max() >= 0.5 * len(matched)  # an untrained mchan=1 RDN: most, not all (random would be ~1%)


def test_match_pairs_errors_name_the_culprit(images, tmp_path, weights):
    features = extract(images, tmp_path / "features.h5", weights)
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("a.png sub/missing.jpg\n")
    with pytest.raises(ValueError, match="sub/missing.jpg"):
        match_pairs(features, pairs, tmp_path / "matches.h5")
    pairs.write_text("a.png\n")
    with pytest.raises(ValueError, match=r"pairs.txt:1"):
        match_pairs(features, pairs, tmp_path / "matches.h5")
    pairs.write_text("a.png sub/b.ppm\n")
    with pytest.raises(FileNotFoundError, match="nowhere.h5"):
        match_pairs(tmp_path / "nowhere.h5", pairs, tmp_path / "matches.h5")
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(features.read_bytes()[:2000])
    with pytest.raises(ValueError, match="corrupt.h5"):
        match_pairs(corrupt, pairs, tmp_path / "matches.h5")


def test_duplicates_are_written_once_and_shards_merged(images, tmp_path, weights):
    output = tmp_path / "features.h5"
    writer = ShardedFeatureWriter(output, settings="{}")
    loader = DataLoader(ImageFolder(images, ["a.png", "sub/b.ppm"]), batch_size=1, sampler=[0, 1, 1, 0])  # padded
    trainer = L.Trainer(logger=False, callbacks=[writer], enable_model_summary=False, **QUIET)
    trainer.predict(FeatureExtraction(RDNFeature.from_pretrained(weights)), loader, return_predictions=False)
    assert sorted(read(output)) == ["a.png", "sub/b.ppm"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5", "images"]  # shards merged and deleted


def test_shards_of_an_interrupted_run_are_merged_not_recomputed(images, tmp_path, weights):
    interrupted = extract(images, tmp_path / "earlier.h5", weights)
    with h5py.File(interrupted, "a") as file:
        file["a.png"].attrs["marker"] = "from the shard"
    output = tmp_path / "features.h5"
    interrupted.rename(tmp_path / "features.h5.rank0.h5")  # the name this run's rank 0 writes to
    (tmp_path / "features.h5.rank1.h5").write_bytes(b"killed mid-write")
    extract(images, output, weights)
    assert sorted(read(output)) == ["a.png", "sub/b.ppm"]
    with h5py.File(output, "r") as file:
        assert file["a.png"].attrs["marker"] == "from the shard"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5", "images"]


@pytest.mark.slow
def test_two_process_ddp_extraction_equals_one_process(images, tmp_path, photo, weights):
    save(photo, images / "c.png", 10, 10, 80, 72)  # 3 images over 2 processes: an uneven split
    single = read(extract(images, tmp_path / "single.h5", weights))
    ddp = tmp_path / "ddp.h5"
    args = ["extract", "--image-dir", str(images), "--output", str(ddp), "--weights", str(weights)]
    args += [
        "--stride",
        "8",
        "--resize-max",
        "0",
        "--num-workers",
        "0",
        "--devices",
        "2",
        "--strategy",
        "ddp",
        "--accelerator",
        "cpu",
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def run() -> str:
        command = [sys.executable, "-m", "rdn_kornia.export", *args]
        result = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
        assert result.returncode == 0, result.stderr[-3000:]
        assert sorted(p.name for p in tmp_path.iterdir()) == ["ddp.h5", "images", "single.h5"]  # no shard left
        return result.stdout + result.stderr

    assert "Starting with 2 processes" in run()
    features = read(ddp)
    assert sorted(features) == sorted(single) == ["a.png", "c.png", "sub/b.ppm"]
    save(photo, images / "d.png", 30, 40, 64, 64)  # resuming with 1 image for 2 processes: one runs it twice
    assert "extracting 1 of 4 images" in run()
    resumed = read(ddp)
    assert sorted(resumed) == ["a.png", "c.png", "d.png", "sub/b.ppm"]
    assert all(resumed[name]["descriptors"].tobytes() == features[name]["descriptors"].tobytes() for name in features)
    for name in single:
        np.testing.assert_array_equal(features[name]["keypoints"], single[name]["keypoints"])
        np.testing.assert_allclose(features[name]["descriptors"], single[name]["descriptors"], atol=1e-5)
        np.testing.assert_array_equal(features[name]["image_size"], single[name]["image_size"])
