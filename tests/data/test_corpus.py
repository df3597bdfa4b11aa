"""The real-photo corpus: the shipped reviewed list, and builds from fake downloaded packages (no network)."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from rdn_kornia.data.corpus import (
    CORPUS_SOURCES,
    build_corpus,
    find_duplicates,
    load_sources,
    picture_signature,
    read_manifest,
)

RESERVED_NAMES = ("motorcycle", "hpatches", "oxford", "opencv", "middlebury", "tsukuba", "lena")


def texture(width: int, height: int, seed: int) -> np.ndarray:
    """A random smooth colour picture (H, W, 3) uint8, distinct per seed."""
    coarse = np.random.default_rng(seed).integers(0, 256, (6, 8, 3), dtype=np.uint8)
    return np.asarray(Image.fromarray(coarse).resize((width, height), Image.Resampling.BICUBIC))


def png_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    Image.fromarray(array).save(buffer, format="PNG")
    return buffer.getvalue()


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


@pytest.fixture
def fake_corpus(tmp_path: Path) -> tuple[Path, Path, dict]:
    """A source list with one fake wheel already in ``cache/downloads``: a photo, its half-size copy, a rendering, an
    npz photo and a test photo."""
    photo = texture(400, 300, 0)
    files = {
        "pkg/data/photo.png": png_bytes(photo),
        "pkg/data/photo_small.png": png_bytes(np.asarray(Image.fromarray(photo).resize((200, 150)))),
        "pkg/data/render.png": png_bytes(texture(300, 300, 1)),
        "pkg/data/test.png": png_bytes(texture(500, 250, 2)),
    }
    array = io.BytesIO()
    np.savez(array, data=texture(64, 48, 3)[..., 0])
    files["pkg/data/grey.npz"] = array.getvalue()
    archive = "fakepkg-1.0-py3-none-any.whl"
    downloads = tmp_path / "cache" / "downloads"
    downloads.mkdir(parents=True)
    with zipfile.ZipFile(downloads / archive, "w") as wheel:
        for name, data in files.items():
            wheel.writestr(name, data)

    def record(image_id: str, name: str, kind: str = "photo", **extra: object) -> dict:
        return {"id": image_id, "package": "fakepkg", "file": name, "license": "CC0-1.0", "sha256": sha(files[name]),
                "kind": kind, "description": image_id, **extra}  # fmt: skip

    sources = {
        "version": 1,
        "packages": {"fakepkg": {"registry": "pypi", "version": "1.0", "archive": archive}},
        "images": [
            record("photo", "pkg/data/photo.png"),
            record("photo-small", "pkg/data/photo_small.png"),
            record("render", "pkg/data/render.png", kind="rendering"),
            record("grey", "pkg/data/grey.npz", decode={"format": "npz", "key": "data"}),
            record("test-photo", "pkg/data/test.png"),
        ],
        "split": {"test": ["test-photo"], "reserved": {"builtin_val": ["grey"]}},
    }
    sources_path = tmp_path / "sources.json"
    sources_path.write_text(json.dumps(sources))
    return tmp_path / "cache", sources_path, sources


def test_build_writes_manifest_with_kinds_splits_sizes_and_duplicates(fake_corpus: tuple[Path, Path, dict]) -> None:
    cache, sources_path, sources = fake_corpus
    manifest = json.loads(build_corpus(cache, max_side=256, progress=False, sources=sources_path).read_text())
    entries = {entry["id"]: entry for entry in manifest["images"]}
    assert set(entries) == {"photo", "render", "grey", "test-photo"}
    assert manifest["duplicates"] == [{"id": "photo-small", "duplicate_of": "photo"}]
    assert {key: entry["split"] for key, entry in entries.items()} == {
        "photo": "train", "render": "train", "grey": "reserved", "test-photo": "test"
    }  # fmt: skip
    assert entries["render"]["kind"] == "rendering" and entries["photo"]["kind"] == "photo"
    assert entries["photo"]["size"] == [256, 192] and entries["photo"]["source_size"] == [400, 300]
    assert entries["grey"]["size"] == [64, 48]  # never enlarged
    listed = {record["id"]: record for record in sources["images"]}
    for image_id, entry in entries.items():
        written = cache / entry["path"]
        assert Image.open(written).size == tuple(entry["size"])
        assert entry["image_sha256"] == sha(written.read_bytes())
        assert entry["sha256"] == listed[image_id]["sha256"] and entry["version"] == "1.0"
    assert read_manifest(cache) == manifest


def test_build_resumes_without_the_archive_and_is_idempotent(fake_corpus: tuple[Path, Path, dict]) -> None:
    cache, sources_path, _ = fake_corpus
    first = build_corpus(cache, max_side=256, progress=False, sources=sources_path).read_text()
    written = {path: path.stat().st_mtime_ns for path in (cache / "images").iterdir()}
    shutil.rmtree(cache / "downloads")  # finished images need no archive (and so no network)
    assert build_corpus(cache, max_side=256, progress=False, sources=sources_path).read_text() == first
    assert {path: path.stat().st_mtime_ns for path in (cache / "images").iterdir()} == written


def test_build_refuses_a_changed_file_naming_it(fake_corpus: tuple[Path, Path, dict]) -> None:
    cache, sources_path, sources = fake_corpus
    sources["images"][2]["sha256"] = "0" * 64
    sources_path.write_text(json.dumps(sources))
    with pytest.raises(ValueError, match=r"fakepkg 1\.0: pkg/data/render\.png has sha256 .* newer version"):
        build_corpus(cache, max_side=256, progress=False, sources=sources_path)
    assert not (cache / "images" / "render.png").exists() and not (cache / "manifest.json").exists()


def test_build_names_a_file_missing_from_the_archive(fake_corpus: tuple[Path, Path, dict]) -> None:
    cache, sources_path, sources = fake_corpus
    sources["images"][0]["file"] = "pkg/data/gone.png"
    sources_path.write_text(json.dumps(sources))
    with pytest.raises(FileNotFoundError, match=r"fakepkg-1\.0-py3-none-any\.whl lacks .*gone\.png"):
        build_corpus(cache, max_side=256, progress=False, sources=sources_path)


def test_build_refuses_a_cache_of_another_size(fake_corpus: tuple[Path, Path, dict]) -> None:
    cache, sources_path, _ = fake_corpus
    build_corpus(cache, max_side=256, progress=False, sources=sources_path)
    with pytest.raises(FileExistsError, match="max_side"):
        build_corpus(cache, max_side=128, progress=False, sources=sources_path)


@pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")
def test_build_extracts_from_a_debian_package(tmp_path: Path) -> None:
    tree = tmp_path / "tree"
    (tree / "DEBIAN").mkdir(parents=True)
    (tree / "DEBIAN" / "control").write_text(
        "Package: fake-wallpapers\nVersion: 2.0-1\nArchitecture: all\nMaintainer: t <t@t>\nDescription: fake\n"
    )
    (tree / "usr/share/backgrounds").mkdir(parents=True)
    data = png_bytes(texture(300, 200, 5))
    (tree / "usr/share/backgrounds/leaf.png").write_bytes(data)
    (tmp_path / "cache" / "downloads").mkdir(parents=True)
    archive = tmp_path / "cache" / "downloads" / "fake-wallpapers_2.0-1_all.deb"
    subprocess.run(["dpkg-deb", "--build", str(tree), str(archive)], check=True, capture_output=True)
    sources = {
        "packages": {"fake-wallpapers": {"registry": "debian", "version": "2.0-1", "archive": archive.name}},
        "images": [{"id": "leaf", "package": "fake-wallpapers", "file": "usr/share/backgrounds/leaf.png",
                    "license": "GPL-2+", "sha256": sha(data), "kind": "photo", "description": "leaf"}],
        "split": {"test": []},
    }  # fmt: skip
    (tmp_path / "sources.json").write_text(json.dumps(sources))
    manifest = read_manifest(
        Path(build_corpus(tmp_path / "cache", progress=False, sources=tmp_path / "sources.json")).parent
    )
    assert manifest["images"][0]["size"] == [300, 200] and manifest["images"][0]["registry"] == "debian"


def test_duplicates_are_the_same_picture_at_any_size_not_similar_pictures() -> None:
    photo = Image.fromarray(texture(640, 480, 0))
    gradient = np.repeat(np.linspace(0, 255, 640, dtype=np.uint8)[None, :, None], 480, 0).repeat(3, 2)
    records = [
        ("photo", "a", picture_signature(photo)),
        ("photo-small", "b", picture_signature(photo.resize((160, 120), Image.Resampling.LANCZOS))),
        ("photo-crop", "c", picture_signature(photo.crop((0, 0, 600, 450)))),  # another framing: another picture
        ("other", "d", picture_signature(Image.fromarray(texture(640, 480, 1)))),
        ("gradient", "e", picture_signature(Image.fromarray(gradient))),
        ("gradient-reversed", "f", picture_signature(Image.fromarray(gradient[:, ::-1].copy()))),
        ("same-file", "d", picture_signature(Image.fromarray(texture(32, 32, 9)))),
    ]
    assert find_duplicates(records) == {"photo-small": "photo", "same-file": "other"}


def test_shipped_list_is_reviewed_split_and_free_of_reserved_sets() -> None:
    sources = load_sources(CORPUS_SOURCES)
    images = {record["id"]: record for record in sources["images"]}
    test = sources["split"]["test"]
    reserved = {image_id for ids in sources["split"]["reserved"].values() for image_id in ids}
    assert len(test) >= 10 and len(set(test)) == len(test)
    assert all(images[image_id]["kind"] == "photo" for image_id in test)
    assert not set(test) & reserved and reserved <= set(images)
    assert {"skimage-brick", "skimage-coffee", "skimage-text"} <= reserved  # the built-in benchmark's photos
    assert len({record["sha256"] for record in images.values()}) == len(images)
    for record in images.values():
        assert len(record["sha256"]) == 64 and record["license"] and record["description"]
        assert not any(name in record["file"].lower() for name in RESERVED_NAMES), record["file"]
    assert sum(record["kind"] == "photo" for record in images.values()) >= 50


def test_build_rebuilds_an_image_whose_listed_file_changed(fake_corpus: tuple[Path, Path, dict]) -> None:
    cache, sources_path, sources = fake_corpus
    build_corpus(cache, max_side=256, progress=False, sources=sources_path)
    before = (cache / "images" / "render.png").read_bytes()
    sources["images"][2].update(file="pkg/data/test.png", sha256=sources["images"][4]["sha256"])  # a reviewed update
    sources_path.write_text(json.dumps(sources))
    manifest = json.loads(build_corpus(cache, max_side=256, progress=False, sources=sources_path).read_text())
    assert (cache / "images" / "render.png").read_bytes() != before
    assert {"id": "render", "duplicate_of": "test-photo"} not in manifest["duplicates"]  # kept first: render
    assert {"id": "test-photo", "duplicate_of": "render"} in manifest["duplicates"]


def test_training_on_a_corpus_reads_only_its_train_photographs(tmp_path):
    from rdn_kornia.data.corpus import corpus_images, is_corpus

    images = [
        {"id": "b", "path": "images/b.png", "split": "train", "kind": "photo"},
        {"id": "a", "path": "images/a.png", "split": "train", "kind": "photo"},
        {"id": "r", "path": "images/r.png", "split": "train", "kind": "rendering"},
        {"id": "t", "path": "images/t.png", "split": "test", "kind": "photo"},
        {"id": "v", "path": "images/v.png", "split": "reserved", "kind": "photo"},
    ]
    (tmp_path / "manifest.json").write_text(json.dumps({"max_side": 64, "images": images, "duplicates": []}))
    assert is_corpus(tmp_path) and not is_corpus(tmp_path / "images")
    assert corpus_images(tmp_path) == [tmp_path / "images/a.png", tmp_path / "images/b.png"]
    assert corpus_images(tmp_path, ("photo", "rendering"))[-1] == tmp_path / "images/r.png"
