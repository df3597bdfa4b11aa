"""Each public call reads an image's pixels for its checks once (one ``check_image`` per image), however many layers
it passes through."""

import sys

import kornia.feature as KF
import pytest
import torch

import rdn_kornia.checks
from rdn_kornia import RDNFeature, RDNMatcher
from rdn_kornia.matching import descriptor_matcher, match_pair
from rdn_kornia.refinement import GridMatchRefiner

torch.manual_seed(0)
_FEATURE = RDNFeature(mchan=1, pool_sizes=(8,), lattice=True).eval()
_IMAGE = torch.rand(1, 3, 48, 64)


@pytest.fixture
def checks(monkeypatch) -> list[str]:
    """The names of the images checked, wherever the check was imported."""
    seen, check = [], rdn_kornia.checks.check_image

    def counted(image, name="image"):
        seen.append(name)
        return check(image, name)

    for module in [m for key, m in sys.modules.items() if key.startswith("rdn_kornia")]:
        if getattr(module, "check_image", None) is check:
            monkeypatch.setattr(module, "check_image", counted)
    return seen


CALLS = {
    "RDNFeature": (lambda: _FEATURE(_IMAGE), ["image"]),
    "RDNDescriptor": (lambda: _FEATURE.descriptor(_IMAGE, _FEATURE.detector(_IMAGE)[0]), ["image"]),
    "RDNDescriptor.encode": (lambda: _FEATURE.descriptor.encode(_IMAGE), ["image"]),
    "RDNDescriptor.dense": (lambda: _FEATURE.descriptor.dense(_IMAGE), ["image"]),
    "RDN.at_points": (lambda: _FEATURE.descriptor.rdn.at_points(_IMAGE, torch.full((1, 3, 2), 6.0)), ["image"]),
    "RDNMatcher": (lambda: RDNMatcher(_FEATURE)({"image0": _IMAGE, "image1": _IMAGE}), ["image0", "image1"]),
    "match_pair(RDNMatcher)": (lambda: match_pair(RDNMatcher(_FEATURE), _IMAGE, _IMAGE), ["image0", "image1"]),
    "match_pair(LocalFeatureMatcher)": (
        lambda: match_pair(KF.LocalFeatureMatcher(_FEATURE, descriptor_matcher()), _IMAGE, _IMAGE),
        ["image", "image"],
    ),
    "GridMatchRefiner": (
        lambda: GridMatchRefiner(_FEATURE.descriptor)(_IMAGE, _IMAGE, torch.full((2, 2), 9.0), torch.full((2, 2), 9.0)),
        ["image0", "image1"],
    ),
}


@pytest.mark.parametrize("call", CALLS)
def test_each_image_is_checked_once_per_public_call(checks, call):
    run, expected = CALLS[call]
    with torch.inference_mode():
        run()
    assert checks == expected


def test_the_match_command_checks_each_image_once(checks, tmp_path, photo):
    from PIL import Image

    from rdn_kornia.cli import main

    paths = []
    for index, crop in enumerate((photo[0, :, 100:196, 100:228], photo[0, :, 104:200, 108:236])):
        paths.append(tmp_path / f"{index}.png")
        Image.fromarray((crop.permute(1, 2, 0).numpy() * 255).astype("uint8")).save(paths[-1])
    command = ["match", *map(str, paths), "--random-init", "1"]
    assert main([*command, "--cross-scale", "none", "--output", str(tmp_path / "m.png")]) == 0
    assert checks == ["image0", "image1"]
    # an untrained network matches this pair poorly, so it is matched across scales too: each shrunk copy once more
    checks.clear()
    assert main([*command, "--output", str(tmp_path / "m2.png")]) == 0
    assert checks == ["image0", "image1", "image1", "image0"]
