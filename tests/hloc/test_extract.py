"""extract: features.h5 in hloc's layout, resizing, resuming, refusing, shards, worker errors and 2-process DDP."""

import os
import subprocess
import sys
from pathlib import Path

import h5py
import lightning as L
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from rdn_kornia.hloc import FeatureExtraction, ImageFolder, ShardedFeatureWriter, list_h5_names
from rdn_kornia.hloc.extract import _one
from rdn_kornia.hloc.h5 import SETTINGS_ATTR, shard_path, write_group
from rdn_kornia.image import read_image

from .helpers import extract, image_folder, make_feature, read, save


@pytest.fixture
def images(tmp_path, photo) -> Path:
    return image_folder(tmp_path / "images", photo)


def test_features_h5_has_hlocs_layout(images, tmp_path):
    output = extract(images, tmp_path / "features.h5")
    feature = make_feature()
    with h5py.File(output, "r") as file:
        assert list_h5_names(file) == ["a.png", "sub/b.ppm"]
        assert isinstance(file["sub"]["b.ppm"], h5py.Group)  # '/' nests groups, as hloc reads them
        assert file.attrs[SETTINGS_ATTR]
        for name, (width, height) in (("a.png", (128, 96)), ("sub/b.ppm", (96, 64))):
            group = file[name]
            assert sorted(group) == ["descriptors", "image_size", "keypoints", "scores"]
            assert sorted(group.attrs) == []  # the shard's completion mark is not carried over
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
                _, _, expected = feature(read_image(images / name))
            np.testing.assert_allclose(descriptors, expected[0].T.numpy(), atol=1e-6)


def test_max_size_maps_keypoints_back_to_original_pixel_centres(tmp_path, photo):
    root = tmp_path / "images"
    save(photo, root / "even.png", 200, 180, 128, 96)  # x0.5 exactly: 64 x 48
    save(photo, root / "odd.png", 100, 300, 130, 75)  # 64 x round(36.92) = 37: per-axis scales differ
    features = read(extract(root, tmp_path / "features.h5", max_size=64))

    # a resized pixel (8i + 4) covers original pixels 16i + 8 and 16i + 9: its centre is 16i + 8.5
    ys, xs = np.meshgrid(np.arange(6) * 16 + 8.5, np.arange(8) * 16 + 8.5, indexing="ij")
    np.testing.assert_array_equal(features["even.png"]["keypoints"], np.stack([xs.ravel(), ys.ravel()], -1))
    assert features["even.png"]["image_size"].tolist() == [128, 96]
    small = read_image(root / "even.png", max_size=64)  # the network sees what the reader gives for max_size
    assert small.shape == (1, 3, 48, 64)
    with torch.inference_mode():
        _, _, expected = make_feature()(small)
    np.testing.assert_allclose(features["even.png"]["descriptors"], expected[0].T.numpy(), atol=1e-6)

    grid_y, grid_x = np.meshgrid(np.arange(5) * 8 + 4, np.arange(8) * 8 + 4, indexing="ij")
    expected = np.stack([(grid_x.ravel() + 0.5) * 130 / 64 - 0.5, (grid_y.ravel() + 0.5) * 75 / 37 - 0.5], -1)
    np.testing.assert_allclose(features["odd.png"]["keypoints"], expected, rtol=1e-6)
    assert features["odd.png"]["image_size"].tolist() == [130, 75]
    with pytest.raises(ValueError, match="max_size"):
        extract(root, tmp_path / "zero.h5", max_size=0)


def test_float16_stores_float_arrays_as_half(images, tmp_path):
    full = read(extract(images, tmp_path / "f32.h5"))
    half = read(extract(images, tmp_path / "f16.h5", float16=True))
    for name in full:
        for key in ("keypoints", "descriptors", "scores"):
            assert half[name][key].dtype == np.float16
            np.testing.assert_allclose(half[name][key], full[name][key], atol=2e-3)
        assert half[name]["image_size"].tolist() == full[name]["image_size"].tolist()
        assert np.issubdtype(half[name]["image_size"].dtype, np.integer)


def test_second_extract_adds_only_new_images(images, tmp_path, photo, capsys):
    output = extract(images, tmp_path / "features.h5")
    with h5py.File(output, "a") as file:
        file["a.png"].attrs["marker"] = "first run"  # a recomputed group would lose it
    before = read(output)
    save(photo, images / "sub" / "deeper" / "c.jpg", 50, 50, 64, 64)
    capsys.readouterr()
    extract(images, output)
    assert "extracting 1 of 3 images" in capsys.readouterr().out
    after = read(output)
    assert sorted(after) == ["a.png", "sub/b.ppm", "sub/deeper/c.jpg"]
    for name in before:
        for key in before[name]:
            assert after[name][key].tobytes() == before[name][key].tobytes()
    with h5py.File(output, "r") as file:
        assert file["a.png"].attrs["marker"] == "first run"
    content = output.read_bytes()
    extract(images, output)
    assert "nothing to extract" in capsys.readouterr().out and output.read_bytes() == content
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5", "images"]


