"""The soft-core's models: motion model α, measurement model γ, and its inverse.

Pure numpy, float64, no rclpy. State conventions (REP-103): the robot pose is
x_v = (x, y, θ) in ``map``; a landmark is (l_x, l_y); a measurement is z = (range, bearing)
with the bearing counter-clockwise positive in the sensor frame. The sensor is mounted
at (s_x, s_y, s_ψ) in the robot base frame.
"""
from __future__ import annotations

import math
import statistics
from collections import deque
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ModelError

Array = npt.NDArray[np.float64]

#: Robot state size r: the pose (x, y, θ).
R_DIM = 3
#: Landmark state size s: (l_x, l_y).
S_DIM = 2

#: Below this |φ| = |ω·dt| the sinc-like terms use their Taylor series.
SMALL_ANGLE = 1e-4


def wrap_angle(a: float) -> float:
    """Wrap an angle to [−π, π).

    :param a: angle [rad]
    :return: the equivalent angle in [−π, π)
    """
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def wrap_angles(a: Array) -> Array:
    """Wrap an array of angles to [−π, π) element-wise.

    :param a: angles [rad]
    :return: the equivalent angles in [−π, π)
    """
    return np.asarray((np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi, dtype=np.float64)


def se2_compose(a: Array, b: Array) -> Array:
    """Return a ⊕ b for poses (…, 3): b expressed in a's frame, taken to a's parent frame.

    :param a: poses (…, 3)
    :param b: poses (…, 3) (broadcast against a)
    :return: the composed poses (…, 3), angle not wrapped
    """
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    out[..., 1] = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    out[..., 2] = a[..., 2] + b[..., 2]
    return out


def se2_inverse(a: Array) -> Array:
    """Return ⊖a for poses (…, 3), so that a ⊕ ⊖a = 0.

    :param a: poses (…, 3)
    :return: the inverses (…, 3)
    """
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    out = np.empty(a.shape)
    out[..., 0] = -c * a[..., 0] - s * a[..., 1]
    out[..., 1] = s * a[..., 0] - c * a[..., 1]
    out[..., 2] = -a[..., 2]
    return out


def angle_diff(a: float, b: float) -> float:
    """Return the wrap-safe difference a − b in [−π, π).

    :param a: first angle [rad]
    :param b: second angle [rad]
    :return: a − b wrapped to [−π, π)
    """
    return wrap_angle(a - b)


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    """Return the yaw of a quaternion: its rotation about z (REP-103).

    Exact for any non-zero quaternion, normalised or not: yaw = atan2(2(wz + xy),
    w² + x² − y² − z²). The caller checks that the quaternion is finite and non-zero.

    :param x: quaternion x
    :param y: quaternion y
    :param z: quaternion z
    :param w: quaternion w
    :return: yaw in [−π, π)
    """
    return wrap_angle(math.atan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z))


def quaternion_tilt(x: float, y: float, z: float, w: float) -> float:
    """Return the angle between a rotation's z axis and the parent's z axis.

    Zero for a rotation about z alone (a planar pose); roll and pitch make it grow.

    :param x: quaternion x
    :param y: quaternion y
    :param z: quaternion z
    :param w: quaternion w
    :return: tilt in [0, π] [rad]
    """
    n = x * x + y * y + z * z + w * w
    cos_tilt = 1.0 - 2.0 * (x * x + y * y) / n      # the (2, 2) entry of the rotation matrix
    return math.acos(max(-1.0, min(1.0, cos_tilt)))


def _sinc_terms(phi: float) -> tuple[float, float, float, float]:
    """Return s1 = sin φ/φ, c1 = (1 − cos φ)/φ and their derivatives, smooth at φ = 0."""
    if abs(phi) < SMALL_ANGLE:
        p2 = phi * phi
        s1 = 1.0 - p2 / 6.0 + p2 * p2 / 120.0
        c1 = phi / 2.0 - phi * p2 / 24.0 + phi * p2 * p2 / 720.0
        ds1 = -phi / 3.0 + phi * p2 / 30.0
        dc1 = 0.5 - p2 / 8.0 + p2 * p2 / 144.0
    else:
        s, c = math.sin(phi), math.cos(phi)
        s1 = s / phi
        c1 = (1.0 - c) / phi
        ds1 = (phi * c - s) / (phi * phi)
        dc1 = (phi * s - (1.0 - c)) / (phi * phi)
    return s1, c1, ds1, dc1


