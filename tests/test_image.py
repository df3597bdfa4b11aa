"""The image module: every PIL mode to (1, 3, H, W) in [0, 1], one size rule, and shrinking while decoding."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from PIL import Image

from rdn_kornia.image import image_size, read_image, resize_max_side, to_tensor


def photo_pixels(height: int = 60, width: int = 80) -> np.ndarray:
    """A smooth colour image (H, W, 3) uint8 with every channel spanning most of [0, 255]."""
    y, x = np.mgrid[0:height, 0:width] / max(height, width)
    channels = [0.5 + 0.45 * np.sin(7 * x + 3 * y), 0.5 + 0.45 * np.cos(5 * y - 2 * x), x * 0.9 + 0.05]
    return (np.stack(channels, axis=-1) * 255).round().astype(np.uint8)


def expected(pixels: np.ndarray) -> torch.Tensor:
    """``pixels`` (H, W, 3) uint8 as the (1, 3, H, W) tensor read_image must give."""
    return torch.from_numpy(pixels.astype(np.float32) / 255.0).permute(2, 0, 1)[None]


def test_rgb_file_is_a_batch_of_one_in_unit_range(tmp_path: Path) -> None:
    pixels = photo_pixels()
    Image.fromarray(pixels).save(tmp_path / "photo.png")
    image = read_image(tmp_path / "photo.png")
    assert image.shape == (1, 3, 60, 80) and image.dtype == torch.float32
    torch.testing.assert_close(image, expected(pixels), atol=0, rtol=0)
    assert image_size(tmp_path / "photo.png") == (80, 60)


@pytest.mark.parametrize(
    ("mode", "suffix"),
    [("L", ".png"), ("1", ".png"), ("P", ".png"), ("LA", ".png"), ("RGBA", ".png"), ("CMYK", ".tif"), ("L", ".pgm")],
)
def test_every_8_bit_mode_reads_as_pil_shows_it_in_rgb(tmp_path: Path, mode: str, suffix: str) -> None:
    """Palette, alpha, CMYK and bilevel images: the RGB that PIL renders, alpha dropped, grey repeated."""
    source = Image.fromarray(photo_pixels())
    source = source.quantize(64) if mode == "P" else source.convert(mode)
    path = tmp_path / f"image{suffix}"
    source.save(path)
    with Image.open(path) as opened:
        assert opened.mode == mode
        rgb = np.asarray(opened.convert("RGB"))
    image = read_image(path)
    torch.testing.assert_close(image, expected(rgb), atol=0, rtol=0)
    if mode in ("L", "1", "LA"):
        assert torch.equal(image[:, 0], image[:, 1]) and torch.equal(image[:, 0], image[:, 2])
    if mode == "1":
        assert set(image.unique().tolist()) == {0.0, 1.0}


def test_to_tensor_repeats_grey_and_drops_alpha() -> None:
    grey = np.arange(12, dtype=np.uint8).reshape(3, 4)
    assert torch.equal(to_tensor(grey), torch.from_numpy(grey / 255.0).float().expand(1, 3, 3, 4))
    rgba = np.random.default_rng(0).integers(0, 256, (3, 4, 4), dtype=np.uint8)
    assert torch.equal(to_tensor(rgba), expected(rgba[..., :3]))
    with pytest.raises(ValueError, match=r"\(3, 4, 2\)"):
        to_tensor(np.zeros((3, 4, 2), np.uint8))


@pytest.mark.parametrize(
    ("height", "width", "max_size", "size"),
    [(750, 1000, 640, (480, 640)), (500, 333, 100, (100, 67)), (40, 60, 60, (40, 60)), (40, 60, 1000, (40, 60))],
)
def test_size_rule_is_hlocs_and_never_enlarges(height: int, width: int, max_size: int, size: tuple) -> None:
    image = torch.rand(2, 3, height, width)
    resized, scale = resize_max_side(image, max_size)
    assert tuple(resized.shape) == (2, 3, *size)
    assert scale.tolist() == pytest.approx([size[1] / width, size[0] / height])
    if size == (height, width):
        assert resized is image


def test_resize_is_area_interpolation() -> None:
    image = torch.rand(1, 3, 40, 60)
    resized, scale = resize_max_side(image, 30)  # by exactly 1/2: each output pixel is the mean of a 2 x 2 block
    torch.testing.assert_close(resized, F.avg_pool2d(image, 2))
    assert scale.tolist() == [0.5, 0.5]
    assert resize_max_side(image, None)[0] is image
    with pytest.raises(ValueError, match=r"\(B, C, H, W\)"):
        resize_max_side(image[0], 30)
    with pytest.raises(ValueError, match="max_size"):
        resize_max_side(image, 0)


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_reading_with_max_size_equals_resizing_the_full_image(tmp_path: Path, suffix: str) -> None:
    """Below twice max_size no decoder shortcut applies: reading shrunk is resizing the full image, bit for bit."""
    Image.fromarray(photo_pixels(150, 200)).save(tmp_path / f"photo{suffix}", quality=95)
    full = read_image(tmp_path / f"photo{suffix}")
    shrunk = read_image(tmp_path / f"photo{suffix}", max_size=120)
    assert shrunk.shape == (1, 3, 90, 120)
    torch.testing.assert_close(shrunk, resize_max_side(full, 120)[0], atol=0, rtol=0)


@pytest.mark.parametrize(("suffix", "mode"), [(".png", "RGB"), (".jpg", "RGB"), (".jpg", "L"), (".tif", "I;16")])
def test_shrinking_while_decoding_stays_close_to_resizing(tmp_path: Path, suffix: str, mode: str) -> None:
    """From four times max_size, JPEGs decode at reduced scale and others are box-reduced: the same picture."""
    pixels = photo_pixels(480, 640)
    if mode == "I;16":
        source = Image.fromarray(pixels[..., 0].astype(np.uint16) * 257)
    else:
        source = Image.fromarray(pixels).convert(mode)
    source.save(tmp_path / f"photo{suffix}", quality=95)
    full = read_image(tmp_path / f"photo{suffix}")
    shrunk = read_image(tmp_path / f"photo{suffix}", max_size=157)  # 157 / 640: factors 4 (reduce) or 1/4 (draft)
    reference = resize_max_side(full, 157)[0]
    assert shrunk.shape == reference.shape == (1, 3, 118, 157)
    assert (shrunk - reference).abs().mean() < 0.01


def test_image_size_reads_only_the_header(tmp_path: Path) -> None:
    Image.fromarray(photo_pixels(300, 400)).save(tmp_path / "photo.png")
    data = (tmp_path / "photo.png").read_bytes()
    (tmp_path / "cut.png").write_bytes(data[: len(data) // 3])
    assert image_size(tmp_path / "cut.png") == (400, 300)
    with pytest.raises(ValueError, match="cut.png"):
        read_image(tmp_path / "cut.png")


@pytest.mark.slow  # a fresh process, so that its peak memory is this read's alone
def test_a_huge_png_read_with_max_size_never_builds_a_full_size_float_array(tmp_path: Path) -> None:
    side = 10000
    ramp = np.linspace(0, 255, side).astype(np.uint8)
    Image.fromarray(np.broadcast_to(ramp, (side, side))).save(tmp_path / "huge.png", compress_level=1)
    script = textwrap.dedent(f"""
        import resource, warnings
        from rdn_kornia.image import read_image
        warnings.simplefilter("ignore")  # PIL's DecompressionBombWarning: 10^8 pixels is over its warning limit
        before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        image = read_image({str(tmp_path / "huge.png")!r}, max_size=1024)
        after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        print(tuple(image.shape), (after - before) * 1024)
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
    shape, peak_bytes = result.stdout.rsplit(" ", 1)[0], int(result.stdout.split()[-1])
    assert shape == "(1, 3, 1024, 1024)"
    assert peak_bytes < side * side * 3 * 4 / 4, f"reading took {peak_bytes / 2**20:.0f} MiB more"
