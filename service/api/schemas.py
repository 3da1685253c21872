"""The service's documents: what the API answers and the JSON bodies it accepts."""

from __future__ import annotations

import math
from typing import Literal, Optional

from pydantic import BaseModel, ConfigDict, Field, field_validator

JobStatus = Literal["pending", "running", "succeeded", "failed", "cancelled"]
MIN_THRESHOLD, MAX_THRESHOLD = 1e-9, 1e12  # stay positive and finite after sensitivity
PRODUCT_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"


class Problem(BaseModel):
    """An error, as RFC 9457 problem details (``application/problem+json``)."""

    type: str = Field(description="URI naming the kind of problem "
                                  "(`urn:splatpose:problem:<kind>` or `about:blank`)",
                      examples=["urn:splatpose:problem:model-not-found"])
    title: str = Field(description="short summary of the kind of problem")
    status: int = Field(description="the HTTP status code")
    detail: str = Field(description="what went wrong with this request, readable by a person")
    instance: Optional[str] = Field(None, description="the request path")
    request_id: Optional[str] = Field(None, description="the request's X-Request-ID")
    errors: Optional[list[dict]] = Field(None, description="per-field validation errors")


class TrainingOptions(BaseModel):
    """Training settings sent as multipart fields beside the data."""

    model_config = ConfigDict(extra="forbid")

    product: Optional[str] = Field(None, pattern=PRODUCT_PATTERN,
                                   description="product name; default: the archive's "
                                               "folder name, else `product`")
    preset: Literal["cpu", "paper"] = Field("cpu", description="training preset")
    size: Optional[int] = Field(None, ge=16, le=4096,
                                description="working resolution (image width, pixels)")
    iterations: Optional[int] = Field(None, ge=1, le=1_000_000)
    max_gaussians: Optional[int] = Field(None, ge=16, le=10_000_000)
    seed: Optional[int] = Field(None, ge=0, le=2**31 - 1)
    holdout_every: Optional[int] = Field(
        None, ge=0, le=1000, description="views 0, n, 2n, ... are held out for the held-out "
                                         "PSNR and the calibration (default 10; 0 or 1: none)")
    mode: Literal["object", "scene"] = Field(
        "object", description="`object`: the part alone (masks, a plate or a uniform "
                              "background tell it from the rest); `scene`: everything in view "
                              "is the product (a fixed large part, a camera moved around it)")


class JobConfig(BaseModel):
    preset: str
    size: int
    iterations: int
    max_gaussians: int
    seed: int


class Job(BaseModel):
    """A training job: one product model being built from an upload."""

    id: str
    product: str
    model_id: str = Field(description="id the model gets when the job succeeds")
    version: int = Field(description="version the model gets (per product, from 1)")
    status: JobStatus
    progress: float = Field(ge=0.0, le=1.0, description="fraction of the work done (training "
                                                         "iterations up to 0.9, calibration "
                                                         "and saving the rest)")
    stage: str = Field(description="queued, starting, loading, training, calibrating, saving, "
                                   "done; cancelling, cancelled, failed")
    iteration: int = 0
    iterations: int = 0
    holdout_psnr: Optional[float] = Field(None, description="latest held-out PSNR (dB)")
    gaussians: Optional[int] = None
    elapsed_s: Optional[float] = None
    eta_s: Optional[float] = Field(None, description="estimated seconds to completion")
    error: Optional[str] = None
    cancel_requested: bool = False
    attempts: int = Field(0, description="times a worker started the job (more than 1: run "
                                         "again after its worker was lost)")
    worker: Optional[str] = Field(None, description="host:pid of the worker that runs or "
                                                    "ran the job")
    views: int = Field(description="posed views in the upload")
    source: Literal["images", "archive"]
    config: JobConfig
    created: str
    started: Optional[str] = None
    finished: Optional[str] = None


class JobList(BaseModel):
    jobs: list[Job]