@dataclass(frozen=True)
class MotionResult:
    """The motion model's prediction and Jacobians for one odometry interval.

    :ivar mu_v: predicted pose (3,)
    :ivar F: ∂α/∂x_v (3, 3)
    :ivar G: ∂α/∂u (3, 2), u = (v, ω)
    :ivar Q: process noise (3, 3): G M Gᵀ from :func:`motion_model`, the integrated
        densities from :meth:`OdometryNoise.motion`
    """

    mu_v: Array
    F: Array
    G: Array
    Q: Array


def _check_finite(name: str, *values: float) -> None:
    for v in values:
        if not math.isfinite(v):
            raise ModelError(f'{name} must be finite, not {v!r}')


def motion_model(mu_v: Array, v: float, omega: float, dt: float,
                 v_std: float = 0.0, omega_std: float = 0.0) -> MotionResult:
    """Apply the velocity motion model α for (v, ω) held over dt (Thrun's model).

    Correct as ω → 0 (series expansion) and for dt = 0 (identity, no noise).

    :param mu_v: pose (x, y, θ) before the interval
    :param v: linear velocity [m/s]
    :param omega: angular velocity [rad/s]
    :param dt: interval length [s], ≥ 0
    :param v_std: standard deviation of v [m/s]
    :param omega_std: standard deviation of ω [rad/s]
    :return: the predicted pose, F, G and Q = G diag(v_std², ω_std²) Gᵀ
    :raises ModelError: if dt < 0, a std is negative, or an input is not finite
    """
    _check_finite('v, omega and dt', v, omega, dt)
    if dt < 0.0:
        raise ModelError(f'dt must be >= 0, not {dt!r}')
    if v_std < 0.0 or omega_std < 0.0:
        raise ModelError(f'v_std and omega_std must be >= 0, not {v_std!r}, {omega_std!r}')
    x, y, th = (float(c) for c in mu_v)
    _check_finite('mu_v', x, y, th)
    phi = omega * dt
    s1, c1, ds1, dc1 = _sinc_terms(phi)
    ct, st = math.cos(th), math.sin(th)
    d = v * dt
    dx = d * (ct * s1 - st * c1)
    dy = d * (st * s1 + ct * c1)
    new = np.array([x + dx, y + dy, wrap_angle(th + phi)], dtype=np.float64)
    F = np.eye(3)
    F[0, 2] = -dy
    F[1, 2] = dx
    G = np.zeros((3, 2))
    G[0, 0] = dt * (ct * s1 - st * c1)
    G[1, 0] = dt * (st * s1 + ct * c1)
    G[0, 1] = d * dt * (ct * ds1 - st * dc1)
    G[1, 1] = d * dt * (st * ds1 + ct * dc1)
    G[2, 1] = dt
    M = np.diag([v_std * v_std, omega_std * omega_std])
    Q = G @ M @ G.T
    return MotionResult(new, F, G, Q)


def first_estimate_F(F: Array, mu_next: Array, lin: Array) -> Array:
    """Return the motion Jacobian of the first-estimates Jacobian EKF (FEJ-EKF).

    The textbook F = ∂α/∂x_v at the updated pose x̂ has F[0, 2] = −(ŷ' − ŷ), F[1, 2] =
    x̂' − x̂; FEJ takes the last predicted pose x̂⁻ in place of x̂ (Huang, Mourikis and
    Roumeliotis, ICRA 2008). It is also the OC-EKF's: the one F that carries the
    unobservable basis at x̂⁻ to the one at x̂' (:func:`unobservable_basis`).

    :param F: the textbook F (3, 3)
    :param mu_next: the predicted pose x̂' (3,)
    :param lin: the last predicted pose x̂⁻ (3,)
    :return: a new F (3, 3)
    """
    out = np.array(F, dtype=np.float64)
    out[0, 2] = -(float(mu_next[1]) - float(lin[1]))
    out[1, 2] = float(mu_next[0]) - float(lin[0])
    return out


