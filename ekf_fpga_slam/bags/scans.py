"""LaserScan streams in bags: write, read, run the pole extractor offline, fit its noise.

Scans are written as :func:`msg_adapters.scan.scan_to_msg` builds them and read back by
:func:`msg_adapters.scan.scan_from_msg`, with the node's checks.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ekf_fpga_slam.bags.storage import read_bag
from ekf_fpga_slam.bags.streams import (
    DetectionFrame,
    FloatArray,
    LandmarkMap,
    PoseSeries,
)
from ekf_fpga_slam.errors import BagError
from ekf_fpga_slam.evaluation.interpolate import interpolate_poses
from ekf_fpga_slam.frontend.extractor import ExtractorConfig, PoleExtractor, ScanArrays
from ekf_fpga_slam.models import SensorPose, wrap_angles
from msg_adapters.errors import AdapterError
from msg_adapters.scan import scan_from_msg, scan_to_msg

#: The scan topic (interfaces: the front-end's input).
SCAN = 'scan'


@dataclass(frozen=True)
class StampedScan:
    """One scan of a bag.

    :ivar stamp_ns: header stamp [ns]
    :ivar frame_id: the laser's frame
    :ivar scan: its arrays
    """

    stamp_ns: int
    frame_id: str
    scan: ScanArrays


def scan_messages(scans: Sequence[StampedScan]) -> Iterator[tuple[str, int, Any]]:
    """Yield (``scan``, stamp, message) for a bag writer.

    :param scans: the scans in time order
    :return: the stream
    """
    for s in scans:
        a = s.scan
        yield SCAN, s.stamp_ns, scan_to_msg(s.stamp_ns, s.frame_id, a.angle_min,
                                            a.angle_increment, a.ranges, a.range_min,
                                            a.range_max, a.intensities)


def read_scans(path: str | Path) -> list[StampedScan]:
    """Read every ``scan`` message of a bag, checked as the node checks them.

    :param path: rosbag2 directory or ``.mcap``
    :return: the scans in bag order
    :raises BagError: if a scan is malformed
    """
    out: list[StampedScan] = []
    for m in read_bag(path, [SCAN]):
        try:
            s = scan_from_msg(m.msg)
        except AdapterError as exc:
            raise BagError(f'scan at {m.log_time_ns} ns must be well-formed: {exc}') from None
        out.append(StampedScan(s.stamp_ns, s.frame_id, ScanArrays(
            s.angle_min, s.angle_increment, s.ranges, s.range_min, s.range_max,
            s.intensities)))
    return out


def extract_frames(scans: Sequence[StampedScan], config: ExtractorConfig | None = None
                   ) -> list[DetectionFrame]:
    """Run the pole extractor over scans: one detection frame (ids −1) per scan.

    :param scans: the scans
    :param config: the extractor's configuration (None: defaults)
    :return: the frames, in the scans' order and with their stamps and frames
    """
    ex = PoleExtractor(config)
    frames = []
    for s in scans:
        e = ex.extract(s.scan)
        frames.append(DetectionFrame(s.stamp_ns, e.xy, np.full(e.xy.shape[0], -1,
                                                               dtype=np.int64), s.frame_id))
    return frames


def label_frames(frames: Sequence[DetectionFrame], truth: PoseSeries, truth_map: LandmarkMap,
                 sensor: SensorPose, gate: float) -> list[DetectionFrame]:
    """Give each detection the id of the nearest true landmark within ``gate`` (else −1).

    The detection is placed in ``map`` with the true pose interpolated at the frame stamp.

    :param frames: detection frames in the sensor frame
    :param truth: true robot poses
    :param truth_map: true landmarks
    :param sensor: the sensor's pose on the robot
    :param gate: largest distance of a match [m]
    :return: the frames with ids
    """
    from scipy.spatial import cKDTree
    tree = cKDTree(truth_map.xy)
    stamps = np.asarray([f.stamp_ns for f in frames], dtype=np.int64)
    poses, _ = interpolate_poses(truth, stamps) if len(frames) else (np.zeros((0, 3)), None)
    out = []
    for f, p in zip(frames, poses, strict=True):
        world = to_map(f.xy, p, sensor)
        d, j = tree.query(world) if len(world) else (np.zeros(0), np.zeros(0, dtype=int))
        ids = np.where(d <= gate, truth_map.ids[np.asarray(j, dtype=np.int64)], -1)
        out.append(DetectionFrame(f.stamp_ns, f.xy, ids.astype(np.int64), f.frame_id))
    return out


def to_map(xy: FloatArray, pose: FloatArray, sensor: SensorPose) -> FloatArray:
    """Transform sensor-frame points into ``map`` at a robot pose.

    :param xy: (k, 2) points in the sensor frame
    :param pose: robot pose (x, y, yaw)
    :param sensor: the sensor's pose on the robot
    :return: (k, 2) points in ``map``
    """
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    sx = pose[0] + c * sensor.x - s * sensor.y
    sy = pose[1] + s * sensor.x + c * sensor.y
    th = float(pose[2]) + sensor.yaw
    cc, ss = math.cos(th), math.sin(th)
    return np.stack([sx + cc * xy[:, 0] - ss * xy[:, 1],
                     sy + ss * xy[:, 0] + cc * xy[:, 1]], axis=1).reshape(-1, 2)


def detection_residuals(frames: Sequence[DetectionFrame], truth: PoseSeries,
                        truth_map: LandmarkMap, sensor: SensorPose
                        ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Range and bearing residuals of labelled detections (ids ≥ 0) against the truth.

    :param frames: frames whose ids name true landmarks (−1: left out)
    :param truth: true robot poses
    :param truth_map: true landmarks
    :param sensor: the sensor's pose on the robot
    :return: measured ranges, range residuals, bearing residuals (each (m,))
    :raises BagError: if no detection is labelled
    """
    lut = {int(i): k for k, i in enumerate(truth_map.ids.tolist())}
    st, rr, bb, ll = [], [], [], []
    for f in frames:
        keep = f.ids >= 0
        if not np.any(keep):
            continue
        st += [f.stamp_ns] * int(keep.sum())
        rr.append(f.ranges[keep])
        bb.append(f.bearings[keep])
        ll += [lut[int(i)] for i in f.ids[keep].tolist()]
    if not st:
        raise BagError('noise fitting needs detections matched to true landmarks, not none')
    pose, _ = interpolate_poses(truth, np.asarray(st, dtype=np.int64))
    c, s = np.cos(pose[:, 2]), np.sin(pose[:, 2])
    sx = pose[:, 0] + c * sensor.x - s * sensor.y
    sy = pose[:, 1] + s * sensor.x + c * sensor.y
    d = truth_map.xy[np.asarray(ll)] - np.stack([sx, sy], axis=1)
    r = np.concatenate(rr)
    b = np.concatenate(bb)
    r_res = r - np.hypot(d[:, 0], d[:, 1])
    b_res = wrap_angles(b - (np.arctan2(d[:, 1], d[:, 0]) - pose[:, 2] - sensor.yaw))
    return r, r_res, b_res
