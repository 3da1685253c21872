"""The anomaly map of SplatPose: a query compared with its anomaly-free render.

``map = rgb_weight * sum_c (q_c - r_c)^2  +  sum_l upsample( sum_c (F_l(q)_c - F_l(r)_c)^2 )``

computed at ``size x size`` (224 in the paper), the layers ``l`` of the extractor's pyramid
added with equal weight, then blurred by a Gaussian of sigma 4. The image score is the
map's maximum. Larger is more anomalous; the values are not normalised (a threshold is
calibrated on normal views elsewhere, never on test data).

``feature_distance`` says what is compared per layer: ``"l2"`` the raw features (the
paper), ``"cosine"`` the features divided by their length over the channels at each
location, so the squared error is ``2 (1 - cos)`` of the two feature vectors. The cosine
form ignores changes of feature magnitude (contrast, the render's slightly softer edges)
and keeps changes of direction (what is there). Measured on generated classes with the same
poses, chosen on two classes and checked on two others: image AUROC 0.935 -> 0.975 and
0.847 -> 0.943, pixel AUROC 0.994 -> 0.995 and 0.985 -> 0.995. The detector uses cosine.

``rgb_shift`` makes the RGB term shift-tolerant (:func:`shift_tolerant_error`): each query
pixel is compared with the closest render pixel within that many pixels of the grid. At a
view it never saw, a model draws some of the part's edges half a pixel off; along a long
edge that line of full-contrast error was the largest value of many good parts' maps. A
stain, a hole or extra material keeps its error at its core. The detector uses 1 px of the
224 grid (about half a pixel of a 128 px view; docs/RESULTS.md, 2026-12-20 eleventh session).

``rgb_subpixel`` matches in finer steps (:func:`rgb_error`): both images are resized to
``rgb_subpixel`` times the grid, matched within ``rgb_shift * rgb_subpixel`` pixels there,
and the error is averaged back onto the grid. A model's edge drawn a third of a pixel off
blends into pixel values that no whole-pixel shift of the render matches, so a good part's
long edges kept a line of error; with thirds of a pixel they match. The detector uses 3
(chosen on four tuning classes: image AUROC 0.972 -> 0.984, F1 at the calibrated threshold
0.893 -> 0.913, false alarms 5 % both; docs/RESULTS.md, 2026-12-24 thirtieth session).
"""

from __future__ import annotations

import math

import kornia
import torch
import torch.nn.functional as F
from torch import Tensor

from .features import FeatureExtractor