def unobservable_basis(pose: Array, landmark: Array) -> Array:
    """Return a basis of the unobservable directions of 2-D SLAM over one pose and landmark.

    The range-bearing measurements and the motion do not change when the robot and the map
    are translated or rotated together: the columns span global translation along x and y
    and rotation about the robot's position, over the rows (x, y, θ, f_x, f_y). Any basis
    of that span gives the same projector; rotating about the robot keeps it well
    conditioned far from the origin.

    :param pose: the robot pose the basis is taken at (3,)
    :param landmark: the landmark position it is taken at (2,)
    :return: N (5, 3)
    """
    N = np.zeros((5, 3))
    N[[0, 3], 0] = 1.0
    N[[1, 4], 1] = 1.0
    N[2, 2] = 1.0
    N[3, 2] = -(float(landmark[1]) - float(pose[1]))
    N[4, 2] = float(landmark[0]) - float(pose[0])
    return N


def observability_constrained_H(Hv: Array, Hf: Array, pose: Array,
                                landmark: Array) -> tuple[Array, Array]:
    """Return the measurement Jacobians of the observability-constrained EKF (OC-EKF).

    The nearest Jacobian (Frobenius norm, over the non-zero blocks H = [H_v H_f]) that
    leaves the unobservable directions N (:func:`unobservable_basis`) unobserved:
    H* = H − H N (NᵀN)⁻¹ Nᵀ, so H* N = 0 (Huang, Mourikis and Roumeliotis, IJRR 2010;
    the minimum-norm form of Hesch et al., IEEE T-RO 2014). N is taken at the point the
    motion Jacobians carry the basis to (the last predicted pose, the landmark's anchor).

    :param Hv: ∂γ/∂x_v at the current estimates (2, 3)
    :param Hf: ∂γ/∂f at the current estimates (2, 2)
    :param pose: the robot pose of the basis (3,)
    :param landmark: the landmark position of the basis (2,)
    :return: (H_v*, H_f*), new arrays (2, 3) and (2, 2)
    """
    Q, _ = np.linalg.qr(unobservable_basis(pose, landmark))
    H = np.hstack([np.asarray(Hv, dtype=np.float64), np.asarray(Hf, dtype=np.float64)])
    H = H - (H @ Q) @ Q.T
    return np.array(H[:, :3]), np.array(H[:, 3:])


def range_bearing_noise(ranges: npt.ArrayLike, range_std: float, range_std_per_m: float,
                        bearing_std: float) -> Array:
    """Return R(r) = diag(range_std² + (range_std_per_m · r)², bearing_std²) for each range.

    :param ranges: ranges r [m], any shape (...)
    :param range_std: σ of a range at range 0 [m]
    :param range_std_per_m: growth of that σ per metre of range
    :param bearing_std: σ of a bearing [rad]
    :return: R (..., 2, 2)
    """
    r = np.asarray(ranges, dtype=np.float64)
    out = np.zeros((*r.shape, 2, 2))
    out[..., 0, 0] = range_std ** 2 + (range_std_per_m * r) ** 2
    out[..., 1, 1] = bearing_std ** 2
    return out


#: Gauss–Legendre nodes per panel of the process-noise integral (:func:`process_noise`).
PROCESS_NOISE_NODES = 8
#: The largest turn |ω·dt| of one panel [rad]: the integrand is a trigonometric polynomial
#: of frequency ≤ 2ω, which 8 nodes integrate to rounding over a turn of 1 rad.
PROCESS_NOISE_PANEL = 1.0
_GL_X, _GL_W = np.polynomial.legendre.leggauss(PROCESS_NOISE_NODES)


