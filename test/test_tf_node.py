"""softcore_node's TF inputs: the sensor pose from a static transform, odom -> base from /tf
(a missing transform is not published), on the real node with in-memory offload."""
from __future__ import annotations

import numpy as np
import pytest
from node_harness import NodePair
from node_inputs import PARAMS, make_inputs
from tf2_msgs.msg import TFMessage

from msg_adapters import clouds
from msg_adapters.geometry import odom_poses, odometry_msg, pose_from_msg, transform_stamped

pytestmark = pytest.mark.ros

OVERRIDES = {**PARAMS, 'input_merge_timeout_s': 0.001, 'known_gate_confidence': 0.0}
SENSOR = (0.3, -0.1, 0.2)


def _feed(pair: NodePair, frame_id: str, with_odom_tf: bool = False,
          upto: int | None = None) -> int:
    """Feed the synthetic inputs (the first ``upto``); return how many were fed."""
    inputs = make_inputs(n_odom=15)
    odom = [ev for ev in inputs.events if ev[0] == 'odom']
    poses = odom_poses([e[1] for e in odom], [e[2] for e in odom], [e[3] for e in odom])
    k = 0
    events = inputs.events[:upto]
    for ev in events:
        if ev[0] == 'odom':
            if with_odom_tf:
                pair.sc._on_tf(TFMessage(transforms=[
                    transform_stamped(ev[1], 'odom', 'base_link', poses[k])]), False)
            pair.sc._on_odom(odometry_msg(ev[1], ev[2], ev[3], pose=poses[k]))
            k += 1
        else:
            pair.sc._on_landmarks(clouds.detections_to_cloud(ev[1], frame_id, ev[2], ev[3]))
        pair.drain()
    pair.settle()
    return len(events)


def _poses(pair: NodePair) -> list[tuple[int, np.ndarray]]:
    return [(s, mu) for s, mu, _ in (pose_from_msg(m) for m in pair.sc._pubs['pose'].msgs)]


def _static_sensor_tf(pair: NodePair) -> None:
    pair.sc._on_tf(TFMessage(transforms=[
        transform_stamped(0, 'base_link', 'laser', SENSOR)]), True)


def test_the_sensor_pose_from_a_static_transform_gives_the_sensor_parameters_estimates(
        ros_domain: int) -> None:
    """Once a frame names the sensor frame, the inputs wait for its transform; then the run
    is the one with sensor_x, sensor_y, sensor_yaw set to the same pose."""
    by_params = NodePair({**OVERRIDES, 'sensor_x': SENSOR[0], 'sensor_y': SENSOR[1],
                          'sensor_yaw': SENSOR[2]})
    by_tf = NodePair({**OVERRIDES, 'sensor_pose_source': 'tf'})
    try:
        n = _feed(by_params, 'laser')
        _feed(by_tf, 'laser')
        assert by_tf.core.totals.frames == 0 and len(_poses(by_tf)) < n   # waiting
        _static_sensor_tf(by_tf)
        by_tf.settle()
        assert by_tf.sc._sensor_fixed
        got, want = _poses(by_tf), _poses(by_params)
        assert len(got) == len(want) == n
        for (s1, a), (s2, b) in zip(got, want, strict=True):
            assert s1 == s2
            np.testing.assert_allclose(a, b, atol=1e-9)
        assert by_tf.core.totals.frames == by_params.core.totals.frames > 0
    finally:
        by_params.close()
        by_tf.close()


def test_a_frame_in_another_sensor_frame_is_refused(ros_domain: int) -> None:
    pair = NodePair({**OVERRIDES, 'sensor_pose_source': 'tf'})
    try:
        _static_sensor_tf(pair)
        _feed(pair, 'laser', upto=3)
        det = clouds.detections_to_cloud(10**9, 'camera', np.zeros((1, 3), np.float32),
                                         np.array([10]))
        pair.sc._on_landmarks(det)
        assert pair.sc.rejected_by_reason.values('r')['r_invalid'] == 1
        assert pair.sc.last_error == (
            "landmarks refused (invalid): landmarks frame_id must be 'laser' (the sensor pose "
            "was taken from TF for it), not 'camera'")
    finally:
        pair.close()


