import numpy as np
import pytest
import torch
from PIL import Image

from rdn_kornia.viz import MatchExample, draw_matches


def test_matches_are_drawn_between_their_points_in_their_colours(tmp_path):
    """A correct match is a green line from its image-0 point to its image-1 point on the right, a wrong one red."""
    image0, image1 = torch.zeros(1, 3, 40, 60), torch.zeros(1, 1, 40, 50)  # black, so only the lines show
    points0 = torch.tensor([[10.0, 10.0], [10.0, 30.0]])
    points1 = torch.tensor([[20.0, 10.0], [20.0, 30.0]])
    example = MatchExample("pair", image0, image1, points0, points1, torch.tensor([True, False]))
    pixels = np.asarray(Image.open(draw_matches([example], tmp_path / "m.png", title="what it shows")))
    top, offset = 22 + 22, 60 + 6  # the title line and the row's title, the left image and the gap
    assert pixels.shape == (top + 40, max(60 + 6 + 50, 320), 3)
    green, red = pixels[top + 10, 10 + 1 : offset + 20 - 1], pixels[top + 30, 10 + 1 : offset + 20 - 1]
    assert (green[:, 1] > 200).all() and (green[:, 0] < 50).all()
    assert (red[:, 0] > 200).all() and (red[:, 1] < 50).all()
    assert (pixels[top + 20, 1:59] == 0).all()  # between the lines the black image is untouched


def test_bad_images_are_refused_naming_the_example_and_nothing_is_written(tmp_path):
    points = torch.zeros(1, 2)
    example = MatchExample("brick/1_2", torch.rand(3, 8, 8), torch.rand(3, 8, 8), points, points, torch.ones(1).bool())
    with pytest.raises(ValueError, match=r"brick/1_2.*\(1, 3, H, W\)"):
        draw_matches([example], tmp_path / "matches.png")
    assert not (tmp_path / "matches.png").exists()