def process_noise(theta: float, v: float, omega: float, dt: float, q_v: float,
                  q_omega: float) -> Array:
    """Return the process noise of white noise densities on (v, ω) over one interval.

    The continuous model ẋ = v cos θ, ẏ = v sin θ, θ̇ = ω with (v, ω) disturbed by white
    noise of densities diag(q_v, q_ω), linearised along the arc of (v, ω) held from heading
    θ, gives Q(dt) = ∫₀^dt Φ(dt, τ) B(τ) diag(q_v, q_ω) B(τ)ᵀ Φ(dt, τ)ᵀ dτ with
    B(τ) = [[cos θ_τ, 0], [sin θ_τ, 0], [0, 1]] and Φ(dt, τ) = I + (the displacement from
    τ to dt) in column θ, the motion Jacobian F of the rest of the interval. Hence
    Q(0, T) = F(t, T) Q(0, t) F(t, T)ᵀ + Q(t, T) for any split t: the noise of an interval
    is the same however many predictions it is cut into. Computed by Gauss–Legendre
    quadrature on panels of turn ≤ :data:`PROCESS_NOISE_PANEL` (exact to rounding; smooth
    as ω → 0).

    :param theta: heading at the start of the interval [rad]
    :param v: linear velocity [m/s]
    :param omega: angular velocity [rad/s]
    :param dt: interval length [s], ≥ 0
    :param q_v: noise density of v [m²/s], ≥ 0
    :param q_omega: noise density of ω [rad²/s], ≥ 0
    :return: Q (3, 3), symmetric positive semi-definite; 0 for dt = 0
    :raises ModelError: if an input is not finite, dt < 0 or a density is negative
    """
    _check_finite('theta, v, omega, dt, q_v and q_omega', theta, v, omega, dt, q_v, q_omega)
    if dt < 0.0:
        raise ModelError(f'dt must be >= 0, not {dt!r}')
    if q_v < 0.0 or q_omega < 0.0:
        raise ModelError(f'q_v and q_omega must be >= 0, not {q_v!r}, {q_omega!r}')
    if dt == 0.0 or (q_v == 0.0 and q_omega == 0.0):
        return np.zeros((3, 3))
    panels = max(1, math.ceil(abs(omega * dt) / PROCESS_NOISE_PANEL))
    h = dt / panels
    tau = (np.arange(panels)[:, None] * h + 0.5 * h * (_GL_X + 1.0)[None, :]).ravel()
    w = np.tile(0.5 * h * _GL_W, panels)
    tau = np.append(tau, dt)

    phi = omega * tau
    s1 = np.sinc(phi / math.pi)                            # sin φ / φ
    c1 = 0.5 * phi * np.sinc(phi / (2.0 * math.pi)) ** 2   # (1 − cos φ) / φ
    ct, st = math.cos(theta), math.sin(theta)
    px = v * tau * (ct * s1 - st * c1)
    py = v * tau * (st * s1 + ct * c1)
    th = theta + phi[:-1]
    a = np.stack([np.cos(th), np.sin(th), np.zeros_like(th)])
    b = np.stack([-(py[-1] - py[:-1]), px[-1] - px[:-1], np.ones_like(th)])
    Q = q_v * (a * w) @ a.T + q_omega * (b * w) @ b.T
    return np.asarray(0.5 * (Q + Q.T), dtype=np.float64)


@dataclass(frozen=True)
class OdometryNoise:
    """The noise of odometry (v, ω), carried as white noise densities on (v, ω).

    Each odometry sample's error is white noise of σ ``v_std`` (``omega_std``) held over one
    odometry period T̄ (:class:`OdometryPeriod`); the filter carries it as the density
    v_std²·T̄ (the same variance v_std²·T̄² of the distance over one period), plus densities
    that do not depend on the sampling (constant, and proportional to the speed):

    q_v = v_std²·T̄ + v_density² + (v_density_per_v · v)²
    q_ω = omega_std²·T̄ + omega_density² + (omega_density_per_omega · ω)²

    and Q(dt) is their integral along the arc (:func:`process_noise`). An interval's noise
    then grows with its length only: it is the same whether frames split it or not.

    :ivar v_std: σ of each sample's v at the odometry period [m/s], ≥ 0
    :ivar omega_std: σ of each sample's ω at the odometry period [rad/s], ≥ 0
    :ivar v_density: constant density of v [m/s·√s], ≥ 0
    :ivar omega_density: constant density of ω [rad/s·√s], ≥ 0
    :ivar v_density_per_v: density of v per unit of |v| [√s], ≥ 0
    :ivar omega_density_per_omega: density of ω per unit of |ω| [√s], ≥ 0
    """

    v_std: float = 0.0
    omega_std: float = 0.0
    v_density: float = 0.0
    omega_density: float = 0.0
    v_density_per_v: float = 0.0
    omega_density_per_omega: float = 0.0

    def __post_init__(self) -> None:
        """Validate.

        :raises ModelError: naming a value that is negative or not finite
        """
        for name, value in vars(self).items():
            if not (math.isfinite(value) and value >= 0.0):
                raise ModelError(f'{name} must be finite and >= 0, not {value!r}')

    def densities(self, v: float, omega: float, period: float) -> tuple[float, float]:
        """Return the densities (q_v, q_ω) for (v, ω) at odometry period T̄.

        :param v: linear velocity [m/s]
        :param omega: angular velocity [rad/s]
        :param period: the odometry period T̄ [s], ≥ 0
        :return: (q_v [m²/s], q_ω [rad²/s])
        :raises ModelError: if the period is negative or not finite
        """
        if not (math.isfinite(period) and period >= 0.0):
            raise ModelError(f'period must be finite and >= 0, not {period!r}')
        return (self.v_std ** 2 * period + self.v_density ** 2
                + (self.v_density_per_v * v) ** 2,
                self.omega_std ** 2 * period + self.omega_density ** 2
                + (self.omega_density_per_omega * omega) ** 2)

    def motion(self, mu_v: Array, v: float, omega: float, dt: float,
               period: float) -> MotionResult:
        """Predict over dt with (v, ω) held: α, its Jacobians and this model's Q.

        :param mu_v: pose (x, y, θ) before the interval
        :param v: linear velocity [m/s]
        :param omega: angular velocity [rad/s]
        :param dt: interval [s], ≥ 0
        :param period: the odometry period T̄ [s], ≥ 0
        :return: :func:`motion_model`'s result with Q = :func:`process_noise`
        :raises ModelError: on a negative dt or period, or an input that is not finite
        """
        m = motion_model(mu_v, v, omega, dt)
        q_v, q_w = self.densities(v, omega, period)
        return replace(m, Q=process_noise(float(mu_v[2]), v, omega, dt, q_v, q_w))


