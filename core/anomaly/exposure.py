"""Lighting and exposure drift between the training photos and a query.

Before scoring, the query's part pixels are mapped onto the render's exposure by an affine
map per channel, ``query ~ gain * render + offset``, fitted by least squares on the pixels
where both show the part and agree (iteratively: pixels whose residual is over 3 robust
sigmas, such as a defect, are dropped; the first time against no change at all, then
against each fit, up to three fits). A global change of brightness, contrast or
white balance is removed; a local stain is not (too few pixels to move the fit, and they are
dropped as outliers). The correction is reported with every result.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..io.foreground import fit_affine
from ..splat.loss import photometric_loss

MIN_PIXELS = 64  # fewer shared part pixels: no correction
MAX_GAIN_CHANGE = 0.5  # |gain - 1| beyond this is not a lighting drift: no correction
SIGNIFICANT = 0.01  # a drift (Exposure.drift) above this is worth correcting


@dataclass
class Exposure:
    gain: Tensor  # [3]
    offset: Tensor  # [3]
    pixels: int  # how many pixels the fit used
    # the largest change the map makes to a colour the part shows (the render's 5-95 %
    # range per channel): ``max |(gain - 1) x + offset|``. Not ``|gain - 1|`` and
    # ``|offset|`` themselves: on a part of one colour they trade off against each other,
    # a gain of 1.4 with an offset of -0.3 leaving its grey 0.75 where it was
    drift: float = 0.0

    @staticmethod
    def identity(device=None) -> Exposure:
        return Exposure(torch.ones(3, device=device), torch.zeros(3, device=device), 0)

    @property
    def significant(self) -> bool:
        return self.drift > SIGNIFICANT

    def to_dict(self) -> dict:
        return {"gain": [round(float(g), 4) for g in self.gain],
                "offset": [round(float(o), 4) for o in self.offset], "pixels": self.pixels}


def part_pixels(query: Tensor, rendered: Tensor, alpha: Tensor) -> Tensor:
    """``[H, W]`` bool: where the render is solidly the part (``alpha [1|H, W]`` > 0.95) and
    the query is not the white background."""
    return (alpha.reshape(query.shape[-2:]) > 0.95) & ((1 - query).amax(0) > 0.02)


def fit_exposure(query: Tensor, rendered: Tensor, region: Tensor) -> Exposure:
    """The affine map per channel from ``rendered [3, H, W]`` to ``query [3, H, W]`` on the
    pixels of ``region [H, W]`` (bool), robust to a defect."""
    keep = region.clone()
    if int(keep.sum()) < MIN_PIXELS:
        return Exposure.identity(query.device)
    # the first outliers are judged against no change at all: a defect that covers a large
    # share of a small part would otherwise drag the first least-squares fit so far that
    # the good pixels look like the outliers
    gain, offset = torch.ones(3, device=query.device), torch.zeros(3, device=query.device)
    for step in range(4):
        resid = (query - gain[:, None, None] * rendered - offset[:, None, None]).abs().amax(0)
        r = resid[keep]
        mad = (r - r.median()).abs().median()
        new = region & (resid <= r.median() + 3 * 1.4826 * mad.clamp_min(0.005))
        if int(new.sum()) >= MIN_PIXELS:
            if step > 0 and torch.equal(new, keep):
                break
            keep = new
        elif step > 0:
            break
        gain, offset = fit_affine(rendered[:, keep], query[:, keep])
    if ((gain - 1).abs() > MAX_GAIN_CHANGE).any():
        return Exposure.identity(query.device)
    shown = rendered[:, keep]
    ends = torch.stack([shown.quantile(0.05, dim=1), shown.quantile(0.95, dim=1)])  # [2, 3]
    drift = float(((gain - 1) * ends + offset).abs().max())
    return Exposure(gain, offset, int(keep.sum()), drift)


def correct(query: Tensor, exposure: Exposure, part: Tensor) -> Tensor:
    """``query [3, H, W]`` (the part composited on white with the alpha ``part [H, W]``)
    with the part's colour mapped onto the render's exposure, ``(colour - offset) / gain``,
    and composited again: an edge pixel's white share stays white."""
    g, o = exposure.gain[:, None, None], exposure.offset[:, None, None]
    a = part.clamp(0, 1)[None]
    solid = a > 0.05
    colour = (query - (1 - a)) / a.clamp_min(0.05)
    fixed = ((colour - o) / g.clamp_min(1e-3)).clamp(0, 1)
    return torch.where(solid, a * fixed + (1 - a), query)


@torch.no_grad()
def correction_fits_better(query: Tensor, corrected: Tensor, rendered: Tensor) -> bool:
    """Whether ``corrected`` (``query`` after :func:`correct`, ``[3, H, W]`` both) is closer
    to ``rendered [3, H, W]`` than ``query`` is, by the pose refinement's photometric loss.
    A real change of lighting or exposure passes by far (tuning class 01 under +-20 %
    brightness or gamma: the correction removes 15-84 % of the loss); a drift the fit reads
    off a render's shading with no change of lighting makes the loss worse (lego val: -3 %,
    tuning class 01: -23 %)."""
    return bool(photometric_loss(rendered, corrected) < photometric_loss(rendered, query))
