"""Isolating the part from its background: the rules of core.io.foreground."""

import torch

from core.io.foreground import isolate


def texture(h: int, w: int, seed: int = 0) -> torch.Tensor:
    """A smooth, coloured, non-uniform background ``[3, h, w]`` in [0.2, 0.8]."""
    g = torch.Generator().manual_seed(seed)
    coarse = torch.rand(3, h // 8 + 1, w // 8 + 1, generator=g)
    t = torch.nn.functional.interpolate(coarse[None], size=(h, w), mode="bicubic")[0]
    return 0.2 + 0.6 * t.clamp(0, 1)


def part_on(background: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A dark-red disc with a dark stripe on ``background``; (image, part mask)."""
    _, h, w = background.shape
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    disc = (yy - h / 2) ** 2 + (xx - w / 2) ** 2 < (0.3 * min(h, w)) ** 2
    part = torch.tensor([0.6, 0.15, 0.1])[:, None, None].expand(3, h, w).clone()
    part[:, (yy - h // 2).abs() < 2] = 0.3
    return torch.where(disc, part, background), disc


def test_a_white_background_is_left_alone():
    img, disc = part_on(torch.ones(3, 48, 64))
    iso = isolate(img)
    assert iso.rule == "white" and torch.equal(iso.image, img)
    assert (iso.alpha > 0.5).eq(disc).float().mean() > 0.98


def test_a_uniform_background_is_found_from_the_border_even_when_darker():
    for level in (0.8, 0.45):  # an underexposed white, a grey belt
        img, disc = part_on(torch.full((3, 48, 64), level))
        iso = isolate(img)
        assert iso.rule == "border"
        assert (iso.image[:, ~disc] > 0.99).float().mean() > 0.97  # background -> white
        inner = -torch.nn.functional.max_pool2d(-disc.float()[None, None], 5, 1, 2)[0, 0] > 0
        assert torch.allclose(iso.image[:, inner], img[:, inner])  # the part unchanged
        assert (iso.image[:, disc] - img[:, disc]).abs().mean() < 0.03  # and its edge
        assert (iso.alpha > 0.5).eq(disc).float().mean() > 0.98


def test_an_edge_pixel_loses_its_share_of_the_station():
    plate = torch.full((3, 40, 40), 0.3)
    plate[2] = 0.7  # a blue station
    img = plate.clone()
    img[:, 10:30, 10:30] = torch.tensor([0.8, 0.2, 0.1])[:, None, None]  # a red part
    img[:, 10:30, 30] = (0.5 * torch.tensor([0.8, 0.2, 0.1]) + 0.5 * plate[:, 0, 0])[:, None]
    iso = isolate(img, plate)
    edge = iso.image[:, 20, 30]  # half part, half white: no blue left in it
    assert torch.allclose(edge, 0.5 * torch.tensor([0.8, 0.2, 0.1]) + 0.5, atol=0.03)
    assert abs(float(iso.alpha[20, 30]) - 0.5) < 0.05


def test_a_textured_background_needs_its_plate():
    plate = texture(48, 64)
    img, disc = part_on(plate)
    assert isolate(img).rule == "none"
    for gain in (1.0, 0.85):  # the station photographed with another exposure
        iso = isolate(img * gain, plate)
        assert iso.rule == "plate"
        assert (iso.image[:, ~disc] > 0.95).float().mean() > 0.95
        assert (iso.alpha > 0.5).eq(disc).float().mean() > 0.97