class Thresholds(BaseModel):
    image_threshold: Optional[float] = Field(None, description="raw score above which an "
                                                               "image is anomalous (in force, "
                                                               "after sensitivity)")
    pixel_threshold: Optional[float] = Field(None, description="anomaly-map value above "
                                                               "which a pixel is in the mask "
                                                               "(in force)")
    sensitivity: Optional[float] = Field(None, description="0..1; 0.5 keeps the thresholds, "
                                                           "higher lowers them")
    calibrated_image_threshold: Optional[float] = Field(
        None, description="the image threshold calibration chose at training time")
    calibrated_pixel_threshold: Optional[float] = None
    overridden: bool = Field(False, description="true when PATCH changed the calibration")
    uncertain_below: Optional[float] = Field(
        None, description="pose agreement below which the answer is `uncertain`")
    statistic: Optional[str] = Field(None, description="how calibration chose the thresholds")
    expected_recall: Optional[dict] = Field(
        None, description="share of synthetic defects of each kind (and size) the threshold "
                          "catches, measured at calibration")
    good_photos: int = Field(0, description="good photos from the line among the normals of "
                                            "the calibrated image threshold "
                                            "(`POST /models/{id}/good-photos`)")
    calibration_false_alarm_rate: Optional[float] = Field(
        None, description="share of the calibration's normals (held-out views and good line "
                          "photos) above the calibrated image threshold")
    predicted_false_alarm_rate: Optional[float] = Field(
        None, description="share of new good parts expected above the calibrated image "
                          "threshold, by the log-normal tail of the calibration normals' "
                          "scores (the threshold aims at 5 %; where the cap at median + 6 "
                          "robust sigmas sets it lower, this is higher). With the held-out "
                          "views alone it under-counts parts seen from the side: add good "
                          "photos from the line, at least `good_photos_recommended`")
    good_photos_recommended: Optional[int] = Field(
        None, description="good photos from the line among the normals before the "
                          "false-alarm rate can be trusted")


class GoodPhoto(BaseModel):
    """What a good photo from the line did to the model's image threshold."""

    model_id: str
    added: bool = Field(description="true when the photo joined the normals of the image "
                                    "threshold; false when its pose was not found")
    reason: Optional[str] = Field(None, description="why it was not added")
    score: float = Field(description="its raw image score, as detection scores it")
    label_before: str = Field(description="the label detection gave it before it was added")
    pose_agreement: Optional[float] = None
    thresholds: Thresholds = Field(description="the thresholds after it")


class Model(BaseModel):
    """A product model in the store."""

    id: str
    product: str
    version: int
    created: Optional[str] = None
    status: Literal["ready", "error"] = Field(description="ready: usable for detection")
    loaded: bool = Field(description="its detector is in memory")
    error: Optional[str] = None
    gaussians: Optional[int] = None
    training_psnr: Optional[float] = Field(None, description="held-out PSNR after training (dB)")
    training_ssim: Optional[float] = None
    training_seconds: Optional[float] = None
    iterations: Optional[int] = None
    views: Optional[int] = Field(None, description="training + held-out views")
    size: Optional[int] = Field(None, description="working resolution (width, pixels)")
    thresholds: Thresholds
    job_id: Optional[str] = None
    mode: Literal["object", "scene"] = Field("object", description="`object` or `scene` "
                                             "(whole-scene model)")
    background_plate: Optional[str] = Field(
        None, description="`WxH` of the station's background plate used by every detection "
                          "(`PUT /models/{id}/background`); null without one")
    warnings: list[str] = Field(default_factory=list,
                                description="what is wrong with the trained model (a held-out "
                                            "PSNR far below the run's best, or below a floor)")


class ModelList(BaseModel):
    models: list[Model]


class ModelPatch(BaseModel):
    """Change how a model decides, without retraining. A field set to ``null`` goes back to
    the calibrated value; a field left out is unchanged."""

    model_config = ConfigDict(extra="forbid", strict=True)  # a number is a JSON number

    image_threshold: Optional[float] = Field(
        None, ge=MIN_THRESHOLD, le=MAX_THRESHOLD,
        description="image-score threshold (1e-9 to 1e12); the threshold in force is this times "
                    "2^(1 - 2 sensitivity), and must stay positive and finite")
    pixel_threshold: Optional[float] = Field(
        None, ge=MIN_THRESHOLD, le=MAX_THRESHOLD,
        description="anomaly-map threshold of the mask (1e-9 to 1e12)")
    sensitivity: Optional[float] = Field(
        None, ge=0.0, le=1.0, description="0..1: 0.5 keeps the thresholds as set, 1 halves "
                                          "them, 0 doubles them")

    @field_validator("image_threshold", "pixel_threshold", "sensitivity")
    @classmethod
    def _finite(cls, v):
        if v is not None and not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v


class Pose(BaseModel):
    """The estimated camera pose of the query image (world frame of the model)."""

    cam_to_world: list[list[float]] = Field(description="4x4 camera-to-world, OpenCV axes "
                                                        "(x right, y down, z forward)")
    quaternion_wxyz: list[float] = Field(description="rotation of cam_to_world, wxyz")
    translation: list[float] = Field(description="camera centre in world coordinates")


class Exposure(BaseModel):
    """A per-channel affine map, image ~ gain * render + offset, fitted on the part's
    agreeing pixels."""

    gain: list[float] = Field(min_length=3, max_length=3, description="R, G, B")
    offset: list[float] = Field(min_length=3, max_length=3, description="R, G, B, in [0, 1] units")
    pixels: int = Field(description="pixels the fit used (0: too few, no correction)")


