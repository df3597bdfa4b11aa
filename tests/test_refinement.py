import kornia
import kornia.feature as KF
import pytest
import torch

from rdn_kornia import RDNFeature
from rdn_kornia.refinement import GridMatchRefiner, parabola_offset

SHIFT = torch.tensor([2.6, 1.3])  # sub-pixel, and far from the stride-8 grid


@pytest.fixture(scope="module")
def shifted_pair(photo):
    """image1 = image0's content moved by SHIFT: a point x of image0 is at x + SHIFT in image1."""
    image0 = photo[..., 100:292, 150:342].contiguous()
    source = photo[..., 90:302, 140:352].contiguous()
    shift = torch.tensor([[[1.0, 0.0, SHIFT[0] - 10.0], [0.0, 1.0, SHIFT[1] - 10.0]]])
    return image0, kornia.geometry.warp_affine(source, shift, (192, 192))


def test_refinement_lowers_the_error_of_grid_matches(shifted_pair):
    image0, image1 = shifted_pair
    feature = RDNFeature(mchan=1).eval()
    with torch.no_grad():
        out = KF.LocalFeatureMatcher(feature, KF.DescriptorMatcher("mnn"))({"image0": image0, "image1": image1})
    keypoints0, keypoints1 = out["keypoints0"], out["keypoints1"]
    errors = (keypoints1 - keypoints0 - SHIFT).norm(dim=-1)
    near = errors < 6.0  # the matches to the grid point nearest to the truth
    assert near.sum() > 100
    refined = GridMatchRefiner(feature.descriptor, radius=4)(image0, image1, keypoints0, keypoints1)
    refined_errors = (refined - keypoints0 - SHIFT).norm(dim=-1)
    assert errors[near].min() > 1.0  # no grid match is within a pixel: the shift is off the grid
    assert refined_errors[near].mean() < 0.5 * errors[near].mean()
    assert (refined_errors[near] < 1.0).float().mean() > 0.4


def test_refined_point_stays_in_the_window_and_in_the_image():
    refiner = GridMatchRefiner(RDNFeature(mchan=1).eval().descriptor, radius=2)
    keypoints1 = torch.tensor([[0.0, 0.0], [30.0, 20.0], [15.0, 10.0]])
    refined = refiner(torch.rand(1, 3, 24, 32), torch.rand(1, 3, 24, 32), torch.rand(3, 2) * 20, keypoints1)
    assert ((refined - keypoints1).abs() <= 2.5).all()
    assert (refined >= 0).all() and (refined[:, 0] <= 31).all() and (refined[:, 1] <= 23).all()


def test_a_peak_on_the_last_column_or_row_stays_there():
    """The window is clamped into the image, repeating the last column and row: no parabola through a repeat."""
    torch.manual_seed(0)
    image = torch.rand(1, 3, 24, 32)
    edge = torch.tensor([[31.0, 5.0], [31.0, 12.0], [10.0, 23.0], [20.0, 23.0], [31.0, 23.0]])
    refined = GridMatchRefiner(RDNFeature(mchan=1).eval().descriptor, radius=2)(image, image, edge, edge)
    # the same image: each point's best match is itself, and no pixel lies beyond it to fit a parabola through
    assert (refined[edge[:, 0] == 31, 0] == 31).all() and (refined[edge[:, 1] == 23, 1] == 23).all()


def test_no_matches_and_bad_shapes():
    refiner = GridMatchRefiner(RDNFeature(mchan=1).eval().descriptor)
    image = torch.rand(1, 3, 16, 16)
    assert refiner(image, image, torch.zeros(0, 2), torch.zeros(0, 2)).shape == (0, 2)
    with pytest.raises(ValueError, match="keypoints0 and keypoints1"):
        refiner(image, image, torch.zeros(3, 2), torch.zeros(2, 2))
    with pytest.raises(ValueError, match="one image"):
        refiner(torch.rand(2, 3, 16, 16), image, torch.zeros(1, 2), torch.zeros(1, 2))


def test_parabola_offset_finds_the_vertex_of_known_parabolas():
    vertex = torch.tensor([-0.4, -0.1, 0.0, 0.25, 0.45])
    steps = torch.tensor([-1.0, 0.0, 1.0])
    scores = 1.0 - 0.3 * (steps[:, None] - vertex).square()  # rows: the scores at steps -1, 0, +1
    torch.testing.assert_close(parabola_offset(*scores), vertex)
    # beyond half a step it is clamped; flat or upward scores have no peak
    assert parabola_offset(torch.tensor(0.0), torch.tensor(1.0), torch.tensor(1.2)).item() == 0.5  # vertex 0.75
    flat = torch.tensor([1.0, 0.5])
    assert parabola_offset(flat, flat, flat).eq(0).all()
    assert parabola_offset(torch.tensor(1.0), torch.tensor(0.0), torch.tensor(2.0)).item() == 0.0
