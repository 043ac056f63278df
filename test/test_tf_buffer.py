"""The TF buffer: chaining through the frame tree, interpolation, bounded history, errors."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ekf_fpga_slam.errors import ExtrapolationError, TransformError, UnknownFrameError
from ekf_fpga_slam.models import se2_compose, se2_inverse, wrap_angle
from ekf_fpga_slam.tf_buffer import TfBuffer, Transform, quat_rotate

coord = st.floats(-50.0, 50.0)
angle = st.floats(-math.pi, math.pi)
pose2 = st.tuples(coord, coord, angle)


def _put(buf: TfBuffer, parent: str, child: str, stamp: int, p: tuple[float, float, float],
         static: bool = False) -> None:
    t = Transform.from_planar(*p)
    buf.set_transform(parent, child, stamp, t.translation, t.rotation, static)


def _close(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    return bool(np.allclose(a[:2], b[:2], atol=tol) and abs(wrap_angle(a[2] - b[2])) < tol)


@settings(max_examples=60, deadline=None)
@given(a=pose2, b=pose2, c=pose2)
def test_a_chain_composes_like_se2_and_inverts(a: tuple, b: tuple, c: tuple) -> None:
    """map -> odom -> base -> laser, and a sibling branch base -> wheel: any pair of frames
    is the SE(2) composition along the tree, in both directions."""
    buf = TfBuffer()
    _put(buf, 'map', 'odom', 0, a, static=True)
    _put(buf, 'odom', 'base', 5, b)
    _put(buf, 'base', 'laser', 0, c, static=True)
    _put(buf, 'base', 'wheel', 5, (0.1, 0.2, 0.3))
    A, B, C = (np.array(p) for p in (a, b, c))
    assert _close(buf.lookup('map', 'laser', 5).planar(), se2_compose(se2_compose(A, B), C))
    assert _close(buf.lookup('laser', 'map', 5).planar(),
                  se2_inverse(se2_compose(se2_compose(A, B), C)))
    assert _close(buf.lookup('laser', 'wheel', 5).planar(),
                  se2_compose(se2_inverse(C), np.array([0.1, 0.2, 0.3])))
    assert _close(buf.lookup('odom', 'odom', 5).planar(), np.zeros(3))


@settings(max_examples=60, deadline=None)
@given(a=pose2, b=pose2, f=st.floats(0.0, 1.0))
def test_interpolation_is_linear_in_translation_and_yaw_by_the_shorter_arc(
        a: tuple, b: tuple, f: float) -> None:
    buf = TfBuffer()
    _put(buf, 'odom', 'base', 1_000, a)
    _put(buf, 'odom', 'base', 3_000, b)
    stamp = 1_000 + round(2_000 * f)
    g = (stamp - 1_000) / 2_000
    got = buf.lookup('odom', 'base', stamp).planar()
    np.testing.assert_allclose(got[:2], (1 - g) * np.array(a[:2]) + g * np.array(b[:2]),
                               atol=1e-9)
    dyaw = wrap_angle(b[2] - a[2])
    if abs(abs(dyaw) - math.pi) > 1e-6:        # the shorter arc is defined
        assert abs(wrap_angle(got[2] - (a[2] + g * dyaw))) < 1e-9


def test_a_3d_chain_tilts_and_lifts_like_rotation_matrices() -> None:
    buf = TfBuffer()
    roll = 0.4
    q = np.array([math.sin(roll / 2), 0.0, 0.0, math.cos(roll / 2)])      # about x
    buf.set_transform('base', 'mast', 0, np.array([0.0, 0.0, 1.0]), q, static=True)
    buf.set_transform('mast', 'cam', 0, np.array([0.0, 1.0, 0.0]), np.array([0, 0, 0, 1.0]),
                      static=True)
    t = buf.lookup('base', 'cam')
    np.testing.assert_allclose(t.translation, [0.0, math.cos(roll), 1.0 + math.sin(roll)],
                               atol=1e-12)
    back = buf.lookup('cam', 'base') * t
    np.testing.assert_allclose(back.translation, 0.0, atol=1e-12)
    assert abs(abs(back.rotation[3]) - 1.0) < 1e-12


def test_the_latest_common_stamp_is_the_oldest_newest_of_the_moving_links() -> None:
    buf = TfBuffer()
    _put(buf, 'map', 'odom', 10, (1, 0, 0))
    _put(buf, 'map', 'odom', 30, (2, 0, 0))
    _put(buf, 'odom', 'base', 10, (0, 0, 0))
    _put(buf, 'odom', 'base', 20, (0, 1, 0))
    _put(buf, 'base', 'laser', 0, (0.5, 0, 0), static=True)
    assert buf.latest_common_stamp('map', 'laser') == 20
    np.testing.assert_allclose(buf.lookup('map', 'laser').planar(), [2.0, 1.0, 0.0])
    assert buf.latest_common_stamp('base', 'laser') is None      # static: any stamp


def test_history_is_bounded_by_the_cache_and_old_data_is_dropped() -> None:
    buf = TfBuffer(cache_s=1.0)
    for k in range(50):
        _put(buf, 'odom', 'base', k * 100_000_000, (k, 0, 0))      # 10 Hz for 5 s
    with pytest.raises(ExtrapolationError,
                       match=r"'odom' -> 'base' at 0 ns would be extrapolation into the "
                             r'past: it is known from 3900000000 to 4900000000 ns'):
        buf.lookup('odom', 'base', 0)
    assert not buf.set_transform('odom', 'base', 0, np.zeros(3), np.array([0, 0, 0, 1.0]))
    np.testing.assert_allclose(buf.lookup('odom', 'base', 4_850_000_000).planar(),
                               [48.5, 0, 0])


def test_errors_name_the_frames_and_stamps() -> None:
    buf = TfBuffer()
    _put(buf, 'odom', 'base', 100, (0, 0, 0))
    _put(buf, 'odom', 'base', 200, (1, 0, 0))
    _put(buf, 'world', 'gps', 0, (0, 0, 0), static=True)
    with pytest.raises(ExtrapolationError, match=r"'odom' -> 'base' at 250 ns would be "
                                                 r'extrapolation into the future: it is known '
                                                 r'from 100 to 200 ns'):
        buf.lookup('odom', 'base', 250)
    with pytest.raises(UnknownFrameError, match=r"frame 'laser' must be in the transform "
                                                r"tree; it has \['base', 'gps', 'odom', "
                                                r"'world'\]"):
        buf.lookup('base', 'laser', 150)
    with pytest.raises(UnknownFrameError, match=r"frames 'odom' and 'gps' must be in one tree:"
                                                r" their roots are 'odom' and 'world'"):
        buf.lookup('odom', 'gps', 150)
    assert isinstance(UnknownFrameError('x'), TransformError)


def test_refused_transforms_leave_the_buffer_unchanged() -> None:
    buf = TfBuffer()
    _put(buf, 'map', 'odom', 0, (1, 2, 0.3), static=True)
    _put(buf, 'odom', 'base', 100, (0, 0, 0))
    before = buf.lookup('map', 'base', 100).planar()
    ident = np.array([0, 0, 0, 1.0])
    with pytest.raises(TransformError, match=r"frame 'base' already has parent 'odom': a "
                                             r"transform from 'map' would give it two"):
        buf.set_transform('map', 'base', 100, np.zeros(3), ident)
    with pytest.raises(TransformError, match=r"'base' -> 'map' would close a loop: 'base' "
                                             r"descends from 'map'"):
        buf.set_transform('base', 'map', 100, np.zeros(3), ident)
    with pytest.raises(TransformError, match=r"'odom' -> 'base' must be finite, not "
                                             r'translation \[nan, 0.0, 0.0\]'):
        buf.set_transform('odom', 'base', 100, np.array([math.nan, 0, 0]), ident)
    with pytest.raises(TransformError, match=r"rotation must be a non-zero quaternion"):
        buf.set_transform('odom', 'base', 100, np.zeros(3), np.zeros(4))
    with pytest.raises(TransformError, match=r"a transform must join two frames, not 'odom' "
                                             r'to itself'):
        buf.set_transform('odom', 'odom', 100, np.zeros(3), ident)
    with pytest.raises(TransformError, match=r"frame names must not be empty, not '' -> "
                                             r"'base'"):
        buf.set_transform('', 'base', 100, np.zeros(3), ident)
    with pytest.raises(TransformError, match=r'cache_s must be positive and finite, not 0.0'):
        TfBuffer(0.0)
    np.testing.assert_array_equal(buf.lookup('map', 'base', 100).planar(), before)
    assert buf.frames == {'map', 'odom', 'base'}


def test_an_unnormalised_quaternion_is_normalised_and_a_repeated_stamp_replaced() -> None:
    buf = TfBuffer()
    buf.set_transform('odom', 'base', 5, np.zeros(3), np.array([0.0, 0.0, 2.0, 2.0]))
    assert abs(buf.lookup('odom', 'base', 5).planar()[2] - math.pi / 2) < 1e-12
    _put(buf, 'odom', 'base', 5, (1.0, 0.0, 0.0))
    np.testing.assert_allclose(buf.lookup('odom', 'base', 5).planar(), [1.0, 0.0, 0.0])


def test_clear_moving_keeps_the_static_transforms() -> None:
    buf = TfBuffer()
    _put(buf, 'odom', 'base', 100, (1, 0, 0))
    _put(buf, 'base', 'laser', 0, (0.5, 0, 0), static=True)
    buf.clear_moving()
    assert buf.frames == {'base', 'laser'}
    np.testing.assert_allclose(buf.lookup('base', 'laser', 7).planar(), [0.5, 0, 0])
    _put(buf, 'odom', 'base', 5, (2, 0, 0))            # an earlier stamp is taken again
    np.testing.assert_allclose(buf.lookup('odom', 'laser', 5).planar(), [2.5, 0, 0])


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda q: sum(v * v for v in q) > 1e-3))
def test_planar_yaw_and_tilt_are_those_of_the_rotation_matrix(q: list[float]) -> None:
    """planar() and tilt() of any rotation: yaw of the rotated x axis, angle of the rotated
    z axis from z (the rotation matrix's own entries)."""
    u = np.array(q) / np.linalg.norm(q)
    t = Transform(np.zeros(3), u)
    x_axis = quat_rotate(u, np.array([1.0, 0.0, 0.0]))
    z_axis = quat_rotate(u, np.array([0.0, 0.0, 1.0]))
    tilt = math.acos(max(-1.0, min(1.0, float(z_axis[2]))))
    assert abs(t.tilt() - tilt) < 1e-7
    if math.hypot(x_axis[0], x_axis[1]) > 1e-3:      # the x axis' heading is defined
        want = math.atan2(float(x_axis[1]), float(x_axis[0]))
        assert abs(wrap_angle(float(t.planar()[2]) - want)) < 1e-6
    # the same yaw as the message adapter's, for a non-unit quaternion too (where the
    # heading is defined: near a vertical x axis both are atan2 of two tiny numbers)
    from geometry_msgs.msg import Quaternion

    from msg_adapters.geometry import quaternion_to_yaw
    m = Quaternion(x=2 * q[0], y=2 * q[1], z=2 * q[2], w=2 * q[3])
    if math.hypot(x_axis[0], x_axis[1]) > 1e-3:
        assert abs(wrap_angle(quaternion_to_yaw(m) - float(t.planar()[2]))) < 1e-9
