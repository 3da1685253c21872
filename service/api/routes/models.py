"""Product models: create (a training job), list, inspect, tune, delete, download."""

from __future__ import annotations

import asyncio
from typing import Optional

from fastapi import APIRouter, Depends, Query, Request, Response
from pydantic import ValidationError
from starlette.datastructures import UploadFile

from core.anomaly.calibrate import with_good_scores, without_good_scores
from core.io.jsonio import json_number
from core.io.model_dir import BACKGROUND

from ...domain.errors import Conflict, NotFound
from ...domain.intake import TrainingRequest, submit_training
from ...domain.registry import ModelEntry, ModelRegistry
from ..auth import DETECT, MANAGE
from ..deps import (
    JobsDep,
    MetricsDep,
    RegistryDep,
    SettingsDep,
    check_fields,
    read_form,
    require_json,
    require_multipart,
    text_field,
)
from ..errors import Problem, bad_input, responses
from ..schemas import (
    PRODUCT_PATTERN,
    GoodPhoto,
    Job,
    Model,
    ModelList,
    ModelPatch,
    Thresholds,
    TrainingOptions,
)

router = APIRouter(prefix="/models", tags=["models"], responses=responses(401, 403))

OPTION_FIELDS = ("product", "preset", "size", "iterations", "max_gaussians", "seed",
                 "holdout_every", "mode")
_option_props = {
    "product": {"type": "string", "pattern": PRODUCT_PATTERN,
                "description": "product name; default: the archive's folder name, else "
                               "`product`"},
    "preset": {"type": "string", "enum": ["cpu", "paper"], "default": "cpu",
               "description": "training preset: `cpu` (minutes on 2 cores) or `paper` "
                              "(the reference 30k-iteration schedule, for a GPU)"},
    "size": {"type": "integer", "minimum": 16, "maximum": 4096,
             "description": "working resolution (image width in pixels)"},
    "iterations": {"type": "integer", "minimum": 1, "maximum": 1000000},
    "max_gaussians": {"type": "integer", "minimum": 16, "maximum": 10000000},
    "seed": {"type": "integer", "minimum": 0},
    "holdout_every": {"type": "integer", "minimum": 0, "maximum": 1000, "default": 10,
                      "description": "views 0, n, 2n, ... are held out for the held-out "
                                     "PSNR and the calibration (0 or 1: none)"},
    "mode": {"type": "string", "enum": ["object", "scene"], "default": "object",
             "description": "`object` (the part alone) or `scene` (everything in view is "
                            "the product)"},
}
TRAIN_BODY = {
    "required": True,
    "description": "Posed defect-free views: either `images` + `transforms`, or one "
                   "`archive`; plus optional training settings.",
    "content": {"multipart/form-data": {"schema": {
        "type": "object",
        "properties": {
            "images": {"type": "array", "items": {"type": "string", "format": "binary"},
                       "description": "PNG or JPEG views, each named like its frame's "
                                      "`file_path` in `transforms`"},
            "transforms": {"type": "string", "format": "binary",
                           "description": "NeRF/MAD/nerfstudio transforms JSON (file or "
                                          "text): `camera_angle_x` or `fl_x` (+ `fl_y`, `cx`, "
                                          "`cy`, `camera_model`, `k1`...), and "
                                          "`frames[{file_path, transform_matrix}]` "
                                          "(camera-to-world, OpenGL axes)"},
            "archive": {"type": "string", "format": "binary",
                        "description": "zip or tar(.gz/.bz2/.xz) of a dataset folder: a "
                                       "MAD-Sim class, a NeRF-synthetic scene, or a capture "
                                       "(nerfstudio transforms.json, COLMAP sparse/0, NeuS "
                                       "cameras_sphere.npz), with masks if it has them"},
            **_option_props,
        }}}},
}


def _plate_size(meta: dict) -> str | None:
    b = meta.get("background")
    return f"{b.get('width')}x{b.get('height')}" if isinstance(b, dict) else None


