"""From uploaded training data to a queued job: reserve the product's place in the queue,
stage the upload (an archive, or images + transforms), validate it as the worker will read
it, move it into the job's folder and submit the job. Runs in a worker thread (disk and
CPU work); raises domain errors only."""

from __future__ import annotations

import os
import shutil
from contextlib import ExitStack
from dataclasses import dataclass
from typing import BinaryIO, Optional

from ..settings import Settings
from .errors import BadInput
from .jobs import JobManager, JobRecord, new_id
from .uploads import extract_archive, parse_transforms, stage_images, validate_views


@dataclass(frozen=True)
class TrainingRequest:
    """What a client asked to train: the product (``None``: named after the data) and the
    training settings (``None``: the preset's)."""

    product: Optional[str] = None
    preset: str = "cpu"
    size: Optional[int] = None
    iterations: Optional[int] = None
    max_gaussians: Optional[int] = None
    seed: Optional[int] = None
    holdout_every: Optional[int] = None
    mode: str = "object"


def train_config(request: TrainingRequest):
    """The :class:`core.training.TrainConfig` of a request; :class:`BadInput` when the
    settings do not make one."""
    from core.training import TrainConfig

    try:
        cfg = TrainConfig.preset(request.preset, size=request.size,
                                 iterations=request.iterations,
                                 max_gaussians=request.max_gaussians, seed=request.seed,
                                 holdout_every=request.holdout_every, mode=request.mode)
    except (TypeError, ValueError) as exc:
        raise BadInput(f"training settings: {exc}") from exc
    if cfg.init_points > cfg.max_gaussians:  # never start above the cap
        cfg = cfg.with_overrides(init_points=cfg.max_gaussians)
    return cfg


def submit_training(jobs: JobManager, settings: Settings, request: TrainingRequest, *,
                    archive: tuple[BinaryIO, Optional[str]] | None = None,
                    transforms: bytes | str | None = None,
                    images: list[tuple[str, bytes]] | None = None) -> JobRecord:
    """Stage, validate and queue one training job from ``archive`` (file object, file
    name) or from ``transforms`` and ``images`` (``(filename, bytes)`` each)."""
    config = train_config(request)
    with ExitStack() as stack:
        rsv = None
        if request.product:
            rsv = stack.enter_context(jobs.reserve(request.product))
        tmp = jobs.store.uploads / f".tmp-{new_id()}"
        stack.callback(shutil.rmtree, tmp, True)
        if archive is not None:
            staged = extract_archive(archive[0], archive[1], tmp, settings)
        else:
            if transforms is None or not images:
                raise BadInput("send 'images' with 'transforms', or one 'archive'")
            staged = stage_images(parse_transforms(transforms), images, tmp / "data", settings)
        if rsv is None:
            rsv = stack.enter_context(jobs.reserve(staged.product_hint or "product"))
        n_views, width = validate_views(staged.root, settings.min_views)
        if config.size > width:  # never train above the images' own resolution
            config = config.with_overrides(size=width)
        target = jobs.store.upload_dir(rsv.job_id)
        target.mkdir(parents=True)
        os.replace(staged.root, target / "data")
        summary = {"preset": request.preset, "size": config.size,
                   "iterations": config.iterations, "max_gaussians": config.max_gaussians,
                   "seed": config.seed}
        return jobs.submit(rsv, views=n_views, source=staged.source, config=summary,
                           train_config=config.to_dict())
