"""The soft-core's pure logic: a driver-agnostic state machine over the offload protocol.

The soft-core is the paper's embedded processor. It takes odometry and landmark frames, runs
the motion model α and the measurement model γ (:mod:`ekf_fpga_slam.models`), associates
observations with landmarks (:mod:`ekf_fpga_slam.softcore.association`) and sends the
accelerator one :class:`~ekf_fpga_slam.protocol.Request` at a time, consuming each
:class:`~ekf_fpga_slam.protocol.Reply` before the next. It never holds the covariance: only
what the replies give it (μ_v, Σ_vv, the μ_fi and marginal blocks it asked for), its id → index
map, tentative landmarks, the queued inputs and the one request awaiting its reply.

Driving it::

    core.on_odom(stamp_ns, v, omega)          # queue inputs (stamps must not go back)
    core.on_frame(stamp_ns, xyz, ids)
    while (req := core.next_request()) is not None:
        core.on_reply(accelerator.handle(req))  # or publish req, call on_reply when it comes

Semantics. Odometry k holds (v, ω) from its stamp to the next odometry stamp: every later input
first predicts over the time elapsed since the last prediction with the held (v, ω)
(Thrun's velocity model; the odometry noise carried as densities on (v, ω) and Q their
integral over the predicted interval, so a sample's noise does not depend on how frames
split its interval: :class:`~ekf_fpga_slam.models.OdometryNoise`); dt = 0 predicts
nothing. A frame at t then, in this order: predicts to t, reading back the candidate
landmarks (``read``, with ``marginals`` when association needs them); associates; updates
(one Update per pair, each built from the μ_v and μ_fi of the previous reply: the next pair's
landmark is in the current request's ``read``); augments new landmarks (known unseen ids and
promoted tentative ones); deletes landmarks that keep being predicted in view but are never
seen (descending index order, following the store's swap-last compaction).
"""
from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Generator
from dataclasses import dataclass, field, fields, replace

import numpy as np
import numpy.typing as npt

from ekf_fpga_slam.errors import (
    ConfigError,
    DesyncError,
    ModelError,
    ProtocolError,
    StampOrderError,
    StateError,
)
from ekf_fpga_slam.models import (
    MotionResult,
    OdometryNoise,
    OdometryPeriod,
    SensorPose,
    first_estimate_F,
    innovation,
    inverse_measurement,
    measurement_model,
    range_bearing_noise,
    se2_compose,
)
from ekf_fpga_slam.protocol import (
    Augment,
    Delete,
    Operation,
    Predict,
    Read,
    Reply,
    Request,
    Reset,
    Status,
    Update,
)
from ekf_fpga_slam.softcore.association import (
    Association,
    associate,
    chi2_gate,
    innovation_covariances,
    mahalanobis,
    nearest_neighbour,
    predict_measurements,
)
from ekf_fpga_slam.softcore.landmarks import (
    LandmarkTable,
    TentativeSet,
    compose_jacobians,
)

Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

TWO_PI = 2.0 * math.pi
_APPLIED = (Status.OK,)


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
        innovations and gates still use the latest estimates. False (the default) is the
        textbook EKF of the interface
    :ivar fej_max_shift: first-estimate Jacobians hold only while the estimates stay near
        their linearisation points: a landmark whose mean has moved farther than this from
        its first estimate is re-linearised there (its first estimate becomes its mean), and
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
        ``SoftCore._deferred_updates``, so none is lost) or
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
        'resume' (read the accelerator's state and carry on with its map)
    :ivar max_predict_period: epoch prediction: the odometry samples between two frames are
        composed in the soft-core (μ_v, Σ_vv propagated locally, F = F_k⋯F_1,
        Q = Σ_i F_k⋯F_{i+1} Q_i (F_k⋯F_{i+1})ᵀ) and sent as one Predict with the next frame,
        or once this much time has been composed without a frame [s], ≥ 0; 0 sends every
        odometry sample's prediction on its own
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
    range_std_per_m: float = 0.0
    v_density: float = 0.0
    omega_density: float = 0.0
    v_density_per_v: float = 0.0
    omega_density_per_omega: float = 0.0
    landmark_noise_density: float = 0.0
    first_estimate_jacobians: bool = False
    fej_max_shift: float = 5.0
    sensor: SensorPose = field(default_factory=SensorPose)
    init_x: float = 0.0
    init_y: float = 0.0
    init_yaw: float = 0.0
    init_pos_std: float = 0.001
    init_yaw_std: float = 0.001
    gate_confidence: float = 0.99
    new_landmark_confidence: float = 0.9999
    known_gate_confidence: float = 0.999
    tentative_hits: int = 2
    tentative_window: int = 5
    tentative_mode: str = 'softcore'
    delete_misses: int = 10
    delete_known: bool = False
    max_range: float = math.inf
    fov: float = TWO_PI
    view_margin: float = 0.5
    ambiguity_margin: float = 0.0
    use_jcbb: bool = False
    jcbb_max_nodes: int = 10000
    grid_cell: float = 0.0
    start: str = 'reset'
    replay_log_limit: int = 10_000
    max_predict_period: float = 0.1

    def __post_init__(self) -> None:
        """Validate every field.

        :raises ConfigError: naming the first field out of its range
        """
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ('delete_known', 'use_jcbb', 'first_estimate_jacobians'):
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
                if v not in ('reset', 'resume'):
                    raise ConfigError(f"start must be 'reset' or 'resume', not {v!r}")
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


@dataclass(frozen=True)
class FrameStats:
    """What one landmark frame did (for /diagnostics).

    :ivar stamp_ns: the frame's stamp
    :ivar observations: detections in the frame
    :ivar known: detections with a known id (≥ 0)
    :ivar candidates: mapped landmarks considered for the frame (read back)
    :ivar associated: unknown-id detections associated with a mapped landmark
    :ivar updates: Update requests applied
    :ivar rejected: detections discarded: ambiguous (inside the new-landmark threshold but not
        assigned), duplicated known ids, or invalid (range ≈ 0)
    :ivar new_landmarks: landmarks augmented into the accelerator's state
    :ivar tentative_created: tentative landmarks started
    :ivar tentative_expired: tentative landmarks dropped unconfirmed
    :ivar tentative: tentative landmarks held after the frame
    :ivar deleted: landmarks deleted
    :ivar failed_ops: requests the accelerator did not apply
    :ivar jcbb: whether JCBB decided the association
    :ivar jcbb_nodes: JCBB search nodes expanded
    :ivar n_features: landmarks in the state after the frame
    :ivar deferred: earlier sightings of the landmarks confirmed in this frame applied as
        updates (counted in ``updates`` too; see ``tentative_mode``)
    """

    stamp_ns: int
    observations: int
    known: int
    candidates: int
    associated: int
    updates: int
    rejected: int
    new_landmarks: int
    tentative_created: int
    tentative_expired: int
    tentative: int
    deleted: int
    failed_ops: int
    jcbb: bool
    jcbb_nodes: int
    n_features: int
    deferred: int = 0


@dataclass(frozen=True)
class AssociationPair:
    """One observation matched to a landmark in the last frame (for markers).

    :ivar obs: the detection's position in the frame
    :ivar index: the landmark's feature index at association time
    :ivar landmark_id: its external id (−1 when unknown)
    :ivar d2: the pair's squared Mahalanobis distance (0 for known ids)
    :ivar observed: where the detection puts the landmark in ``map`` (2,)
    :ivar landmark: the landmark's mean at association time (2,)
    """

    obs: int
    index: int
    landmark_id: int
    d2: float
    observed: tuple[float, float]
    landmark: tuple[float, float]


@dataclass
class Totals:
    """Counters since start (for /diagnostics)."""

    odometry: int = 0
    frames: int = 0
    requests: int = 0
    replies: int = 0
    ignored_replies: int = 0
    updates: int = 0
    associated: int = 0
    rejected: int = 0
    new_landmarks: int = 0
    deleted: int = 0
    failed_ops: int = 0
    capacity_refused: int = 0
    accel_restarts: int = 0
    replayed_ops: int = 0
    replay_mismatches: int = 0
    map_resets: int = 0
    resyncs: int = 0
    log_forgotten: int = 0
    dropped_inputs: int = 0
    deferred_updates: int = 0
    deferred_refused: int = 0
    known_gated: int = 0


@dataclass(frozen=True)
class Estimate:
    """The robot pose estimate after one input, at the input's stamp.

    :ivar stamp_ns: the input's stamp [ns]
    :ivar mu_v: pose (3,)
    :ivar Sigma_vv: its covariance (3, 3)
    :ivar frame: True after a frame (its updates applied), False after an odometry sample
    """

    stamp_ns: int
    mu_v: Array
    Sigma_vv: Array
    frame: bool


@dataclass
class _PendingPredict:
    """Odometry composed locally and not yet sent: F, Q and Qf of the whole stretch."""

    start_ns: int
    F: Array
    Q: Array
    Qf: float


@dataclass(frozen=True)
class _Odom:
    stamp_ns: int
    v: float
    omega: float


@dataclass(frozen=True)
class _Frame:
    stamp_ns: int
    z: Array          # (k, 2) range, bearing
    ids: IntArray     # (k,)
    valid: npt.NDArray[np.bool_]


@dataclass(frozen=True)
class _Restart:
    """Queue marker of :meth:`SoftCore.restart` (not an input)."""


@dataclass(frozen=True)
class _Flush:
    """Queue marker of :meth:`SoftCore.flush` (not an input)."""


@dataclass
class _Count:
    associated: int = 0
    updates: int = 0
    rejected: int = 0
    new: int = 0
    created: int = 0
    expired: int = 0
    deleted: int = 0
    failed: int = 0
    deferred: int = 0
    deferred_refused: int = 0


Task = Generator[Request, Reply, None]
_Sightings = tuple[Array, Array, Array]   # TentativeSet.sightings: z, relative pose, its Σ


def _as_stamp(stamp_ns: object) -> int:
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, int | np.integer):
        raise StateError(f'stamp_ns must be an integer, not {stamp_ns!r}')
    if int(stamp_ns) < 0:
        raise StateError(f'stamp_ns must be >= 0, not {stamp_ns!r}')
    return int(stamp_ns)


