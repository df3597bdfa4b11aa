"""Strong illumination changes: each effect's known signature, range, determinism per generator, bad effect names."""

from __future__ import annotations

import pytest
import torch

from rdn_kornia.data.illumination import ILLUMINATION_EFFECTS, illumination_change, jpeg_roundtrip


def _image() -> torch.Tensor:
    ys, xs = torch.meshgrid(torch.linspace(0, 1, 48), torch.linspace(0, 1, 64), indexing="ij")
    return torch.stack([xs, ys, (xs + ys) / 2]).clamp(0.05, 0.95)


@pytest.mark.parametrize("effect", ILLUMINATION_EFFECTS)
def test_every_effect_stays_in_range_and_is_fixed_by_the_generator(effect: str) -> None:
    image = _image()
    a = illumination_change(image, effect, torch.Generator().manual_seed(0))
    b = illumination_change(image, effect, torch.Generator().manual_seed(0))
    c = illumination_change(image, effect, torch.Generator().manual_seed(1))
    assert a.shape == image.shape and a.min() >= 0 and a.max() <= 1
    assert torch.equal(a, b)
    assert not torch.equal(a, c)


def test_night_darkens_and_blur_smooths() -> None:
    image = _image()
    night = illumination_change(image, "night", torch.Generator().manual_seed(0))
    assert night.mean() < 0.2 * image.mean()
    checker = ((torch.arange(64)[None] + torch.arange(48)[:, None]) % 2).float().expand(3, 48, 64) * 0.5 + 0.25
    blurred = illumination_change(checker, "blur", torch.Generator().manual_seed(0))
    plain = illumination_change(checker, "none", torch.Generator().manual_seed(0))  # same exposure draws
    assert blurred.diff(dim=-1).abs().mean() < 0.2 * plain.diff(dim=-1).abs().mean()


def test_jpeg_roundtrip_keeps_a_flat_image_and_loses_detail_at_low_quality() -> None:
    flat = torch.full((3, 32, 32), 0.5)
    torch.testing.assert_close(jpeg_roundtrip(flat, 90), flat, atol=2 / 255, rtol=0)
    noise = torch.rand(3, 32, 32, generator=torch.Generator().manual_seed(0))
    assert (jpeg_roundtrip(noise, 10) - noise).abs().mean() > (jpeg_roundtrip(noise, 90) - noise).abs().mean()


def test_unknown_effect_names_the_choices() -> None:
    with pytest.raises(ValueError, match="effect must be one of"):
        illumination_change(_image(), "fog")
