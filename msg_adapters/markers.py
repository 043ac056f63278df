"""Landmark covariance ellipses and id labels as a ``visualization_msgs/MarkerArray``.

The ellipse geometry is computed for all landmarks at once (closed-form eigen-decomposition
of the 2×2 marginals); only the capped subset that is drawn becomes Marker objects.
"""
from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt
from builtin_interfaces.msg import Duration
from visualization_msgs.msg import Marker, MarkerArray

from msg_adapters.errors import FieldError
from msg_adapters.geometry import yaw_to_quaternion
from msg_adapters.stamps import ns_to_stamp

Array = npt.NDArray[np.float64]

#: Scale of a 95 % confidence ellipse for 2 dof: sqrt(χ²₂(0.95)) = sqrt(−2 ln 0.05).
CONFIDENCE_95 = math.sqrt(-2.0 * math.log(0.05))


def ellipse_axes(cov: npt.ArrayLike) -> tuple[Array, Array, Array]:
    """Return the standard deviations along the principal axes and the major axis' angle.

    :param cov: symmetric 2×2 covariances (n, 2, 2)
    :return: major σ (n,), minor σ (n,), angle of the major axis [rad] (n,)
    :raises FieldError: if the shape is not (n, 2, 2)
    """
    c = np.asarray(cov, dtype=np.float64)
    if c.ndim != 3 or c.shape[1:] != (2, 2):
        raise FieldError(f'cov must have shape (n, 2, 2), not {c.shape}')
    a, b, d = c[:, 0, 0], 0.5 * (c[:, 0, 1] + c[:, 1, 0]), c[:, 1, 1]
    mean = 0.5 * (a + d)
    rad = np.hypot(0.5 * (a - d), b)
    major = np.sqrt(np.maximum(mean + rad, 0.0))
    minor = np.sqrt(np.maximum(mean - rad, 0.0))
    angle = 0.5 * np.arctan2(2.0 * b, a - d)
    return major, minor, angle


def select_nearest(xy: npt.ArrayLike, centre: npt.ArrayLike, cap: int) -> npt.NDArray[np.intp]:
    """Return the indices of the ``cap`` points nearest to ``centre`` (all when fewer).

    :param xy: points (n, 2)
    :param centre: (x, y)
    :param cap: how many to keep, ≥ 0
    :return: indices, nearest first
    """
    p = np.asarray(xy, dtype=np.float64)
    n = p.shape[0]
    d2 = np.sum((p - np.asarray(centre, dtype=np.float64)[:2]) ** 2, axis=1)
    if cap >= n:
        return np.argsort(d2, kind='stable')
    part = np.argpartition(d2, cap)[:cap] if cap > 0 else np.zeros(0, dtype=np.intp)
    return part[np.argsort(d2[part], kind='stable')]


def landmark_markers(stamp_ns: int, frame_id: str, ids: npt.ArrayLike, xy: npt.ArrayLike,
                     cov: npt.ArrayLike, *, indices: npt.ArrayLike | None = None,
                     scale: float = CONFIDENCE_95, lifetime_s: float = 0.0,
                     namespace: str = 'landmarks') -> MarkerArray:
    """Build covariance ellipses (flat cylinders) and id texts for chosen landmarks.

    The array starts with a DELETEALL marker so that landmarks no longer drawn disappear.

    :param stamp_ns: stamp [ns]
    :param frame_id: the map frame
    :param ids: landmark ids (n,)
    :param xy: positions (n, 2)
    :param cov: 2×2 marginals (n, 2, 2)
    :param indices: which landmarks to draw (default all); cap them with :func:`select_nearest`
    :param scale: ellipse half-axis = scale · σ (default: 95 % confidence)
    :param lifetime_s: marker lifetime (0 = forever)
    :param namespace: marker namespace prefix (``<ns>/ellipses``, ``<ns>/ids``)
    :return: the marker array
    :raises FieldError: on mismatched shapes
    """
    ida = np.asarray(ids).reshape(-1)
    p = np.asarray(xy, dtype=np.float64)
    n = ida.shape[0]
    if p.shape != (n, 2):
        raise FieldError(f'xy must have shape ({n}, 2), not {p.shape}')
    major, minor, angle = ellipse_axes(np.asarray(cov).reshape(n, 2, 2))
    sel = np.arange(n) if indices is None else np.asarray(indices, dtype=np.intp)
    stamp = ns_to_stamp(stamp_ns)
    life = Duration(sec=int(lifetime_s), nanosec=int((lifetime_s % 1.0) * 1e9))
    out = MarkerArray()
    clear = Marker()
    clear.header.stamp = stamp
    clear.header.frame_id = frame_id
    clear.action = Marker.DELETEALL
    out.markers.append(clear)
    # Gather the chosen rows once, as Python floats, then build the objects.
    rows = zip(sel.tolist(), ida[sel].tolist(), p[sel, 0].tolist(), p[sel, 1].tolist(),
               (2.0 * scale * major[sel]).tolist(), (2.0 * scale * minor[sel]).tolist(),
               angle[sel].tolist(), strict=True)
    for index, lid, x, y, dmaj, dmin, ang in rows:
        e = Marker()
        e.header.stamp = stamp
        e.header.frame_id = frame_id
        e.ns = f'{namespace}/ellipses'
        e.id = int(index)
        e.type = Marker.CYLINDER
        e.action = Marker.ADD
        e.pose.position.x, e.pose.position.y = x, y
        e.pose.orientation = yaw_to_quaternion(ang)
        e.scale.x, e.scale.y, e.scale.z = max(dmaj, 1e-3), max(dmin, 1e-3), 0.01
        e.color.r, e.color.g, e.color.b, e.color.a = 0.1, 0.4, 1.0, 0.5
        e.lifetime = life
        t = Marker()
        t.header = e.header
        t.ns = f'{namespace}/ids'
        t.id = e.id
        t.type = Marker.TEXT_VIEW_FACING
        t.action = Marker.ADD
        t.pose.position.x, t.pose.position.y, t.pose.position.z = x, y, 0.2
        t.pose.orientation.w = 1.0
        t.scale.z = 0.25
        t.color.r = t.color.g = t.color.b = t.color.a = 1.0
        t.text = str(lid) if lid >= 0 else f'#{index}'
        t.lifetime = life
        out.markers.append(e)
        out.markers.append(t)
    return out