class OdometryPeriod:
    """A running estimate T̄ of the odometry period, robust to jitter, gaps and repeats.

    T̄ is the median of the last :attr:`window` positive intervals between consecutive
    odometry stamps (stamps repeated by the source are not intervals). Used by the filters
    (:meth:`OdometryNoise.motion`) and by noise fitting, so both read ``v_std`` alike.

    :param window: intervals kept, ≥ 1
    :raises ModelError: if window < 1
    """

    #: Intervals kept by default.
    WINDOW = 25

    def __init__(self, window: int = WINDOW) -> None:
        """Start with no interval seen."""
        if isinstance(window, bool) or not isinstance(window, int) or window < 1:
            raise ModelError(f'window must be an integer >= 1, not {window!r}')
        self.window = window
        self._last: int | None = None
        self._intervals: deque[float] = deque(maxlen=window)

    def observe(self, stamp_ns: int) -> None:
        """Take an odometry stamp.

        :param stamp_ns: the sample's stamp [ns]
        """
        if self._last is not None and stamp_ns > self._last:
            self._intervals.append((stamp_ns - self._last) * 1e-9)
        self._last = stamp_ns if self._last is None else max(self._last, stamp_ns)

    def period(self, fallback: float) -> float:
        """Return T̄, or ``fallback`` before any positive interval was seen.

        :param fallback: the value to use before the first interval [s]
        :return: T̄ [s]
        """
        return statistics.median(self._intervals) if self._intervals else fallback

    def reset(self) -> None:
        """Forget every stamp (as at start-up)."""
        self._last = None
        self._intervals.clear()


def odometry_periods(stamps_ns: npt.ArrayLike, window: int = OdometryPeriod.WINDOW,
                     fallback: float = 0.0) -> Array:
    """Return the T̄ a filter uses over each odometry interval of a series.

    Interval k runs from stamp k to stamp k + 1; its T̄ is :class:`OdometryPeriod`'s
    estimate after stamps 0..k (the filters update it once the interval is predicted).

    :param stamps_ns: odometry stamps [ns], non-decreasing
    :param window: intervals kept
    :param fallback: T̄ before the first positive interval [s]
    :return: T̄ per interval (n − 1,) [s]
    """
    est = OdometryPeriod(window)
    s = np.asarray(stamps_ns, dtype=np.int64).tolist()
    out = np.empty(max(len(s) - 1, 0))
    for k in range(len(s) - 1):
        est.observe(s[k])
        out[k] = est.period(fallback if fallback > 0.0 else (s[k + 1] - s[k]) * 1e-9)
    return out


