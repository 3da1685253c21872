"""From posed defect-free views to a complete product model: the stages that run at
training time, in order. The service's training jobs and ``splatpose train`` call this."""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from datetime import datetime, timezone

import torch

from ..anomaly.calibrate import calibrate
from ..anomaly.detect import Detector
from ..evaluation.report import calibration_report
from ..io.foreground import isolate_views
from ..io.images import png_bytes, resize_image
from ..io.model_dir import BACKGROUND, ProductModel, software_versions
from ..io.views import View
from .config import TrainConfig
from .train import TrainingCancelled, TrainProgress, train_cloud

PSNR_FLOOR_DB = 20.0  # a held-out PSNR below this: the model does not explain its views
PSNR_DROP_DB = 3.0  # the final held-out PSNR this far below the best seen during training


def quality_warnings(result) -> list[str]:
    """What is wrong with a trained cloud that still trained (``[]``: nothing): a final
    held-out PSNR far below the best the run reached, or below a floor."""
    final = result.holdout_psnr
    if final is None or not math.isfinite(final):
        return []
    seen = [h["holdout_psnr"] for h in result.history
            if h.get("holdout_psnr") is not None and math.isfinite(h["holdout_psnr"])]
    out = []
    if seen and final < max(seen) - PSNR_DROP_DB:
        out.append(f"the final held-out PSNR {final:.1f} dB is {max(seen) - final:.1f} dB "
                   f"below the best of the run ({max(seen):.1f} dB)")
    if final < PSNR_FLOOR_DB:
        out.append(f"held-out PSNR {final:.1f} dB is below {PSNR_FLOOR_DB:g} dB: the model "
                   f"does not explain its views; detections will not be reliable")
    return out


def build_model(views: list[View], config: TrainConfig | None = None, *,
                progress: Callable[[TrainProgress], None] | None = None,
                should_stop: Callable[[], bool] | None = None,
                device: str | torch.device = "cpu", calibrate_model: bool = True,
                background: torch.Tensor | None = None,
                points: torch.Tensor | None = None) -> ProductModel:
    """Isolate the part in each view (:func:`core.io.foreground.isolate_views`: masks were
    applied at load; else the ``background`` plate ``[3, H, W]`` or a uniform border),
    train the cloud, index the training views for coarse search, and calibrate the
    thresholds on the held-out views (``calibrate_model=False`` skips the last two). The
    plate is kept with the model: detection isolates every query with it. ``points [N, 3]``
    seed the cloud (:func:`core.training.init.initial_cloud`). A ``scene`` model
    (``config.mode``) is not isolated: everything in view is the product."""
    config = config or TrainConfig.cpu()
    start = time.perf_counter()
    warnings = []
    if config.mode == "scene":
        if background is not None:
            raise ValueError("a scene model has no background: everything in view is the "
                             "product (leave out the plate, or train an object model)")
        rules = {"scene": len(views)}
    else:
        views, rules = isolate_views(views, background)
    if rules.get("none"):
        warnings.append(f"{rules['none']} of {len(views)} views show a background that is "
                        f"neither white nor uniform, and no plate was given: the cloud will "
                        f"model it as part of the product (give masks or a background plate)")
    result = train_cloud(views, config, progress=progress, should_stop=should_stop, device=device,
                         points=points)
    cloud = result.cloud.to("cpu")
    meta = {
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "config": config.to_dict(),
        "versions": software_versions(),
        "training": {
            "gaussians": len(cloud),
            "iterations": result.iterations,
            "seconds": round(result.seconds, 2),
            "holdout_views": len(result.holdout_views),
            "train_views": len(result.train_views),
            "initial_psnr": result.initial_psnr,
            "holdout_psnr": result.holdout_psnr,
            "holdout_ssim": result.holdout_ssim,
            "densify_added": result.added,
            "densify_pruned": result.pruned,
            "history": result.history,
            "warnings": quality_warnings(result) + warnings,
            "background_rules": rules,
        },
    }
    plate = None
    if background is not None:
        w, h = result.train_views[0].image.shape[-1], result.train_views[0].image.shape[-2]
        plate = resize_image(background.float(), w, h).clamp(0, 1)
        meta["background"] = {"file": BACKGROUND, "width": w, "height": h}
    model = ProductModel(cloud, result.train_views, result.holdout_views, meta,
                         background=plate)
    if calibrate_model:
        detector = Detector(model, device=device)  # computes the retrieval descriptors
        if should_stop is not None and should_stop():
            raise TrainingCancelled("cancelled before calibration")
        held = result.holdout_views or result.train_views
        if progress is not None:
            progress(TrainProgress(result.iterations, result.iterations, float("nan"),
                                   result.holdout_psnr, len(cloud), result.seconds, 0.0,
                                   stage="calibrate"))
        cal = calibrate(detector, held)
        meta["calibration"]["calibrated_on"] = ("holdout" if result.holdout_views
                                                else "train (no views held out)")
        if "pseudo_defects" in cal:
            model.files["calibration.png"] = png_bytes(calibration_report(cal))
    meta["build_seconds"] = round(time.perf_counter() - start, 2)
    return model
