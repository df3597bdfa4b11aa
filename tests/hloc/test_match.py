"""match-pairs: matches.h5 in hloc's layout, one pair's matching, resuming, refusing, errors naming the culprit."""

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rdn_kornia.hloc import match_descriptors, match_pairs, names_to_pair, read_pairs
from rdn_kornia.hloc.h5 import SETTINGS_ATTR, shard_path, write_group
from rdn_kornia.matching import descriptor_matcher

from .helpers import extract, image_folder, read, save


@pytest.fixture(scope="module")
def extracted(tmp_path_factory, photo) -> Path:
    root = tmp_path_factory.mktemp("extracted")
    return extract(image_folder(root / "images", photo), root / "features.h5")


@pytest.fixture
def features(extracted, tmp_path) -> Path:
    """A copy of a features file of a.png (128 x 96) and sub/b.ppm (96 x 64), at stride 8."""
    return Path(shutil.copyfile(extracted, tmp_path / "features.h5"))


@pytest.fixture
def pairs(tmp_path) -> Path:
    path = tmp_path / "pairs.txt"
    path.write_text("a.png sub/b.ppm\n")
    return path


def test_match_descriptors_is_mutual_and_hlocs_dtypes():
    descriptors0 = F.normalize(torch.randn(50, 16), dim=-1)
    descriptors1 = torch.cat([descriptors0[:30].flip(0), F.normalize(torch.randn(40_000, 16), dim=-1)])
    matches0, scores0 = match_descriptors(descriptors0, descriptors1, descriptor_matcher("mnn"))
    assert matches0.dtype == np.int32 and scores0.dtype == np.float16  # 40030 keypoints: beyond int16
    np.testing.assert_array_equal(matches0[:30], np.arange(29, -1, -1))  # each finds its copy
    np.testing.assert_allclose(scores0[:30], 1.0, atol=1e-3)
    matched = matches0 > -1
    assert len(set(matches0[matched].tolist())) == matched.sum() and (scores0[~matched] == 0).all()

    matches0, _ = match_descriptors(descriptors0, descriptors0[:30], descriptor_matcher("mnn"))
    assert matches0.dtype == np.int16
    empty, scores = match_descriptors(descriptors0, descriptors0[:0], descriptor_matcher("mnn"))
    assert (empty == -1).all() and (scores == 0).all() and empty.shape == (50,)


def test_matches_h5_layout_and_pair_names_with_slashes(features, tmp_path):
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("# retrieval\nsub/b.ppm a.png\n\na.png sub/b.ppm\nsub/b.ppm a.png\n")  # one pair, thrice
    assert read_pairs(pairs) == [("sub/b.ppm", "a.png"), ("a.png", "sub/b.ppm"), ("sub/b.ppm", "a.png")]
    matches = match_pairs(features, pairs, tmp_path / "matches.h5", progress=False)
    assert names_to_pair("sub/b.ppm", "a.png") == "sub-b.ppm/a.png"
    with h5py.File(matches, "r") as file:
        assert list(file) == ["sub-b.ppm"] and list(file["sub-b.ppm"]) == ["a.png"]  # nested, only one order
        group = file["sub-b.ppm"]["a.png"]
        assert sorted(group) == ["matches0", "matching_scores0"] and sorted(group.attrs) == []
        matches0, scores0 = group["matches0"][()], group["matching_scores0"][()]
    n0, n1 = 8 * 12, 12 * 16
    assert matches0.shape == (n0,) and matches0.dtype == np.int16  # hloc writes int16
    assert scores0.shape == (n0,) and scores0.dtype == np.float16
    matched = matches0 > -1
    assert matched.any() and (matches0[~matched] == -1).all() and matches0.max() < n1
    assert (scores0[matched] > 0).all() and (scores0[~matched] == 0).all()
    assert len(set(matches0[matched].tolist())) == matched.sum()  # mutual: one-to-one
    assert sorted(p.name for p in tmp_path.iterdir()) == ["features.h5", "matches.h5", "pairs.txt"]


def test_match_pairs_on_a_shifted_copy_follows_the_shift(tmp_path, photo):
    root = tmp_path / "images"
    save(photo, root / "view.png", 150, 100, 128, 128)
    save(photo, root / "shifted.png", 166, 108, 128, 128)  # shifted(x, y) = view(x + 16, y + 8)
    features = extract(root, tmp_path / "features.h5")
    (tmp_path / "pairs.txt").write_text("view.png shifted.png\n")
    match_pairs(features, tmp_path / "pairs.txt", tmp_path / "matches.h5", "smnn", 0.9, progress=False)
    with h5py.File(tmp_path / "matches.h5", "r") as file, h5py.File(features, "r") as feats:
        matches0 = file[names_to_pair("view.png", "shifted.png")]["matches0"][()]
        keypoints0, keypoints1 = feats["view.png"]["keypoints"][()], feats["shifted.png"]["keypoints"][()]
    matched = np.flatnonzero(matches0 > -1)
    shifts = keypoints0[matched] - keypoints1[matches0[matched]]
    values, counts = np.unique(shifts, axis=0, return_counts=True)
    assert len(matched) >= 50
    assert values[counts.argmax()].tolist() == [16.0, 8.0]
    assert counts.max() >= 0.5 * len(matched)  # an untrained mchan=1 RDN: most, not all (random would be ~1%)


