"""Blank images and images too large for memory, into RDNMatcher: a blank image gives no matches and a near-blank one
low confidence, where real photos keep theirs bit for bit; a pair beyond the memory available is refused in one
error before anything is allocated."""

import os
import subprocess
import sys

import pytest
import torch
from PIL import Image

from rdn_kornia import RDNFeature, RDNMatcher, memory
from rdn_kornia.checks import check_image
from rdn_kornia.cli import main
from rdn_kornia.data import builtin_images
from rdn_kornia.image import max_side_size, resize_max_side
from rdn_kornia.matcher import MatcherConfig, pipeline
from rdn_kornia.memory import InsufficientMemoryError, available_memory


@pytest.fixture(scope="module")
def shipped():
    return RDNMatcher(RDNFeature.from_pretrained())


@pytest.fixture(scope="module")
def untrained():
    torch.manual_seed(0)  # module fixtures are built before the per-test seed
    return RDNMatcher(RDNFeature(mchan=1, pool_sizes=(8,), lattice=True, bf16=False).eval())


@pytest.fixture
def shifted(photo):
    """A crop of the astronaut and the same crop moved by (5, 3) px: a pair whose matches are known."""
    return photo[..., 103:359, 105:361].contiguous(), photo[..., 100:356, 100:356].contiguous()


def _grey(level: int, colour=(1, 1, 1)) -> torch.Tensor:
    return (torch.tensor(colour, dtype=torch.float32) * level / 255).view(1, 3, 1, 1).expand(1, 3, 256, 320).clone()


UNIFORM = {
    "grey 128 and 200": (_grey(128), _grey(200)),
    "grey 128 and itself": (_grey(128), _grey(128)),
    "red and itself": (_grey(255, (1, 0, 0)), _grey(255, (1, 0, 0))),  # contrast 0 in each channel, not across
}


@pytest.mark.parametrize("case", UNIFORM)
def test_uniform_images_give_no_matches(shipped, case):
    image0, image1 = UNIFORM[case]
    out = shipped({"image0": image0, "image1": image1})
    assert len(out["confidence"]) == 0 and out["keypoints0"].shape == (0, 2) and out["lafs1"].shape == (1, 0, 2, 3)
    grids = shipped.describe(image0), shipped.describe(image1)._replace(maps=None)  # as the SfM path matches
    assert len(shipped.match_described(*grids)[2]) == 0


def test_without_the_rule_a_uniform_image_matches_itself_at_full_confidence(shipped):
    """The hostile case the rule removes: without it, every descriptor of a uniform image is alike."""
    out = RDNMatcher(shipped.feature, full_contrast=None)({"image0": _grey(128), "image1": _grey(128)})
    assert len(out["confidence"]) > 0 and out["confidence"].max() > 0.99


def _near_blank(image: torch.Tensor) -> dict[str, torch.Tensor]:
    return {"1/255 of the range": 0.5 + image / 255, "dark (x 0.05)": image * 0.05}


@pytest.mark.parametrize("case", ["1/255 of the range", "dark (x 0.05)"])
def test_near_blank_confidence_is_below_a_real_pairs(shipped, shifted, case):
    """A photo at a 255th of its contrast, or 20 times darker, matched to itself shifted: every confidence below the
    median of the same pair at full contrast (without the rule, above it)."""
    real = shipped({"image0": shifted[0], "image1": shifted[1]})["confidence"]
    image0, image1 = (_near_blank(image)[case] for image in shifted)
    low = shipped({"image0": image0, "image1": image1})["confidence"]
    unscaled = RDNMatcher(shipped.feature, full_contrast=None)({"image0": image0, "image1": image1})["confidence"]
    assert len(low) > 0 and low.max() < real.median() < unscaled.max()


