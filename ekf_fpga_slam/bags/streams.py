"""The streams a bag holds, and reading and writing them (on :mod:`.storage`).

- inputs: :class:`InputBag` (``odom`` as :class:`OdomSeries`, ``landmarks`` as
  :class:`DetectionFrame` s, ground truth as :class:`PoseSeries` and :class:`LandmarkMap`)
  with :func:`write_input_bag` / :func:`read_input_bag`;
- estimates: :class:`Estimates` (``slam/pose``, ``slam/landmarks``, ``/diagnostics``) with
  :func:`write_estimate_bag` / :func:`read_estimate_bag`.

Messages are built and parsed by :mod:`msg_adapters`.
"""
from __future__ import annotations

import itertools
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.bags.storage import (
    merge_streams,
    norm_topic,
    params_path,
    read_bag,
    write_bag,
    write_params,
)
from ekf_fpga_slam.errors import BagError
from msg_adapters import diagnostics
from msg_adapters.clouds import array_to_cloud, cloud_to_array
from msg_adapters.errors import FieldError
from msg_adapters.geometry import (
    odom_poses,
    odometry_msg,
    path_from_poses,
    pose_from_msg,
    pose_with_covariance,
    quaternion_to_yaw,
)
from msg_adapters.stamps import stamp_to_ns

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

# -- topic names (interfaces.md) -----------------------------------------------------------
ODOM = 'odom'
LANDMARKS = 'landmarks'
GT_ODOM = 'ground_truth/odom'
GT_LANDMARKS = 'ground_truth/landmarks'
SLAM_POSE = 'slam/pose'
SLAM_PATH = 'slam/path'
SLAM_LANDMARKS = 'slam/landmarks'
DIAGNOSTICS = '/diagnostics'
#: the accelerator's per-iteration timing (DiagnosticArray); older runs have it on
#: /diagnostics, which is read too
TIMING = 'accelerator/timing'


def pointcloud2_array(msg: Any) -> np.ndarray[Any, Any]:
    """Return a bag's PointCloud2 points as a 1-D structured array (one field per PointField).

    :param msg: the PointCloud2 message
    :return: structured array of width × height points
    :raises BagError: if the cloud's layout is malformed (see
        :func:`msg_adapters.clouds.cloud_to_array`)
    """
    try:
        return cloud_to_array(msg)
    except FieldError as exc:
        raise BagError(f'PointCloud2 must be well-formed: {exc}') from None


# -- streams -------------------------------------------------------------------------------

@dataclass
class OdomSeries:
    """Odometry inputs: (v, ω) held from each stamp to the next.

    :ivar stamps: (n,) int64 [ns], non-decreasing (equal stamps keep their order)
    :ivar v: (n,) [m/s]
    :ivar omega: (n,) [rad/s]
    """

    stamps: IntArray
    v: FloatArray
    omega: FloatArray

    def __len__(self) -> int:
        """Return the number of samples."""
        return int(self.stamps.size)