def model_view(entry: ModelEntry, registry: ModelRegistry) -> Model:
    meta = entry.metadata
    t = meta.get("training") or {}
    cfg = meta.get("config") or {}
    views = None
    if t.get("train_views") is not None:
        views = int(t.get("train_views") or 0) + int(t.get("holdout_views") or 0)
    return Model(id=entry.id, product=entry.product, version=entry.version,
                 created=meta.get("created"),
                 status="error" if entry.error or (entry.load_error and entry.detector is None)
                 else "ready",
                 loaded=entry.detector is not None, error=entry.error or entry.load_error,
                 gaussians=t.get("gaussians"), training_psnr=json_number(t.get("holdout_psnr")),
                 training_ssim=json_number(t.get("holdout_ssim")),
                 training_seconds=json_number(t.get("seconds")),
                 iterations=t.get("iterations"), views=views, size=cfg.get("size"),
                 thresholds=Thresholds(**registry.thresholds(entry)),
                 job_id=meta.get("job_id"),
                 mode=cfg.get("mode", "object"),
                 background_plate=_plate_size(meta),
                 warnings=[str(w) for w in t.get("warnings") or []])


@router.post("", status_code=202, response_model=Job, dependencies=[MANAGE],
             summary="Create a product model from posed defect-free views",
             description="Validates the upload, then queues a training job and answers "
                         "`202` with the job and a `Location` header to poll. Training runs "
                         "in a separate worker process. At most one job per product at a "
                         "time (409); when the queue is full, 503 with `Retry-After`.",
             openapi_extra={"requestBody": TRAIN_BODY},
             responses={**responses(400, 409, 413, 415, 422, 503),
                        202: {"description": "Job accepted",
                              "headers": {"Location": {"description": "the job to poll",
                                                       "schema": {"type": "string"}}}}})
async def create_model(request: Request, response: Response, settings: SettingsDep,
                       jobs: JobsDep) -> Job:
    require_multipart(request)
    form = await read_form(request, max_files=settings.max_files + 2)
    try:
        # unpacking and validating uploads is CPU and disk work: two at a time
        async with request.app.state.staging_slots:
            rec = await _create(form, settings, jobs)
    finally:
        await form.close()
    response.headers["Location"] = f"/jobs/{rec.id}"
    return Job(**rec.public())


async def _create(form, settings, jobs):
    """The form's HTTP checks; staging, validation and queueing are the domain's."""
    check_fields(form, {"images", "transforms", "archive", *OPTION_FIELDS})
    raw = {k: v for k in OPTION_FIELDS if (v := text_field(form, k)) not in (None, "")}
    try:
        options = TrainingOptions.model_validate(raw)
    except ValidationError as exc:
        errors = [{"field": ".".join(map(str, e["loc"])) or "request", "message": e["msg"]}
                  for e in exc.errors()]
        raise Problem(422, "; ".join(f"{e['field']}: {e['message']}" for e in errors),
                      kind="invalid-input", title="Invalid input",
                      extra={"errors": errors}) from exc
    request = TrainingRequest(**options.model_dump())
    archives = form.getlist("archive")
    images = form.getlist("images")
    transforms = form.getlist("transforms")
    if archives and (images or transforms):
        raise bad_input("send either 'archive' or 'images' + 'transforms', not both")
    if not archives and not (images and transforms):
        missing = "transforms" if images else "images" if transforms else None
        raise bad_input(f"missing '{missing}'" if missing else
                        "no data: send 'images' (the views) with 'transforms' (their "
                        "poses), or one 'archive' of a dataset folder",
                        kind="missing-poses" if missing == "transforms" else "invalid-input")
    if len(archives) > 1 or len(transforms) > 1:
        raise bad_input("send one 'archive' or one 'transforms'")
    if archives:
        if not isinstance(archives[0], UploadFile):
            raise bad_input("'archive' must be a file part")
        return await asyncio.to_thread(submit_training, jobs, settings, request,
                                       archive=(archives[0].file, archives[0].filename))
    t = transforms[0]
    raw_transforms = await t.read() if isinstance(t, UploadFile) else t
    uploads = []
    for f in images:
        if not isinstance(f, UploadFile):
            raise bad_input("'images' must be file parts")
        uploads.append((f.filename or "", await f.read()))
    return await asyncio.to_thread(submit_training, jobs, settings, request,
                                   transforms=raw_transforms, images=uploads)


@router.get("", response_model=ModelList, summary="List product models", dependencies=[DETECT],
            responses=responses(422))
