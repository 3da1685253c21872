"""The detector: one loaded product model turns one image into a result.

Stages (each timed): decode (when given bytes), isolating the part from its background
(:mod:`core.io.foreground`: a stored plate, or a uniform border), coarse pose search, fine
refinement, and scoring (render at the refined pose, exposure correction of the query onto
the render, :mod:`.exposure`; feature comparison, threshold). With a background, the map
counts only inside the render's silhouette at the refined pose, widened by
``SILHOUETTE_MARGIN`` of the map's side (a burr sticks out of it, a missing piece lies in
it), so that the background never scores. Everything a query
needs (cloud, views, descriptors, feature extractor, thresholds) is loaded once and
reused; ``detect`` is safe to call from several threads at once (it only reads shared
state; the lazily filled SIFT cache of the coarse search is guarded by a lock).
"""

from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import torch
from torch import Tensor

from ..geometry.camera import Camera
from ..geometry.se3 import orbits
from ..io.foreground import isolate
from ..io.images import decode_image, resize_image
from ..io.model_dir import ProductModel
from ..pose import CoarseConfig, CoarseSearch, PoseResult, RefineConfig, refine
from ..pose.lm import masked_levels
from ..pose.long_axis import other_sides, turn_about_long_axis
from ..pose.restarts import restart_at_working_size
from ..splat.raster import render
from .agreement import (
    RESTART_AGREEMENT_TIE,
    RESTART_LOSS_RATIO,
    most_agreeing,
    pose_agreement,
    restart_level,
    second_look_level,
)
from .exposure import Exposure, correct, correction_fits_better, fit_exposure, part_pixels
from .features import FeatureExtractor
from .normal_error import NormalErrorField
from .score import FEATURE_DISTANCES, combine_terms, error_terms, resize_map, rgb_error

STATION_RULES = ("plate", "border")  # isolation rules that took a station background away
NORMAL_ERROR = "normal_error"  # the model's extras key of the normal-error field (calibration)


