"""Bad tensors into every public entry point of the kornia API: each is refused with a message naming the problem."""

import kornia.feature as KF
import pytest
import torch

from rdn_kornia import RDN, DenseGridDetector, RDNDescriptor, RDNFeature
from rdn_kornia.matching import descriptor_matcher, match_pair
from rdn_kornia.refinement import GridMatchRefiner

torch.manual_seed(0)
_FEATURE = RDNFeature(mchan=1, stride=8).eval()
_GOOD = torch.rand(1, 3, 32, 32)


_LAFS = DenseGridDetector(stride=8)(_GOOD)[0]


ENTRY_POINTS = {
    "RDNFeature": lambda image: _FEATURE(image),
    "RDNDescriptor": lambda image: _FEATURE.descriptor(image, _LAFS),
    "RDNDescriptor.encode": lambda image: _FEATURE.descriptor.encode(image),
    "RDNDescriptor.dense": lambda image: _FEATURE.descriptor.dense(image),
    "RDN.forward": lambda image: _FEATURE.descriptor.rdn(image),
    "RDN.at_points": lambda image: _FEATURE.descriptor.rdn.at_points(image, torch.zeros(1, 1, 2)),
    "match_pair": lambda image: match_pair(KF.LocalFeatureMatcher(_FEATURE, descriptor_matcher()), image, _GOOD),
    "GridMatchRefiner": lambda image: GridMatchRefiner(_FEATURE.descriptor)(
        image, _GOOD, torch.zeros(1, 2), torch.zeros(1, 2)
    ),
}

BAD_IMAGES = {
    "rank 3": (torch.rand(3, 32, 32), ValueError, r"\(B, C, H, W\)"),
    "2 channels": (torch.rand(1, 2, 32, 32), ValueError, "channels"),
    "uint8": ((torch.rand(1, 3, 32, 32) * 255).to(torch.uint8), TypeError, "divide uint8 images by 255"),
    "NaN": (torch.full((1, 3, 32, 32), float("nan")), ValueError, "NaN"),
    "Inf": (torch.full((1, 3, 32, 32), float("inf")), ValueError, "NaN or Inf"),
    "0..255 floats": (torch.rand(1, 3, 32, 32) * 255, ValueError, "divide 0..255 images by 255"),
    "[-1, 1]": (torch.rand(1, 3, 32, 32) * 2 - 1, ValueError, r"\[0, 1\]"),
    "ImageNet-normalised": ((torch.rand(1, 3, 32, 32) - 0.45) / 0.225, ValueError, r"\[0, 1\]"),
    "empty": (torch.rand(1, 3, 0, 32), ValueError, "empty"),
    "a list": ([[0.5]], TypeError, "torch.Tensor"),
}


@pytest.mark.parametrize("entry", ENTRY_POINTS)
@pytest.mark.parametrize("case", BAD_IMAGES)
def test_bad_images_are_refused_naming_the_problem(entry, case):
    image, error, message = BAD_IMAGES[case]
    with pytest.raises(error, match=message):
        ENTRY_POINTS[entry](image)


def test_rounding_outside_the_range_is_accepted():
    image = (_GOOD * 1.002 - 0.001).clamp(-0.002, 1.002)
    assert _FEATURE(image)[2].shape == (1, 16, 256)


@pytest.mark.parametrize("entry", ["RDNFeature", "RDNDescriptor", "RDNDescriptor.dense"])
def test_float64_is_computed_in_float32_and_returned_as_float64(entry):
    with torch.no_grad():
        single, double = ENTRY_POINTS[entry](_GOOD), ENTRY_POINTS[entry](_GOOD.double())
    single, double = (single[2], double[2]) if entry == "RDNFeature" else (single, double)
    assert double.dtype == torch.float64
    assert torch.allclose(double.float(), single, atol=1e-6)


@pytest.mark.parametrize(
    ("points", "error", "message"),
    [
        (torch.zeros(1, 4, 3), ValueError, r"\(1, N, 2\)"),
        (torch.zeros(2, 4, 2), ValueError, r"\(1, N, 2\)"),
        (torch.zeros(1, 4, 2, dtype=torch.int64), TypeError, "float"),
        (torch.full((1, 4, 2), float("nan")), ValueError, "NaN"),
    ],
)
def test_bad_points_are_refused(points, error, message):
    with pytest.raises(error, match=message):
        _FEATURE.descriptor.rdn.at_points(_GOOD, points)


def test_bad_lafs_and_masks_are_refused():
    with pytest.raises(ValueError, match="batch size"):
        _FEATURE.descriptor(torch.rand(2, 3, 32, 32), _LAFS)
    with pytest.raises(ValueError, match=r"mask must have shape \(1, 1, 32, 32\)"):
        DenseGridDetector(stride=8)(_GOOD, torch.ones(1, 1, 16, 16))


@pytest.mark.parametrize(
    ("build", "message"),
    [
        (lambda: DenseGridDetector(stride=0), "stride must be >= 1"),
        (lambda: DenseGridDetector(border=-1), "border must be >= 0"),
        (lambda: DenseGridDetector(max_keypoints=0), "max_keypoints must be >= 1"),
        (lambda: RDN(mchan=0), "mchan must be >= 1"),
        (lambda: RDN(pool_sizes=(0,)), "pool_sizes"),
        (lambda: RDNDescriptor(compile=True), "compile=True needs optimize=True"),
        (lambda: RDNDescriptor("builtin", mchan=4), "mchan=4 was asked for"),
        (lambda: descriptor_matcher("mnn", 0.8), "has no ratio threshold"),
        (lambda: descriptor_matcher("smnn", 1.5), r"in \(0, 1\]"),
        (lambda: descriptor_matcher("lightglue"), "matcher must be one of"),
        (lambda: GridMatchRefiner(_FEATURE.descriptor, radius=0), "radius must be >= 1"),
        (lambda: GridMatchRefiner(_FEATURE.descriptor, chunk_size=0), "chunk_size must be >= 1"),
    ],
)
def test_bad_arguments_are_refused(build, message):
    with pytest.raises(ValueError, match=message):
        build()


def test_integer_or_nan_points_are_refused_by_describe_and_the_refiner():
    maps = _FEATURE.descriptor.encode(_GOOD)
    with pytest.raises(TypeError, match="float tensor"):  # not cast to zero descriptors
        _FEATURE.descriptor.describe(maps, torch.tensor([[[3, 4]]]))
    refiner = GridMatchRefiner(_FEATURE.descriptor)
    with pytest.raises(TypeError, match="keypoints1 must be a float tensor"):
        refiner(_GOOD, _GOOD, torch.zeros(1, 2), torch.zeros(1, 2, dtype=torch.long))
    with pytest.raises(ValueError, match="keypoints0 contains NaN"):
        refiner(_GOOD, _GOOD, torch.full((1, 2), float("nan")), torch.zeros(1, 2))


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_half_precision_images_keep_float32_keypoints(dtype):
    """bfloat16 holds every 4th pixel position at x = 512: keypoints stay float32, on the exact grid."""
    image = torch.rand(1, 3, 16, 1030)
    lafs, _ = DenseGridDetector(stride=4)(image.to(dtype))
    assert lafs.dtype == torch.float32
    torch.testing.assert_close(lafs, DenseGridDetector(stride=4)(image)[0], rtol=0, atol=0)
    assert _FEATURE.descriptor(_GOOD.to(dtype), _LAFS).dtype == dtype  # descriptors in the image's dtype
