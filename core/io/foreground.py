"""The part's own pixels: a photo with a background becomes the part on white, which is what
training, the pose search and scoring take.

Rules, in order (``isolate`` names the one it used):

* ``"white"``: the photo already shows the part on white (its border is uniform and within
  ``WHITE`` of 1 in every channel): it is returned unchanged;
* ``"plate"``: a background plate (a photo of the empty station, same camera) is given: the
  plate is first matched to the photo's exposure (an affine map per channel, fitted on the
  photo's border, where the station is empty), and the part is where the photo differs from
  it by more than ``PLATE_LOW``..``PLATE_HIGH`` (a soft edge);
* ``"border"``: no plate, but a uniform background (the border's colour spread is below
  ``UNIFORM``): the part is where the photo's ratio to the border's median colour differs
  from 1 by more than ``BORDER_LOW``..``BORDER_HIGH`` (a ratio, so that a darker exposure
  of the whole photo finds the same part);
* ``"none"``: neither (a textured or cluttered background without a plate): the photo is
  returned unchanged, and the caller says so.

Small speckles of "part" (under 3 x 3 px) are removed. A part that touches the border, or
has the background's colour, is not separated by the border rule: give a plate or masks.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from kornia.filters import gaussian_blur2d
from kornia.morphology import opening
from torch import Tensor

WHITE = 0.03
UNIFORM = 0.05
BORDER_LOW, BORDER_HIGH = 0.04, 0.10
PLATE_LOW, PLATE_HIGH = 0.06, 0.14
BORDER_SHARE = 0.03  # the border ring is this share of the shorter side (at least 2 px)


@dataclass
class Isolated:
    image: Tensor  # [3, H, W] the part on white
    alpha: Tensor  # [H, W] float in [0, 1]: the part's pixels
    rule: str  # "white" | "plate" | "border" | "none"


def border_ring(h: int, w: int, device=None) -> Tensor:
    """``[H, W]`` bool: the outer ring of the image (``BORDER_SHARE`` of the shorter side)."""
    b = max(2, round(BORDER_SHARE * min(h, w)))
    ring = torch.ones(h, w, dtype=torch.bool, device=device)
    ring[b:h - b, b:w - b] = False
    return ring


def _soft(d: Tensor, low: float, high: float) -> Tensor:
    a = ((d - low) / (high - low)).clamp(0, 1)
    hard = opening((a > 0.5).float()[None, None], torch.ones(3, 3, device=d.device))[0, 0]
    # keep the soft edge next to kept pixels; drop isolated speckles
    near = F.max_pool2d(hard[None, None], 3, 1, 1)[0, 0]
    return a * near


def unmix_edges(image: Tensor, background: Tensor, alpha: Tensor) -> tuple[Tensor, Tensor]:
    """The part on white without a fringe of the background: an edge pixel mixes the
    part's colour ``p`` (estimated from the solid part pixels within 2 px) and the
    background ``b`` (``[3, H, W]``, or ``[3, 1, 1]`` uniform): its share of the part is the
    projection ``a = (q - b).(p - b) / |p - b|^2``, and its background share is replaced by
    white. Returns (image ``[3, H, W]``, alpha ``[H, W]``); pixels without a solid neighbour
    keep ``alpha``."""
    solid = -F.max_pool2d(-(alpha > 0.99).float()[None, None], 3, 1, 1)[0, 0]  # eroded
    w = F.avg_pool2d(solid[None, None], 5, 1, 2)[0, 0]
    part = F.avg_pool2d((image * solid)[None], 5, 1, 2)[0] / w.clamp_min(1e-6)
    b = background.expand_as(image)
    diff = part - b
    a = ((image - b) * diff).sum(0) / (diff * diff).sum(0).clamp_min(1e-4)
    edge = (w > 0.05) & (solid < 0.5) & ((diff * diff).sum(0) > 0.01)
    a = torch.where(edge, a.clamp(0, 1), alpha)
    a = torch.where(alpha <= 0, alpha, a)  # never bring back what the rule took away
    out = image + (1 - a)[None] * (1 - b)  # the background's share -> white
    return torch.where(edge[None], out.clamp(0, 1), image * a + (1 - a)), a


def fit_affine(src: Tensor, dst: Tensor) -> tuple[Tensor, Tensor]:
    """Per-channel least-squares ``dst ~ gain * src + offset`` over pixels ``[3, N]``;
    ``(gain [3], offset [3])``. A channel without contrast gets gain 1."""
    ms, md = src.mean(1), dst.mean(1)
    var = ((src - ms[:, None]) ** 2).mean(1)
    cov = ((src - ms[:, None]) * (dst - md[:, None])).mean(1)
    gain = torch.where(var > 1e-5, cov / var.clamp_min(1e-5), torch.ones_like(var))
    return gain, md - gain * ms


def isolate(image: Tensor, plate: Tensor | None = None) -> Isolated:
    """``image [3, H, W]`` in [0, 1] as the part on white; ``plate [3, H, W]`` (the same
    size) is the empty station, when there is one."""
    h, w = image.shape[-2:]
    ring = border_ring(h, w, image.device)
    border = image[:, ring]  # [3, N]
    colour = border.median(dim=1).values
    spread = (border - colour[:, None]).abs().amax(0).median()
    if bool((colour > 1 - WHITE).all()) and float(spread) < WHITE:
        return Isolated(image, ((1 - image).amax(0) > 0.04).float(), "white")
    if plate is not None:
        if plate.shape != image.shape:
            raise ValueError(f"the background plate is {tuple(plate.shape)}, the image "
                             f"{tuple(image.shape)}")
        gain, offset = fit_affine(plate[:, ring], border)
        expected = (gain[:, None, None] * plate + offset[:, None, None]).clamp(0, 1)
        d = gaussian_blur2d((image - expected).abs()[None], (3, 3), (0.5, 0.5))[0].amax(0)
        alpha, rule, bg = _soft(d, PLATE_LOW, PLATE_HIGH), "plate", expected
    elif float(spread) < UNIFORM:
        d = ((image - colour[:, None, None]) / colour.clamp_min(0.05)[:, None, None]
             ).abs().amax(0)
        alpha, rule, bg = _soft(d, BORDER_LOW, BORDER_HIGH), "border", colour[:, None, None]
    else:
        return Isolated(image, torch.ones(h, w, device=image.device), "none")
    out, alpha = unmix_edges(image, bg, alpha)
    return Isolated(out, alpha, rule)


def isolate_views(views: list, plate: Tensor | None = None) -> tuple[list, dict[str, int]]:
    """Training views (:class:`core.io.View`) with the part isolated on white by
    :func:`isolate` (``plate [3, H, W]``, any size of the views' aspect, resized to each);
    also how many views each rule handled."""
    from .images import resize_image
    from .views import View

    out, counts = [], {}
    for v in views:
        p = None
        if plate is not None:
            h, w = v.image.shape[-2:]
            p = resize_image(plate.to(v.image.dtype), w, h)
        iso = isolate(v.image, p)
        counts[iso.rule] = counts.get(iso.rule, 0) + 1
        out.append(v if iso.rule in ("white", "none") else View(iso.image, v.camera, v.name))
    return out, counts
