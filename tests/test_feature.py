import kornia.feature as KF
import pytest
import torch
from kornia.geometry.ransac import RANSAC

from rdn_kornia import DenseGridDetector, RDNFeature, sample_descriptors
from rdn_kornia.feature import GRID_STRIDE, MAX_KEYPOINTS

from .markers import needs_bf16


@pytest.fixture(scope="module")
def feature() -> RDNFeature:
    torch.manual_seed(0)
    return RDNFeature(stride=8, mchan=1).eval()


def test_grid_keypoints_are_cell_centres():
    lafs, responses = DenseGridDetector(stride=6)(torch.rand(2, 3, 14, 25))
    centers = KF.get_laf_center(lafs)
    assert lafs.shape == (2, 2 * 4, 2, 3) and responses.shape == (2, 8)  # rows at y = 3, 9; columns at x = 3..21
    assert centers[0, :4].tolist() == [[3, 3], [9, 3], [15, 3], [21, 3]]
    assert torch.allclose(KF.get_laf_scale(lafs), torch.full((2, 8, 1, 1), 6.0))
    assert torch.allclose(KF.get_laf_orientation(lafs), torch.zeros(2, 8, 1))


@pytest.mark.parametrize(("stride", "cap"), [(4, 40), (12, 10)])
def test_grids_on_the_lattice_stay_on_it_when_widened(stride, cap):
    detector = DenseGridDetector(stride=stride, max_keypoints=cap)
    assert detector.on_lattice and not DenseGridDetector(stride=8).on_lattice
    points = detector.keypoints(50, 70)
    widened = detector.effective_stride(50, 70)
    assert widened > stride and widened % 4 == 0 and len(points) <= cap
    assert bool((points.remainder(4) == 2).all())  # pixels 4 j + 2, where a lattice model has FEN
    assert points.min() <= widened // 2 and bool((points.diff(dim=0)[:, 0].abs().remainder(widened) == 0).all())


def test_the_default_grid_widens_on_the_lattice_at_large_sizes():
    detector = RDNFeature(mchan=1).detector
    for height, width in ((1200, 1600), (720, 1280), (3000, 4000)):
        points = detector.keypoints(height, width)
        assert bool((points.remainder(4) == 2).all()) and len(points) <= MAX_KEYPOINTS
        assert detector.effective_stride(height, width) % 4 == 0
    assert detector.effective_stride(720, 1280) == 8  # 14,400 points, where stride 4 gives 57,600


def test_border_and_max_keypoints():
    assert DenseGridDetector(stride=8, border=5)(torch.rand(1, 1, 32, 32))[0].shape[1] == 4
    lafs, _ = DenseGridDetector(stride=4, max_keypoints=100)(torch.rand(1, 1, 64, 96))
    assert 80 <= lafs.shape[1] <= 100
    x = KF.get_laf_center(lafs)[0, :, 0].unique()
    assert torch.allclose(x.diff(), x.diff()[:1].expand_as(x.diff()))  # still evenly spaced


def test_default_grid_is_within_three_pixels_of_any_point_and_capped():
    detector = RDNFeature(mchan=1).detector
    points = detector.keypoints(480, 640)
    assert points.shape[0] == 120 * 160  # a VGA image keeps its full stride-4 grid
    queries = torch.rand(2000, 2) * torch.tensor([639.0, 479.0])
    inner = ((queries >= 2) & (queries <= torch.tensor([637.0, 477.0]))).all(-1)  # nearest grid point on all sides
    assert torch.cdist(queries[inner], points).min(1).values.max() <= GRID_STRIDE / 2**0.5 < 3
    large = detector.keypoints(1200, 1600)
    assert MAX_KEYPOINTS * 0.6 < large.shape[0] <= MAX_KEYPOINTS  # stride 12: 100 x 133


def test_mask_zeroes_the_masked_slots():
    mask = torch.ones(1, 1, 32, 32)
    mask[..., :16, :] = 0
    lafs, responses = DenseGridDetector(stride=8)(torch.rand(1, 3, 32, 32), mask)
    assert KF.laf_is_filled(lafs).sum() == 8 and responses.sum() == 8


