"""SplatPose core: Gaussian splatting, pose estimation and anomaly scoring (no HTTP here)."""

__version__ = "0.1.0"