def test_low_contrast_scales_the_confidence_and_keeps_the_matches(shipped, shifted):
    """Below ``full_contrast`` the matches are those of the unscaled matcher and their confidences those times the
    lower contrast of the pair over ``full_contrast``."""
    image0, image1 = 0.5 + 0.02 * shifted[0], 0.5 + 0.04 * shifted[1]
    out = shipped({"image0": image0, "image1": image1})
    unscaled = RDNMatcher(shipped.feature, full_contrast=None)({"image0": image0, "image1": image1})
    factor = float(min(check_image(image0), check_image(image1))) / MatcherConfig().full_contrast
    assert 0.05 < factor < 0.1
    for key in ("keypoints0", "keypoints1", "batch_indexes"):
        assert torch.equal(out[key], unscaled[key])
    torch.testing.assert_close(out["confidence"], factor * unscaled["confidence"], rtol=1e-6, atol=0)


def test_real_photos_keep_their_confidence_bit_for_bit(shipped, shifted):
    """Every built-in photo has more than ``full_contrast``, and a real pair's outputs are those without the rule."""
    contrasts = {name: float(check_image(image[None])[0]) for name, image in builtin_images("all")}
    assert min(contrasts.values()) > MatcherConfig().full_contrast, contrasts
    pair = {"image0": shifted[0], "image1": shifted[1]}
    out, unscaled = shipped(pair), RDNMatcher(shipped.feature, full_contrast=None)(pair)
    assert len(out["confidence"]) > 1000
    for key in out:
        assert torch.equal(out[key], unscaled[key]), key


@pytest.mark.parametrize("value", [0.0, -0.1, 1.5])
def test_full_contrast_outside_its_range_is_refused(value):
    with pytest.raises(ValueError, match=r"full_contrast must be in \(0, 1\] or None"):
        MatcherConfig(full_contrast=value)


def test_the_match_command_finds_nothing_between_blank_files(tmp_path, capsys):
    paths = [tmp_path / "grey128.png", tmp_path / "grey200.png"]
    for path, level in zip(paths, (128, 200)):
        Image.new("RGB", (320, 240), (level, level, level)).save(path)
    assert main(["match", *map(str, paths), "--random-init", "1", "--output", str(tmp_path / "m.png")]) == 0
    assert "0 matches, 0 RANSAC inliers" in capsys.readouterr().out


# memory: a pair refused before anything is allocated

_SIZE = (1024, 1536)  # (H, W): 19 MB of float32 RGB, with a monkeypatched budget below what matching it needs


@pytest.fixture
def budget(monkeypatch, untrained):
    """The memory available on every device, set to what matching a pair shrunk to a long side of 512 px needs."""
    shrunk = max_side_size(*_SIZE, 512)
    available = untrained.peak_memory(shrunk, shrunk)
    monkeypatch.setattr(pipeline, "available_memory", lambda device: available)
    return available


def test_a_pair_beyond_the_available_memory_is_refused_before_anything_is_allocated(untrained, budget, monkeypatch):
    image = torch.zeros(1, 3, *_SIZE)
    needed = untrained.peak_memory(_SIZE, _SIZE)
    assert needed > budget
    with monkeypatch.context() as patched:
        patched.setattr(untrained.feature.descriptor, "encode", lambda *args, **kwargs: pytest.fail("FEN ran"))
        with pytest.raises(InsufficientMemoryError) as refused:
            untrained({"image0": image, "image1": image})
    assert isinstance(refused.value, MemoryError) and isinstance(refused.value, ValueError)  # the command's one line
    message = str(refused.value)
    assert "matching 1536 x 1024 px and 1536 x 1024 px" in message, message
    assert f"about {needed / 2**30:.1f} GiB" in message and f"the {budget / 2**30:.1f} GiB available on cpu" in message
    assert "a long side of 512 px" in message and "refine_radius=0" in message, message
    # the advice holds: the shrunk pair is matched within the budget, and without pixel windows the pair needs less
    shrunk = resize_max_side(torch.rand(1, 3, *_SIZE), 512)[0]
    assert len(untrained({"image0": shrunk, "image1": shrunk})["confidence"]) > 0
    assert RDNMatcher(untrained.feature, refine_radius=0).peak_memory(_SIZE, _SIZE) < needed / 5


