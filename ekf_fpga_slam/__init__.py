"""EKF-SLAM with the covariance work offloaded to an emulated FPGA accelerator."""
from __future__ import annotations

__version__ = '0.1.0'
ROBOT_STATE_SIZE = 3
FEATURE_STATE_SIZE = 2
