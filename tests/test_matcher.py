import kornia
import kornia.feature as KF
import pytest
import torch
import torch.nn.functional as F

from rdn_kornia import RDNFeature
from rdn_kornia.feature import GRID_STRIDE, MAX_KEYPOINTS, DenseGridDetector
from rdn_kornia.geometry import grid_points
from rdn_kornia.matcher import (
    MATCHER_MAX_KEYPOINTS,
    MIN_SHRUNK_SIDE,
    MIN_SUPPORT,
    MatcherConfig,
    NeighbourCheck,
    RDNMatcher,
    affine_residuals,
)
from rdn_kornia.weights import DEFAULT_WEIGHTS

SUBPIXEL_SHIFT = torch.tensor([2.6, 1.3])  # off the stride-4 grid in x and y


@pytest.fixture(scope="module")
def random_feature():
    torch.manual_seed(0)  # module fixtures are built before the per-test seed
    return RDNFeature(mchan=1, pool_sizes=(8,)).eval()


@pytest.fixture(scope="module")
def shipped_feature():
    return RDNFeature.from_pretrained()


@pytest.fixture(scope="module")
def realphoto_feature():
    return RDNFeature.from_pretrained("realphoto")


def brute_force(descriptors0: torch.Tensor, descriptors1: torch.Tensor) -> set[tuple[int, int]]:
    """Mutual nearest neighbours (highest cosine similarity) of two grids (R, C, D) as flat index pairs."""
    similarity = descriptors0.flatten(0, 1) @ descriptors1.flatten(0, 1).T
    nearest0, nearest1 = similarity.argmax(1), similarity.argmax(0)
    mutual = nearest1[nearest0] == torch.arange(len(nearest0))
    return set(zip(torch.arange(len(nearest0))[mutual].tolist(), nearest0[mutual].tolist()))


def guided(matcher: RDNMatcher, descriptors0, points0, descriptors1, points1) -> set[tuple[int, int]]:
    index0, index1, _ = matcher.match_grids(descriptors0, points0, descriptors1, points1)
    return set(zip(index0.tolist(), index1.tolist()))


