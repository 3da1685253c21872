"""From posed defect-free views to a complete product model: the stages that run at
training time, in order. The service's training jobs and ``splatpose train`` call this."""

from __future__ import annotations

import time
from datetime import datetime, timezone
from typing import Callable

import torch

from .datasets import View
from .model import ProductModel, software_versions
from .train import TrainConfig, TrainProgress, train_cloud


def build_model(views: list[View], config: TrainConfig | None = None, *,
                progress: Callable[[TrainProgress], None] | None = None,
                should_stop: Callable[[], bool] | None = None,
                device: str | torch.device = "cpu") -> ProductModel:
    config = config or TrainConfig.cpu()
    start = time.perf_counter()
    result = train_cloud(views, config, progress=progress, should_stop=should_stop, device=device)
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
            "history": result.history,
        },
    }
    model = ProductModel(cloud, result.train_views, result.holdout_views, meta)
    meta["build_seconds"] = round(time.perf_counter() - start, 2)
    return model
