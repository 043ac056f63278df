"""The soft-core's models: motion model α, measurement model γ, and its inverse.

Pure numpy, float64, no rclpy. State conventions (REP-103): the robot pose is
x_v = (x, y, θ) in ``map``; a landmark is (l_x, l_y); a measurement is z = (range, bearing)
with the bearing counter-clockwise positive in the sensor frame. The sensor is mounted
at (s_x, s_y, s_ψ) in the robot base frame.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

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
    :ivar Q: process noise G M Gᵀ (3, 3)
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
    Roumeliotis, ICRA 2008).

    :param F: the textbook F (3, 3)
    :param mu_next: the predicted pose x̂' (3,)
    :param lin: the last predicted pose x̂⁻ (3,)
    :return: a new F (3, 3)
    """
    out = np.array(F, dtype=np.float64)
    out[0, 2] = -(float(mu_next[1]) - float(lin[1]))
    out[1, 2] = float(mu_next[0]) - float(lin[0])
    return out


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


@dataclass(frozen=True)
class OdometryNoise:
    """The noise of odometry (v, ω) held over one prediction interval of length dt.

    Two terms per input: white noise of each odometry sample (``v_std``, ``omega_std``, held
    over the sample's interval: the interface's M = diag(v_std², omega_std²)), and a noise
    density (σ² per second, constant plus proportional to the commanded speed) whose effect
    grows with the interval's length only, not with how often odometry is sampled:

    σ_v² = v_std² + (v_density² + (v_density_per_v · v)²) / dt
    σ_ω² = omega_std² + (omega_density² + (omega_density_per_omega · ω)²) / dt

    so that Q = G diag(σ_v², σ_ω²) Gᵀ (G ∝ dt) grows as dt for the density terms. With the
    density terms 0 (the default) this is the interface's per-sample model.

    :ivar v_std: σ of each sample's v [m/s], ≥ 0
    :ivar omega_std: σ of each sample's ω [rad/s], ≥ 0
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

    def stds(self, v: float, omega: float, dt: float) -> tuple[float, float]:
        """Return σ_v and σ_ω for (v, ω) held over dt.

        :param v: linear velocity [m/s]
        :param omega: angular velocity [rad/s]
        :param dt: interval [s]; ≤ 0 gives (0, 0) (no motion, no noise)
        :return: (σ_v, σ_ω)
        """
        if not dt > 0.0:
            return 0.0, 0.0
        rv = self.v_density ** 2 + (self.v_density_per_v * v) ** 2
        rw = self.omega_density ** 2 + (self.omega_density_per_omega * omega) ** 2
        return (math.sqrt(self.v_std ** 2 + rv / dt),
                math.sqrt(self.omega_std ** 2 + rw / dt))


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