async def list_models(registry: RegistryDep,
                      product: Optional[str] = Query(None, description="only this product")
                      ) -> ModelList:
    return ModelList(models=[model_view(e, registry) for e in registry.list(product)])


@router.get("/{model_id}", response_model=Model, summary="A product model", dependencies=[DETECT],
            responses=responses(404, 422))
async def get_model(model_id: str, registry: RegistryDep) -> Model:
    return model_view(registry.get(model_id), registry)


@router.patch("/{model_id}", response_model=Model, dependencies=[MANAGE],
              summary="Change a model's thresholds or sensitivity (no retraining)",
              description="`image_threshold` and `pixel_threshold` replace the calibrated "
                          "values; `sensitivity` (0..1) is passed to the detector's "
                          "`set_thresholds`. `null` goes back to the calibration. Persisted "
                          "in the model's `model.json`.",
              responses=responses(400, 404, 409, 415, 422))
async def patch_model(model_id: str, body: ModelPatch, registry: RegistryDep,
                      _: None = Depends(require_json)) -> Model:
    entry = registry.get(model_id)
    changes = {k: getattr(body, k) for k in body.model_fields_set}
    if not changes:
        raise bad_input("nothing to change: send image_threshold, pixel_threshold or "
                        "sensitivity")
    await asyncio.to_thread(registry.update_thresholds, entry, changes)
    return model_view(entry, registry)


@router.delete("/{model_id}", status_code=204, summary="Delete a product model",
               dependencies=[MANAGE],
               responses=responses(404, 422), response_class=Response)
async def delete_model(model_id: str, registry: RegistryDep) -> Response:
    await asyncio.to_thread(registry.delete, model_id)
    return Response(status_code=204)


@router.get("/{model_id}/cloud.ply", summary="The model's Gaussian cloud (3DGS .ply)",
            dependencies=[MANAGE],
            description="Standard 3DGS layout (x, y, z, f_dc_0..2, opacity, scale_0..2, "
                        "rot_0..3), readable by common splat viewers.",
            response_class=Response,
            responses={200: {"description": "binary little-endian PLY",
                             "content": {"application/octet-stream":
                                         {"schema": {"type": "string", "format": "binary"}}}},
                       **responses(404, 422)})
async def get_cloud(model_id: str, registry: RegistryDep) -> Response:
    entry = registry.get(model_id)
    try:
        data = await asyncio.to_thread((entry.path / "cloud.ply").read_bytes)
    except OSError as exc:
        raise NotFound(f"model {model_id} has no cloud.ply ({exc.strerror})",
                       kind="model-not-found") from exc
    name = f"{entry.product}-v{entry.version}.ply"
    return Response(data, media_type="application/octet-stream",
                    headers={"Content-Disposition": f'attachment; filename="{name}"'})


_PLATE_BODY = {"required": True, "content": {
    "image/png": {"schema": {"type": "string", "format": "binary"}},
    "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
    "multipart/form-data": {"schema": {"type": "object", "required": ["image"], "properties": {
        "image": {"type": "string", "format": "binary"}}}}}}


@router.put("/{model_id}/background", response_model=Model, dependencies=[MANAGE],
            summary="Store the station's background plate for every detection",
            description="A photo of the empty station from the line's camera (the views' "
                        "aspect). Every detection with this model then tells the part from "
                        "what differs from the plate (after matching its exposure), and "
                        "scores only inside the part's silhouette. Persisted with the model.",
            openapi_extra={"requestBody": _PLATE_BODY},
            responses=responses(400, 404, 409, 413, 415, 422))
async def put_background(model_id: str, request: Request, registry: RegistryDep,
                         settings: SettingsDep) -> Model:
    from .detect import read_image_request

    entry = registry.get(model_id)
    data, _ = await read_image_request(request, settings, allow_model=False)
    await asyncio.to_thread(registry.set_background, entry, data)
    return model_view(entry, registry)


@router.get("/{model_id}/background", summary="The model's background plate (PNG)",
            dependencies=[DETECT], response_class=Response,
            responses={200: {"description": "the plate at the working size",
                             "content": {"image/png": {"schema": {"type": "string",
                                                                  "format": "binary"}}}},
                       **responses(404, 422)})