def test_odom_source_tf_publishes_against_tf_and_never_a_guessed_transform(
        ros_domain: int) -> None:
    with_tf = NodePair({**OVERRIDES, 'odom_source': 'tf'})
    without = NodePair({**OVERRIDES, 'odom_source': 'tf', 'tf_timeout_s': 0.0})
    try:
        n = _feed(with_tf, 'base_link', with_odom_tf=True)
        assert len(with_tf.sc._pubs['map_to_odom'].msgs) == len(_poses(with_tf)) == n
        assert with_tf.sc.tf_missing == 0
        _feed(without, 'base_link')
        assert len(_poses(without)) == n                 # the estimates still go out …
        assert without.sc._pubs['map_to_odom'].msgs == []   # … their transforms do not
        assert without.sc.tf_missing == n
        assert without.sc.last_error.startswith(
            'map -> odom at ') and "no odom -> base within tf_timeout_s = 0.0 s: frame " \
            "'odom' must be in the transform tree" in without.sc.last_error
    finally:
        with_tf.close()
        without.close()


def test_a_malformed_transform_is_refused_counted_and_the_rest_kept(ros_domain: int) -> None:
    pair = NodePair({**OVERRIDES, 'odom_source': 'tf'})
    try:
        bad = transform_stamped(5, 'odom', 'base_link', (1.0, 2.0, 0.0))
        bad.transform.rotation.w = 0.0                      # a zero quaternion
        good = transform_stamped(5, 'base_link', 'laser', SENSOR)
        pair.sc._on_tf(TFMessage(transforms=[bad, good]), True)
        assert pair.sc.tf_refused == 1
        assert pair.sc.last_error == ("transform refused: 'odom' -> 'base_link' rotation must "
                                      'be a non-zero quaternion, not [0.0, 0.0, 0.0, 0.0]')
        assert pair.sc._tf_buffer.frames == {'base_link', 'laser'}
        np.testing.assert_allclose(pair.sc._tf_buffer.lookup('base_link', 'laser').planar(),
                                   SENSOR)
    finally:
        pair.close()


def test_a_tilted_sensor_frame_is_warned_about_and_its_planar_pose_used(
        ros_domain: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """A sensor frame with roll/pitch: x, y, yaw are taken and the node says it ignores the
    tilt; a level one gives no warning."""
    from geometry_msgs.msg import TransformStamped
    said: list[tuple[str, str]] = []

    class Log:
        def warn(self, m: str, **_: object) -> None:
            said.append(('warn', m))

        def info(self, m: str, **_: object) -> None:
            said.append(('info', m))

    for pitch, warned in ((0.1, True), (0.0, False)):
        said.clear()
        pair = NodePair({**OVERRIDES, 'sensor_pose_source': 'tf'})
        try:
            monkeypatch.setattr(pair.sc, 'get_logger', lambda: Log())
            t = TransformStamped()
            t.header.frame_id, t.child_frame_id = 'base_link', 'laser'
            t.transform.translation.x, t.transform.translation.y = SENSOR[0], SENSOR[1]
            # yaw about z, then pitch about the new y: q = q_z(yaw) * q_y(pitch)
            cz, sz = np.cos(SENSOR[2] / 2), np.sin(SENSOR[2] / 2)
            cy, sy = np.cos(pitch / 2), np.sin(pitch / 2)
            r = t.transform.rotation
            r.x, r.y, r.z, r.w = -sz * sy, cz * sy, sz * cy, cz * cy
            pair.sc._on_tf(TFMessage(transforms=[t]), True)
            _feed(pair, 'laser', upto=6)
            assert pair.sc._sensor_fixed
            assert pair.core.config.sensor.yaw == pytest.approx(SENSOR[2], abs=1e-12)
            tilts = [m for k, m in said if k == 'warn' and 'tilted' in m]
            assert bool(tilts) == warned, said
            if warned:
                assert "'laser' is tilted 5.73 deg from the plane of 'base_link'" in tilts[0]
        finally:
            pair.close()