def test_resumes_and_refuses_other_settings_unchanged(features, pairs, tmp_path, capsys):
    matches = match_pairs(features, pairs, tmp_path / "matches.h5", progress=False)
    content = matches.read_bytes()
    for matcher, threshold in (("smnn", None), ("smnn", 0.8)):
        with pytest.raises(FileExistsError, match="other settings"):
            match_pairs(features, pairs, matches, matcher=matcher, threshold=threshold)
    with pytest.raises(ValueError, match="no ratio threshold"):
        match_pairs(features, pairs, matches, threshold=0.8)  # mnn would ignore it
    assert matches.read_bytes() == content
    capsys.readouterr()
    match_pairs(features, pairs, matches, progress=False)
    assert "nothing to match" in capsys.readouterr().out and matches.read_bytes() == content

    pairs.write_text("a.png sub/b.ppm\nsub/b.ppm sub/b.ppm\n")
    match_pairs(features, pairs, matches, progress=False)
    assert "matching 1 of 2 pairs" in capsys.readouterr().out
    assert sorted(read(matches)) == ["a.png/sub-b.ppm", "sub-b.ppm/sub-b.ppm"]
    match_pairs(features, pairs, matches, matcher="smnn", overwrite=True, progress=False)
    with h5py.File(matches, "r") as file:
        assert '"smnn"' in file.attrs[SETTINGS_ATTR]


def test_pairs_of_an_interrupted_run_are_kept(features, pairs, tmp_path):
    clean = read(match_pairs(features, pairs, tmp_path / "clean.h5", progress=False))
    output = tmp_path / "matches.h5"
    with h5py.File(tmp_path / "clean.h5", "r") as source, h5py.File(shard_path(output, 0), "w") as shard:
        shard.attrs[SETTINGS_ATTR] = source.attrs[SETTINGS_ATTR]
        write_group(shard, "a.png/sub-b.ppm", {**clean["a.png/sub-b.ppm"], "matches0": np.full(96, -1, np.int16)})
    match_pairs(features, pairs, output, progress=False)
    assert (read(output)["a.png/sub-b.ppm"]["matches0"] == -1).all()  # the shard's pair, not matched again
    assert sorted(p.name for p in tmp_path.iterdir()) == ["clean.h5", "features.h5", "matches.h5", "pairs.txt"]


def test_match_pairs_errors_name_the_culprit(features, pairs, tmp_path):
    output = tmp_path / "matches.h5"
    pairs.write_text("a.png sub/missing.jpg\n")
    with pytest.raises(ValueError, match="sub/missing.jpg"):
        match_pairs(features, pairs, output)
    pairs.write_text("a.png\n")
    with pytest.raises(ValueError, match=r"pairs.txt:1"):
        match_pairs(features, pairs, output)
    pairs.write_text("a.png sub/b.ppm\n")
    with pytest.raises(FileNotFoundError, match="nowhere.h5"):
        match_pairs(tmp_path / "nowhere.h5", pairs, output)
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(features.read_bytes()[:2000])
    with pytest.raises(ValueError, match="corrupt.h5"):
        match_pairs(corrupt, pairs, output)
    with pytest.raises(ValueError, match="is the features file"):
        match_pairs(features, pairs, features)
    assert not output.exists()


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_descriptors_are_refused_naming_the_image(features, pairs, tmp_path, value):
    with h5py.File(features, "a") as file:
        file["sub/b.ppm/descriptors"][3, 5] = value
    with pytest.raises(ValueError, match=r"features.h5: image 'sub/b.ppm' has non-finite \(NaN or Inf\)"):
        match_pairs(features, pairs, tmp_path / "matches.h5", progress=False)
    assert not (tmp_path / "matches.h5").exists()


def test_other_programs_files_are_refused_unchanged(features, pairs, tmp_path):
    foreign = tmp_path / "matches.h5"
    with h5py.File(foreign, "w") as file:
        file.create_group("a.png").create_group("sub-b.ppm")
        file.attrs["creator"] = "another tool"
    content = foreign.read_bytes()
    with pytest.raises(FileExistsError, match="matches.h5 was not written by rdn-kornia"):
        match_pairs(features, pairs, foreign)
    assert foreign.read_bytes() == content
    match_pairs(features, pairs, foreign, overwrite=True, progress=False)
    assert sorted(read(foreign)) == ["a.png/sub-b.ppm"]