class SoftCore:
    """The soft-core state machine (see the module docstring).

    :param config: the configuration
    :param epoch: this session's id, carried by every request (default: from the clock)
    """

    def __init__(self, config: SoftCoreConfig, epoch: int | None = None) -> None:
        """Start idle, with the reset (or resume) sequence as the first task."""
        if not isinstance(config, SoftCoreConfig):
            raise ConfigError(f'config must be a SoftCoreConfig, not {config!r}')
        if epoch is None:
            epoch = time.time_ns() // 1_000_000 % (2 ** 31)
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
            raise ConfigError(f'epoch must be an integer >= 0, not {epoch!r}')
        self.config = config
        self.epoch = epoch
        self.processed = 0
        self.totals = Totals()
        self.table = LandmarkTable(config.cell)
        self.tentative = TentativeSet()
        self._gate = chi2_gate(config.gate_confidence, 2)
        self._new_gate = chi2_gate(config.new_landmark_confidence, 2)
        self._odometry_noise = config.odometry_noise
        self._period = OdometryPeriod()
        self._known_gate = chi2_gate(config.known_gate_confidence, 2) \
            if config.known_gate_confidence > 0.0 else math.inf
        self._mu_v = config.mu_v0
        self._lin = config.mu_v0      # the last predicted pose (first-estimate Jacobians)
        self._Sigma_vv = config.Sigma_vv0
        self._stamp_ns = 0
        self._last_input: int | None = None
        self._t_pred: int | None = None
        self._u = (0.0, 0.0)
        self._seq = 0
        self._frame_no = 0
        self._queue: deque[_Odom | _Frame | _Restart | _Flush] = deque()
        self._markers_queued = 0
        self.restarts = 0
        self._task: Task | None = (self._reset_task() if config.start == 'reset'
                                   else self._resume_task())
        self._task_counts = False
        self._outstanding: Request | None = None
        self._sent = False
        # exactly-once offload: the request in flight, the consumed requests not yet in a
        # checkpoint (with their outcome), and what must be re-sent after a restart
        self._inflight: Request | None = None
        self._log: deque[tuple[Request, Status]] = deque()
        self._log_floor = 0          # seqs <= this were forgotten (limit), never re-sendable
        self._checkpointed = False   # a reply of this epoch reported a checkpoint
        self._desync = ''            # why sending stopped until resync() (a DesyncError)
        self._contradictions = 0     # refused replies to the request in flight
        self._replay: deque[tuple[Request, Status]] = deque()
        self._accel_epoch: int | None = None
        self._generation: int | None = None
        self.last_reply_kind = ''
        self._primed = False
        self._synced = config.start == 'reset'
        self._fresh: dict[int, Array] = {}
        self.last_stats: FrameStats | None = None
        self.last_pairs: tuple[AssociationPair, ...] = ()
        self._pending: _PendingPredict | None = None
        self._estimates: deque[Estimate] = deque()

    # -- inputs ---------------------------------------------------------------------------
    def _check_stamp(self, stamp_ns: object) -> int:
        s = _as_stamp(stamp_ns)
        if self._last_input is not None and s < self._last_input:
            raise StampOrderError(f'stamp_ns must be >= the last input stamp '
                                  f'{self._last_input}, not {s}')
        return s

    def on_odom(self, stamp_ns: int, v: float, omega: float) -> None:
        """Queue an odometry sample: (v, ω) is held from ``stamp_ns`` to the next one.

        :param stamp_ns: its stamp [ns], not before the last input's
        :param v: linear velocity [m/s]
        :param omega: angular velocity [rad/s]
        :raises StampOrderError: if the stamp goes back in time (nothing is queued)
        :raises ModelError: if v or ω is not finite
        """
        s = self._check_stamp(stamp_ns)
        vf, wf = float(v), float(omega)
        if not (math.isfinite(vf) and math.isfinite(wf)):
            raise ModelError(f'v and omega must be finite, not {v!r}, {omega!r}')
        self._queue.append(_Odom(s, vf, wf))
        self._last_input = s

    def on_frame(self, stamp_ns: int, xyz: npt.ArrayLike, ids: npt.ArrayLike | None = None
                 ) -> None:
        """Queue a frame of point detections in the sensor frame.

        range = hypot(x, y), bearing = atan2(y, x); z is ignored.

        :param stamp_ns: its stamp [ns], not before the last input's
        :param xyz: detections (k, 3) (or (k, 2))
        :param ids: their ids (k,), ≥ 0 known, −1 unknown; None: all unknown
        :raises StampOrderError: if the stamp goes back in time (nothing is queued)
        :raises StateError: on wrong shapes or ids below −1
        :raises ModelError: if a coordinate is not finite
        """
        s = self._check_stamp(stamp_ns)
        try:
            p = np.asarray(xyz, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise StateError(f'xyz must be numeric of shape (k, 3), not {xyz!r}') from exc
        if p.size == 0:
            p = p.reshape(0, 3)
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise StateError(f'xyz must have shape (k, 3), not {p.shape}')
        k = p.shape[0]
        if not np.all(np.isfinite(p[:, :2])):
            raise ModelError(f'detections must be finite, not {p.tolist()!r}')
        if ids is None:
            idv = np.full(k, -1, dtype=np.int64)
        else:
            raw = np.asarray(ids)
            if raw.size == 0:
                raw = raw.reshape(0).astype(np.int64)
            if raw.shape != (k,) or not np.issubdtype(raw.dtype, np.integer):
                raise StateError(f'ids must be integers of shape ({k},), not {raw.dtype} '
                                 f'{raw.shape}')
            idv = raw.astype(np.int64)
            if k and int(idv.min()) < -1:
                raise StateError(f'ids must be >= -1, not {idv.tolist()!r}')
        z = np.empty((k, 2))
        z[:, 0] = np.hypot(p[:, 0], p[:, 1])
        z[:, 1] = np.arctan2(p[:, 1], p[:, 0])
        self._queue.append(_Frame(s, z, idv, z[:, 0] > 1e-6))
        self._last_input = s

    def restart(self) -> None:
        """Restart the filter after a clock jump (e.g. a bag looping), in input order.

        The inputs queued so far are processed first; then the accelerator is sent a Reset to
        the initial pose, the landmark maps (table and tentative set) are cleared and the
        motion model forgets its held (v, ω) and prediction time, exactly as at start-up.
        Inputs queued after this call may start again from any stamp. :attr:`restarts`
        counts the restarts done.
        """
        self._queue.append(_Restart())
        self._markers_queued += 1
        self._last_input = None

    def flush(self) -> None:
        """Send the odometry composed since the last prediction, after the queued inputs.

        Epoch prediction holds the motion since the last frame in the soft-core (its pose
        estimates include it) until the next frame or ``max_predict_period``; a driver calls
        this when the inputs pause, so that the accelerator's state catches up.
        """
        self._queue.append(_Flush())
        self._markers_queued += 1

    @property
    def motion_pending(self) -> bool:
        """Whether composed odometry awaits its Predict (see :meth:`flush`)."""
        return self._pending is not None

    def drop_oldest(self) -> bool:
        """Drop the oldest queued input not yet started (a bounded queue, drop-oldest).

        It counts as processed (a player's flow control goes on) and in ``dropped_inputs``;
        the input in progress and restart and flush markers are never dropped.

        :return: whether an input was dropped
        """
        for k, item in enumerate(self._queue):
            if not isinstance(item, _Restart | _Flush):
                del self._queue[k]
                self.processed += 1
                self.totals.dropped_inputs += 1
                return True
        return False

    # -- the driver interface -------------------------------------------------------------
    @property
    def outstanding(self) -> Request | None:
        """The request awaiting its reply (to re-send after a timeout), or None."""
        return self._inflight

    @property
    def queued(self) -> int:
        """Inputs queued and not yet fully processed (including the one in progress)."""
        return len(self._queue) - self._markers_queued + (
            1 if self._task is not None and self._task_counts else 0)

    @property
    def idle(self) -> bool:
        """Whether every queued input is processed and nothing awaits a reply."""
        return (self._task is None and not self._queue and self._outstanding is None
                and not self._replay and self._inflight is None)

    @property
    def log_length(self) -> int:
        """Operations kept for re-sending (not yet covered by a confirmed checkpoint)."""
        return len(self._log)

    @property
    def desynchronised(self) -> str:
        """Why the soft-core stopped sending until :meth:`resync` ('' when it did not)."""
        return self._desync

    @property
    def replaying(self) -> int:
        """Operations still to re-send after an accelerator restart."""
        return len(self._replay)

    @property
    def accel_epoch(self) -> int | None:
        """The accelerator epoch of the last reply consumed (None before the first)."""
        return self._accel_epoch

    def next_request(self) -> Request | None:
        """Return the next request to send, or None while waiting for a reply or idle.

        After an accelerator restart the operations it lost are returned first (in seq
        order), then the operation that was in flight, then new ones.

        :return: the request; each is returned once (see :attr:`outstanding` to re-send)
        """
        if self._inflight is not None or self._desync:
            return None
        if self._replay:
            req = self._replay[0][0]
            self.totals.replayed_ops += 1
        else:
            if self._outstanding is None:
                self._advance(None)
            if self._outstanding is None:
                return None
            req = self._outstanding
            self._sent = True
        self._inflight = req
        self._contradictions = 0
        self.totals.requests += 1
        return req

    def on_reply(self, reply: Reply) -> bool:
        """Consume the reply to the request in flight and drive the next step.

        Replies of another soft-core epoch and replies to any request sent before other than
        the one in flight (late duplicates, answers to resends, answers that a restart made
        stale) are ignored and counted in ``ignored_replies``.
        An OUT_OF_ORDER reply to the request in flight means the accelerator lost
        operations (it restarted from an older checkpoint): every logged operation after its
        ``last_applied`` is re-sent, then the request in flight. A change of
        ``map_generation`` means the accelerator's map was reset under the soft-core: its
        own map is cleared and the input in progress is abandoned (counted as processed).
        :attr:`last_reply_kind` says what the reply was: 'ignored', 'task', 'replay',
        'recovery' or 'map_reset'.

        :param reply: the accelerator's reply
        :return: True when consumed, False when ignored
        :raises ProtocolError: if the reply answers a request not sent, or is the first
            to contradict the request in flight (DUPLICATE, read list, marginals, feature
            count): nothing changes and the request stays in flight
        :raises DesyncError: if a second reply contradicts the request in flight (a resend
            was answered the same way), a Reset was not applied, or the operations a
            restarted accelerator needs are no longer in the log: nothing more is sent until
            :meth:`resync`
        """
        req = self._inflight
        if reply.epoch != self.epoch or (reply.seq <= self._seq and (
                req is None or reply.seq != req.seq)):
            self.totals.ignored_replies += 1
            self.last_reply_kind = 'ignored'
            return False
        if req is None or reply.seq != req.seq:
            raise ProtocolError(f'reply seq must answer the request sent '
                                f'({req.seq if req is not None else "none"}), '
                                f'not {reply.seq}')
        try:
            self._precheck(req, reply)
        except ProtocolError as exc:
            self._contradictions += 1
            if self._contradictions < 2:
                raise   # refused, the request stays in flight: a right answer may follow
            raise self._desynchronise(req, reply, exc) from exc
        try:
            return self._consume(req, reply)
        except ProtocolError as exc:
            raise self._desynchronise(req, reply, exc) from exc

    def _precheck(self, req: Request, reply: Reply) -> None:
        """Check the reply to ``req`` against it before anything changes."""
        replay = bool(self._replay) and req is self._replay[0][0]
        reset = self._generation is not None and reply.map_generation != self._generation
        if reply.status == Status.DUPLICATE:
            raise ProtocolError(f'reply to request {req.seq} must carry its outcome, not '
                                f'DUPLICATE: {reply.error}')
        if reply.status in _APPLIED and not replay and not reset:
            self._check_reply(req, reply)

    def _desynchronise(self, req: Request, reply: Reply, exc: ProtocolError) -> DesyncError:
        """Stop sending until :meth:`resync`; return the error that says why."""
        self._inflight = None
        self._desync = (f'request {req.seq} (epoch {self.epoch}, {type(req.op).__name__}) '
                        f'answered {reply.status.name} by accelerator epoch '
                        f'{reply.accel_epoch} (last_applied {reply.last_applied}, '
                        f'{self._contradictions} contradicting replies): {exc}')
        return DesyncError(self._desync)

    def _consume(self, req: Request, reply: Reply) -> bool:
        replay = bool(self._replay) and req is self._replay[0][0]
        reset = self._generation is not None and reply.map_generation != self._generation
        applied = reply.status in _APPLIED
        self.totals.replies += 1
        if self._accel_epoch is not None and reply.accel_epoch != self._accel_epoch:
            self.totals.accel_restarts += 1
        self._accel_epoch = reply.accel_epoch
        self._inflight = None
        if reply.checkpoint_seq > 0:
            self._checkpointed = True
        if reply.status == Status.OUT_OF_ORDER:
            self._plan_replay(reply)
            self.last_reply_kind = 'recovery'
            return True
        self._trim(reply.checkpoint_seq)
        if reset:
            self._generation = reply.map_generation
            self._map_reset(reply)
            self.last_reply_kind = 'map_reset'
            return True
        self._generation = reply.map_generation
        if replay:
            _, status = self._replay.popleft()
            if reply.status != status:
                self.totals.replay_mismatches += 1
            self.last_reply_kind = 'replay'
            return True
        self._outstanding = None
        self._sent = False
        self._log_append(req, reply.status)
        if applied:
            self._mu_v = reply.mu_v.copy()
            self._Sigma_vv = reply.Sigma_vv.copy()
            if isinstance(req.op, Predict | Reset) or not self._synced:
                self._lin = self._mu_v
            self._stamp_ns = req.stamp_ns
            self._fresh = {i: reply.mu_f[r].copy() for r, i in enumerate(reply.read)}
            inside = [r for r, i in enumerate(reply.read) if i < len(self.table)]
            if inside and self._synced and not isinstance(req.op, Reset):
                self.table.set_means(tuple(reply.read[r] for r in inside), reply.mu_f[inside])
        self.last_reply_kind = 'task'
        self._advance(reply)
        return True

    def _log_append(self, req: Request, status: Status) -> None:
        self._log.append((req, status))
        if self._checkpointed:
            return   # trimmed only by checkpoint_seq: the log always reaches back to it
        while len(self._log) > self.config.replay_log_limit:
            self._log_floor = self._log.popleft()[0].seq
            self.totals.log_forgotten += 1

    def _trim(self, checkpoint_seq: int) -> None:
        log = self._log
        while log and log[0][0].seq <= checkpoint_seq:
            log.popleft()

    def _plan_replay(self, reply: Reply) -> None:
        """Queue every consumed operation after the accelerator's ``last_applied``."""
        last = reply.last_applied
        first = self._log[0][0].seq if self._log else None
        if last < self._log_floor or (first is not None and last + 1 < first):
            have = f'{first}..{self._log[-1][0].seq}' if self._log else 'nothing'
            raise ProtocolError(
                f'the accelerator restarted with seq {last} applied (error: {reply.error}); '
                f're-sending needs the log to hold seq {last + 1} on, it holds {have}')
        self._replay = deque(e for e in self._log if e[0].seq > last)

    def resync(self, epoch: int | None = None) -> int:
        """Re-synchronise from the accelerator's state after a :class:`DesyncError`.

        A new session starts (a new epoch, which the accelerator accepts from seq 1): its
        first requests read the accelerator's pose and every landmark, and the landmark
        table is rebuilt from them, as ``start='resume'`` does. The input in progress is
        abandoned (counted as processed), the log, the replay and the tentative landmarks
        are dropped; queued inputs are processed afterwards. Counted in ``resyncs``.

        :param epoch: the new session's id (default: from the clock, never the current one)
        :return: the new epoch
        :raises ConfigError: if ``epoch`` is not an integer >= 0 or is the current epoch
        """
        if epoch is None:
            epoch = time.time_ns() // 1_000_000 % (2 ** 31)
            if epoch == self.epoch:
                epoch = (epoch + 1) % (2 ** 31)
        if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0 \
                or epoch == self.epoch:
            raise ConfigError(f'epoch must be an integer >= 0 other than {self.epoch}, '
                              f'not {epoch!r}')
        self.totals.resyncs += 1
        self.epoch = epoch
        self._seq = 0
        self._desync = ''
        self._contradictions = 0
        self._inflight = None
        self._replay.clear()
        self._log.clear()
        self._log_floor = 0
        self._checkpointed = False
        self._generation = None
        if self._task is not None:
            self._task.close()
            if self._task_counts:
                self.processed += 1
        self._task = self._resume_task(self._stamp_ns)
        self._task_counts = False
        self._primed = False
        self._outstanding = None
        self._sent = False
        self._synced = False
        self.tentative.clear()
        self._fresh = {}
        self._pending = None    # the accelerator's pose read back replaces the composed motion
        self.last_pairs = ()
        return epoch

    def _map_reset(self, reply: Reply) -> None:
        """Follow the accelerator whose map its reset service cleared."""
        self.totals.map_resets += 1
        self._replay.clear()
        self._log.clear()
        self._log_floor = self._seq
        if self._task is not None:
            self._task.close()
            if self._task_counts:
                self.processed += 1
        self._task = None
        self._outstanding = None
        self._sent = False
        self.table.clear()
        self.tentative.clear()
        self._fresh = {}
        self._pending = None
        self._mu_v = reply.mu_v.copy()
        self._lin = self._mu_v
        self._Sigma_vv = reply.Sigma_vv.copy()
        self._synced = True
        self._advance(None)

    def run_with(self, handle: Callable[[Request], Reply]) -> None:
        """Drain every queued input through ``handle`` (in-process driver).

        :param handle: sends a request and returns its reply (e.g. ``Accelerator.handle``)
        """
        while (req := self.next_request()) is not None:
            self.on_reply(handle(req))

    def _check_reply(self, req: Request, reply: Reply) -> None:
        if tuple(reply.read) != tuple(req.read):
            raise ProtocolError(f'reply read must be {req.read!r}, not {reply.read!r}')
        if req.marginals and req.read and reply.Sigma_vf.shape[0] != len(req.read):
            raise ProtocolError(f'reply must carry {len(req.read)} marginal blocks, '
                                f'not {reply.Sigma_vf.shape[0]}')
        if not self._synced:
            return
        n = len(self.table)
        expect = {Augment: n + 1, Delete: n - 1, Reset: 0}.get(type(req.op), n)
        if reply.n_features != expect:
            raise ProtocolError(f'reply n_features must be {expect} after {type(req.op).__name__}'
                                f', not {reply.n_features}')
        if isinstance(req.op, Augment) and reply.new_index != n:
            raise ProtocolError(f'reply new_index must be {n}, not {reply.new_index}')

    def _advance(self, reply: Reply | None) -> None:
        """Feed ``reply`` to the current task, starting queued tasks until one yields."""
        while True:
            if self._task is None:
                if not self._queue:
                    return
                item = self._queue.popleft()
                if isinstance(item, _Restart | _Flush):
                    self._markers_queued -= 1
                    self._task = (self._restart_task() if isinstance(item, _Restart)
                                  else self._flush_task())
                    self._task_counts = False
                else:
                    self._task = self._odom_task(item) if isinstance(item, _Odom) \
                        else self._frame_task(item)
                    self._task_counts = True
                self._primed = False
            try:
                if self._primed:
                    assert reply is not None
                    req = self._task.send(reply)
                else:
                    self._primed = True
                    req = next(self._task)
            except StopIteration:
                if self._task_counts:
                    self.processed += 1
                self._task = None
                reply = None
                continue
            except BaseException:
                self._task = None
                raise
            self._outstanding = req
            self._sent = False
            return

    # -- accessors ------------------------------------------------------------------------
    @property
    def mu_v(self) -> Array:
        """The robot pose from the last applied reply (3,)."""
        return self._mu_v.copy()

    @property
    def Sigma_vv(self) -> Array:
        """The robot covariance from the last applied reply (3, 3)."""
        return self._Sigma_vv.copy()

    @property
    def stamp_ns(self) -> int:
        """The input stamp of the last applied reply [ns]."""
        return self._stamp_ns

    @property
    def n_features(self) -> int:
        """Landmarks in the accelerator's state (as the soft-core tracks them)."""
        return len(self.table)

    @property
    def landmark_means(self) -> Array:
        """The last returned mean of every landmark (n, 2) (a copy)."""
        return np.array(self.table.means)

    @property
    def landmark_ids(self) -> IntArray:
        """External ids of the landmarks (n,), −1 when found by association (a copy)."""
        return np.array(self.table.ids)

    # -- tasks ----------------------------------------------------------------------------
    def _request(self, op: Operation, stamp_ns: int, read: tuple[int, ...] = (),
                 marginals: bool = False) -> Request:
        self._seq += 1
        return Request(self._seq, self.epoch, op, read, marginals, stamp_ns)

    def _reset_task(self) -> Task:
        reply = yield self._request(Reset(self.config.mu_v0, self.config.Sigma_vv0), 0)
        if reply.status not in _APPLIED:
            raise ProtocolError(f'Reset must be applied, not answered {reply.status.name}: '
                                f'{reply.error}')
        self.table.clear()
        self.tentative.clear()

    def _restart_task(self) -> Task:
        yield from self._reset_task()
        self._pending = None
        self._t_pred = None
        self._u = (0.0, 0.0)
        self._period.reset()
        self._frame_no = 0
        self._fresh = {}
        self._synced = True
        self.last_pairs = ()
        self.restarts += 1

    def _resume_task(self, stamp_ns: int = 0) -> Task:
        reply = yield self._request(Read(), stamp_ns)
        if reply.status not in _APPLIED:
            raise ProtocolError(f'Read must be applied to resume, not answered '
                                f'{reply.status.name}: {reply.error}')
        n = reply.n_features
        self.table.clear()
        if n:
            reply = yield self._request(Read(), stamp_ns, tuple(range(n)))
            if reply.status not in _APPLIED:
                raise ProtocolError(f'Read must be applied to resume, not answered '
                                    f'{reply.status.name}: {reply.error}')
            for i in range(n):
                lid = int(reply.ids[i])
                if lid >= 0 and self.table.index_of(lid) is not None:
                    lid = -1  # a repeated id cannot be told apart: keep it as unknown
                self.table.append(reply.mu_f[i], lid)
        self._synced = True

    def _propagate(self, stamp_ns: int) -> MotionResult | None:
        """Predict locally from the last prediction time to ``stamp_ns`` with the held (v, ω).

        μ_v and Σ_vv are propagated here (Σ_vv ← F Σ_vv Fᵀ + Q) and the step is composed into
        the pending prediction (:meth:`_take_predict` sends it). The process noise is the
        odometry densities' integral over the interval
        (:meth:`~ekf_fpga_slam.models.OdometryNoise.motion`) at the odometry period T̄ of the
        samples before the held one, so one sample's noise enters once however many frames
        split its interval (before any period is known, T̄ is this interval's length).

        :param stamp_ns: predict to this stamp [ns]
        :return: the motion model's result, or None when no time passed
        """
        t0, self._t_pred = self._t_pred, stamp_ns
        if t0 is None or stamp_ns == t0:
            return None
        v, w = self._u
        dt = (stamp_ns - t0) * 1e-9
        period = self._period.period(dt)
        m = self._odometry_noise.motion(self._mu_v, v, w, dt, period)
        lin = self._lin
        if self.config.first_estimate_jacobians and \
                math.hypot(*(self._mu_v[:2] - lin[:2])) <= self.config.fej_max_shift:
            m = replace(m, F=first_estimate_F(m.F, m.mu_v, lin))
        if len(self.tentative):  # robot-centric tentative landmarks follow the robot
            local = self._odometry_noise.motion(np.zeros(3), v, w, dt, period)
            self.tentative.propagate(local.mu_v, local.Q)
        qf = self.config.landmark_noise_density * dt
        p = self._pending
        if p is None:
            self._pending = _PendingPredict(t0, m.F.copy(), m.Q.copy(), qf)
        else:
            p.F = m.F @ p.F
            p.Q = m.F @ p.Q @ m.F.T + m.Q
            p.Qf += qf
        self._mu_v = m.mu_v
        self._Sigma_vv = m.F @ self._Sigma_vv @ m.F.T + m.Q
        self._lin = m.mu_v
        self._stamp_ns = stamp_ns
        return m

    def _take_predict(self) -> Predict | None:
        """Return the pending composed prediction (and forget it), or None."""
        p, self._pending = self._pending, None
        if p is None:
            return None
        return Predict(self._mu_v.copy(), p.F, 0.5 * (p.Q + p.Q.T), p.Qf)

    def _predict_failed(self, reply: Reply) -> None:
        """Follow the accelerator's pose after a prediction it did not apply."""
        if reply.mu_v.shape == (3,) and reply.Sigma_vv.shape == (3, 3) and \
                bool(np.all(np.isfinite(reply.mu_v))) and \
                bool(np.all(np.isfinite(reply.Sigma_vv))):
            self._mu_v = reply.mu_v.copy()
            self._Sigma_vv = reply.Sigma_vv.copy()
            self._lin = self._mu_v

    def _estimate(self, stamp_ns: int, frame: bool) -> None:
        self._estimates.append(Estimate(stamp_ns, self._mu_v.copy(), self._Sigma_vv.copy(),
                                        frame))

    def take_estimates(self) -> list[Estimate]:
        """Return the pose estimates of the inputs processed since the last call, in order.

        One per input: after an odometry sample (propagated locally, with no round trip
        unless the composed prediction is due) and after a frame (its updates applied).

        :return: the estimates
        """
        out = list(self._estimates)
        self._estimates.clear()
        return out

    def _flush_task(self) -> Task:
        op = self._take_predict()
        if op is not None:
            reply = yield self._request(op, self._stamp_ns)
            if reply.status not in _APPLIED:
                self.totals.failed_ops += 1
                self._predict_failed(reply)

    def _odom_task(self, od: _Odom) -> Task:
        self.totals.odometry += 1
        self._propagate(od.stamp_ns)
        p = self._pending
        if p is not None and od.stamp_ns - p.start_ns >= self.config.max_predict_period * 1e9:
            op = self._take_predict()
            assert op is not None
            reply = yield self._request(op, od.stamp_ns)
            if reply.status not in _APPLIED:
                self.totals.failed_ops += 1
                self._predict_failed(reply)
        self._u = (od.v, od.omega)
        self._period.observe(od.stamp_ns)
        self._estimate(od.stamp_ns, False)

    def _sensor_frame(self, mu_v: Array) -> tuple[Array, float]:
        s = self.config.sensor
        c, si = math.cos(float(mu_v[2])), math.sin(float(mu_v[2]))
        pos = np.array([mu_v[0] + c * s.x - si * s.y, mu_v[1] + si * s.x + c * s.y])
        return pos, float(mu_v[2]) + s.yaw

    def _candidates(self, mu_v: Array, Sigma_vv: Array, fr: _Frame) -> IntArray:
        """Landmarks whose stored mean may fall in the sensor's range and field of view."""
        cfg = self.config
        if len(self.table) == 0:
            return np.zeros(0, dtype=np.int64)
        zr = fr.z[fr.valid]
        reach = max(cfg.max_range, float(zr[:, 0].max()) if zr.size else 0.0)
        pos_std = math.sqrt(max(float(Sigma_vv[0, 0] + Sigma_vv[1, 1]), 0.0))
        yaw_std = math.sqrt(max(float(Sigma_vv[2, 2]), 0.0))
        margin = cfg.view_margin + 3.0 * pos_std
        if math.isfinite(reach):
            margin += 3.0 * yaw_std * reach
        centre, heading = self._sensor_frame(mu_v)
        idx = self.table.grid.query_disc(centre, reach + margin)
        half = max(cfg.fov / 2.0, float(np.abs(zr[:, 1]).max()) if zr.size else 0.0)
        if idx.size == 0 or half + 3.0 * yaw_std >= math.pi:
            return idx
        d = self.table.means[idx] - centre
        r = np.hypot(d[:, 0], d[:, 1])
        b = np.abs((np.arctan2(d[:, 1], d[:, 0]) - heading + math.pi) % TWO_PI - math.pi)
        slack = np.arcsin(np.minimum(1.0, margin / np.maximum(r, 1e-9))) + 3.0 * yaw_std
        return idx[b <= half + slack]

    def _R_candidates(self, mu_v: Array, means: Array) -> Array:
        """R at each candidate's predicted range (m, 2, 2), for gating."""
        centre, _ = self._sensor_frame(mu_v)
        d = means - centre
        return self.config.R_at(np.hypot(d[:, 0], d[:, 1]))

    def _in_view(self, mu_v: Array, means: Array) -> npt.NDArray[np.bool_]:
        """Which landmarks are predicted well inside the range and field of view."""
        cfg = self.config
        if not math.isfinite(cfg.max_range) or means.shape[0] == 0:
            return np.zeros(means.shape[0], dtype=np.bool_)
        centre, heading = self._sensor_frame(mu_v)
        d = means - centre
        r = np.hypot(d[:, 0], d[:, 1])
        inside = (r <= cfg.max_range - cfg.view_margin) & (r > cfg.view_margin)
        if cfg.fov < TWO_PI:
            b = np.abs((np.arctan2(d[:, 1], d[:, 0]) - heading + math.pi) % TWO_PI - math.pi)
            slack = np.arcsin(np.minimum(1.0, cfg.view_margin / np.maximum(r, 1e-9)))
            inside &= b <= cfg.fov / 2.0 - slack
        return np.asarray(inside, dtype=np.bool_)

    def _frame_task(self, fr: _Frame) -> Task:
        cfg = self.config
        cnt = _Count()
        self._frame_no += 1
        self.totals.frames += 1
        k = fr.z.shape[0]
        stamp = fr.stamp_ns
        self._propagate(stamp)
        mu_pred, Sigma_pred = self._mu_v.copy(), self._Sigma_vv.copy()
        predict = self._take_predict()

        # Known ids: index via the id map; duplicates within the frame are rejected.
        valid = fr.valid.copy()
        cnt.rejected += int((~valid).sum())
        known_obs: list[tuple[int, int]] = []       # (obs, index) to update
        new_known: list[tuple[int, int]] = []       # (obs, id) to augment
        claimed: set[int] = set()
        seen_ids: set[int] = set()
        for j in np.flatnonzero(valid & (fr.ids >= 0)).tolist():
            lid = int(fr.ids[j])
            if lid in seen_ids:
                cnt.rejected += 1
                continue
            seen_ids.add(lid)
            idx = self.table.index_of(lid)
            if idx is None:
                new_known.append((j, lid))
            else:
                known_obs.append((j, idx))
                claimed.add(idx)
        unknown = np.flatnonzero(valid & (fr.ids < 0))
        need_cands = unknown.size > 0 or (
            cfg.delete_misses > 0 and math.isfinite(cfg.max_range) and len(self.table) > 0
            and (cfg.delete_known or bool(np.any(self.table.ids < 0))))
        cand = self._candidates(mu_pred, Sigma_pred, fr) if need_cands else \
            np.zeros(0, dtype=np.int64)
        read = tuple(sorted(set(cand.tolist()) | claimed))
        gate_known = bool(known_obs) and math.isfinite(self._known_gate)
        marginals = (unknown.size > 0 and cand.size > 0) or gate_known
        reply: Reply | None = None
        if predict is not None:
            reply = yield self._request(predict, stamp, read, marginals)
            if reply.status not in _APPLIED:
                cnt.failed += 1
                self._predict_failed(reply)
                reply = None
        if reply is None and read:
            reply = yield self._request(Read(), stamp, read, marginals)
            if reply.status not in _APPLIED:
                cnt.failed += 1
                reply = None
        fetched = reply is not None or not read  # False: the read-back failed
        if reply is None or not reply.read:
            cand = np.zeros(0, dtype=np.int64)

        # Known ids: optionally gate the innovation (outliers are not used).
        if gate_known and reply is not None and reply.Sigma_vf.shape[0]:
            kj = np.array([j for j, _ in known_obs], dtype=np.int64)
            kpos = np.searchsorted(np.asarray(reply.read, dtype=np.int64),
                                   np.array([i for _, i in known_obs], dtype=np.int64))
            pred = predict_measurements(self._mu_v, reply.mu_f[kpos], cfg.sensor)
            S = innovation_covariances(pred, self._Sigma_vv, reply.Sigma_vf[kpos],
                                       reply.Sigma_ff[kpos], cfg.R_at(pred.z[:, 0]))
            _, d2 = mahalanobis(fr.z[kj], pred.z, S, pred.valid)
            keep = np.diagonal(d2) <= self._known_gate
            cnt.rejected += int((~keep).sum())
            self.totals.known_gated += int((~keep).sum())
            known_obs = [o for o, ok in zip(known_obs, keep.tolist(), strict=True) if ok]
        # Association of the unknown-id detections with the candidates.
        pairs: list[tuple[int, int, float]] = [(j, i, 0.0) for j, i in known_obs]
        used_jcbb = False
        nodes = 0
        mu_v = self._mu_v
        claimed_arr = np.fromiter(claimed, np.int64, len(claimed))
        seen_cand = np.isin(cand, claimed_arr)
        pos = np.zeros(0, dtype=np.int64)
        cmu = np.zeros((0, 2))
        if reply is not None and cand.size:
            pos = np.searchsorted(np.asarray(reply.read, dtype=np.int64), cand)
            cmu = reply.mu_f[pos]
        if unknown.size:
            assoc: Association | None = None
            if reply is not None and cand.size and reply.Sigma_vf.shape[0]:
                assoc, d2, used_jcbb = associate(
                    fr.z[unknown], mu_v, self._Sigma_vv, cmu, reply.Sigma_vf[pos],
                    reply.Sigma_ff[pos], self._R_candidates(mu_v, cmu), cfg.sensor, ~seen_cand,
                    gate_confidence=cfg.gate_confidence, use_jcbb=cfg.use_jcbb,
                    jcbb_max_nodes=cfg.jcbb_max_nodes, ambiguity_margin=cfg.ambiguity_margin)
                nodes = assoc.nodes
                seen_cand |= np.any(d2 <= self._new_gate, axis=0)
            new_obs: list[int] = []
            for u, j in enumerate(unknown.tolist()):
                if not fetched:
                    cnt.rejected += 1  # no marginals to associate with: never guess "new"
                elif assoc is not None and assoc.assignment[u] >= 0:
                    a = int(assoc.assignment[u])
                    pairs.append((j, int(cand[a]), float(assoc.d2[u])))
                    cnt.associated += 1
                elif assoc is None or assoc.min_d2[u] > self._new_gate:
                    new_obs.append(j)
                else:
                    cnt.rejected += 1
        else:
            new_obs = []
        promote = self._tentative_step(fr, new_obs, cnt)

        # Sighting counters and the deletion policy, over the candidates read back.
        obs_idx = np.array([i for _, i, _ in pairs], dtype=np.int64)
        self.table.hits[obs_idx] += 1
        to_delete: list[int] = []
        if reply is not None and cand.size:
            misses = self.table.misses
            seen_cand |= np.isin(cand, obs_idx)
            misses[cand[seen_cand]] = 0
            missed = cand[self._in_view(mu_v, cmu) & ~seen_cand]
            misses[missed] += 1
            if cfg.delete_misses > 0:
                gone = missed[misses[missed] >= cfg.delete_misses]
                if not cfg.delete_known:
                    gone = gone[self.table.ids[gone] < 0]
                to_delete = gone.tolist()
        if cfg.tentative_mode == 'provisional' and cfg.tentative_hits > 1 and len(self.table):
            tab = self.table
            unconfirmed = (tab.ids < 0) & (tab.hits < cfg.tentative_hits) & (
                self._frame_no - tab.born + 1 >= cfg.tentative_window)
            expired = np.flatnonzero(unconfirmed)
            cnt.expired += int(expired.size)
            to_delete.extend(expired.tolist())
        to_delete = sorted(set(to_delete), reverse=True)

        # Markers of the last frame's pairs.
        out: list[AssociationPair] = []
        for j, i, d2v in pairs:
            obs_xy = inverse_measurement(mu_v, fr.z[j], cfg.sensor).landmark
            lm = self._fresh.get(i, self.table.means[i])
            out.append(AssociationPair(j, i, int(self.table.ids[i]), d2v,
                                       (float(obs_xy[0]), float(obs_xy[1])),
                                       (float(lm[0]), float(lm[1]))))
        self.last_pairs = tuple(out)

        # Updates, one per pair, each from the previous reply's μ_v and μ_fi.
        for n, (j, i, _) in enumerate(pairs):
            mu_f = self._fresh.get(i)
            if mu_f is None:
                r = yield self._request(Read(), stamp, (i,))
                if r.status not in _APPLIED:
                    cnt.failed += 1
                    continue
                mu_f = self._fresh[i]
            try:
                mm = measurement_model(self._mu_v, mu_f, cfg.sensor)
            except ModelError:
                cnt.rejected += 1
                continue
            nxt = (pairs[n + 1][1],) if n + 1 < len(pairs) else ()
            nu_j = innovation(fr.z[j], mm.z)
            R_j = cfg.R_at(mm.z[0])
            Hv, Hf = mm.Hv, mm.Hf
            if cfg.first_estimate_jacobians:
                first = self.table.first
                if math.hypot(*(mu_f - first[i])) > cfg.fej_max_shift:
                    first[i] = mu_f                  # re-linearise at the current mean
                try:
                    fe = measurement_model(self._lin, first[i], cfg.sensor)
                    Hv, Hf = fe.Hv, fe.Hf
                except ModelError:
                    pass  # the first estimate sits on the sensor: the latest one is used
            r = yield self._request(Update(i, nu_j, Hv, Hf, R_j), stamp, nxt)
            if r.status in _APPLIED:
                cnt.updates += 1
            else:
                cnt.failed += 1

        # Augments: known unseen ids, then confirmed tentative landmarks, each initialised
        # from this frame's sighting; a confirmed landmark's earlier sightings then update it.
        no_sightings: _Sightings | None = None
        for j, lid, seen in [*((j, lid, no_sightings) for j, lid in new_known), *promote]:
            inv = inverse_measurement(self._mu_v, fr.z[j], cfg.sensor)
            n_now = len(self.table)
            deferred = seen is not None and seen[0].shape[0] > 0
            R_j = cfg.R_at(fr.z[j, 0])
            r = yield self._request(Augment(lid, inv.landmark, inv.Gv, inv.Gz, R_j), stamp,
                                    (n_now,) if deferred else (), deferred)
            if r.status in _APPLIED:
                self.table.append(inv.landmark, lid, self._frame_no)
                cnt.new += 1
                if deferred and seen is not None:
                    yield from self._deferred_updates(n_now, seen, r, stamp, cnt)
            elif r.status == Status.CAPACITY:
                self.totals.capacity_refused += 1   # the store is full: drop, keep tracking
            else:
                cnt.failed += 1

        # Deletions, highest index first: the store's swap-last leaves the others in place.
        for i in to_delete:
            r = yield self._request(Delete(i), stamp)
            if r.status in _APPLIED:
                self.table.swap_remove(i)
                self._fresh = {}
                cnt.deleted += 1
            else:
                cnt.failed += 1

        self._estimate(stamp, True)
        t = self.totals
        t.updates += cnt.updates
        t.associated += cnt.associated
        t.rejected += cnt.rejected
        t.new_landmarks += cnt.new
        t.deleted += cnt.deleted
        t.failed_ops += cnt.failed
        t.deferred_updates += cnt.deferred
        t.deferred_refused += cnt.deferred_refused
        self.last_stats = FrameStats(
            stamp, k, int(np.count_nonzero(fr.ids >= 0)), int(cand.size), cnt.associated,
            cnt.updates, cnt.rejected, cnt.new, cnt.created, cnt.expired, len(self.tentative),
            cnt.deleted, cnt.failed, used_jcbb, nodes, len(self.table), cnt.deferred)

    def _deferred_updates(self, i: int, seen: _Sightings, reply: Reply, stamp: int,
                          cnt: _Count) -> Task:
        """Apply the earlier sightings of landmark ``i``, just augmented, as updates.

        Sighting s was taken from the pose x_s = x_v ⊕ d_s, d_s its pose relative to the
        current robot frame by odometry alone (:class:`TentativeSet`), with covariance P_s.
        It is predicted as γ(x_v ⊕ d_s, f_i), so H_v = ∂γ/∂x_s · ∂(x_v ⊕ d_s)/∂x_v, and the
        odometry noise of d_s is added to the measurement noise:
        R_s = R + J P_s Jᵀ with J = ∂γ/∂x_s · ∂(x_v ⊕ d_s)/∂d_s. A sighting outside the χ²
        gate of the landmark it confirmed is not applied.
        """
        cfg = self.config
        zs, poses, covs = seen
        mu_f = reply.mu_f[0]
        Svf, Sff = reply.Sigma_vf[0], reply.Sigma_ff[0]
        todo = zs.shape[0]
        for q in range(todo):
            x_v = self._mu_v
            x_s = se2_compose(x_v, poses[q])
            try:
                mm = measurement_model(x_s, mu_f, cfg.sensor)
            except ModelError:
                cnt.deferred_refused += 1
                continue
            Ja, Jb = compose_jacobians(x_v, poses[q:q + 1])
            Hv = mm.Hv @ Ja[0]
            HJ = mm.Hv @ Jb
            R_s = cfg.R_at(mm.z[0]) + HJ @ covs[q] @ HJ.T
            R_s = 0.5 * (R_s + R_s.T)
            nu = innovation(zs[q], mm.z)
            B = Hv @ Svf @ mm.Hf.T
            S = Hv @ self._Sigma_vv @ Hv.T + B + B.T + mm.Hf @ Sff @ mm.Hf.T + R_s
            try:
                d2 = float(nu @ np.linalg.solve(S, nu))
            except np.linalg.LinAlgError:
                d2 = math.inf
            if not d2 <= self._gate:
                cnt.deferred_refused += 1
                continue
            more = q + 1 < todo
            r = yield self._request(Update(i, nu, Hv, mm.Hf, R_s), stamp,
                                    (i,) if more else (), more)
            if r.status not in _APPLIED:
                cnt.failed += 1
                return
            cnt.updates += 1
            cnt.deferred += 1
            if more:
                mu_f, Svf, Sff = r.mu_f[0], r.Sigma_vf[0], r.Sigma_ff[0]

    def _tentative_step(self, fr: _Frame, new_obs: list[int], cnt: _Count
                        ) -> list[tuple[int, int, _Sightings | None]]:
        """Match new sightings with tentative landmarks; return the detections to augment.

        Sightings and tentative landmarks are compared in the robot frame, where their only
        relative error is the measurement noise and the odometry between them (the robot's
        absolute uncertainty is common to both). Each detection to augment comes with the
        earlier sightings of its tentative landmark (None when there are none).
        """
        cfg = self.config
        promote: list[tuple[int, int, _Sightings | None]] = []
        if new_obs:
            if cfg.tentative_hits == 1 or cfg.tentative_mode == 'provisional':
                promote = [(j, -1, None) for j in new_obs]
                cnt.created += len(new_obs) if cfg.tentative_hits > 1 else 0
            else:
                origin = np.zeros(3)
                P = np.empty((len(new_obs), 2))
                C = np.empty((len(new_obs), 2, 2))
                for q, j in enumerate(new_obs):
                    inv = inverse_measurement(origin, fr.z[j], cfg.sensor)
                    P[q] = inv.landmark
                    C[q] = inv.Gz @ cfg.R_at(fr.z[j, 0]) @ inv.Gz.T
                d2 = self.tentative.distances(P, C)
                match = nearest_neighbour(d2, self._gate).assignment
                done = np.zeros(len(self.tentative), dtype=np.bool_)
                for q, j in enumerate(new_obs):
                    a = int(match[q])
                    if a >= 0:
                        if self.tentative.hits[a] + 1 >= cfg.tentative_hits:
                            done[a] = True
                            promote.append((j, -1, self.tentative.sightings(a)))
                        self.tentative.fuse(a, P[q], C[q], fr.z[j])
                    else:
                        self.tentative.add(P[q], C[q], self._frame_no, fr.z[j])
                        done = np.append(done, False)
                        cnt.created += 1
                self.tentative.remove(done)
        old = (self._frame_no - self.tentative.first + 1) >= cfg.tentative_window
        cnt.expired += self.tentative.remove(old & (self.tentative.hits < cfg.tentative_hits))
        return promote