@dataclass
class DetectionFrame:
    """One sensor frame of point detections in the sensor frame.

    :ivar stamp_ns: stamp [ns]
    :ivar xy: (k, 2) float64 positions in the sensor frame [m]
    :ivar ids: (k,) int64 landmark ids (−1 unknown)
    :ivar frame_id: the sensor frame name
    """

    stamp_ns: int
    xy: FloatArray
    ids: IntArray
    frame_id: str = 'sensor'

    @property
    def ranges(self) -> FloatArray:
        """Ranges [m] (k,)."""
        return np.asarray(np.hypot(self.xy[:, 0], self.xy[:, 1]), dtype=np.float64)

    @property
    def bearings(self) -> FloatArray:
        """Bearings [rad] (k,), counter-clockwise positive."""
        return np.asarray(np.arctan2(self.xy[:, 1], self.xy[:, 0]), dtype=np.float64)

    @staticmethod
    def from_range_bearing(stamp_ns: int, r: FloatArray, b: FloatArray, ids: IntArray,
                           frame_id: str = 'sensor') -> DetectionFrame:
        """Build a frame from range-bearing measurements.

        :param stamp_ns: stamp [ns]
        :param r: ranges (k,)
        :param b: bearings (k,)
        :param ids: ids (k,)
        :param frame_id: sensor frame
        :return: the frame
        """
        r = np.asarray(r, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        xy = np.stack([r * np.cos(b), r * np.sin(b)], axis=1).reshape(-1, 2)
        return DetectionFrame(int(stamp_ns), xy, np.asarray(ids, dtype=np.int64), frame_id)


@dataclass
class PoseSeries:
    """A stamped pose stream (x, y, yaw), optionally with 3×3 covariances.

    :ivar stamps: (n,) int64 [ns]
    :ivar poses: (n, 3)
    :ivar cov: (n, 3, 3) or None
    """

    stamps: IntArray
    poses: FloatArray
    cov: FloatArray | None = None

    def __len__(self) -> int:
        """Return the number of poses."""
        return int(self.stamps.size)


@dataclass
class LandmarkMap:
    """Landmark positions in ``map`` with ids and optional 2×2 covariances.

    :ivar ids: (m,) int64
    :ivar xy: (m, 2)
    :ivar cov: (m, 2, 2) or None
    """

    ids: IntArray
    xy: FloatArray
    cov: FloatArray | None = None

    def __len__(self) -> int:
        """Return the number of landmarks."""
        return int(self.ids.size)


@dataclass
class InputBag:
    """What a SLAM input bag holds: the inputs and (optionally) the ground truth.

    :ivar odom: the ``odom`` samples
    :ivar frames: the ``landmarks`` frames, in time order
    :ivar truth: ``ground_truth/odom`` poses (and true v, ω in the bag's twist), or None
    :ivar truth_map: ``ground_truth/landmarks`` (the last message), or None
    """

    odom: OdomSeries
    frames: list[DetectionFrame]
    truth: PoseSeries | None = None
    truth_map: LandmarkMap | None = None


def detection_points(frame: DetectionFrame, with_ids: bool = True) -> np.ndarray[Any, Any]:
    """Return a frame's detections as the ``landmarks`` PointCloud2 structured array.

    :param frame: the frame
    :param with_ids: include the INT32 ``id`` field
    :return: structured array x, y, z (float32) [, id (int32)]
    """
    fields: list[tuple[str, str]] = [('x', '<f4'), ('y', '<f4'), ('z', '<f4')]
    if with_ids:
        fields.append(('id', '<i4'))
    pts = np.zeros(frame.xy.shape[0], dtype=fields)
    pts['x'] = frame.xy[:, 0]
    pts['y'] = frame.xy[:, 1]
    if with_ids:
        pts['id'] = frame.ids
    return pts


def map_points(m: LandmarkMap, z: float = 0.0) -> np.ndarray[Any, Any]:
    """Return a map as a PointCloud2 structured array x y z id [cov_xx cov_xy cov_yy].

    :param m: the map
    :param z: the z to write
    :return: structured array (float32 coordinates, int32 id, float32 covariances)
    """
    fields: list[tuple[str, str]] = [('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('id', '<i4')]
    if m.cov is not None:
        fields += [('cov_xx', '<f4'), ('cov_xy', '<f4'), ('cov_yy', '<f4')]
    pts = np.zeros(len(m), dtype=fields)
    pts['x'] = m.xy[:, 0]
    pts['y'] = m.xy[:, 1]
    pts['z'] = z
    pts['id'] = m.ids
    if m.cov is not None:
        pts['cov_xx'] = m.cov[:, 0, 0]
        pts['cov_xy'] = m.cov[:, 0, 1]
        pts['cov_yy'] = m.cov[:, 1, 1]
    return pts


def map_from_points(pts: np.ndarray[Any, Any]) -> LandmarkMap:
    """Parse a ``slam/landmarks`` / ``ground_truth/landmarks`` structured array.

    :param pts: structured array with x, y and optional id, cov_xx, cov_xy, cov_yy
    :return: the map (ids −1 when the field is absent; cov None unless all three are present)
    :raises BagError: if x or y is missing
    """
    names = set(pts.dtype.names or ())
    if not {'x', 'y'} <= names:
        raise BagError(f'landmark cloud must have fields x and y, not {sorted(names)!r}')
    n = pts.shape[0]
    ids = (np.asarray(pts['id'], dtype=np.int64) if 'id' in names
           else np.full(n, -1, dtype=np.int64))
    xy = np.stack([np.asarray(pts['x'], dtype=np.float64),
                   np.asarray(pts['y'], dtype=np.float64)], axis=1).reshape(n, 2)
    cov = None
    if {'cov_xx', 'cov_xy', 'cov_yy'} <= names:
        cov = np.empty((n, 2, 2), dtype=np.float64)
        cov[:, 0, 0] = pts['cov_xx']
        cov[:, 0, 1] = cov[:, 1, 0] = pts['cov_xy']
        cov[:, 1, 1] = pts['cov_yy']
    return LandmarkMap(ids, xy, cov)


def frame_from_points(stamp_ns: int, frame_id: str, pts: np.ndarray[Any, Any]) -> DetectionFrame:
    """Parse a ``landmarks`` structured array into a frame.

    :param stamp_ns: stamp [ns]
    :param frame_id: the sensor frame
    :param pts: structured array with x, y [, id]
    :return: the frame (ids −1 when the field is absent)
    """
    m = map_from_points(pts)
    return DetectionFrame(int(stamp_ns), m.xy, m.ids, frame_id)


def input_messages(data: InputBag, *, with_ids: bool = True, sensor_frame: str = 'sensor',
                   truth_twist: OdomSeries | None = None) -> Iterator[tuple[str, int, Any]]:
    """Turn an :class:`InputBag` into the time-ordered (topic, stamp, msg) stream of a bag.

    The ground-truth landmarks are written once, at the first stamp of the bag.

    :param data: the inputs and ground truth
    :param with_ids: write the ``id`` field in ``landmarks``
    :param sensor_frame: ``header.frame_id`` of ``landmarks``
    :param truth_twist: true (v, ω) to put in ``ground_truth/odom``'s twist (same length as
        data.truth), or None for zeros
    :return: the message stream
    """
    odom = data.odom

    def odoms() -> Iterator[tuple[str, int, Any]]:
        poses = odom_poses(odom.stamps, odom.v, odom.omega)   # what a driver publishes
        for s, v, w, p in zip(odom.stamps.tolist(), odom.v.tolist(), odom.omega.tolist(),
                              poses, strict=True):
            yield ODOM, s, odometry_msg(s, v, w, pose=p)

    def frames() -> Iterator[tuple[str, int, Any]]:
        for f in data.frames:
            yield LANDMARKS, f.stamp_ns, array_to_cloud(
                detection_points(f, with_ids), f.stamp_ns, f.frame_id or sensor_frame)

    def truth() -> Iterator[tuple[str, int, Any]]:
        t = data.truth
        if t is None:
            return
        tv = truth_twist
        for k, (s, p) in enumerate(zip(t.stamps.tolist(), t.poses.tolist(), strict=True)):
            v = float(tv.v[k]) if tv is not None else 0.0
            w = float(tv.omega[k]) if tv is not None else 0.0
            yield GT_ODOM, s, odometry_msg(s, v, w, 'map', pose=p)

    def truth_map() -> Iterator[tuple[str, int, Any]]:
        if data.truth_map is None:
            return
        firsts = [int(odom.stamps[0])] if len(odom) else []
        if data.frames:
            firsts.append(data.frames[0].stamp_ns)
        if data.truth is not None and len(data.truth):
            firsts.append(int(data.truth.stamps[0]))
        s = min(firsts) if firsts else 0
        yield GT_LANDMARKS, s, array_to_cloud(map_points(data.truth_map), s, 'map')

    return merge_streams(truth_map(), truth(), odoms(), frames())


def write_input_bag(path: str | Path, data: InputBag, *,
                    params: Mapping[str, float | int | str | bool] | None = None,
                    with_ids: bool = True, truth_twist: OdomSeries | None = None
                    ) -> dict[str, int]:
    """Write an input bag (``odom``, ``landmarks``, ``ground_truth/*``) and its params file.

    :param path: the rosbag2 directory to create (MCAP storage)
    :param data: the inputs and ground truth
    :param params: node parameters, written to ``path/params.yaml`` when given
    :param with_ids: write the ``id`` field in ``landmarks``
    :param truth_twist: true (v, ω) for ``ground_truth/odom``'s twist, or None
    :return: topic → message count
    :raises BagError: if the path exists
    """
    counts = write_bag(path, input_messages(data, with_ids=with_ids, truth_twist=truth_twist))
    if params is not None:
        write_params(params_path(path), params)
    return counts


def read_input_bag(path: str | Path, *, with_truth: bool = True) -> InputBag:
    """Read ``odom``, ``landmarks`` and (optionally) ``ground_truth/*`` from a bag.

    :param path: rosbag2 directory or ``.mcap``
    :param with_truth: also read the ground truth topics
    :return: the streams (truth None when the bag has none)
    :raises BagError: if the bag lacks ``odom``
    """
    topics = [ODOM, LANDMARKS] + ([GT_ODOM, GT_LANDMARKS] if with_truth else [])
    os_, ov, ow = [], [], []
    frames: list[DetectionFrame] = []
    ts_, tp = [], []
    tmap: LandmarkMap | None = None
    for m in read_bag(path, topics):
        t = norm_topic(m.topic)
        if t == ODOM:
            os_.append(stamp_to_ns(m.msg.header.stamp))
            ov.append(float(m.msg.twist.twist.linear.x))
            ow.append(float(m.msg.twist.twist.angular.z))
        elif t == LANDMARKS:
            frames.append(frame_from_points(stamp_to_ns(m.msg.header.stamp),
                                            str(m.msg.header.frame_id),
                                            pointcloud2_array(m.msg)))
        elif t == GT_ODOM:
            p = m.msg.pose.pose
            ts_.append(stamp_to_ns(m.msg.header.stamp))
            tp.append((float(p.position.x), float(p.position.y), quaternion_to_yaw(p.orientation)))
        elif t == GT_LANDMARKS:
            tmap = map_from_points(pointcloud2_array(m.msg))
    if not os_:
        raise BagError(f"input bag must have messages on 'odom', {str(path)!r} has none")
    odom = OdomSeries(np.asarray(os_, dtype=np.int64), np.asarray(ov), np.asarray(ow))
    truth = (PoseSeries(np.asarray(ts_, dtype=np.int64), np.asarray(tp).reshape(-1, 3))
             if ts_ else None)
    return InputBag(odom, frames, truth, tmap)


@dataclass
class DiagnosticRecord:
    """One DiagnosticStatus of a ``/diagnostics`` message.

    :ivar stamp_ns: the array's header stamp [ns]
    :ivar name: status name
    :ivar level: 0 OK, 1 WARN, 2 ERROR, 3 STALE
    :ivar message: status message
    :ivar values: key → value
    """

    stamp_ns: int
    name: str
    level: int
    message: str
    values: dict[str, str]


@dataclass
class Estimates:
    """What a recorded run (``replay --record``) or :func:`run_reference` produced.

    :ivar poses: ``slam/pose`` (with covariances)
    :ivar final_map: the last ``slam/landmarks`` message, or None
    :ivar map_stamps: (k,) stamps of every ``slam/landmarks`` message
    :ivar map_sizes: (k,) number of landmarks in each
    :ivar diagnostics: every status of every ``/diagnostics`` message
    """

    poses: PoseSeries
    final_map: LandmarkMap | None = None
    map_stamps: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    map_sizes: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    diagnostics: list[DiagnosticRecord] = field(default_factory=list)


def estimate_messages(est: Estimates, maps: Iterable[tuple[int, LandmarkMap]] = (),
                      path_every: int = 0) -> Iterator[tuple[str, int, Any]]:
    """Turn estimates into the time-ordered stream a recorded run holds.

    :param est: poses and diagnostics (est.final_map is written last unless maps are given)
    :param maps: (stamp, map) for each ``slam/landmarks`` message, in time order
    :param path_every: also write ``slam/path`` every this many poses (0: only at the end)
    :return: the message stream
    """
    P = est.poses
    cov = P.cov if P.cov is not None else np.zeros((len(P), 3, 3))

    def poses() -> Iterator[tuple[str, int, Any]]:
        for k, s in enumerate(P.stamps.tolist()):
            yield SLAM_POSE, s, pose_with_covariance(s, 'map', P.poses[k], cov[k])
            if path_every and (k + 1) % path_every == 0:
                yield SLAM_PATH, s, path_from_poses(s, 'map', P.stamps[:k + 1], P.poses[:k + 1])
        if len(P):
            s = int(P.stamps[-1])
            yield SLAM_PATH, s, path_from_poses(s, 'map', P.stamps, P.poses)

    given = list(maps)
    if not given and est.final_map is not None:
        last = int(P.stamps[-1]) if len(P) else 0
        given = [(last, est.final_map)]

    def lms() -> Iterator[tuple[str, int, Any]]:
        for s, m in given:
            yield SLAM_LANDMARKS, s, array_to_cloud(map_points(m), s, 'map')

    def diags() -> Iterator[tuple[str, int, Any]]:
        for s, group in itertools.groupby(est.diagnostics, key=lambda d: d.stamp_ns):
            yield DIAGNOSTICS, s, diagnostics.array(s, [
                diagnostics.status(d.name, '', bytes([d.level]), d.message, d.values)
                for d in group])

    return merge_streams(poses(), lms(), diags())


def write_estimate_bag(path: str | Path, est: Estimates,
                       maps: Iterable[tuple[int, LandmarkMap]] = ()) -> dict[str, int]:
    """Write estimates as a recorded run: ``slam/pose``, ``slam/path``, ``slam/landmarks``.

    ``/diagnostics`` too, when est.diagnostics is not empty.

    :param path: the rosbag2 directory to create
    :param est: the estimates
    :param maps: (stamp, map) for every ``slam/landmarks`` message (default: est.final_map)
    :return: topic → message count
    """
    return write_bag(path, estimate_messages(est, maps))


def read_estimate_bag(path: str | Path) -> Estimates:
    """Read ``slam/pose``, ``slam/landmarks``, ``/diagnostics`` and ``accelerator/timing``.

    Only the last map is kept (and every map's stamp and size), so memory stays bounded.

    :param path: rosbag2 directory or ``.mcap``
    :return: the estimates
    :raises BagError: if the bag has no ``slam/pose``
    """
    ps, pp, pc = [], [], []
    final: LandmarkMap | None = None
    mst, msz = [], []
    diags: list[DiagnosticRecord] = []
    for m in read_bag(path, [SLAM_POSE, SLAM_LANDMARKS, DIAGNOSTICS, TIMING]):
        t = norm_topic(m.topic)
        if t == SLAM_POSE:
            p = m.msg.pose.pose
            ps.append(stamp_to_ns(m.msg.header.stamp))
            pp.append((float(p.position.x), float(p.position.y), quaternion_to_yaw(p.orientation)))
            pc.append(pose_from_msg(m.msg)[2])
        elif t == SLAM_LANDMARKS:
            final = map_from_points(pointcloud2_array(m.msg))
            mst.append(stamp_to_ns(m.msg.header.stamp))
            msz.append(len(final))
        elif t in (norm_topic(DIAGNOSTICS), norm_topic(TIMING)):
            s = stamp_to_ns(m.msg.header.stamp)
            if s == 0:
                s = m.log_time_ns
            for st in m.msg.status:
                diags.append(DiagnosticRecord(s, str(st.name), int(st.level), str(st.message),
                                              {str(kv.key): str(kv.value) for kv in st.values}))
    if not ps:
        raise BagError(f"recorded run must have messages on 'slam/pose', {str(path)!r} has none")
    poses = PoseSeries(np.asarray(ps, dtype=np.int64), np.asarray(pp).reshape(-1, 3),
                       np.asarray(pc).reshape(-1, 3, 3))
    return Estimates(poses, final, np.asarray(mst, dtype=np.int64),
                     np.asarray(msz, dtype=np.int64), diags)