@dataclass(frozen=True)
class DetectConfig:
    coarse: CoarseConfig = field(default_factory=CoarseConfig)
    refine: RefineConfig = field(default_factory=RefineConfig)
    score_size: int = 224
    blur_sigma: float = 4.0
    # per-layer feature comparison ("cosine" | "l2", core.anomaly.score); a calibration records the
    # one its thresholds were derived with, and a calibrated detector uses that one
    feature_distance: str = "cosine"
    # the RGB error matched within this many pixels of the score grid (core.anomaly.score.
    # shift_tolerant_error; 1 of 224 is about half a pixel of a 128 px view); recorded by a
    # calibration like the feature distance (calibrations from before it: 0)
    rgb_shift: int = 1
    # ... in steps of 1 / rgb_subpixel of a score pixel (core.anomaly.score.rgb_error: an edge
    # drawn a fraction of a pixel off matches); recorded by a calibration like the shift
    # (calibrations from before it: 1)
    rgb_subpixel: int = 3
    # ... and the smallest over the render at the pose and at the camera turned by this angle
    # (radians) either way about its x and y axes through the part's centre
    # (core.geometry.se3.orbits): a thin gap or an edge seen almost edge-on changes with a
    # turn of a few milliradians more than the model renders it right, a defect does not.
    # Chosen on seed 211 (docs/RESULTS.md, thirty-fourth session); recorded by a calibration
    # like the shift (calibrations from before it: 0, no turns)
    rgb_orbit: float = 0.012
    min_side: int = 16  # smaller query images are rejected
    # an exposure drift (core.anomaly.exposure.Exposure.drift) above this, where the correction
    # also lowers the photometric loss at the pose found: the pose is refined again on the
    # corrected query (a darker part pulls the photometric fit off the pose)
    rerefine_drift: float = 0.04
    # where the pose agreement is below the calibrated uncertain level, search again from the
    # coarse starts with the defect blobs masked at the coarse levels too (RefineConfig.
    # coarse_outliers: a missing piece pulls a thin part's pose round at the unmasked coarse
    # levels) and keep that pose where its render agrees with at least as many of the part's
    # pixels (the rule of every look again at a pose: Detector.locate)
    masks_when_uncertain: bool = True
    # the masked search refines this many of the screened starts through every level and
    # keeps the lowest photometric loss (RefineConfig.finalists_to_end), its render budget
    # grown as much; None: as the first search (the best after the second level goes on)
    masked_finalists: int | None = 4
    # where the pose agreement is below the calibrated uncertain level, try turns of the pose
    # about the part's long axis (core.pose.long_axis: a missing piece pulls a thin part's
    # pose round it) and keep a better one
    turn_when_uncertain: bool = True
    # where the pose agreement is below the calibrated second-look level (above the uncertain
    # one, core.anomaly.agreement), try the pose's other sides (RefineConfig.side_turns about
    # the long axis, core.pose.long_axis.other_sides) and keep a better fit
    sides_when_doubtful: bool = True
    # where the pose agreement is below the calibrated restart level (at or above the
    # second-look one, core.anomaly.agreement.restart_level), refine the coarse starts again
    # at the working size only, masked (core.pose.restarts: the coarse levels pull a thin
    # part with a missing end to a foreshortened pose), and keep the most agreeing result
    # of a loss near the lowest (core.anomaly.agreement.most_agreeing)
    restarts_when_doubtful: bool = True
    # "near the lowest": a restarted pose may cost up to this many times the lowest loss
    restart_loss_ratio: float = RESTART_LOSS_RATIO
    # and agreements within this of the highest count as one, the lowest loss chooses
    restart_agreement_tie: float = RESTART_AGREEMENT_TIE
    max_aspect_change: float = 0.05  # relative; the query must have the views' aspect

    def __post_init__(self) -> None:
        if self.feature_distance not in FEATURE_DISTANCES:
            raise ValueError(f"unknown feature distance {self.feature_distance!r}: "
                             f"one of {FEATURE_DISTANCES}")
        if self.rgb_shift < 0:
            raise ValueError(f"rgb_shift must be >= 0, got {self.rgb_shift}")
        if self.rgb_subpixel < 1:
            raise ValueError(f"rgb_subpixel must be >= 1, got {self.rgb_subpixel}")
        if not 0 <= self.rgb_orbit < 0.5:
            raise ValueError(f"rgb_orbit must be in [0, 0.5) radians, got {self.rgb_orbit}")
        if not self.restart_loss_ratio >= 1:
            raise ValueError(f"restart_loss_ratio must be >= 1, got {self.restart_loss_ratio}")
        if not 0 <= self.restart_agreement_tie < 1:
            raise ValueError("restart_agreement_tie must be in [0, 1), got "
                             f"{self.restart_agreement_tie}")
        if self.masked_finalists is not None and self.masked_finalists < 1:
            raise ValueError(f"masked_finalists must be >= 1 or None, got {self.masked_finalists}")


@dataclass
class DetectionResult:
    score: float  # raw image score (max of the anomaly map)
    normalized_score: float  # 0..1, the image threshold at 0.5 (normalize_score)
    label: str  # "normal" | "anomalous" | "uncertain" (pose not trusted) | "uncalibrated"
    anomaly_map: Tensor  # [H, W] float32 at the input's resolution
    mask: Tensor  # [H, W] bool at the input's resolution
    pose: PoseResult
    timings: dict[str, float]  # seconds: decode, coarse, refine, score, total
    render: Tensor | None = None  # [3, h, w] the anomaly-free render at the working size
    pose_agreement: float = float("nan")  # share of the part's pixels render and query agree on
    reason: str | None = None  # why the label is "uncertain"
    exposure: Exposure | None = None  # the query's exposure relative to the render
    background: str = "white"  # how the part was isolated (core.io.foreground's rules, or
    # "scene" for a whole-scene model)

    @property
    def cam_to_world(self) -> Tensor:
        return self.pose.cam_to_world

    @property
    def quaternion_wxyz(self) -> Tensor:
        return self.pose.quaternion_wxyz

    @property
    def translation(self) -> Tensor:
        return self.pose.translation


