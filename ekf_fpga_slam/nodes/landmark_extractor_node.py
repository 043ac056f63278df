"""landmark_extractor_node: LaserScan in, pole and trunk detections out (the scan front-end).

Subscribes to ``scan`` (``sensor_msgs/LaserScan``; best-effort subscription, so reliable and
best-effort publishers both connect), runs
:class:`~ekf_fpga_slam.frontend.extractor.PoleExtractor` on every scan and publishes one
``landmarks`` cloud per scan (x y z id, id −1, the scan's stamp and ``frame_id``; an empty
cloud when nothing is found, so the soft-core's input count keeps pace). A malformed scan is
counted under its reason, logged once per reason, and skipped. Parameter changes take effect
at the next scan.
"""
from __future__ import annotations

import sys
from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
from rcl_interfaces.msg import SetParametersResult
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import LaserScan, PointCloud2

from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.frontend.extractor import ExtractorConfig, PoleExtractor, ScanArrays
from ekf_fpga_slam.nodes import params
from ekf_fpga_slam.nodes.common import run_node
from ekf_fpga_slam.parameters import EXTRACTOR, extractor_config, names_for
from msg_adapters.clouds import detections_to_cloud
from msg_adapters.errors import AdapterError, reason_of
from msg_adapters.scan import scan_from_msg

NAME = 'landmark_extractor_node'

#: scan: best effort (accepts reliable and best-effort publishers), a short history.
SCAN_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                      reliability=ReliabilityPolicy.BEST_EFFORT)
#: landmarks: reliable and deep (a reliable soft-core subscription gets every frame).
LANDMARKS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                           reliability=ReliabilityPolicy.RELIABLE)

def scan_to_landmarks(msg: Any, extractor: PoleExtractor) -> PointCloud2:
    """Read a LaserScan, extract its poles and build the ``landmarks`` cloud.

    :param msg: the scan (ROS message or any object with the LaserScan fields)
    :param extractor: the extractor
    :return: the cloud: x y z id (−1), the scan's stamp and frame
    :raises AdapterError: if the scan is malformed (see :func:`msg_adapters.scan.scan_from_msg`)
    """
    s = scan_from_msg(msg)
    e = extractor.extract(ScanArrays(s.angle_min, s.angle_increment, s.ranges, s.range_min,
                                     s.range_max, s.intensities))
    return detections_to_cloud(s.stamp_ns, s.frame_id, e.xy,
                               np.full(e.xy.shape[0], -1, dtype=np.int64))


class LandmarkExtractorNode(Node):
    """The scan front-end node.

    :param node_name: node name
    :param kwargs: forwarded to ``Node`` (``parameter_overrides``, ``context``…)
    :raises rclpy.exceptions.ParameterException: if a parameter override is refused
    """

    def __init__(self, node_name: str = NAME, **kwargs: Any) -> None:
        """Declare the parameters, build the extractor, subscribe and advertise."""
        super().__init__(node_name, **kwargs)
        self.add_on_set_parameters_callback(self._check)
        params.declare(self, EXTRACTOR)
        self.extractor = PoleExtractor(self._config({}))
        self.scans = 0
        self.published = 0
        self.rejected: Counter[str] = Counter()
        self._pub = self.create_publisher(PointCloud2, 'landmarks', LANDMARKS_QOS)
        self._sub = self.create_subscription(LaserScan, 'scan', self._on_scan, SCAN_QOS)
        self.get_logger().info(f'extracting poles of {self.extractor.config.min_diameter} to '
                               f'{self.extractor.config.max_diameter} m from scan')

    def _config(self, changes: dict[str, Any]) -> ExtractorConfig:
        return extractor_config(params.read(self, EXTRACTOR, changes))

    def _check(self, parameters: Sequence[Any]) -> SetParametersResult:
        mine = names_for(EXTRACTOR)
        changes = {p.name: p.value for p in parameters if p.name in mine}
        if not changes or not all(self.has_parameter(name) for name in mine):
            return SetParametersResult(successful=True)  # being declared: check_parameters
        try:
            self.extractor = PoleExtractor(self._config(changes))
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _on_scan(self, msg: LaserScan) -> None:
        self.scans += 1
        try:
            cloud = scan_to_landmarks(msg, self.extractor)
        except AdapterError as exc:
            reason = reason_of(exc)
            if self.rejected[reason] == 0:
                self.get_logger().warning(f'scan refused ({reason}; further ones counted '
                                          f'silently): {exc}')
            self.rejected[reason] += 1
            return
        self._pub.publish(cloud)
        self.published += 1


def main(argv: Sequence[str] | None = None) -> int:
    """Run landmark_extractor_node until shutdown.

    :param argv: command line (default ``sys.argv``), ROS arguments included
    :return: exit status (1 when a parameter is refused at start-up)
    """
    return run_node(LandmarkExtractorNode, NAME, argv)


if __name__ == '__main__':
    sys.exit(main())
