"""``rdn-kornia demo`` and ``match`` (the LightningCLI subcommands are tested in tests/test_training_cli.py)."""

import argparse
import re

import torch

from rdn_kornia.cli import FeatureOptions, _add_matcher_arguments, _pair_matcher, _sfm_matcher, main
from rdn_kornia.feature import MAX_KEYPOINTS, RDNFeature
from rdn_kornia.image import read_image
from rdn_kornia.matcher import MATCHER_MAX_KEYPOINTS, MatcherConfig, RDNMatcher
from rdn_kornia.matching import match_pair
from rdn_kornia.sfm import SFM_MAX_KEYPOINTS


def test_demo_writes_a_picture_and_never_overwrites(tmp_path, capsys):
    output = tmp_path / "matches.png"
    assert main(["demo", "--crop-size", "96", "--output", str(output)]) == 0
    assert output.stat().st_size > 1000 and "matches" in capsys.readouterr().out
    before = output.read_bytes()
    assert main(["demo", "--crop-size", "96", "--output", str(output)]) == 2
    assert "exists; pass --overwrite" in capsys.readouterr().err and output.read_bytes() == before


def test_match_two_files(tmp_path, photo, capsys):
    from PIL import Image

    # b.png is a.png moved by (-16, -8): a match is right when its image-1 point is its image-0 point minus that
    for name, crop in (("a.png", photo[0, :, 100:260, 100:300]), ("b.png", photo[0, :, 108:268, 116:316])):
        Image.fromarray((crop.permute(1, 2, 0).numpy() * 255).astype("uint8")).save(tmp_path / name)
    pair = [str(tmp_path / "a.png"), str(tmp_path / "b.png")]
    counts = {}
    every_pair = ["--unchecked-below", "none"]  # the check on this small pair even where it keeps few matches
    for value in (None, "none", "2", "1", "0.5", "0.1"):  # None: the default bound
        output = tmp_path / f"m_{value}.png"
        bound = ["--max-residual", value] if value else []
        assert main(["match", *pair, "--output", str(output), *bound, *every_pair]) == 0
        assert output.is_file()
        counts[value] = int(re.search(r"keypoints, (\d+) matches", capsys.readouterr().out)[1])
    assert MatcherConfig().max_residual == 1.0 and counts[None] == counts["1"]
    assert counts["none"] > counts["2"] > counts["1"] > counts["0.5"] > counts["0.1"] > 0  # each bound keeps fewer
    # the command's matches are RDNMatcher's with that bound; the ones the check drops are mostly wrong
    feature, images = RDNFeature.from_pretrained(), [read_image(path) for path in pair]
    accuracy = {}
    for value, bound in (("none", None), ("0.5", 0.5)):
        matches = match_pair(RDNMatcher(feature, max_residual=bound, unchecked_below=None), *images)
        assert len(matches.points0) == counts[value]
        errors = (matches.points1 - matches.points0 + torch.tensor([16.0, 8.0])).norm(dim=-1)
        accuracy[value] = float((errors <= 1.0).double().mean())
    assert accuracy["0.5"] > accuracy["none"] + 0.03
    # by default a pair whose check keeps fewer than unchecked_below matches keeps them all
    assert counts["0.1"] < MatcherConfig().unchecked_below
    assert main(["match", *pair, "--output", str(tmp_path / "m.png"), "--max-residual", "0.1"]) == 0
    assert int(re.search(r"keypoints, (\d+) matches", capsys.readouterr().out)[1]) == counts["none"]
    command = ["match", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--output", str(tmp_path / "zero.png")]
    assert main([*command, "--max-residual", "0"]) == 2 and "max_residual" in capsys.readouterr().err
    missing = tmp_path / "missing.png"
    assert main(["match", str(missing), str(tmp_path / "b.png"), "--output", str(tmp_path / "x.png")]) == 2
    assert str(missing) in capsys.readouterr().err


def test_each_command_caps_the_grid_for_how_it_matches():
    parser = argparse.ArgumentParser()
    _add_matcher_arguments(parser)
    args, untrained = parser.parse_args([]), FeatureOptions(random_init=1)
    # demo, match, evaluate's rdn: RDNMatcher, no all-pairs distances of points
    assert _pair_matcher(untrained, args).feature.detector.max_keypoints == MATCHER_MAX_KEYPOINTS
    assert untrained.build("rdn", grid_cap=MATCHER_MAX_KEYPOINTS).detector.max_keypoints == MATCHER_MAX_KEYPOINTS
    # extract, export-onnx, the brute-force methods: MAX_KEYPOINTS
    assert untrained.build().detector.max_keypoints == MAX_KEYPOINTS
    assert untrained.build("rdn_mnn", grid_cap=MATCHER_MAX_KEYPOINTS).detector.max_keypoints == MAX_KEYPOINTS
    # sfm and posebench: tracks for COLMAP
    sfm, _ = _sfm_matcher("rdn", untrained, args)
    assert sfm.feature.detector.max_keypoints == SFM_MAX_KEYPOINTS == MAX_KEYPOINTS < MATCHER_MAX_KEYPOINTS
    given = FeatureOptions(random_init=1, max_keypoints=5000)  # --max-keypoints wins everywhere
    assert _pair_matcher(given, args).feature.detector.max_keypoints == 5000
    assert _sfm_matcher("rdn", given, args)[0].feature.detector.max_keypoints == 5000


def test_evaluate_records_the_grid_cap_each_method_got(tmp_path):
    import json

    command = ["evaluate", "--dataset", "builtin", "--root", str(tmp_path / "builtin"), "--random-init", "1"]
    command += ["--method", "rdn", "rdn_mnn", "--max-pairs", "1", "--num-examples", "1", "--no-progress"]
    assert main([*command, "--output", str(tmp_path / "out")]) == 0
    caps = {m: json.loads((tmp_path / "out" / m / "summary.json").read_text())["run"] for m in ("rdn", "rdn_mnn")}
    assert caps["rdn"]["max_keypoints"] == MATCHER_MAX_KEYPOINTS and caps["rdn_mnn"]["max_keypoints"] == MAX_KEYPOINTS