class Detection(BaseModel):
    """The answer for one inspected image."""

    model_id: str
    product: str
    version: int
    score: float = Field(description="raw image anomaly score: the largest value of the "
                                     "anomaly map (divided by the model's normal-error "
                                     "field when its calibration has one)")
    normalized_score: Optional[float] = Field(
        description="a logistic of the raw score around the image threshold (0.5 there, "
                    "strictly increasing, the spread of the normal calibration scores as its "
                    "scale); null for an uncalibrated model")
    label: Literal["normal", "anomalous", "uncertain", "uncalibrated"] = Field(
        description="what the line acts on: `uncertain` when the pose search did not find "
                    "the part (see `reason`): send the part to a person")
    reason: Optional[str] = Field(None, description="why the label is `uncertain`")
    pose_agreement: Optional[float] = Field(
        None, description="share of the part's pixels where the render at the estimated "
                          "pose agrees with the image (the pose confidence)")
    pose_residual: Optional[float] = Field(
        None, description="photometric loss (0.8 L1 + 0.2 (1 - SSIM)) between the image and "
                          "the render at the estimated pose, at the model's working size")
    pose_margin: Optional[float] = Field(
        None, description="margin to the second-best basin of the pose search: the lowest "
                          "screening cost of a start that settled at least 0.1 rad away, "
                          "over the chosen start's, less 1 (below 0: another pose screened "
                          "better; a person may want to check); null when every start "
                          "settled into the same basin")
    image_threshold: Optional[float] = Field(description="image threshold in force (after "
                                                         "sensitivity)")
    pixel_threshold: Optional[float] = Field(description="pixel threshold in force (after "
                                                         "sensitivity)")
    width: int = Field(description="input width; the mask and map have this size")
    height: int
    pose: Pose
    anomalous_fraction: float = Field(description="fraction of pixels in the mask")
    mask_png: Optional[str] = Field(None, description="binary mask, 8-bit grey PNG "
                                                      "(255 = anomalous), base64")
    anomaly_map_png: Optional[str] = Field(
        None, description="anomaly map, 8-bit grey PNG, base64; grey level g stands for "
                          "g / 255 * anomaly_map_max")
    anomaly_map_max: float = Field(description="anomaly-map value of grey level 255")
    background: Literal["white", "plate", "border", "none", "scene"] = Field(
        "white", description="how the part was told from its background: `white` (already "
                             "on white), `plate` (the model's station plate), `border` (a "
                             "uniform background estimated from the image border), `none` "
                             "(neither: compared as it is), `scene` (a whole-scene model)")
    exposure: Optional[Exposure] = Field(
        None, description="the image's exposure relative to the model's render, removed "
                          "before scoring")
    timings: dict[str, float] = Field(description="seconds per stage: decode, isolate, coarse, "
                                                  "refine, score, encode, wait, total; and "
                                                  "where the pose was looked at again: "
                                                  "rerefine, masked, turn, sides, restart")
    request_id: Optional[str] = None


class Live(BaseModel):
    """The Open Inference Protocol's server-live answer."""

    live: bool


class Ready(BaseModel):
    """The Open Inference Protocol's server-ready answer, with what this replica holds."""

    ready: bool
    models: int = Field(description="models in the store")
    loaded_models: list[str] = Field(description="ids of the models whose detectors are in "
                                                 "memory on this replica")


# --- Open Inference Protocol (KServe v2) ----------------------------------------------------
OipDatatype = Literal["BOOL", "UINT8", "UINT16", "UINT32", "UINT64", "INT8", "INT16", "INT32",
                      "INT64", "FP16", "FP32", "FP64", "BYTES"]


class InferenceError(BaseModel):
    """An Open Inference Protocol error."""

    error: str


class ServerMetadata(BaseModel):
    name: str
    version: str
    extensions: list[str]


class TensorMetadata(BaseModel):
    name: str
    datatype: OipDatatype
    shape: list[int] = Field(description="-1 for a dimension of variable size")


class ModelMetadata(BaseModel):
    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]


class ModelReady(BaseModel):
    name: str
    ready: bool


class RequestInput(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    shape: list[int]
    datatype: OipDatatype
    parameters: Optional[dict] = None
    data: Optional[list] = Field(None, description="for BYTES in JSON: base64 strings; "
                                                   "absent with the binary extension")


class RequestOutput(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str
    parameters: Optional[dict] = None


class InferenceRequest(BaseModel):
    model_config = ConfigDict(extra="forbid")
    id: Optional[str] = None
    parameters: Optional[dict] = None
    inputs: list[RequestInput]
    outputs: Optional[list[RequestOutput]] = None


class ResponseOutput(BaseModel):
    name: str
    shape: list[int]
    datatype: OipDatatype
    parameters: Optional[dict] = None
    data: Optional[list] = None


class InferenceResponse(BaseModel):
    model_name: str
    model_version: Optional[str] = None
    id: Optional[str] = None
    parameters: Optional[dict] = None
    outputs: list[ResponseOutput]