async def get_background(model_id: str, registry: RegistryDep) -> Response:
    entry = registry.get(model_id)
    try:
        data = await asyncio.to_thread((entry.path / BACKGROUND).read_bytes)
    except OSError:
        raise NotFound(f"model {model_id} has no background plate",
                       kind="background-not-found") from None
    return Response(data, media_type="image/png")


@router.delete("/{model_id}/background", status_code=204, dependencies=[MANAGE],
               summary="Remove the background plate (back to the uniform-border rule)",
               responses=responses(404, 409, 422), response_class=Response)
async def delete_background(model_id: str, registry: RegistryDep) -> Response:
    entry = registry.get(model_id)
    await asyncio.to_thread(registry.set_background, entry, None)
    return Response(status_code=204)


@router.post("/{model_id}/good-photos", response_model=GoodPhoto, dependencies=[MANAGE],
             summary="Add a good photo from the line to the normals of the image threshold",
             description="A photo of a part known to be good (any pose, the views' aspect), "
                         "as the line takes them. It is inspected as `detect` inspects it; "
                         "when its pose is found, its score joins the calibration's normals "
                         "(the held-out views) and the image threshold is derived again: the "
                         "highest F1 against the model's synthetic defects with at most 5 % "
                         "false alarms on all normals. The term weights, the normal-error "
                         "field and the pixel threshold stay. About 10 held-out views bound "
                         "the false-alarm rate only to about 1 in 10; some 40 good photos of "
                         "the poses the line sees set it for those (at some cost in recall "
                         "where they score higher than the held-out views). Send a random "
                         "sample of good parts, not only the false alarms: those alone would "
                         "lift the threshold above the defects. The newest 1000 are kept; "
                         "persisted in `model.json`; overrides (`PATCH`) stay in force.",
             openapi_extra={"requestBody": {"required": True, "content": {
                 "multipart/form-data": {"schema": {"type": "object", "required": ["image"],
                                                    "properties": {"image": {
                                                        "type": "string",
                                                        "format": "binary"}}}},
                 "image/png": {"schema": {"type": "string", "format": "binary"}},
                 "image/jpeg": {"schema": {"type": "string", "format": "binary"}}}}},
             responses=responses(400, 404, 409, 413, 415, 422, 503))
async def add_good_photo(model_id: str, request: Request, registry: RegistryDep,
                         settings: SettingsDep, metrics: MetricsDep) -> GoodPhoto:
    from .detect import read_image_request, run_inspection

    entry = registry.get(model_id)
    data, fields = await read_image_request(request, settings, allow_model=False)
    out = await run_inspection(request, entry, data, fields["_name"], fields["_size"],
                               settings, registry, metrics, want_map=False, want_mask=False)
    if out.label == "uncalibrated":
        raise Conflict(f"model {entry.id} has no calibration to add good photos to; "
                       f"calibrate it first", kind="not-calibrated")
    added = out.label != "uncertain"
    scores = [out.score] if added else []  # a lost pose says nothing of normals; counted
    await asyncio.to_thread(registry.update_calibration, entry,
                            lambda cal: with_good_scores(cal, scores, photos=1))
    metrics.good_photos.labels(str(added).lower()).inc()
    return GoodPhoto(model_id=entry.id, added=added, score=out.score, label_before=out.label,
                     reason=None if added else f"not added: {out.reason}",
                     pose_agreement=out.pose_agreement,
                     thresholds=Thresholds(**registry.thresholds(entry)))


@router.delete("/{model_id}/good-photos", status_code=204, dependencies=[MANAGE],
               summary="Forget the good line photos (back to the held-out views' threshold)",
               responses=responses(404, 409, 422), response_class=Response)
async def delete_good_photos(model_id: str, registry: RegistryDep) -> Response:
    entry = registry.get(model_id)

    def forget(cal: dict) -> dict:  # decided on model.json as read under the lock: another
        if not cal.get("line_scores"):  # replica may have added photos a moment ago
            raise NotFound(f"model {model_id} has no good photos from the line",
                           kind="good-photos-not-found")
        return without_good_scores(cal)

    await asyncio.to_thread(registry.update_calibration, entry, forget)
    return Response(status_code=204)
