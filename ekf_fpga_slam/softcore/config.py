"""The soft-core's configuration, validated on construction (:class:`SoftCoreConfig`)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import OdometryNoise, SensorPose, range_bearing_noise
from ekf_fpga_slam.parameters import P
from ekf_fpga_slam.softcore.local_maps import LocalMapper

Array = npt.NDArray[np.float64]

TWO_PI = 2.0 * math.pi


@dataclass(frozen=True, kw_only=True)
class SoftCoreConfig:
    """Everything the soft-core needs, validated on construction.

    :ivar range_std: σ of a range at range 0 [m], > 0
    :ivar range_std_per_m: growth of the range σ with the range r, ≥ 0: the range variance is
        range_std² + (range_std_per_m · r)², so R(r) = diag(that, bearing_std²); r is the
        predicted range for an update (and for gating), the measured one for a new landmark;
        0 (the default) is the constant R = diag(range_std², bearing_std²)
    :ivar bearing_std: σ of a bearing [rad], > 0
    :ivar v_std: σ of each odometry sample's v over one odometry period T̄ [m/s], ≥ 0; the
        filter carries it as the density v_std²·T̄ (T̄ the median of recent odometry
        intervals, :class:`~ekf_fpga_slam.models.OdometryPeriod`)
    :ivar omega_std: σ of each odometry sample's ω over T̄ [rad/s], ≥ 0
    :ivar v_density: odometry noise density of v [m/s·√s], ≥ 0 (see
        :class:`~ekf_fpga_slam.models.OdometryNoise`; 0: none)
    :ivar omega_density: noise density of ω [rad/s·√s], ≥ 0
    :ivar v_density_per_v: noise density of v per unit of |v| [√s], ≥ 0
    :ivar omega_density_per_omega: noise density of ω per unit of |ω| [√s], ≥ 0
    :ivar landmark_noise_density: landmark random walk [m²/s], ≥ 0: every prediction over dt
        adds q·dt to each landmark coordinate's variance (``Predict.Qf``). 0 (the default)
        keeps landmarks static, as the textbook filter; a small q (stabilising noise) keeps
        a long float32 run's covariance positive definite against accumulated rounding
    :ivar sensor: the sensor's pose in the robot base frame
    :ivar init_x: initial x in ``map`` [m]
    :ivar init_y: initial y [m]
    :ivar init_yaw: initial yaw [rad]
    :ivar init_pos_std: σ of the initial x and y [m], ≥ 0
    :ivar init_yaw_std: σ of the initial yaw [rad], ≥ 0
    :ivar first_estimate_jacobians: linearise as the first-estimates Jacobian EKF (FEJ-EKF,
        Huang, Mourikis and Roumeliotis, ICRA 2008) instead of at the latest estimates: the
        measurement Jacobians H_v, H_f of an update at the robot's predicted pose of that
        frame and the landmark's first estimate (its mean at augmentation), and the motion
        Jacobian F with the last predicted pose in place of the updated one
        (F[0, 2] = −(ŷ' − ŷ⁻), F[1, 2] = x̂' − x̂⁻), so that the filter does not gain
        information about the unobservable global pose from its own linearisation; the
        innovations and gates still use the latest estimates. When true it is used whatever
        ``observability_constrained`` says
    :ivar observability_constrained: linearise as the observability-constrained EKF
        (OC-EKF, Huang, Mourikis and Roumeliotis, IJRR 2010): the motion Jacobian F as with
        first-estimate Jacobians, which carries the unobservable basis N (global translation
        and rotation) at the last predicted pose to the next one, and each update's H_v, H_f
        at the latest estimates, projected to the nearest Jacobians with H N = 0, N at the
        frame's predicted pose and the landmark's anchor (its augmentation estimate moved by
        the pose's correction since that prediction, the point the augmentation's Jacobian
        carries N to). The default; with both false the filter is the textbook EKF
    :ivar fej_max_shift: first-estimate (and observability-constrained) Jacobians hold
        only while the estimates stay near their linearisation points: a landmark whose mean
        has moved farther than this from its first estimate (anchor) is re-linearised there
        (its first estimate becomes its mean), and
        a prediction after an update that moved the pose farther than this uses the updated
        pose (the textbook F), so that a large correction (a loop closure) cannot enter F or
        H as if it were motion [m], > 0
    :ivar gate_confidence: χ² confidence of the association gate (2 dof), in (0, 1)
    :ivar new_landmark_confidence: an unassociated observation starts a landmark only when it is
        beyond this second, larger χ² threshold from every candidate; in (gate_confidence, 1)
    :ivar known_gate_confidence: χ² confidence (2 dof) of an innovation gate for observations
        with a known id: one farther than that from its landmark is not used (counted in
        ``rejected`` and ``known_gated``); 0.999 by default (real detectors give gross
        outliers); 0 uses every known-id observation, as the textbook filter
    :ivar tentative_hits: sightings a new landmark needs before it is augmented (k), ≥ 1;
        1 augments at the first sighting
    :ivar tentative_window: frames within which those k sightings must fall, ≥ tentative_hits
    :ivar tentative_mode: where tentative landmarks live: 'softcore' (held here, robot-centric,
        augmented at the k-th sighting from that sighting; the first k − 1 sightings are then
        applied as updates through the odometry since they were taken, see
        :func:`~ekf_fpga_slam.softcore.frame.deferred_updates`, so none is lost) or
        'provisional' (augmented at the first sighting and deleted again unless seen k times
        within the window; augmenting then deleting a landmark no update used leaves the rest
        of the state exactly as it was, so clutter costs nothing and no sighting is lost)
    :ivar delete_misses: delete a landmark after this many consecutive frames in which it was
        predicted well inside the field of view but nothing compatible was observed; 0 never
    :ivar delete_known: the deletion policy also applies to landmarks with a known id
    :ivar max_range: the sensor's range [m], > 0 (inf: unbounded, and nothing is ever
        considered in view for deletion)
    :ivar fov: the sensor's field of view [rad], in (0, 2π], centred on the sensor's x axis
    :ivar view_margin: margin [m] added to the candidate region and taken off the in-view
        region of the deletion policy, ≥ 0
    :ivar ambiguity_margin: nearest neighbour refuses a pair unless it beats every other gated
        candidate of its detection, and every other gated detection of its landmark, by this
        much in d², ≥ 0 (0: plain nearest neighbour; inf: only pairs unique within the gate)
    :ivar use_jcbb: associate by joint compatibility branch and bound instead of nearest neighbour
    :ivar jcbb_max_nodes: JCBB search budget per frame, ≥ 1
    :ivar grid_cell: cell of the spatial index [m], ≥ 0; 0 picks max_range / 2 (10 m if unbounded)
    :ivar start: 'reset' (the first request resets the accelerator to the initial pose) or
        'resume' (read the accelerator's state and carry on with its map); 'auto' is
        'reset' here (softcore_node resumes a crashed session from its snapshot instead of
        building a new core)
    :ivar max_predict_period: epoch prediction: the odometry samples between two frames are
        composed in the soft-core (μ_v, Σ_vv propagated locally, F = F_k⋯F_1,
        Q = Σ_i F_k⋯F_{i+1} Q_i (F_k⋯F_{i+1})ᵀ) and sent as one Predict with the next frame,
        or once this much time has been composed without a frame [s], ≥ 0; 0 sends every
        odometry sample's prediction on its own
    :ivar local_maps: ``mapping: local``: the closing rule of the local maps
        (:mod:`~ekf_fpga_slam.softcore.local_maps`; the accelerator must run with
        ``mapping: local``); None: one global map
    :ivar replay_log_limit: operations kept for re-sending after an accelerator restart
        while the accelerator reports no checkpoint (``checkpoint_seq`` 0 in this epoch):
        beyond this many the oldest are forgotten (counted in ``log_forgotten``) and a
        restart that needs them ends in a re-synchronisation. Once the accelerator
        checkpoints, the log is trimmed only to its ``checkpoint_seq`` and always reaches
        back to it, however long the run, ≥ 1
    """

    range_std: float
    bearing_std: float
    v_std: float
    omega_std: float
    range_std_per_m: float = P.range_std_per_m.default
    v_density: float = P.v_density.default
    omega_density: float = P.omega_density.default
    v_density_per_v: float = P.v_density_per_v.default
    omega_density_per_omega: float = P.omega_density_per_omega.default
    landmark_noise_density: float = P.landmark_noise_density.default
    first_estimate_jacobians: bool = P.first_estimate_jacobians.default
    observability_constrained: bool = P.observability_constrained.default
    fej_max_shift: float = P.fej_max_shift.default
    sensor: SensorPose = field(default_factory=lambda: SensorPose(
        P.sensor_x.default, P.sensor_y.default, P.sensor_yaw.default))
    init_x: float = P.init_x.default
    init_y: float = P.init_y.default
    init_yaw: float = P.init_yaw.default
    init_pos_std: float = P.init_pos_std.default
    init_yaw_std: float = P.init_yaw_std.default
    gate_confidence: float = P.gate_confidence.default
    new_landmark_confidence: float = P.new_landmark_confidence.default
    known_gate_confidence: float = P.known_gate_confidence.default
    tentative_hits: int = P.tentative_hits.default
    tentative_window: int = P.tentative_window.default
    tentative_mode: str = P.tentative_mode.default
    delete_misses: int = P.delete_misses.default
    delete_known: bool = P.delete_known.default
    max_range: float = math.inf     # the parameter max_range: 0 (unbounded) becomes inf
    fov: float = P.fov.default
    view_margin: float = P.view_margin.default
    ambiguity_margin: float = P.ambiguity_margin.default
    use_jcbb: bool = P.use_jcbb.default
    jcbb_max_nodes: int = P.jcbb_max_nodes.default
    grid_cell: float = P.grid_cell.default
    start: str = P.start.default
    replay_log_limit: int = 10_000
    max_predict_period: float = P.max_predict_period.default
    local_maps: LocalMapper | None = None

    def __post_init__(self) -> None:
        """Validate every field.

        :raises ConfigError: naming the first field out of its range
        """
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ('delete_known', 'use_jcbb', 'first_estimate_jacobians',
                          'observability_constrained'):
                if not isinstance(v, bool):
                    raise ConfigError(f'{f.name} must be a bool, not {v!r}')
            elif f.name in ('tentative_hits', 'tentative_window', 'delete_misses',
                            'jcbb_max_nodes', 'replay_log_limit'):
                if isinstance(v, bool) or not isinstance(v, int | np.integer):
                    raise ConfigError(f'{f.name} must be an integer, not {v!r}')
            elif f.name == 'sensor':
                if not isinstance(v, SensorPose):
                    raise ConfigError(f'sensor must be a SensorPose, not {v!r}')
                for c in (v.x, v.y, v.yaw):
                    if not math.isfinite(c):
                        raise ConfigError(f'sensor pose must be finite, not {v!r}')
            elif f.name == 'tentative_mode':
                if v not in ('softcore', 'provisional'):
                    raise ConfigError(f"tentative_mode must be 'softcore' or 'provisional', "
                                      f'not {v!r}')
            elif f.name == 'start':
                if v not in ('auto', 'reset', 'resume'):
                    raise ConfigError(f"start must be 'auto', 'reset' or 'resume', not {v!r}")
            elif f.name == 'local_maps':
                if v is not None and not isinstance(v, LocalMapper):
                    raise ConfigError(f'local_maps must be a LocalMapper or None, not {v!r}')
                if v is not None and self.start == 'resume':
                    raise ConfigError(f"start must be 'reset' with local maps (the global "
                                      f"map is not read back on resume), not {self.start!r}")
            elif isinstance(v, bool) or not isinstance(v, int | float):
                raise ConfigError(f'{f.name} must be a number, not {v!r}')
            elif math.isnan(v) or (math.isinf(v) and f.name not in ('max_range',
                                                                   'ambiguity_margin')):
                raise ConfigError(f'{f.name} must be finite, not {v!r}')
        positive = ('range_std', 'bearing_std', 'max_range', 'fej_max_shift')
        non_negative = ('max_predict_period', 'range_std_per_m', 'v_std', 'omega_std',
                        'v_density', 'omega_density',
                        'v_density_per_v', 'omega_density_per_omega',
                        'landmark_noise_density', 'init_pos_std',
                        'init_yaw_std', 'view_margin', 'grid_cell', 'delete_misses',
                        'ambiguity_margin')
        for name in positive:
            if not getattr(self, name) > 0:
                raise ConfigError(f'{name} must be > 0, not {getattr(self, name)!r}')
        for name in non_negative:
            if not getattr(self, name) >= 0:
                raise ConfigError(f'{name} must be >= 0, not {getattr(self, name)!r}')
        if not 0.0 < self.gate_confidence < 1.0:
            raise ConfigError(f'gate_confidence must be in (0, 1), not {self.gate_confidence!r}')
        if not 0.0 <= self.known_gate_confidence < 1.0:
            raise ConfigError(f'known_gate_confidence must be in [0, 1), not '
                              f'{self.known_gate_confidence!r}')
        if not self.gate_confidence < self.new_landmark_confidence < 1.0:
            raise ConfigError(f'new_landmark_confidence must be in (gate_confidence = '
                              f'{self.gate_confidence}, 1), not {self.new_landmark_confidence!r}')
        if self.tentative_hits < 1:
            raise ConfigError(f'tentative_hits must be >= 1, not {self.tentative_hits!r}')
        if self.tentative_window < self.tentative_hits:
            raise ConfigError(f'tentative_window must be >= tentative_hits = '
                              f'{self.tentative_hits}, not {self.tentative_window!r}')
        if self.replay_log_limit < 1:
            raise ConfigError(f'replay_log_limit must be >= 1, not {self.replay_log_limit!r}')
        if self.jcbb_max_nodes < 1:
            raise ConfigError(f'jcbb_max_nodes must be >= 1, not {self.jcbb_max_nodes!r}')
        if not 0.0 < self.fov <= TWO_PI:
            raise ConfigError(f'fov must be in (0, 2π], not {self.fov!r}')

    @property
    def constrained(self) -> bool:
        """Whether the observability-constrained linearisation is in effect.

        First-estimate Jacobians take its place when both are set.
        """
        return self.observability_constrained and not self.first_estimate_jacobians

    @property
    def R(self) -> Array:
        """Measurement noise at range 0, diag(range_std², bearing_std²) (2, 2)."""
        return np.diag([self.range_std ** 2, self.bearing_std ** 2])

    @property
    def odometry_noise(self) -> OdometryNoise:
        """The odometry noise model (per-sample and density terms)."""
        return OdometryNoise(self.v_std, self.omega_std, self.v_density, self.omega_density,
                             self.v_density_per_v, self.omega_density_per_omega)

    def R_at(self, ranges: npt.ArrayLike) -> Array:
        """Return the measurement noise R(r) for each range.

        :param ranges: ranges r [m], any shape (...)
        :return: R(r) = diag(range_std² + (range_std_per_m · r)², bearing_std²), (..., 2, 2)
        """
        return range_bearing_noise(ranges, self.range_std, self.range_std_per_m,
                                   self.bearing_std)

    @property
    def mu_v0(self) -> Array:
        """Initial pose (3,)."""
        return np.array([self.init_x, self.init_y, self.init_yaw], dtype=np.float64)

    @property
    def Sigma_vv0(self) -> Array:
        """Initial pose covariance (3, 3)."""
        return np.diag([self.init_pos_std ** 2, self.init_pos_std ** 2, self.init_yaw_std ** 2])

    @property
    def cell(self) -> float:
        """The spatial index's cell edge [m]."""
        if self.grid_cell > 0.0:
            return self.grid_cell
        return self.max_range / 2.0 if math.isfinite(self.max_range) else 10.0