def grid_descriptors(feature: RDNFeature, image: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """The descriptors (R, C, D) of an image (1, 3, H, W) at grid points (R, C, 2)."""
    descriptor = feature.descriptor
    with torch.inference_mode():
        return descriptor.describe(descriptor.encode(image), points.reshape(1, -1, 2)).reshape(*points.shape[:2], -1)


def rotated_and_zoomed(
    photo: torch.Tensor, angle: float, zoom: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A 256 x 256 crop of the photo, the photo rotated by ``angle`` degrees and zoomed by ``zoom`` about the crop's
    centre into a 256 x 256 view, and the homography (3, 3) from crop to view."""
    corner, size = 128, 256
    centre = torch.full((1, 2), (size - 1) / 2)
    rotation = kornia.geometry.get_rotation_matrix2d(centre, torch.tensor([angle]), torch.full((1, 2), zoom))
    homography = kornia.geometry.convert_affinematrix_to_homography(rotation)
    crop = torch.tensor([[[1.0, 0.0, -corner], [0.0, 1.0, -corner], [0.0, 0.0, 1.0]]])
    view = kornia.geometry.warp_perspective(photo, homography @ crop, (size, size))
    return photo[..., corner : corner + size, corner : corner + size].contiguous(), view, homography[0]


def test_guided_equals_brute_force_on_shifted_random_descriptors(random_feature):
    rows, cols, (dy, dx) = 24, 32, (3, 5)  # a shift of 3 x 5 grid points, not a multiple of the coarse block
    points = grid_points(rows * 4, cols * 4, 4).reshape(rows, cols, 2)
    descriptors0 = F.normalize(torch.randn(rows, cols, 256), dim=-1)
    descriptors1 = F.normalize(torch.randn(rows, cols, 256), dim=-1)
    descriptors1[dy:, dx:] = descriptors0[: rows - dy, : cols - dx]  # image-0 point (r, c) is image-1 (r + dy, c + dx)
    twins = {(r * cols + c, (r + dy) * cols + c + dx) for r in range(rows - dy) for c in range(cols - dx)}
    matcher = RDNMatcher(random_feature)
    found_guided = guided(matcher, descriptors0, points, descriptors1, points)
    found_brute = brute_force(descriptors0, descriptors1)
    sources, targets = {a for a, _ in twins}, {b for _, b in twins}

    def touching(found: set[tuple[int, int]]) -> set[tuple[int, int]]:
        return {pair for pair in found if pair[0] in sources or pair[1] in targets}

    assert touching(found_guided) == touching(found_brute) == twins


def test_guided_keeps_a_match_only_where_it_is_mutual_in_the_windows(random_feature):
    """Two image-0 points of neighbouring blocks both find image-1 point j nearest in their windows; only the one
    that j finds nearest in its own window (image 1's block landed in image 0) keeps it."""
    rows, cols = 16, 16
    points = grid_points(rows * 4, cols * 4, 4).reshape(rows, cols, 2)
    descriptors0 = F.normalize(torch.randn(rows, cols, 256, generator=torch.Generator().manual_seed(1)), dim=-1)
    descriptors1 = descriptors0.clone()  # every point is its own twin: the coarse blocks match in place
    a, b, j = (5, 4), (5, 8), (5, 6)  # blocks of columns 4-7 and 8-11: both windows (3 steps of margin) hold column 6
    target = descriptors1[j].clone()
    descriptors0[a] = target
    descriptors0[b] = F.normalize(target + 0.3 * descriptors0[b], dim=-1)  # near j, less near than a
    descriptors1[b] = F.normalize(torch.randn(256, generator=torch.Generator().manual_seed(2)), dim=-1)  # b's twin gone
    (a, b, j) = (point[0] * cols + point[1] for point in (a, b, j))  # flat indices
    found = guided(RDNMatcher(random_feature), descriptors0, points, descriptors1, points)
    assert (a, j) in found
    assert not any(pair[0] == b for pair in found)  # b's nearest is j, whose nearest is a


@pytest.mark.parametrize("weights", ["builtin", DEFAULT_WEIGHTS])
def test_guided_equals_brute_force_on_a_photo_shifted_by_grid_steps(photo, weights):
    """Shifted by (24, 8) px, multiples of the stride: the grid points' twins are the answer, where unambiguous, and
    the guided stage finds all but 0.5 % of them (a coarse prediction may miss at the edge). Float32 or bf16
    descriptors: int8's (the default on CPUs without native bf16) miss 0.53 % on this pair."""
    shipped_feature = RDNFeature.from_pretrained(weights, int8=False)
    image0, image1 = photo[..., 100:292, 100:356], photo[..., 92:284, 76:332]  # content moves by (+24, +8)
    matcher = RDNMatcher(shipped_feature, refine=False)
    points = matcher.grid(image0)
    descriptors = [grid_descriptors(shipped_feature, image, points) for image in (image0, image1)]
    found_guided = guided(matcher, descriptors[0], points, descriptors[1], points)
    rows, cols = points.shape[:2]
    index = torch.arange(rows * cols).reshape(rows, cols)
    pairs0, pairs1 = index[: rows - 2, : cols - 6].flatten(), index[2:, 6:].flatten()  # (dy, dx) = (2, 6) grid steps
    flat0, flat1 = descriptors[0].flatten(0, 1), descriptors[1].flatten(0, 1)
    similarity = flat0 @ flat1.T
    twin = similarity[pairs0, pairs1]
    similarity[pairs0, pairs1] = -2.0
    # the known answer: twins, where each is the other's best match in both directions by a clear margin
    clear = (twin > similarity[pairs0].amax(1) + 0.02) & (twin > similarity[:, pairs1].amax(0) + 0.02)
    known = set(zip(pairs0[clear].tolist(), pairs1[clear].tolist()))
    assert len(known) > 0.5 * rows * cols
    assert known <= brute_force(*descriptors)
    assert len(known - found_guided) <= 0.005 * len(known)


@pytest.mark.parametrize(("angle", "zoom"), [(45.0, 1.0), (0.0, 1.6), (0.0, 1 / 1.6)])
def test_guided_keeps_brute_force_correct_matches_under_rotation_and_zoom(photo, realphoto_feature, angle, zoom):
    """The correct matches (within 3 px of the truth) of mutual NN over all pairs, found by the guided matching: the
    similarity guidance keeps a rotated or zoomed block's twins in its window (a median translation of 4 neighbours,
    the guidance before, kept 64 %, 75 % and 68 % of them)."""
    image0, image1, homography = rotated_and_zoomed(photo, angle, zoom)
    matcher = RDNMatcher(realphoto_feature, refine=False)
    points = matcher.grid(image0)
    descriptors = [grid_descriptors(realphoto_feature, image, points) for image in (image0, image1)]

    def correct(found: set[tuple[int, int]]) -> set[tuple[int, int]]:
        pairs = sorted(found)
        keypoints0, keypoints1 = (points.reshape(-1, 2)[list(index)] for index in zip(*pairs))
        error = (kornia.geometry.transform_points(homography[None], keypoints0[None])[0] - keypoints1).norm(dim=-1)
        return {pair for pair, near in zip(pairs, (error < 3.0).tolist()) if near}

    known = correct(brute_force(*descriptors))
    assert len(known) > 300
    assert len(known & correct(guided(matcher, descriptors[0], points, descriptors[1], points))) >= 0.95 * len(known)


def test_land_fits_a_similarity_through_wrong_coarse_matches(random_feature):
    """Blocks' corners land where the similarity of the right coarse matches takes them, though a third are wrong, the
    blocks' own among them; by the median translation where the only similarity zooms too much or with one match."""
    grid = torch.stack(torch.meshgrid(torch.arange(8.0), torch.arange(8.0), indexing="xy"), -1).reshape(-1, 2) * 16 + 8
    angle, shift = torch.tensor(0.7), torch.tensor([30.0, -20.0])
    matrix = 1.6 * torch.stack([torch.stack([angle.cos(), -angle.sin()]), torch.stack([angle.sin(), angle.cos()])])
    to1 = grid @ matrix.T + shift
    wrong = torch.arange(0, len(grid), 3)
    to1[wrong] = torch.rand(len(wrong), 2) * 300
    blocks = torch.tensor([9, 27, 45])  # wrong matches
    corners = grid[blocks, None] + torch.tensor([[-6.0, -6.0], [6.0, -6.0], [-6.0, 6.0], [6.0, 6.0]])  # (3, 4, 2)
    landed = RDNMatcher(random_feature).guided.land(corners, grid, to1, 16.0)
    torch.testing.assert_close(landed, corners @ matrix.T + shift)
    one = RDNMatcher(random_feature, neighbours=1).guided.land(corners, grid, to1, 16.0)
    torch.testing.assert_close(one, corners + (to1 - grid)[blocks, None])
    two = torch.tensor([[0.0, 0.0], [10.0, 0.0]])
    zoomed = RDNMatcher(random_feature).guided.land(corners, two, 5 * two, 16.0)
    torch.testing.assert_close(zoomed, corners + (4 * two).median(0).values)


def test_refined_positions_on_a_known_subpixel_shift(photo, shipped_feature):
    image0 = photo[..., 100:292, 150:342].contiguous()
    source = photo[..., 90:302, 140:352].contiguous()
    shift = torch.tensor([[[1.0, 0.0, SUBPIXEL_SHIFT[0] - 10.0], [0.0, 1.0, SUBPIXEL_SHIFT[1] - 10.0]]])
    image1 = kornia.geometry.warp_affine(source, shift, (192, 192))
    pair = {"image0": image0, "image1": image1}
    grid = RDNMatcher(shipped_feature, refine=False)(pair)
    grid_errors = (grid["keypoints1"] - grid["keypoints0"] - SUBPIXEL_SHIFT).norm(dim=-1)
    near = grid_errors < 3.0
    assert near.float().mean() > 0.9 and grid_errors[near].min() > 0.5  # no grid point is on the truth
    # the stated errors: the default grid parabola halves the grid's median error (0.67 px measured); the pixel
    # window (refine_radius=1) has a median under half a pixel and 80 % within one pixel (0.38 px, 89 % measured)
    for refine_radius, median, within_1px in ((0, 0.8, 0.6), (1, 0.5, 0.8)):
        refined = RDNMatcher(shipped_feature, refine_radius=refine_radius, max_residual=None)(pair)
        # the grid's matches, refined: under bf16 the pixel window's dense FEN may flip a borderline one
        same = (refined["keypoints0"][:, None] == grid["keypoints0"][None]).all(-1)  # (M refined, M grid)
        assert same.any(1).float().mean() > 0.995 and same.any(0).float().mean() > 0.995
        errors = (refined["keypoints1"] - refined["keypoints0"] - SUBPIXEL_SHIFT).norm(dim=-1)[(same & near).any(1)]
        assert errors.median() < min(median, 0.5 * grid_errors[near].median())
        assert (errors < 1.0).float().mean() > within_1px


@pytest.mark.parametrize(("angle", "zoom", "median"), [(10.0, 1.0, 0.8), (20.0, 1.2, 1.5), (0.0, 0.8, 1.0)])
def test_refined_positions_under_rotation_and_zoom(photo, shipped_feature, angle, zoom, median):
    """The stated errors of the default refinement on rotated and zoomed views: median within ``median`` px and
    below 0.8x the grid's (measured 0.68 / 1.32 / 0.90 px against the grid's 1.51 / 1.69 / 1.26)."""
    image0, image1, homography = rotated_and_zoomed(photo, angle, zoom)
    pair = {"image0": image0, "image1": image1}
    grid = RDNMatcher(shipped_feature, refine=False)(pair)
    refined = RDNMatcher(shipped_feature, max_residual=None)(pair)
    truth = kornia.geometry.transform_points(homography[None], grid["keypoints0"][None])[0]
    grid_errors = (grid["keypoints1"] - truth).norm(dim=-1)
    near = grid_errors < 3.0
    errors = (refined["keypoints1"] - truth).norm(dim=-1)[near]
    assert near.sum() > 500 and errors.median() < min(median, 0.8 * grid_errors[near].median())


@pytest.mark.parametrize("refine_radius", [0, 1])  # 1: pixel windows in both images
def test_both_ways_joins_the_reverse_direction(photo, shipped_feature, refine_radius):
    image0, image1 = photo[..., 40:200, 60:260], photo[..., 45:205, 68:268]  # image 1 = image 0 moved by (-8, -5)
    one_way = RDNMatcher(shipped_feature, refine_radius=refine_radius)
    both_ways = RDNMatcher(shipped_feature, refine_radius=refine_radius, both_ways=True)
    forward, reverse = one_way.match_pair(image0, image1), one_way.match_pair(image1, image0)
    joined = both_ways.match_pair(image0, image1)
    assert len(forward[0]) > 100 and len(reverse[0]) > 100
    # with pixel windows both images are described densely, whose FEN differs from the lattice's by rounding
    close = {"atol": 0.05 if refine_radius else 0.0, "rtol": 0.0}  # measured: at most 0.022 px
    torch.testing.assert_close(joined[0], torch.cat([forward[0], reverse[1]]), **close)
    torch.testing.assert_close(joined[1], torch.cat([forward[1], reverse[0]]), **close)
    torch.testing.assert_close(joined[2], torch.cat([forward[2], reverse[2]]), **close)
    right = (joined[1] - joined[0] + torch.tensor([8.0, 5.0])).norm(dim=-1) <= 1.0
    forward_share, reverse_share = right[: len(forward[0])].double().mean(), right[len(forward[0]) :].double().mean()
    assert forward_share > 0.7 and reverse_share > forward_share - 0.05  # swapped back, as right as the forward ones
    assert both_ways.settings["both_ways"] and not one_way.settings["both_ways"]
    # the memory bound counts image 0's maps at every pixel where the reverse direction's windows read them
    size = (480, 640)
    more = both_ways.peak_memory(size, size) > one_way.peak_memory(size, size)
    assert more == bool(refine_radius)


def test_output_like_local_feature_matcher(random_feature):
    images = {"image0": torch.rand(2, 3, 48, 64), "image1": torch.rand(2, 3, 40, 56)}
    out = RDNMatcher(random_feature, matcher="smnn", threshold=0.95, max_residual=None)(images)
    reference = KF.LocalFeatureMatcher(random_feature, KF.DescriptorMatcher("mnn"))(images)
    assert out.keys() == reference.keys()
    count = len(out["keypoints0"])
    assert count > 0 and out["keypoints1"].shape == (count, 2) and out["confidence"].shape == (count,)
    assert out["lafs0"].shape == out["lafs1"].shape == (1, count, 2, 3)
    assert torch.equal(kornia.feature.get_laf_center(out["lafs1"])[0], out["keypoints1"])
    assert set(out["batch_indexes"].tolist()) == {0, 1} and out["batch_indexes"].dtype == torch.long
    for key, value in out.items():
        assert value.dtype == reference[key].dtype, key
    assert (out["confidence"] <= 1).all()


def test_bad_inputs(random_feature):
    matcher = RDNMatcher(random_feature)
    image = torch.rand(1, 3, 32, 32)
    with pytest.raises(ValueError, match="'image0' and 'image1'.*'img0'"):
        matcher({"img0": image, "image1": image})
    with pytest.raises(ValueError, match="dict"):
        matcher(image)
    with pytest.raises(ValueError, match="as many images"):
        matcher({"image0": torch.rand(2, 3, 32, 32), "image1": image})
    with pytest.raises(ValueError, match="image1"):
        matcher({"image0": image, "image1": torch.rand(3, 32, 32)})
    with pytest.raises(ValueError, match="cell"):
        RDNMatcher(random_feature, cell=0)
    with pytest.raises(ValueError, match="matcher must be one of"):
        RDNMatcher(random_feature, matcher="bogus")
    with pytest.raises(ValueError, match="chunk_size must be >= 1"):
        RDNMatcher(random_feature, chunk_size=0)
    with pytest.raises(ValueError, match=r"got also \['descriptors0'\]"):  # precomputed features are not used
        matcher({"image0": image, "image1": image, "descriptors0": torch.rand(1, 64, 256)})
    with pytest.raises(TypeError, match="mask0 must be a torch.Tensor"):
        matcher({"image0": image, "image1": image, "mask0": [[1]]})
    with pytest.raises(ValueError, match=r"mask1 must have shape \(1, 1, 32, 32\)"):
        matcher({"image0": image, "image1": image, "mask1": torch.ones(1, 32, 32)})
    with pytest.raises(ValueError, match="no grid keypoint lies on a 2x2 image"):  # the first is at (2, 2)
        matcher({"image0": torch.rand(1, 3, 2, 2), "image1": image})


def test_masks_drop_the_matches_on_their_zeros(photo):
    image = photo[..., 100:196, 150:278].contiguous()  # the same crop twice: matches everywhere
    matcher = RDNMatcher(RDNFeature.from_pretrained("realphoto_m1"))
    everything = matcher({"image0": image, "image1": image})
    mask0, mask1 = torch.ones(1, 1, 96, 128), torch.ones(1, 1, 96, 128)
    mask0[..., :, :64], mask1[..., :48, :] = 0, 0  # image 0's left half, image 1's top half
    masked = matcher({"image0": image, "image1": image, "mask0": mask0, "mask1": mask1})
    expected = (everything["keypoints0"][:, 0] >= 64) & (everything["keypoints1"][:, 1].round() >= 48)
    assert 0 < len(masked["keypoints0"]) == int(expected.sum()) < len(everything["keypoints0"])
    assert torch.equal(masked["keypoints1"], everything["keypoints1"][expected])


def test_match_pair_and_evaluation_take_the_pair_matcher(photo):
    from rdn_kornia.evaluation.methods import build_feature, build_pair_matcher
    from rdn_kornia.matching import match_pair

    feature = build_feature("rdn", random_init=True, mchan=1, stride=8)
    matcher = build_pair_matcher("rdn", feature, MatcherConfig(max_residual=None))
    image0, image1 = photo[..., 100:196, 100:228], photo[..., 100:196, 108:236]
    matches = match_pair(matcher, image0, image1)
    assert isinstance(matcher, RDNMatcher) and matcher.check is None
    assert isinstance(build_pair_matcher("xfeat", feature, MatcherConfig("smnn", 0.8)).matcher, KF.DescriptorMatcher)
    assert matches.num_keypoints0 == matches.num_keypoints1 == 12 * 16
    assert matches.points0.shape == matches.points1.shape and matches.points0.dtype == torch.float32


def test_max_distance_drops_the_matches_of_larger_descriptor_distance(photo, shipped_feature):
    image0, image1, _ = rotated_and_zoomed(photo, 20.0, 1.2)
    pair = {"image0": image0, "image1": image1}
    every = RDNMatcher(shipped_feature, max_residual=None)(pair)
    bounded = RDNMatcher(shipped_feature, max_distance=0.8, max_residual=None)(pair)
    kept = 1 - every["confidence"] <= 0.8
    assert 0 < kept.sum() < len(kept)  # the bound cuts this pair's matches
    for key in ("keypoints0", "keypoints1", "confidence"):
        torch.testing.assert_close(bounded[key], every[key][kept])
    with pytest.raises(ValueError, match="max_distance"):
        RDNMatcher(shipped_feature, max_distance=0.0)


def test_affine_residuals_on_a_known_affine_field():
    points0 = grid_points(40, 48, 4).reshape(10, 12, 2)
    matrix, shift = torch.tensor([[1.2, 0.3], [-0.2, 0.9]]), torch.tensor([5.0, -3.0])
    index0 = torch.cat([torch.arange(0, 60), torch.arange(61, 120)])  # grid point 60 unmatched
    keypoints1 = points0.reshape(-1, 2)[index0] @ matrix.T + shift
    outlier = int((index0 == 50).nonzero())
    keypoints1[outlier] += torch.tensor([4.0, 0.0])
    residuals = affine_residuals(points0, index0, keypoints1, radius=3)
    torch.testing.assert_close(residuals[outlier], torch.tensor(4.0), atol=0.01, rtol=0)
    assert residuals[torch.arange(len(index0)) != outlier].max() < 0.05  # the refit leaves the outlier out
    # a match with fewer than MIN_SUPPORT matched neighbours (here at most 2 of a 3 x 3 window) is not supported
    assert MIN_SUPPORT > 2
    sparse = torch.tensor([0, 1, 2, 3, 4, 5, 119])
    lonely = affine_residuals(points0, sparse, points0.reshape(-1, 2)[sparse] @ matrix.T + shift, radius=1)
    assert lonely.isinf().all()


def test_the_default_matcher_keeps_the_stride_4_grid_that_brute_force_widens():
    matcher = RDNMatcher()
    assert matcher.feature.detector.max_keypoints == MATCHER_MAX_KEYPOINTS
    brute_force = DenseGridDetector(GRID_STRIDE, max_keypoints=MAX_KEYPOINTS)
    for size in ((630, 840), (1200, 1600), (2000, 2667)):
        assert matcher.feature.detector.effective_stride(*size) == GRID_STRIDE < brute_force.effective_stride(*size)
    assert matcher.feature.detector.effective_stride(3000, 4000) > GRID_STRIDE  # 750,000 points: over the cap
    # the widened grid costs the matcher more memory: its refinement reads FEN at every pixel of image 1
    widened = RDNMatcher(RDNFeature.from_pretrained(bf16=False, max_keypoints=MAX_KEYPOINTS))
    stride4 = RDNMatcher(RDNFeature.from_pretrained(bf16=False, max_keypoints=MATCHER_MAX_KEYPOINTS))
    for size in ((630, 840), (1200, 1600)):
        assert stride4.peak_memory(size, size) < widened.peak_memory(size, size)


@pytest.mark.parametrize(("zoom", "both_ways"), [(2.0, False), (0.5, False), (2.0, True)])  # zoomed in, out
def test_matching_across_scales_finds_a_zoomed_pair(photo, shipped_feature, zoom, both_ways):
    image0, image1, homography = rotated_and_zoomed(photo, 0.0, zoom)
    correct = {}
    for cross_scale in (None, 0.5):  # on every pair: the trigger is tested below
        matcher = RDNMatcher(shipped_feature, cross_scale=cross_scale, cross_scale_below=None, both_ways=both_ways)
        out = matcher({"image0": image0, "image1": image1})
        truth = kornia.geometry.transform_points(homography[None], out["keypoints0"][None])[0]
        errors = (out["keypoints1"] - truth).norm(dim=-1)
        correct[cross_scale] = (int((errors < 3).sum()), float((errors < 3).float().mean()))
    # measured: 215 correct of 777 (zoom 2) and 464 of 774 (zoom 0.5) at one size; 943 of 949 and 1,065 of 1,093
    assert correct[0.5][0] > 1.8 * correct[None][0] and correct[0.5][1] > 0.9 > correct[None][1]


def test_only_a_pair_matched_poorly_at_full_size_crosses_scales(photo, shipped_feature):
    matcher, grid = RDNMatcher(shipped_feature), 64 * 64  # a 256 x 256 image's stride-4 grid
    config = matcher.config
    assert (config.cross_scale, config.cross_scale_below) == (0.5, 0.1)
    fewest = 410  # the fewest matches of 4096 grid points not under their share 0.1 (409.6)
    assert matcher.crosses_scales(fewest - 1, (256, 256), (256, 256))
    assert not matcher.crosses_scales(fewest, (256, 256), (256, 256))
    both_ways = RDNMatcher(shipped_feature, both_ways=True)  # matches from both grids: a share of both (819.2)
    assert both_ways.crosses_scales(819, (256, 256), (256, 256))
    assert not both_ways.crosses_scales(820, (256, 256), (256, 256))
    small = 2 * MIN_SHRUNK_SIDE - 1  # shrunk below MIN_SHRUNK_SIDE
    assert not matcher.crosses_scales(0, (256, 256), (small, 256))
    assert RDNMatcher(shipped_feature, cross_scale_below=None).crosses_scales(grid, (256, 256), (256, 256))
    assert not RDNMatcher(shipped_feature, cross_scale=None).crosses_scales(0, (256, 256), (256, 256))
    # a pair matched well at full size is matched at that size only
    image0, image1, _ = rotated_and_zoomed(photo, 0.0, 1.0)
    once = RDNMatcher(shipped_feature, cross_scale=None).match_pair(image0, image1)
    assert len(once[0]) >= 0.1 * grid
    for part, expected in zip(matcher.match_pair(image0, image1), once):
        torch.testing.assert_close(part, expected)
    for options, name in (({"cross_scale": 1.0}, "cross_scale"), ({"cross_scale_below": 1.5}, "cross_scale_below")):
        with pytest.raises(ValueError, match=name):
            MatcherConfig(**options)


def test_a_pair_too_sparse_to_verify_keeps_its_matches_unchecked():
    points0 = grid_points(40, 48, 4).reshape(10, 12, 2)  # 120 grid points
    matrix, shift = torch.tensor([[1.2, 0.3], [-0.2, 0.9]]), torch.tensor([5.0, -3.0])
    # scattered matches: none has MIN_SUPPORT matched neighbours, so the check verifies none of them
    sparse = torch.tensor([0, 5, 11, 40, 64, 90, 119])
    keypoints1 = points0.reshape(-1, 2)[sparse] @ matrix.T + shift
    always = NeighbourCheck(1.0, 3, unchecked_below=None)
    assert not always(points0, sparse, points0, keypoints1).any()
    # 0 kept is below 6: the pair keeps every match
    assert NeighbourCheck(1.0, 3, unchecked_below=6)(points0, sparse, points0, keypoints1).all()
    # a dense affine field with one outlier keeps 118 of 119 matches, above 6: the check applies
    dense = torch.cat([torch.arange(0, 60), torch.arange(61, 120)])
    moved = points0.reshape(-1, 2)[dense] @ matrix.T + shift
    outlier = int((dense == 50).nonzero())
    moved[outlier] += torch.tensor([4.0, 0.0])
    kept = NeighbourCheck(1.0, 3, unchecked_below=6)(points0, dense, points0, moved)
    assert torch.equal(kept, always(points0, dense, points0, moved)) and kept.sum() == 118 and not kept[outlier]
    # a bound above what the check kept (118 < 119) keeps the outlier too
    assert NeighbourCheck(1.0, 3, unchecked_below=119)(points0, dense, points0, moved).all()
    assert NeighbourCheck(1.0, 3, unchecked_below=118)(points0, dense, points0, moved).sum() == 118
    assert not NeighbourCheck(1.0, 3, unchecked_below=6)(points0, sparse, points0, keypoints1, fallback=False).any()
    assert NeighbourCheck(1.0, 3, 6).falls_back(5) and not NeighbourCheck(1.0, 3, 6).falls_back(6)
    assert MatcherConfig().unchecked_below == 250
    for bad in (-1, -10):
        with pytest.raises(ValueError, match="unchecked_below"):
            MatcherConfig(unchecked_below=bad)


def test_max_residual_keeps_the_matches_consistent_with_their_neighbours(photo):
    # float32 or bf16 descriptors: with int8's (the default without native bf16) the check keeps 49.85 % of them
    shipped_feature = RDNFeature.from_pretrained(int8=False)
    image0, image1, homography = rotated_and_zoomed(photo, 20.0, 1.2)
    pair = {"image0": image0, "image1": image1}
    every, checked = RDNMatcher(shipped_feature, max_residual=None)(pair), RDNMatcher(shipped_feature)(pair)
    matcher = RDNMatcher(shipped_feature)
    points0 = matcher.grid(image0)
    index0 = ((every["keypoints0"] - points0[0, 0]) / (points0[1, 1] - points0[0, 0])).round().long()
    index0 = index0[:, 1] * points0.shape[1] + index0[:, 0]
    kept = affine_residuals(points0, index0, every["keypoints1"], matcher.config.consistency_radius)
    kept = kept <= matcher.check.residual_limit(matcher.grid(image1))
    assert torch.equal(kept, matcher.check(points0, index0, matcher.grid(image1), every["keypoints1"]))
    assert 0.5 < kept.float().mean() < 1  # the check drops some of this pair's matches, keeps most
    for key in ("keypoints0", "keypoints1", "confidence"):
        torch.testing.assert_close(checked[key], every[key][kept])

    def within_1px(out: dict) -> float:
        truth = kornia.geometry.transform_points(homography[None], out["keypoints0"][None])[0]
        return float(((out["keypoints1"] - truth).norm(dim=-1) <= 1).float().mean())

    assert within_1px(checked) > within_1px(every) + 0.05
    # grid matches are not checked: their points are quantised to the grid
    grid, unchecked = (
        RDNMatcher(shipped_feature, refine=False),
        RDNMatcher(shipped_feature, refine=False, max_residual=None),
    )
    assert torch.equal(grid(pair)["keypoints1"], unchecked(pair)["keypoints1"])
    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="max_residual"):
            RDNMatcher(shipped_feature, max_residual=bad)
    with pytest.raises(ValueError, match="consistency_radius"):
        RDNMatcher(shipped_feature, consistency_radius=0)


def test_the_pixel_window_and_wider_check_are_the_defaults_on_grids_wider_than_stride_4(random_feature):
    def grid(stride: int) -> torch.Tensor:
        return grid_points(96, 144, stride).reshape(96 // stride, 144 // stride, 2)

    default = RDNMatcher(random_feature)
    assert default.refiner.window_radius(4) == 0 and default.refiner.window_radius(12) == 1
    assert not default.needs_pixels(grid(4)) and default.needs_pixels(grid(12))
    assert RDNMatcher(random_feature, refine_radius=0).refiner.window_radius(12) == 0
    assert RDNMatcher(random_feature, refine_radius=2).refiner.window_radius(4) == 2
    assert RDNMatcher(random_feature, refine=False).refiner is None
    # and the neighbours' check's bound grows with the stride beyond 4
    assert default.check.residual_limit(grid(4)) == 1.0 and default.check.residual_limit(grid(12)) == 3.0
    assert RDNMatcher(random_feature, max_residual=0.5).check.residual_limit(grid(8)) == 1.0
    # and a pair too sparse to verify keeps its matches, unless unchecked_below is None
    assert default.check.unchecked_below == MatcherConfig().unchecked_below == 250
    assert RDNMatcher(random_feature, unchecked_below=None).check.unchecked_below is None


@pytest.mark.parametrize("options", [{}, {"max_distance": 0.9}, {"max_residual": None}, {"refine": False}])
def test_matching_described_images_equals_match_pair(photo, random_feature, options):
    """Images described once and matched later (as for many pairs) give exactly the pair's matches."""
    matcher = RDNMatcher(random_feature, **options)
    image0, image1 = photo[..., 100:196, 100:228].contiguous(), photo[..., 104:200, 108:236].contiguous()
    with torch.inference_mode():
        expected = matcher.match_pair(image0, image1)
        grids = matcher.describe(image0), matcher.describe(image1)._replace(maps=None)
        assert not matcher.needs_pixels(grids[1].points)  # stride 4: the grid parabola reads no maps
        for got, want in zip(matcher.match_described(*grids), expected):
            assert torch.equal(got, want)
    assert len(expected[0]) > 0


def test_pixel_windows_need_the_maps_of_image_1(photo, random_feature):
    matcher = RDNMatcher(random_feature, refine_radius=1)
    image = photo[..., 100:196, 100:228].contiguous()
    with torch.inference_mode():
        grid = matcher.describe(image)
        assert matcher.needs_pixels(grid.points)
        expected = matcher.match_pair(image, image)
        for got, want in zip(matcher.match_described(grid, grid), expected):  # maps kept, not dense: the same
            assert torch.equal(got, want)
        with pytest.raises(ValueError, match="pixel windows read image 1's maps"):
            matcher.match_described(grid, grid._replace(maps=None))