@dataclass(frozen=True)
class SensorPose:
    """The sensor's pose in the robot base frame.

    :ivar x: forward offset [m]
    :ivar y: left offset [m]
    :ivar yaw: yaw offset [rad]
    """

    x: float = 0.0
    y: float = 0.0
    yaw: float = 0.0


def _sensor_in_map(mu_v: Array, sensor: SensorPose) -> tuple[float, float, float, float, float]:
    """Return the sensor position (xs, ys), heading θs and ∂(xs, ys)/∂θ."""
    x, y, th = (float(c) for c in mu_v[:3])
    ct, st = math.cos(th), math.sin(th)
    xs = x + ct * sensor.x - st * sensor.y
    ys = y + st * sensor.x + ct * sensor.y
    dxs = -st * sensor.x - ct * sensor.y
    dys = ct * sensor.x - st * sensor.y
    return xs, ys, th + sensor.yaw, dxs, dys


@dataclass(frozen=True)
class MeasurementResult:
    """The measurement model's prediction and Jacobians.

    :ivar z: predicted (range, bearing) (2,)
    :ivar Hv: ∂γ/∂x_v (2, 3)
    :ivar Hf: ∂γ/∂l (2, 2)
    """

    z: Array
    Hv: Array
    Hf: Array


def measurement_model(mu_v: Array, landmark: Array,
                      sensor: SensorPose = SensorPose()) -> MeasurementResult:
    """Predict the range-bearing measurement γ(x_v, l) and its Jacobians.

    :param mu_v: robot pose (x, y, θ)
    :param landmark: landmark position (l_x, l_y)
    :param sensor: the sensor's mounting pose
    :return: z_pred, H_v and H_f
    :raises ModelError: if the landmark coincides with the sensor (range 0)
    """
    xs, ys, ths, dxs, dys = _sensor_in_map(mu_v, sensor)
    dx = float(landmark[0]) - xs
    dy = float(landmark[1]) - ys
    q = dx * dx + dy * dy
    if not q > 1e-18:
        raise ModelError(f'landmark must not coincide with the sensor, range^2 = {q!r}')
    r = math.sqrt(q)
    z = np.array([r, wrap_angle(math.atan2(dy, dx) - ths)])
    Hf = np.array([[dx / r, dy / r], [-dy / q, dx / q]])
    Hv = np.array([
        [-dx / r, -dy / r, -(dx * dxs + dy * dys) / r],
        [dy / q, -dx / q, (dy * dxs - dx * dys) / q - 1.0],
    ])
    return MeasurementResult(z, Hv, Hf)


@dataclass(frozen=True)
class InverseResult:
    """A landmark initialised from one measurement, with its Jacobians.

    :ivar landmark: (l_x, l_y) (2,)
    :ivar Gv: ∂l/∂x_v (2, 3)
    :ivar Gz: ∂l/∂z (2, 2)
    """

    landmark: Array
    Gv: Array
    Gz: Array


def inverse_measurement(mu_v: Array, z: Array,
                        sensor: SensorPose = SensorPose()) -> InverseResult:
    """Initialise a landmark from a range-bearing measurement (γ⁻¹).

    :param mu_v: robot pose (x, y, θ)
    :param z: measurement (range, bearing)
    :param sensor: the sensor's mounting pose
    :return: the landmark position and its Jacobians w.r.t. pose and measurement
    :raises ModelError: if the range is negative or not finite
    """
    r, b = float(z[0]), float(z[1])
    _check_finite('z', r, b)
    if r < 0.0:
        raise ModelError(f'range must be >= 0, not {r!r}')
    xs, ys, ths, dxs, dys = _sensor_in_map(mu_v, sensor)
    a = ths + b
    ca, sa = math.cos(a), math.sin(a)
    landmark = np.array([xs + r * ca, ys + r * sa])
    Gv = np.array([[1.0, 0.0, dxs - r * sa], [0.0, 1.0, dys + r * ca]])
    Gz = np.array([[ca, -r * sa], [sa, r * ca]])
    return InverseResult(landmark, Gv, Gz)


def innovation(z: Array, z_pred: Array) -> Array:
    """Return ν = z − z_pred with the bearing difference wrapped (10).

    :param z: measured (range, bearing)
    :param z_pred: predicted (range, bearing)
    :return: ν (2,)
    """
    return np.array([float(z[0]) - float(z_pred[0]), angle_diff(float(z[1]), float(z_pred[1]))])