def _as_batch(x: Tensor, name: str, channels: int | None) -> tuple[Tensor, bool]:
    """``[C, H, W]`` -> ``[1, C, H, W]``; returns the tensor and whether it was unbatched."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a tensor, got {type(x).__name__}")
    single = x.dim() == 3
    if single:
        x = x.unsqueeze(0)
    if x.dim() != 4 or (channels is not None and x.shape[1] != channels):
        want = f"[{channels}, H, W] or [B, {channels}, H, W]" if channels else "[C, H, W]"
        raise ValueError(f"{name} must be {want}, got {tuple(x.shape)}")
    return x, single


def _resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear resize of ``[B, C, H, W]``, antialiased when shrinking."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)


def gaussian_blur(amap: Tensor, sigma: float) -> Tensor:
    """Blur ``[B, 1, H, W]`` with a Gaussian of ``sigma`` px, kernel ``2*ceil(4 sigma)+1``
    (scipy's ``gaussian_filter`` truncation), reflected borders (kornia)."""
    k = 2 * math.ceil(4.0 * sigma) + 1
    return kornia.filters.gaussian_blur2d(amap, (k, k), (sigma, sigma), border_type="reflect")


FEATURE_DISTANCES = ("l2", "cosine")


def shift_tolerant_error(query: Tensor, render: Tensor, radius: int) -> Tensor:
    """``min over |d|_inf <= radius`` of ``sum_c (query_c(p) - render_c(p + d))^2``:
    ``[B, 1, H, W]`` for ``[B, C, H, W]`` inputs (borders replicated). Each query pixel is
    matched to the best render pixel in its neighbourhood, so a part's edge drawn a pixel
    off in the render does not count, while a stain, a hole or extra material wider than
    the neighbourhood keeps its full error at its core. ``radius`` 0: the plain error."""
    if radius < 0:
        raise ValueError(f"the shift radius must be >= 0, got {radius}")
    if radius == 0:
        return (query - render).square().sum(dim=1, keepdim=True)
    h, w = query.shape[-2:]
    padded = F.pad(render, (radius,) * 4, mode="replicate")
    best = None
    for dy in range(2 * radius + 1):
        for dx in range(2 * radius + 1):
            e = (query - padded[..., dy:dy + h, dx:dx + w]).square().sum(dim=1, keepdim=True)
            best = e if best is None else torch.minimum(best, e)
    return best


def rgb_error(query: Tensor, render: Tensor, size: int, shift: int = 0,
              subpixel: int = 1) -> Tensor:
    """The RGB term of the map: ``[B, 1, size, size]`` for ``[B, 3, H, W]`` inputs (any
    ``H, W``, resized), the squared error summed over channels, matched within ``shift``
    pixels of the ``size`` grid in steps of ``1 / subpixel`` pixel: both images are resized
    to ``size * subpixel``, compared there by :func:`shift_tolerant_error` with radius
    ``shift * subpixel``, and the error is averaged over each ``subpixel x subpixel`` cell.
    ``subpixel`` 1: the error on the grid itself."""
    if subpixel < 1:
        raise ValueError(f"the RGB error's sub-pixel steps must be >= 1, got {subpixel}")
    fine = (size * subpixel,) * 2
    err = shift_tolerant_error(_resize(query, fine), _resize(render, fine), shift * subpixel)
    return F.avg_pool2d(err, subpixel) if subpixel > 1 else err


def error_terms(query: Tensor, render: Tensor, extractor: FeatureExtractor, *,
                size: int = 224, feature_distance: str = "l2", rgb_shift: int = 0,
                rgb_subpixel: int = 1) -> Tensor:
    """The terms of the map before weighting and blur: ``[B, 1 + L, size, size]`` with the
    squared RGB error summed over channels first, then one squared feature error per
    pyramid layer (summed over channels, bilinearly upsampled to ``size``); with
    ``feature_distance="cosine"`` the features are unit vectors over the channels first.
    ``rgb_shift`` and ``rgb_subpixel``: the RGB error is shift-tolerant by this many pixels
    of the ``size`` grid, in steps of ``1 / rgb_subpixel`` pixel (:func:`rgb_error`).

    ``query`` and ``render``: ``[3, H, W]`` or ``[B, 3, H, W]`` in [0, 1] (render clamped)."""
    if feature_distance not in FEATURE_DISTANCES:
        raise ValueError(f"unknown feature distance {feature_distance!r}: "
                         f"one of {FEATURE_DISTANCES}")
    q, _ = _as_batch(query, "query", 3)
    r, _ = _as_batch(render, "render", 3)
    if q.shape[0] != r.shape[0]:
        raise ValueError(f"query and render batch sizes differ: {q.shape[0]} vs {r.shape[0]}")
    if size < 1:
        raise ValueError(f"size must be positive, got {size}")
    dev = extractor.device
    hw = (size, size)
    with torch.no_grad():
        q = q.to(dev, torch.float32)
        r = r.to(dev, torch.float32).clamp(0.0, 1.0)
        terms = [rgb_error(q, r, size, rgb_shift, rgb_subpixel)]
        q, r = _resize(q, hw), _resize(r, hw)
        for f in extractor.pyramid(torch.cat([q, r])):  # one pass for both
            if feature_distance == "cosine":
                f = F.normalize(f, dim=1, eps=1e-6)
            fq, fr = f.chunk(2)
            d = (fq - fr).square().sum(dim=1, keepdim=True)
            terms.append(F.interpolate(d, size=hw, mode="bilinear", align_corners=False))
    return torch.cat(terms, 1)


def anomaly_map(
    query: Tensor,
    render: Tensor,
    extractor: FeatureExtractor,
    *,
    size: int = 224,
    blur_sigma: float | None = 4.0,
    rgb_weight: float = 1.0,
    layer_weights: list[float] | tuple[float, ...] | None = None,
    mask: Tensor | None = None,
    feature_distance: str = "l2",
) -> Tensor:
    """The paper's anomaly map of ``query`` against its anomaly-free ``render``.

    Args:
        query: ``[3, H, W]`` or ``[B, 3, H, W]`` RGB in [0, 1].
        render: the same batch of renders at the query's pose (any ``H', W'``); clamped
            to [0, 1] first.
        extractor: a :class:`~core.anomaly.features.FeatureExtractor` (its ``pyramid`` layers).
        size: both images are resized to ``size x size`` (bilinear, antialiased).
        blur_sigma: Gaussian blur of the summed map, in pixels of the ``size`` grid;
            ``None`` or 0 for none.
        rgb_weight: weight of the RGB term.
        layer_weights: one weight per pyramid layer; default 1 each (the paper). The
            detector passes weights calibrated on normal views (``core.anomaly.calibrate``).
        mask: optional ``[1, H, W]``, ``[H, W]`` or ``[B, 1, H, W]`` weights in [0, 1]
            (e.g. the render's alpha), resized to ``size`` and multiplied into the map
            after the blur. Off by default: it suppresses background differences, but
            also any defect that lies outside the render's silhouette (excess material).
        feature_distance: ``"l2"`` (the paper) or ``"cosine"`` (see the module docstring).

    Returns:
        ``[size, size]`` (or ``[B, size, size]``) float32, >= 0, on the query's device;
        exactly 0 where query and render are identical.

    Example:
        >>> fx = FeatureExtractor()
        >>> img = torch.rand(3, 400, 400)
        >>> float(anomaly_map(img, img, fx).max())
        0.0
    """
    single = query.dim() == 3
    terms = error_terms(query, render, extractor, size=size, feature_distance=feature_distance)
    amap = combine_terms(terms, rgb_weight, layer_weights, blur_sigma)
    if mask is not None:
        m = mask.unsqueeze(0) if mask.dim() == 2 else mask
        m, _ = _as_batch(m, "mask", 1)
        if m.shape[0] not in (1, amap.shape[0]):
            raise ValueError(f"mask batch {m.shape[0]} does not match {amap.shape[0]}")
        amap = amap * _resize(m.to(amap.device, torch.float32), (size, size))[:, 0]
    amap = amap.to(query.device)
    return amap[0] if single else amap


def combine_terms(terms: Tensor, rgb_weight: float = 1.0,
                  layer_weights: list[float] | tuple[float, ...] | None = None,
                  blur_sigma: float | None = 4.0) -> Tensor:
    """Weighted sum of :func:`error_terms` ``[B, 1 + L, S, S]``, blurred: ``[B, S, S]``."""
    n_layers = terms.shape[1] - 1
    lw = [1.0] * n_layers if layer_weights is None else [float(w) for w in layer_weights]
    if len(lw) != n_layers:
        raise ValueError(f"{len(lw)} layer weights for {n_layers} pyramid layers")
    weights = torch.tensor([rgb_weight, *lw], device=terms.device).view(1, -1, 1, 1)
    amap = (terms * weights).sum(1, keepdim=True)
    if blur_sigma:
        amap = gaussian_blur(amap, float(blur_sigma))
    return amap[:, 0]


def image_score(amap: Tensor) -> Tensor:
    """The image-level anomaly score: the map's maximum (``[H, W]`` -> scalar,
    ``[B, H, W]`` -> ``[B]``)."""
    if amap.dim() not in (2, 3):
        raise ValueError(f"expected a map [H, W] or [B, H, W], got {tuple(amap.shape)}")
    return amap.amax(dim=(-2, -1))


def resize_map(amap: Tensor, size: int | tuple[int, int]) -> Tensor:
    """Resize a map ``[h, w]`` or ``[B, h, w]`` back to an image's ``(H, W)`` (bilinear),
    e.g. to compare it with a ground-truth mask at the input resolution."""
    if amap.dim() not in (2, 3):
        raise ValueError(f"expected a map [H, W] or [B, H, W], got {tuple(amap.shape)}")
    hw = (size, size) if isinstance(size, int) else tuple(int(s) for s in size)
    x = amap.reshape(-1, 1, *amap.shape[-2:])
    if tuple(x.shape[-2:]) != hw:
        x = F.interpolate(x, size=hw, mode="bilinear", align_corners=False,
                          antialias=x.shape[-2] > hw[0] or x.shape[-1] > hw[1])
    return x.reshape(*amap.shape[:-2], *hw)