def test_kornia_local_feature_of_grid_and_descriptor(feature):
    """kornia's own LocalFeature around our two modules: valid LAFs, and the dense map's values at the grid."""
    image = torch.rand(1, 3, 48, 64)
    lafs, responses, descs = KF.LocalFeature(DenseGridDetector(stride=8), feature.descriptor)(image)
    assert descs.shape == (1, 48, 256) and responses.shape == (1, 48)
    KF.laf.KORNIA_CHECK_LAF(lafs)
    with torch.no_grad():
        dense = feature.descriptor.dense(image)
    centres = KF.get_laf_center(lafs)[0].long()
    assert torch.allclose(descs[0], dense[0, :, centres[:, 1], centres[:, 0]].T, atol=1e-5)
    assert torch.allclose(descs.norm(dim=-1), torch.ones(1, 48), atol=1e-5)


def test_descriptor_refuses_bad_lafs(feature):
    with pytest.raises(Exception, match="LAF|shape"):
        feature.descriptor(torch.rand(1, 3, 16, 16), torch.zeros(1, 4, 3, 3))
    with pytest.raises(ValueError, match="batch size"):
        feature.descriptor(torch.rand(2, 3, 16, 16), torch.zeros(1, 4, 2, 3))


def test_too_small_image_gives_no_keypoints(feature):
    lafs, responses, descs = feature(torch.rand(2, 3, 3, 3))
    assert lafs.shape == (2, 0, 2, 3) and descs.shape == (2, 0, 256)


