"""Coarse pose search: starting poses for refinement, from the model's training views.

1. Retrieval: the training views are ranked by the cosine similarity of a global image
   descriptor (``FeatureExtractor.global_descriptor``: grid-pooled pretrained CNN features),
   computed once per model at training time and stored with it.
2. Confirmation: the ``top_k`` best are matched against the query with OpenCV SIFT
   (rotation invariant, no weights), ratio test, and a RANSAC similarity
   (``cv2.estimateAffinePartial2D``). Its inlier count ranks the views.
3. Correction: the similarity's in-plane rotation, scale and shift are turned into a
   camera motion (roll about the optical axis, a move along it, a small pan/tilt), so the
   hypothesis starts closer than the discrete training pose.
4. Lifting (``CoarseConfig.pnp``, with a depth source): the view's matched points are
   lifted to 3D by the view's rendered depth and the query's camera is solved by PnP +
   RANSAC (OpenCV EPnP, then an iterative polish on the inliers), a full 6-DoF start that
   also corrects the out-of-plane offset between the query and the nearest training view.
   It replaces the similarity's start where it has at least ``min_inliers`` inliers and
   lands near the view, for queries of at least ``pnp_min_side`` px. On lego's val views
   the best start came 0.026 rad from the truth instead of 0.26 (docs/RESULTS.md,
   fifteenth and sixteenth sessions).

The ``hypotheses`` best starting cameras are returned for refinement to choose among.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
from torch import Tensor

from ..geometry.camera import Camera
from ..geometry.se3 import invert_rigid, pose_errors
from ..io.images import to_uint8
from ..io.views import View

if TYPE_CHECKING:  # the extractor is passed in; pose does not build one
    from ..anomaly.features import FeatureExtractor


@dataclass(frozen=True)
class CoarseConfig:
    top_k: int = 8  # views confirmed with SIFT
    hypotheses: int = 4  # starting poses handed to refinement
    sift_side: int = 256  # images are scaled to this longer side for SIFT
    ratio: float = 0.8  # Lowe's ratio test
    min_inliers: int = 8  # below this a match gives no correction
    max_scale_change: float = 1.6
    # a full 6-DoF start from the matches: the training view's SIFT points lifted to 3D by
    # its rendered depth, then PnP + RANSAC on the query's points (needs a depth source;
    # without one, or with False, the similarity's start alone), for queries whose longer
    # side is at least pnp_min_side: on the 64 px tuning classes it raised the coarse hit
    # rate but moved one class's calibrated threshold up, F1 0.61 -> 0.54 (sixteenth
    # session); at 128 and 200 px the detection figures were unchanged
    pnp: bool = True
    pnp_min_side: int = 128
    pnp_error_px: float = 3.0  # RANSAC reprojection error, query pixels


@dataclass
class Hypothesis:
    camera: Camera  # at the query's resolution
    view_index: int  # training view it came from
    similarity: float  # descriptor cosine similarity
    inliers: int  # SIFT RANSAC inliers (0: not confirmed)
    corrected: bool  # whether the similarity transform adjusted the camera


def to_uint8_gray(image: Tensor, side: int) -> np.ndarray:
    """``[3, H, W]`` in [0, 1] -> grey uint8 with longer side ``side``."""
    arr = to_uint8(image)
    gray = cv2.cvtColor(arr, cv2.COLOR_RGB2GRAY)
    h, w = gray.shape
    s = side / max(h, w)
    if s != 1:
        gray = cv2.resize(gray, (max(1, round(w * s)), max(1, round(h * s))),
                          interpolation=cv2.INTER_CUBIC if s > 1 else cv2.INTER_AREA)
    return gray


class CoarseSearch:
    """Holds a model's training views, their descriptors and (lazily) their SIFT features."""

    def __init__(self, views: list[View], descriptors: Tensor, extractor: FeatureExtractor,
                 config: CoarseConfig | None = None,
                 depth_of: Callable[[int], Tensor] | None = None):
        """``depth_of(i)``: the camera-space depth ``[H, W]`` of training view ``i`` at its
        own size (0 off the part), for :attr:`CoarseConfig.pnp`."""
        if descriptors.shape[0] != len(views):
            raise ValueError(f"{descriptors.shape[0]} descriptors for {len(views)} views")
        self.views = views
        self.descriptors = descriptors.float()
        self.extractor = extractor
        self.config = config or CoarseConfig()
        self._sift = cv2.SIFT_create()
        self._matcher = cv2.BFMatcher(cv2.NORM_L2)
        self._view_features: dict[int, tuple] = {}
        self._depth_of = depth_of
        self._depths: dict[int, np.ndarray] = {}

    @staticmethod
    def describe(views: list[View], extractor: FeatureExtractor) -> Tensor:
        """Descriptors ``[V, D]`` of the views (done once, at training time)."""
        return extractor.global_descriptor(torch.stack([v.image for v in views])).cpu()

    def _features(self, image: Tensor):
        gray = to_uint8_gray(image, self.config.sift_side)
        kps, desc = self._sift.detectAndCompute(gray, None)
        pts = np.float32([k.pt for k in kps]).reshape(-1, 2)
        return pts, desc, gray.shape

    def _view_feature(self, i: int):
        if i not in self._view_features:
            self._view_features[i] = self._features(self.views[i].image)
        return self._view_features[i]

    def search(self, query: Tensor) -> list[Hypothesis]:
        """Starting cameras for ``query [3, H, W]`` (their intrinsics at the query's size),
        best first."""
        cfg = self.config
        h, w = query.shape[-2:]
        qdesc = self.extractor.global_descriptor(query[None]).cpu()[0]
        sims = self.descriptors @ qdesc
        order = torch.argsort(sims, descending=True)[: cfg.top_k].tolist()
        q_pts, q_desc, q_shape = self._features(query)
        lift = cfg.pnp and self._depth_of is not None and max(h, w) >= cfg.pnp_min_side
        hyps = []
        for i in order:
            cam = self.views[i].camera.scaled(w, h)
            v_pts, v_desc, v_shape = self._view_feature(i)
            inliers, M, pairs = self._match(v_pts, v_desc, q_pts, q_desc)
            corrected = False
            if M is not None and inliers >= cfg.min_inliers:
                # pixel coordinates of the SIFT images -> the query's resolution
                cam, corrected = self._corrected(cam, M, v_shape, q_shape, w, h)
            if lift and pairs is not None:
                solved = self._pnp(i, cam, *pairs, v_shape, q_shape, w)
                if solved is not None and solved[1] >= cfg.min_inliers:
                    cam, inliers, corrected = solved[0], solved[1], True
            hyps.append(Hypothesis(cam, i, float(sims[i]), inliers, corrected))
        # a handful of RANSAC inliers happens by chance: below min_inliers a match does
        # not outrank the descriptor's order
        hyps.sort(key=lambda hy: (hy.inliers if hy.inliers >= cfg.min_inliers else 0,
                                  hy.similarity), reverse=True)
        return hyps[: cfg.hypotheses]

    def _match(self, v_pts, v_desc, q_pts, q_desc):
        if v_desc is None or q_desc is None or len(v_desc) < 2 or len(q_desc) < 2:
            return 0, None, None
        pairs = self._matcher.knnMatch(v_desc, q_desc, k=2)
        ratio = self.config.ratio
        good = [m for m, n in (p for p in pairs if len(p) == 2) if m.distance < ratio * n.distance]
        if len(good) < 3:
            return len(good), None, None
        src = v_pts[[m.queryIdx for m in good]]
        dst = q_pts[[m.trainIdx for m in good]]
        M, mask = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC,
                                              ransacReprojThreshold=3.0, maxIters=500)
        if M is None:
            return 0, None, (src, dst)
        return int(mask.sum()), M, (src, dst)

    def _pnp(self, i: int, cam: Camera, src: np.ndarray, dst: np.ndarray, v_shape, q_shape,
             w: int) -> tuple[Camera, int] | None:
        """A start from PnP + RANSAC: view ``i``'s matched points ``src`` (its SIFT image's
        pixels) at their rendered depth, against the query's ``dst``; None if it fails or
        lands far from the view (more than 0.6 rad, or a distance off by the scale limit)."""
        view_cam = self.views[i].camera
        if i not in self._depths:
            self._depths[i] = self._depth_of(i).detach().cpu().numpy()
        depth = self._depths[i]
        uv = src * (view_cam.width / v_shape[1])
        col = np.clip(np.round(uv[:, 0] - 0.5).astype(int), 0, depth.shape[1] - 1)
        row = np.clip(np.round(uv[:, 1] - 0.5).astype(int), 0, depth.shape[0] - 1)
        z = depth[row, col]
        ok = z > 0
        if int(ok.sum()) < max(6, self.config.min_inliers):
            return None
        xc = np.stack([(uv[ok, 0] - view_cam.cx) / view_cam.fx * z[ok],
                       (uv[ok, 1] - view_cam.cy) / view_cam.fy * z[ok], z[ok]], 1)
        # double precision throughout (Camera.K and .cam_to_world are float32): RANSAC's
        # inlier decisions at the 3 px bound change with the last bits
        c2w = torch.linalg.inv(view_cam.world_to_cam.double()).cpu().numpy()
        xw = xc @ c2w[:3, :3].T + c2w[:3, 3]
        qk = dst[ok] * (w / q_shape[1])
        K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], dtype=np.float64)
        found, rvec, tvec, inl = cv2.solvePnPRansac(
            xw.astype(np.float64), qk.astype(np.float64), K, None, iterationsCount=300,
            reprojectionError=self.config.pnp_error_px, flags=cv2.SOLVEPNP_EPNP)
        if not found or inl is None or len(inl) < 6:
            return None
        idx = inl[:, 0]
        _, rvec, tvec = cv2.solvePnP(xw[idx], qk[idx].astype(np.float64), K, None, rvec, tvec,
                                     useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        w2c = np.eye(4)
        w2c[:3, :3] = cv2.Rodrigues(rvec)[0]
        w2c[:3, 3] = tvec[:, 0]
        w2c_t = torch.from_numpy(w2c)
        turn = pose_errors(invert_rigid(w2c_t), torch.from_numpy(c2w))[0]
        d_new, d_ref = float(w2c_t[2, 3]), float(view_cam.world_to_cam[2, 3])
        limit = self.config.max_scale_change
        if turn > 0.6 or not (d_ref / limit <= d_new <= d_ref * limit):
            return None
        return cam.with_pose(w2c_t.to(cam.world_to_cam.dtype)), len(idx)

    def _corrected(self, cam: Camera, M: np.ndarray, v_shape, q_shape, w: int, h: int):
        """Camera whose image is the training view moved by the similarity ``M``."""
        # Express M in query pixels relative to the principal point.
        sv = w / v_shape[1]  # SIFT-image pixels of the view -> query pixels (same aspect)
        sq = w / q_shape[1]
        scale = math.hypot(M[0, 0], M[1, 0])
        angle = math.atan2(M[1, 0], M[0, 0])
        if not (1 / self.config.max_scale_change <= scale <= self.config.max_scale_change):
            return cam, False
        c_v = np.array([cam.cx / sv, cam.cy / sv])  # principal point in view-SIFT pixels
        mapped = M[:, :2] @ c_v + M[:, 2]  # where the view's centre lands, query-SIFT pixels
        shift = mapped * sq - np.array([cam.cx, cam.cy])  # query pixels
        w2c = cam.world_to_cam.double()
        depth = float((w2c @ torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64))[2])
        move = torch.eye(4, dtype=torch.float64)
        move[2, 3] = -depth * (1 - 1 / scale)  # camera forward: the object grows by `scale`
        roll = torch.eye(4, dtype=torch.float64)
        c, s = math.cos(angle), math.sin(angle)
        roll[:2, :2] = torch.tensor([[c, -s], [s, c]], dtype=torch.float64)
        pan = torch.eye(4, dtype=torch.float64)
        gy = math.atan2(shift[0], cam.fx)  # about the camera's y axis: image moves in x
        gx = -math.atan2(shift[1], cam.fy)  # about x: image moves in y
        ry = torch.tensor([[math.cos(gy), 0, math.sin(gy)], [0, 1, 0],
                           [-math.sin(gy), 0, math.cos(gy)]], dtype=torch.float64)
        rx = torch.tensor([[1, 0, 0], [0, math.cos(gx), -math.sin(gx)],
                           [0, math.sin(gx), math.cos(gx)]], dtype=torch.float64)
        pan[:3, :3] = rx @ ry
        new = pan @ roll @ move @ w2c
        return cam.with_pose(new.to(cam.world_to_cam.dtype)), True