def test_refuses_other_settings_and_files_of_other_programs_unchanged(images, tmp_path):
    output = extract(images, tmp_path / "features.h5")
    content = output.read_bytes()
    with pytest.raises(FileExistsError, match="other settings"):
        extract(images, output, make_feature(stride=16))  # resuming would mix two grids in one file
    with pytest.raises(FileExistsError, match="other settings"):
        extract(images, output, max_size=64)
    assert output.read_bytes() == content
    extract(images, output, make_feature(stride=16), overwrite=True)
    assert read(output)["a.png"]["keypoints"].shape == (48, 2)  # (96 / 16) * (128 / 16): afresh, stride 16

    not_hdf5 = tmp_path / "other.h5"
    not_hdf5.write_text("not HDF5")
    with pytest.raises(ValueError, match="other.h5"):
        extract(images, not_hdf5)
    assert not_hdf5.read_text() == "not HDF5"

    foreign = tmp_path / "foreign.h5"  # another program's file with groups and attributes but no dataset
    with h5py.File(foreign, "w") as file:
        file.create_group("a.png").attrs["note"] = "someone else's"
        file.attrs["creator"] = "another tool"
    content = foreign.read_bytes()
    with pytest.raises(FileExistsError, match="foreign.h5 was not written by rdn-kornia"):
        extract(images, foreign)
    assert foreign.read_bytes() == content


@pytest.mark.parametrize("num_workers", [0, 2])
def test_unreadable_image_gives_one_line_naming_it(images, tmp_path, num_workers):
    (images / "sub" / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    with pytest.raises(ValueError) as error:
        extract(images, tmp_path / "features.h5", num_workers=num_workers)
    message = str(error.value)
    assert "broken.jpg" in message and "\n" not in message and "Traceback" not in message
    assert sorted(read(shard_path(tmp_path / "features.h5", 0))) == [
        "a.png",
        "sub/b.ppm",
    ]  # done before it: kept for a re-run


def test_duplicates_are_written_once_and_shards_merged(images, tmp_path):
    output = tmp_path / "features.h5"
    writer = ShardedFeatureWriter(output, settings="{}")
    dataset = ImageFolder(images, ["a.png", "sub/b.ppm"])
    loader = DataLoader(dataset, batch_size=1, sampler=[0, 1, 1, 0], collate_fn=_one)  # padded
    trainer = L.Trainer(logger=False, callbacks=[writer], enable_model_summary=False, accelerator="cpu")
    trainer.predict(FeatureExtraction(make_feature()), loader, return_predictions=False)
    assert sorted(read(output)) == ["a.png", "sub/b.ppm"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5", "images"]  # shards merged and deleted


def test_complete_groups_of_an_interrupted_run_are_merged_the_rest_redone(images, tmp_path):
    clean = read(extract(images, tmp_path / "clean.h5"))
    output = tmp_path / "features.h5"
    with h5py.File(tmp_path / "clean.h5", "r") as source:
        settings = source.attrs[SETTINGS_ATTR]
    with h5py.File(shard_path(output, 0), "w") as shard:
        shard.attrs[SETTINGS_ATTR] = settings
        write_group(shard, "a.png", {**clean["a.png"], "scores": np.full(96 // 8 * 128 // 8, 7, np.float32)})
        shard.create_group("sub/b.ppm").create_dataset("keypoints", data=np.zeros((3, 2)))  # cut short by a kill
    shard_path(output, 1).write_bytes(b"killed mid-write")
    (tmp_path / ".features.h5.abc.partial").write_bytes(b"a merge cut short")
    extract(images, output)
    merged = read(output)
    assert (merged["a.png"]["scores"] == 7).all()  # taken from the shard, not recomputed
    np.testing.assert_array_equal(merged["sub/b.ppm"]["keypoints"], clean["sub/b.ppm"]["keypoints"])  # redone
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clean.h5", "features.h5", "images"]


@pytest.mark.slow
def test_two_process_ddp_extraction_equals_one_process(images, tmp_path, photo):
    save(photo, images / "c.png", 10, 10, 80, 72)  # 3 images over 2 processes: an uneven split
    single = read(extract(images, tmp_path / "single.h5"))
    ddp = tmp_path / "ddp.h5"
    script = tmp_path / "run.py"  # Lightning's DDP launcher runs the script once more per extra process
    script.write_text(
        "import sys\nfrom pathlib import Path\nfrom tests.hloc.helpers import extract\n"
        "extract(Path(sys.argv[1]), Path(sys.argv[2]), devices=2, strategy='ddp')\n"
    )
    command = [sys.executable, str(script), str(images), str(ddp)]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).parents[2])}

    def run() -> str:
        result = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
        assert result.returncode == 0, result.stderr[-3000:]
        assert sorted(p.name for p in tmp_path.iterdir()) == ["ddp.h5", "images", "run.py", "single.h5"]  # no shard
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