def test_describing_one_image_beyond_the_available_memory_is_refused(untrained, monkeypatch):
    """With memory for FEN on the image's lattice only, describing it is refused where FEN must run at every pixel
    (``dense``, for pixel windows), and done where not."""
    available = untrained.peak_memory(_SIZE)
    assert untrained.peak_memory(_SIZE, dense=True) > available
    monkeypatch.setattr(pipeline, "available_memory", lambda device: available)
    image = torch.rand(1, 3, *_SIZE)
    with pytest.raises(InsufficientMemoryError, match=r"describing 1536 x 1024 px needs about .* GiB available on cpu"):
        untrained.describe(image, dense=True)
    assert untrained.describe(image).descriptors.shape[-1] == 256


def test_without_a_grid_cap_the_advice_names_max_keypoints(untrained, budget):
    matcher = RDNMatcher(RDNFeature(mchan=1, pool_sizes=(8,), max_keypoints=None).eval())
    image = torch.zeros(1, 3, *_SIZE)
    with pytest.raises(InsufficientMemoryError, match="max_keypoints") as refused:
        matcher({"image0": image, "image1": image})
    assert "refine_radius" not in str(refused.value)  # a stride-4 grid reads no pixel windows


def test_the_estimate_grows_with_the_pixels_and_the_grid():
    """About linear in the pixels where the grid is capped; the uncapped stride-4 grid adds its descriptors and the
    coarse stage's block distances, which grow faster."""
    capped = RDNMatcher(RDNFeature(mchan=1, bf16=False).eval())
    uncapped = RDNMatcher(RDNFeature(mchan=1, bf16=False, max_keypoints=None).eval())
    size, double = (3000, 4000), (6000, 8000)
    assert 3.8 < capped.peak_memory(double, double) / capped.peak_memory(size, size) < 4.2
    grid = (3000 // 4) * (4000 // 4)
    extra = 2 * (2 * grid * 256 * 4 + 4 * (grid // 16) ** 2)  # twice: descriptors of both grids, block distances
    assert uncapped.peak_memory(size, size) >= extra
    assert uncapped.peak_memory(double, double) / uncapped.peak_memory(size, size) > 8


_PEAK = """
import resource, sys, torch
from rdn_kornia import RDNFeature, RDNMatcher
torch.manual_seed(0)
matcher = RDNMatcher(RDNFeature(mchan=1, lattice=True, bf16=False, optimize=True).eval())  # as from_pretrained
height, width = int(sys.argv[1]), int(sys.argv[2])
image0 = torch.rand(1, 3, height, width)
image1 = image0.roll(5, -1)
matcher({"image0": image0[..., :64, :64], "image1": image1[..., :64, :64]})  # the first call's one-off allocations
before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
with open("/proc/self/status") as status:
    resident = next(int(line.split()[1]) * 1024 for line in status if line.startswith("VmRSS"))
matcher({"image0": image0, "image1": image1})
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
print(peak - resident, matcher.peak_memory((height, width), (height, width)))
"""


@pytest.mark.slow
@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="reads the resident memory from /proc")
def test_the_estimate_is_near_the_measured_peak():
    """In a fresh process, matching a 1536 x 1024 pair grows the resident memory by within a factor of two of the
    estimate: one that misses FEN's dense map of image 1, or counts it twice over, is further off."""
    result = subprocess.run([sys.executable, "-c", _PEAK, "1024", "1536"], capture_output=True, text=True, check=True)
    grown, estimate = map(int, result.stdout.split())
    assert grown / 2 < estimate < 2 * grown, (grown, estimate)


def test_available_memory_on_each_device(monkeypatch):
    physical = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    assert 2**20 <= available_memory() <= physical
    assert available_memory("meta") is None  # unknown: nothing is refused there
    monkeypatch.setattr(memory, "_MEMINFO", "/nonexistent/meminfo")
    assert available_memory("cpu") == physical  # no /proc/meminfo (macOS): the physical memory
    monkeypatch.delattr(os, "sysconf")
    assert available_memory("cpu") == memory.FALLBACK_MEMORY  # neither (Windows)
