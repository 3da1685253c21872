"""Conventions every layer shares: pinhole cameras (world-to-camera, OpenCV axes) and the
SE(3) / SO(3) maps, quaternions (wxyz) and pose errors."""

from .camera import GL_TO_CV, Camera
from .se3 import (
                  hat,
                  invert_rigid,
                  pose_errors,
                  quaternion_multiply,
                  quaternion_to_rotation,
                  rotation_error,
                  rotation_to_quaternion,
                  screw_to_matrix,
                  se3_exp,
                  se3_log,
                  so3_exp,
                  so3_log,
)

__all__ = ["Camera", "GL_TO_CV", "hat", "invert_rigid", "pose_errors", "quaternion_multiply",
           "quaternion_to_rotation", "rotation_error", "rotation_to_quaternion",
           "screw_to_matrix", "se3_exp", "se3_log", "so3_exp", "so3_log"]