def shifted_pair(photo: torch.Tensor, dx: int, dy: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Two 160x192 crops of a photo, the second's content shifted by (dx, dy) (multiples of the stride)."""
    image0 = photo[..., 200:360, 180:372]
    image1 = photo[..., 200 - dy : 360 - dy, 180 - dx : 372 - dx]
    return image0, image1


@pytest.mark.parametrize(
    ("matcher", "min_correct"),
    # plain NN also matches the ~13 % of grid points that left the view, so its bar is lower
    [(KF.DescriptorMatcher("nn"), 0.45)]
    + [(KF.DescriptorMatcher(mode), 0.6) for mode in ("mnn", "snn", "smnn")]
    + [(KF.DescriptorMatcher("smnn", 0.95), 0.6)],
)
def test_local_feature_matcher_recovers_integer_shift(feature, photo, matcher, min_correct):
    """Random weights already match a shifted copy: the grids coincide and the descriptors are deterministic."""
    image0, image1 = shifted_pair(photo, 16, 8)
    with torch.no_grad():
        out = KF.LocalFeatureMatcher(feature, matcher)({"image0": image0, "image1": image1})
    assert len(out["keypoints0"]) > 10
    correct = (out["keypoints1"] - out["keypoints0"] - torch.tensor([16.0, 8.0])).norm(dim=-1) < 0.5
    assert correct.float().mean() > min_correct


def test_ransac_homography_of_shift(feature, photo):
    image0, image1 = shifted_pair(photo, 16, 8)
    with torch.no_grad():
        out = KF.LocalFeatureMatcher(feature, KF.DescriptorMatcher("mnn"))({"image0": image0, "image1": image1})
    homography, inliers = RANSAC("homography", inl_th=1.0)(out["keypoints0"], out["keypoints1"])
    assert inliers.sum() > 20
    assert torch.allclose(homography / homography[2, 2], torch.tensor([[1, 0, 16], [0, 1, 8], [0, 0, 1.0]]), atol=0.05)


def test_geometry_aware_matchers(feature, photo):
    image0, image1 = shifted_pair(photo, 16, 8)
    with torch.no_grad():
        lafs0, _, descs0 = feature(image0)
        lafs1, _, descs1 = feature(image1)
    for matcher in (KF.GeometryAwareDescriptorMatcher("fginn"), KF.GeometryAwareDescriptorMatcher("adalam")):
        _, indices = matcher(descs0[0], descs1[0], lafs0, lafs1)
        assert indices.ndim == 2 and indices.shape[1] == 2 and len(indices) > 0
    _, indices = KF.match_adalam(descs0[0], descs1[0], lafs0, lafs1, hw1=image0.shape[-2:], hw2=image1.shape[-2:])
    shift = KF.get_laf_center(lafs1)[0, indices[:, 1]] - KF.get_laf_center(lafs0)[0, indices[:, 0]]
    assert ((shift - torch.tensor([16.0, 8.0])).norm(dim=-1) < 0.5).float().mean() > 0.6


def test_grey_input(feature):
    image = torch.rand(1, 1, 32, 32)
    assert torch.allclose(feature(image)[2], feature(image.repeat(1, 3, 1, 1))[2], atol=1e-6)


def test_descriptor_dense_and_sample_agree(feature):
    image = torch.rand(1, 3, 40, 40)
    lafs, _ = feature.detector(image)
    with torch.no_grad():
        sparse = feature.descriptor(image, lafs)
        dense = feature.descriptor.dense(image)
    assert torch.allclose(sparse, sample_descriptors(dense, KF.get_laf_center(lafs)), atol=1e-5)


@needs_bf16
def test_bf16_descriptors_of_the_shipped_weights_are_close_and_float32(photo):
    """bfloat16 autocast changes the shipped default's descriptors by a small angle, not their meaning."""
    image = photo[..., 100:196, 120:248]
    lafs, _ = RDNFeature().detector(image)
    with torch.no_grad():
        reference = RDNFeature.from_pretrained(bf16=False).descriptor(image, lafs)
        low = RDNFeature.from_pretrained(bf16=True).descriptor(image, lafs)
    assert low.dtype == torch.float32 and not torch.equal(low, reference)
    cosine = (low * reference).sum(-1)
    assert cosine.min() > 0.99 and cosine.mean() > 0.999  # 8 degrees at worst; a wrong net is near 0
    torch.testing.assert_close(low.norm(dim=-1), torch.ones(low.shape[:2]))  # unit length in float32


def test_float64_images_are_described_in_float32_and_returned_as_float64(feature):
    image = torch.rand(1, 3, 32, 32)
    with torch.no_grad():
        single = feature(image)[2]
        double = feature(image.double())[2]
    assert double.dtype == torch.float64
    assert torch.allclose(double.float(), single)


@pytest.fixture(scope="module")
def scored_weights(tmp_path_factory):
    """An untrained lattice network with a matchability head whose probabilities spread over (0, 1)."""
    from rdn_kornia.models import RDN
    from rdn_kornia.weights import save_rdn

    torch.manual_seed(0)
    rdn = RDN(mchan=1, lattice=True, matchability=True)
    with torch.no_grad():
        rdn.matchability[-1].weight.mul_(200.0)
    return save_rdn(rdn, tmp_path_factory.mktemp("weights") / "scored.pt")


def test_with_a_matchability_head_the_cap_keeps_the_best_scored_grid_points(scored_weights):
    image = torch.rand(2, 3, 64, 96)
    capped = RDNFeature(scored_weights, max_keypoints=100).eval()
    everything = RDNFeature(scored_weights, max_keypoints=None).eval()
    with torch.no_grad():
        lafs, responses, descriptors = capped(image)
        all_lafs, all_responses, all_descriptors = everything(image)
    assert lafs.shape == (2, 100, 2, 3) and all_lafs.shape == (2, 16 * 24, 2, 3)  # the stride-4 grid, not widened
    assert bool((responses.diff(dim=1) <= 0).all())  # best first
    assert responses.min() > 0 and all_responses.max() < 1 and all_responses.std() > 0.01
    for b in range(2):
        best = all_responses[b].topk(100).indices
        torch.testing.assert_close(responses[b], all_responses[b, best])
        torch.testing.assert_close(KF.get_laf_center(lafs)[b], KF.get_laf_center(all_lafs)[b, best])
        torch.testing.assert_close(descriptors[b], all_descriptors[b, best], atol=1e-5, rtol=0)
    assert torch.allclose(KF.get_laf_scale(lafs), torch.full((2, 100, 1, 1), 4.0))
    assert capped.spacing(64, 96) == 4 and RDNFeature(mchan=1, max_keypoints=100).spacing(64, 96) > 4


@pytest.mark.parametrize(("cap", "kept"), [(None, 8 * 6), (40, 40)])
def test_with_a_matchability_head_the_mask_zeroes_the_masked_slots_and_scores(scored_weights, cap, kept):
    image, mask = torch.rand(1, 3, 32, 48), torch.ones(1, 1, 32, 48)
    mask[..., :, :24] = 0
    feature = RDNFeature(scored_weights, max_keypoints=cap).eval()
    with torch.no_grad():
        lafs, responses, _ = feature(image, mask)
    filled = KF.laf_is_filled(lafs)[0]
    assert int(filled.sum()) == kept and bool((responses[0] > 0).eq(filled).all())  # the cap keeps unmasked ones
    assert bool((KF.get_laf_center(lafs)[0, filled, 0] >= 24).all())


def test_without_a_matchability_head_the_responses_are_one_and_the_grid_widens():
    lafs, responses, _ = RDNFeature(mchan=1, max_keypoints=100).eval()(torch.rand(1, 3, 64, 96))
    assert lafs.shape[1] <= 100 and bool((responses == 1).all())
    assert KF.get_laf_scale(lafs)[0, 0].item() > GRID_STRIDE