def normalize_score(score: float, threshold: float, spread: float) -> float:
    """A logistic around the threshold: ``1 / (1 + exp(-(s - t) / spread))``, so 0.5 at the
    threshold, strictly increasing in the raw score and informative on both sides of it;
    ``spread`` is the robust spread of the normal calibration scores (a normal image one
    spread below the threshold scores 0.27, one spread above 0.73)."""
    z = (score - threshold) / max(spread, 1e-12)
    return float(1.0 / (1.0 + math.exp(-max(-60.0, min(60.0, z)))))


SILHOUETTE_MARGIN = 0.04  # share of the map's side the silhouette is widened by


@dataclass
class Comparison:
    """A query against the render at its pose: the map's terms ``[1, 1 + L, S, S]``, the
    render ``[3, h, w]`` and its alpha ``[h, w]``, the query after exposure correction
    ``[3, h, w]`` and that correction."""

    terms: Tensor
    rendered: Tensor
    alpha: Tensor
    query: Tensor
    exposure: Exposure


def silhouette_region(alpha: Tensor, size: int) -> Tensor:
    """``[S, S]`` float 0/1: the render's silhouette (``alpha [h, w]`` > 0.5) at the map's
    size, widened by ``SILHOUETTE_MARGIN`` of its side."""
    a = resize_map(alpha, (size, size))
    k = 2 * max(1, round(SILHOUETTE_MARGIN * size)) + 1
    return torch.nn.functional.max_pool2d((a > 0.5).float()[None, None], k, 1, k // 2)[0, 0]


class Detector:
    def __init__(self, model: ProductModel, extractor: FeatureExtractor | None = None,
                 config: DetectConfig | None = None, device: str | torch.device = "cpu"):
        self.model = model
        self.config = config or DetectConfig()
        self.device = torch.device(device)
        self.extractor = extractor or FeatureExtractor.shared(device=self.device)
        self.cloud = model.cloud.to(self.device)
        self.centre = self.cloud.means.median(dim=0).values  # [3]: the pivot of rgb_orbit
        if not model.train_views:
            raise ValueError("the model has no training views")
        descriptors = model.extras.get("descriptors")
        if descriptors is None or descriptors.shape[0] != len(model.train_views):
            descriptors = CoarseSearch.describe(model.train_views, self.extractor)
            model.extras["descriptors"] = descriptors
        self.coarse = CoarseSearch(model.train_views, descriptors, self.extractor,
                                   self.config.coarse, depth_of=self.view_depth)
        self._coarse_lock = threading.Lock()
        self.background = torch.ones(3, device=self.device)
        cam = model.train_views[0].camera
        self.working_size = (cam.width, cam.height)
        self.plate: Tensor | None = None
        # "object" (the part isolated on white) or "scene" (everything in view is the product)
        self.mode = (model.metadata.get("config") or {}).get("mode", "object")
        if model.background is not None:
            self.set_background(model.background)
        self.apply_calibration(model.metadata.get("calibration", {}))

    def apply_calibration(self, cal: dict) -> None:
        """Use the calibration metadata ``cal`` (``core.anomaly.calibrate``; ``{}``: uncalibrated)
        and store it in the model's metadata."""
        if cal:
            self.model.metadata["calibration"] = cal
        self.image_threshold = cal.get("image_threshold")
        self.pixel_threshold = cal.get("pixel_threshold")
        self.sensitivity = float(cal.get("sensitivity", 0.5))
        # calibrations from before the option existed were made with the paper's l2
        self.feature_distance = (cal.get("feature_distance", "l2") if cal
                                 else self.config.feature_distance)
        self.rgb_shift = int(cal.get("rgb_shift", 0) if cal else self.config.rgb_shift)
        self.rgb_subpixel = int(cal.get("rgb_subpixel", 1) if cal else self.config.rgb_subpixel)
        self.rgb_orbit = float(cal.get("rgb_orbit", 0.0) if cal else self.config.rgb_orbit)
        thr = cal.get("image_threshold") or 1.0
        self.score_spread = float(cal.get("score_spread") or 0.1 * abs(thr))
        # below this pose agreement the answer is "uncertain" (None: never)
        self.uncertain_below: float | None = cal.get("uncertain_below")
        # below this one the pose's other sides are tried (None: never); from the stored
        # normals' agreements, so that calibrations from before it have it too
        self.second_look_below: float | None = second_look_level(
            cal.get("pose_agreement_normal"), self.uncertain_below)
        # below this one the coarse starts are refined again at the working size (None: never)
        self.restart_below: float | None = restart_level(
            cal.get("pose_agreement_normal"), self.second_look_below)
        # weights of the map's terms (RGB, then each feature layer); None: the paper's 1s
        self.term_weights: list[float] | None = cal.get("term_weights")
        # the normal-error field the maps are divided by (None: calibrated without one)
        self.normal_error: NormalErrorField | None = None
        if cal.get("normal_error_level") is not None:
            value = self.model.extras.get(NORMAL_ERROR)
            if value is None:
                raise ValueError("the model was calibrated with a normal-error field, but its "
                                 f"extras/{NORMAL_ERROR}.pt is missing; calibrate it again")
            self.normal_error = NormalErrorField(self.cloud, value.to(self.device),
                                                 float(cal["normal_error_level"]))

    @staticmethod
    def load(model_dir: str | Path, device: str = "cpu",
             extractor: FeatureExtractor | None = None,
             config: DetectConfig | None = None) -> Detector:
        return Detector(ProductModel.load(model_dir), extractor, config, device)

    # --- thresholds -------------------------------------------------------------------------
    @property
    def calibrated(self) -> bool:
        return self.image_threshold is not None and self.pixel_threshold is not None

    def effective_thresholds(self) -> tuple[float, float]:
        """(image, pixel) thresholds after sensitivity: 0.5 leaves them as calibrated,
        1 halves them, 0 doubles them."""
        if not self.calibrated:
            raise RuntimeError("the model has no calibrated thresholds")
        f = 2.0 ** (1.0 - 2.0 * self.sensitivity)
        return self.image_threshold * f, self.pixel_threshold * f

    def set_thresholds(self, image_threshold: float | None = None,
                       pixel_threshold: float | None = None,
                       sensitivity: float | None = None) -> None:
        for name, value in (("image_threshold", image_threshold),
                            ("pixel_threshold", pixel_threshold)):
            if value is not None and not value > 0:
                raise ValueError(f"{name} must be positive, got {value}")
        if sensitivity is not None and not 0.0 <= sensitivity <= 1.0:
            raise ValueError(f"sensitivity must lie in [0, 1], got {sensitivity}")
        f = 2.0 ** (1.0 - 2.0 * (self.sensitivity if sensitivity is None else sensitivity))
        for name, value in (("image_threshold", image_threshold or self.image_threshold),
                            ("pixel_threshold", pixel_threshold or self.pixel_threshold)):
            if value is not None and not (math.isfinite(value * f) and value * f > 1e-12):
                raise ValueError(f"{name} {value:g} with sensitivity gives a threshold in "
                                 f"force of {value * f:g}; it must stay positive and finite")
        cal = self.model.metadata.setdefault("calibration", {})
        cal.setdefault("feature_distance", self.feature_distance)
        if image_threshold is not None:
            self.image_threshold = cal["image_threshold"] = float(image_threshold)
        if pixel_threshold is not None:
            self.pixel_threshold = cal["pixel_threshold"] = float(pixel_threshold)
        if sensitivity is not None:
            self.sensitivity = cal["sensitivity"] = float(sensitivity)

    # --- stages -------------------------------------------------------------------------------
    def working_image(self, image: Tensor) -> Tensor:
        """``image [3, H, W]`` checked (RGB, large enough, the views' aspect) and resized
        to the working size; ``ValueError`` otherwise."""
        if image.dim() != 3 or image.shape[0] != 3:
            raise ValueError(f"expected an RGB image [3, H, W], got {tuple(image.shape)}")
        h, w = image.shape[-2:]
        if min(h, w) < self.config.min_side:
            raise ValueError(f"image is {w}x{h} px; at least {self.config.min_side} px per side")
        ww, wh = self.working_size
        if abs((w / h) / (ww / wh) - 1) > self.config.max_aspect_change:
            raise ValueError(f"image is {w}x{h} px, but this model's views have the aspect "
                             f"{ww}:{wh}")
        return resize_image(image.to(self.device, torch.float32), ww, wh).clamp(0, 1)

    def set_background(self, plate: Tensor | None) -> None:
        """The station's background plate ``[3, H, W]`` (any size of the views' aspect;
        ``None``: the uniform-border rule). A scene model has none."""
        if plate is not None and self.mode == "scene":
            raise ValueError("a scene model has no background plate: everything in view is "
                             "the product")
        self.plate = None if plate is None else self.working_image(plate)

    def isolate(self, query: Tensor) -> tuple[Tensor, Tensor, str]:
        """``query`` (working size) as the part on white: (image, alpha ``[h, w]``, rule);
        a scene model takes the image as it is (rule ``"scene"``)."""
        if self.mode == "scene":
            return query, torch.ones(query.shape[-2:], device=query.device), "scene"
        iso = isolate(query, self.plate)
        return iso.image, iso.alpha, iso.rule

    def locate_photo(self, work: Tensor
                     ) -> tuple[PoseResult, Comparison, dict[str, float], str]:
        """:meth:`isolate` then :meth:`locate` for a photo ``work`` at the working size:
        (pose, comparison, seconds per stage including ``isolate``, the isolation rule).
        With a station background taken away, the photo itself is what is compared inside
        the render's silhouette."""
        t0 = time.perf_counter()
        query, query_alpha, rule = self.isolate(work)
        timings = {"isolate": time.perf_counter() - t0}
        raw = work if rule in STATION_RULES else None
        pose, c, stages = self.locate(query, query_alpha, raw)
        return pose, c, timings | stages, rule

    def locate(self, query: Tensor, query_alpha: Tensor | None = None,
               raw: Tensor | None = None) -> tuple[PoseResult, Comparison, dict[str, float]]:
        """Pose of ``query`` (working size, the part on white) and its comparison with the
        render there (``raw``: see :meth:`compare`). When the query's exposure drifted
        (above ``rerefine_drift``, and the correction fits the render better: a drift read
        off a synthetic render's shading, with no lighting change, does not, and refining on
        it moved lego's poses off; docs/RESULTS.md) or its background was taken away (``raw`` given:
        the isolated part may have holes where it looks like the station), the pose is
        refined once more on the compared query, from the pose found. Where the pose
        agreement then is below the calibrated uncertain level, the pose is searched again
        from the coarse starts with the defect blobs masked at the coarse levels too
        (``masks_when_uncertain``, ``timings["masked"]``: a missing piece pulls a thin part's
        pose round at the unmasked coarse levels), each start refined through every level
        (``masked_finalists``: the screening at 32 px ranks a missing piece's right start
        too low); where it is still below that level
        (``turn_when_uncertain``), small turns of the pose about the part's long axis are
        tried (:func:`core.pose.long_axis.turn_about_long_axis`, ``timings["turn"]``); where
        it is still below the second-look level (``sides_when_doubtful``), the pose's other
        sides (:func:`core.pose.long_axis.other_sides`, ``timings["sides"]``: the coarse
        stage may start a near-symmetric part on the wrong one); where it is still below the
        restart level (``restarts_when_doubtful``), the coarse starts refined again at the
        working size alone (:mod:`core.pose.restarts`, ``timings["restart"]``). Each look's
        pose replaces the pose only where its render agrees with at least as many of the
        part's pixels: a side that fits better on the whole image may just hide a missing
        piece (the tuning bar's Missing/1, 0.14 -> 2.90 rad, agreement 0.93 -> 0.24)."""
        pose, timings = self.estimate_pose(query)
        timings["score"] = 0.0

        def compared(p: PoseResult) -> Comparison:  # the turned renders wait for the pose kept
            t = time.perf_counter()
            out = self.compare(query, p, query_alpha, raw, turned=False)
            timings["score"] = time.perf_counter() - t  # the comparison kept
            return out

        c = compared(pose)
        target = query  # what the pose was last refined on
        if raw is not None or (c.exposure.drift > self.config.rerefine_drift
                               and correction_fits_better(query, c.query, c.rendered)):
            t1 = time.perf_counter()
            start = self.model.train_views[0].camera.with_pose(pose.world_to_cam)
            again = refine(self.cloud, [start], c.query, self.config.refine, self.background)
            again.diagnostics = pose.diagnostics
            again.renders += pose.renders
            pose, target = again, c.query
            timings["rerefine"] = time.perf_counter() - t1
            c = compared(pose)
        masked = replace(self.config.refine, coarse_outliers=True)
        if self.config.masked_finalists is not None:
            n = self.config.masked_finalists  # the render budget grows with the finalists
            masked = replace(masked, finalists=n, finalists_to_end=True,
                             max_renders=masked.max_renders * n // masked.finalists)
        side = max(query.shape[-2:])

        def search_masked(cloud, camera, p: PoseResult, q: Tensor, config, background):
            again, _ = self.estimate_pose(q, masked)
            return replace(again, renders=again.renders + p.renders)

        def restart(cloud, camera, p: PoseResult, q: Tensor, config, background):
            found = restart_at_working_size(cloud, camera, p, q, config, background)
            if not found:
                return p
            pool = [p, *found]
            with torch.no_grad():
                agreements = [pose_agreement(q, render(cloud, camera.with_pose(r.world_to_cam),
                                                       background).image.clamp(0, 1))
                              for r in pool]
            k = most_agreeing([r.loss for r in pool], agreements,
                              self.config.restart_loss_ratio,
                              tie=self.config.restart_agreement_tie)
            renders = sum(r.renders for r in pool) + len(pool)
            return replace(pool[k], renders=renders, hypothesis=p.hypothesis,
                           diagnostics=p.diagnostics)

        for enabled, level, look, stage in (
                (self.config.masks_when_uncertain
                 and masked_levels(masked, side) != masked_levels(self.config.refine, side),
                 self.uncertain_below, search_masked, "masked"),
                (self.config.turn_when_uncertain, self.uncertain_below, turn_about_long_axis,
                 "turn"),
                (self.config.sides_when_doubtful, self.second_look_below, other_sides, "sides"),
                (self.config.restarts_when_doubtful, self.restart_below, restart, "restart")):
            agreement = pose_agreement(c.query, c.rendered)
            if not enabled or level is None or agreement >= level:
                continue
            t1 = time.perf_counter()
            found = look(self.cloud, self.pose_camera(pose), pose, target, self.config.refine,
                         self.background)
            timings[stage] = time.perf_counter() - t1
            if torch.equal(found.world_to_cam, pose.world_to_cam):
                pose = found
                continue
            t2 = time.perf_counter()
            cf = self.compare(query, found, query_alpha, raw, turned=False)
            # a restart chose among agreements within its tie by the loss (most_agreeing)
            tie = self.config.restart_agreement_tie if stage == "restart" else 0.0
            if pose_agreement(cf.query, cf.rendered) >= agreement - tie:
                pose, c, timings["score"] = found, cf, time.perf_counter() - t2
            else:  # e.g. a lower loss on fewer agreeing pixels: a defect hidden, not a fit
                pose = replace(pose, renders=found.renders)
        t = time.perf_counter()
        c = self._turned(c, pose)
        timings["score"] += time.perf_counter() - t
        return pose, c, timings

    @torch.no_grad()
    def view_depth(self, i: int) -> Tensor:
        """Camera-space depth ``[H, W]`` of training view ``i``'s render where the part
        covers the pixel (alpha > 0.5), else 0."""
        out = render(self.cloud, self.model.train_views[i].camera.to(self.device),
                     self.background)
        alpha = out.alpha[0]
        return torch.where(alpha > 0.5, out.depth[0] / alpha.clamp_min(1e-6), 0.0)

    def estimate_pose(self, query: Tensor, refine_config: RefineConfig | None = None
                      ) -> tuple[PoseResult, dict[str, float]]:
        """Pose of ``query`` at the working size: coarse search, then refinement (with
        ``refine_config``, default the detector's)."""
        t0 = time.perf_counter()
        with self._coarse_lock:
            hyps = self.coarse.search(query)
        t1 = time.perf_counter()
        pose = refine(self.cloud, [h.camera for h in hyps], query,
                      refine_config or self.config.refine, self.background)
        pose.diagnostics.coarse_view = hyps[pose.hypothesis].view_index
        pose.diagnostics.coarse_world_to_cam = hyps[pose.hypothesis].camera.world_to_cam
        pose.diagnostics.candidates_world_to_cam = [h.camera.world_to_cam for h in hyps]
        return pose, {"coarse": t1 - t0, "refine": time.perf_counter() - t1}

    @torch.no_grad()
    def compare(self, query: Tensor, pose: PoseResult, query_alpha: Tensor | None = None,
                raw: Tensor | None = None, turned: bool = True) -> Comparison:
        """``query`` (working size, the part on white; its part pixels ``query_alpha
        [h, w]``, default: not white) against the render at ``pose``, after correcting the
        query's exposure onto the render's. ``raw`` (the photo before its background was
        taken away) is what the query shows inside the render's silhouette: a part's pixel
        that happens to look like the station is still the part there, and where material
        is missing the station shows through and scores. ``turned=False``: the RGB term
        without the turned renders (:meth:`_turned` adds them)."""
        out = render(self.cloud, self.pose_camera(pose).to(self.device), self.background)
        rendered, alpha = out.image.clamp(0, 1), out.alpha[0]
        if raw is not None:
            query = alpha[None] * raw + (1 - alpha[None]) * query
            if query_alpha is not None:
                query_alpha = torch.maximum(query_alpha, alpha)
        exposure = fit_exposure(query, rendered, part_pixels(query, rendered, alpha))
        if exposure.significant:
            part = (query_alpha if query_alpha is not None
                    else ((1 - query).amax(0) > 0.02).float())
            query = correct(query, exposure, part)
        terms = error_terms(query, rendered, self.extractor, size=self.config.score_size,
                            feature_distance=self.feature_distance, rgb_shift=self.rgb_shift,
                            rgb_subpixel=self.rgb_subpixel)
        c = Comparison(terms, rendered, alpha, query, exposure)
        return self._turned(c, pose) if turned else c

    @torch.no_grad()
    def _turned(self, c: Comparison, pose: PoseResult) -> Comparison:
        """``c`` with its RGB term the smallest of its own and those of its (corrected) query
        against the renders at the pose's camera turned by ``rgb_orbit``
        (:func:`core.geometry.se3.orbits`), matched within ``rgb_shift`` whole pixels of the
        score grid (in thirds, as the pose's own term, they took 1 s on 2 CPU cores and found
        about as much); ``c`` itself when ``rgb_orbit`` is 0."""
        if not self.rgb_orbit > 0:
            return c
        cam = self.pose_camera(pose).to(self.device)
        renders = torch.stack([
            render(self.cloud, cam.with_pose(w2c), self.background).image.clamp(0, 1)
            for w2c in orbits(cam.world_to_cam, self.centre, self.rgb_orbit)])
        err = rgb_error(c.query[None].expand(len(renders), -1, -1, -1).to(self.device), renders,
                        self.config.score_size, self.rgb_shift)  # whole steps: 1/10 the time
        terms = c.terms.clone()
        terms[:, :1] = torch.minimum(terms[:, :1], err.amin(0, keepdim=True))
        return replace(c, terms=terms)

    def pose_camera(self, pose: PoseResult) -> Camera:
        """The camera of ``pose`` at the working size."""
        return self.model.train_views[0].camera.with_pose(pose.world_to_cam)

    def anomaly_map(self, c: Comparison, pose: PoseResult) -> Tensor:
        """The calibrated anomaly map ``[S, S]`` of a comparison at ``pose``: the weighted
        terms, divided by the normal-error field there when the calibration has one."""
        amap = self.combine(c.terms)
        if self.normal_error is not None:
            amap = self.normal_error.normalise(amap, self.pose_camera(pose).to(self.device))
        return amap

    def combine(self, terms: Tensor, weights: list[float] | None = None) -> Tensor:
        """Anomaly map ``[S, S]`` from the terms, with ``weights`` (RGB, then each layer;
        default the calibrated ones, or the paper's 1s when uncalibrated)."""
        w = self.term_weights if weights is None else weights
        return combine_terms(terms, 1.0 if w is None else w[0], None if w is None else w[1:],
                             self.config.blur_sigma)[0]

    def detect(self, image: Tensor, *, decode_seconds: float = 0.0) -> DetectionResult:
        """One image ``[3, H, W]`` in [0, 1], any size of the views' aspect."""
        t0 = time.perf_counter()
        h, w = image.shape[-2:]
        pose, c, timings, rule = self.locate_photo(self.working_image(image))
        t1 = time.perf_counter()
        amap, rendered = self.anomaly_map(c, pose), c.rendered
        if rule in STATION_RULES:  # the background never scores
            amap = amap * silhouette_region(c.alpha, amap.shape[-1])
        score = float(amap.max())
        agreement = pose_agreement(c.query, rendered)
        full_map = resize_map(amap, (h, w)).cpu()
        reason = None
        if self.calibrated:
            image_thr, pixel_thr = self.effective_thresholds()
            label = "anomalous" if score > image_thr else "normal"
            mask = full_map > pixel_thr
            norm = normalize_score(score, image_thr, self.score_spread)
            if self.uncertain_below is not None and agreement < self.uncertain_below:
                label = "uncertain"
                reason = (f"the pose search did not find the part: only {100 * agreement:.0f}% "
                          f"of its pixels agree with the render (calibrated minimum "
                          f"{100 * self.uncertain_below:.0f}%); a person should look")
        else:  # an uncalibrated model still reports raw scores
            label, norm = "uncalibrated", float("nan")
            mask = torch.zeros_like(full_map, dtype=torch.bool)
        timings["score"] += time.perf_counter() - t1
        timings["decode"] = decode_seconds
        timings["total"] = time.perf_counter() - t0 + decode_seconds
        return DetectionResult(score, norm, label, full_map, mask, pose, timings, rendered,
                               agreement, reason, c.exposure, rule)

    @torch.no_grad()
    def detect_without_pose(self, image: Tensor) -> tuple[float, Tensor]:
        """The no-pose baseline: (score, map ``[H, W]``) of the query against the most
        similar training image by descriptor, without pose refinement or rendering."""
        h, w = image.shape[-2:]
        query = self.working_image(image)
        sims = self.coarse.descriptors @ self.extractor.global_descriptor(query[None]).cpu()[0]
        nearest = self.model.train_views[int(sims.argmax())].image.to(self.device)
        amap = self.combine(error_terms(query, nearest, self.extractor,
                                        size=self.config.score_size,
                                        feature_distance=self.feature_distance,
                                        rgb_shift=self.rgb_shift,
                                        rgb_subpixel=self.rgb_subpixel))
        return float(amap.max()), resize_map(amap, (h, w)).cpu()

    def detect_bytes(self, data: bytes) -> DetectionResult:
        """Decode a PNG/JPEG (``ValueError`` when it cannot be decoded) and detect."""
        t0 = time.perf_counter()
        image = decode_image(data)
        return self.detect(image, decode_seconds=time.perf_counter() - t0)
