"""The nodes' parameters: one table, ROS descriptors, and typed configs for the cores.

Both nodes read ONE params file (``/**:`` → ``ros__parameters:``). Each node declares only
the parameters it reads: both the map frame, the initial pose and ``autostart``; the
soft-core the odom and base frames, the sensor pose and the noise; the accelerator its
configuration and ``rate_hz``. rclpy ignores overrides for parameters a node does not
declare, so the file may hold both nodes' parameters.

Declared values are checked twice: by the ROS descriptor (``FloatingPointRange`` /
``IntegerRange``, ``read_only``) and by this module's ``on_set_parameters`` callback, which
also checks string choices and lets a float parameter be written as an integer (``0`` for
``0.0``). A refused value makes the node's construction fail with
:class:`rclpy.exceptions.InvalidParameterValueException` naming the parameter, the range and
the value. The typed configs (:class:`SharedParams`, :class:`SoftcoreNodeParams`,
:class:`AcceleratorNodeParams`) validate again on construction (:class:`ConfigError`), so
they can be built without ROS too (tests, benchmark).

Parameters are read on ``configure``: changing a writable one at run time takes effect at
the next configure (``cleanup`` → ``configure``).
"""
from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

from ekf_fpga_slam.errors import ConfigError
from ekf_fpga_slam.models import Array, SensorPose

if TYPE_CHECKING:
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from ekf_fpga_slam.accelerator.config import AcceleratorConfig
    from ekf_fpga_slam.softcore.config import SoftCoreConfig
    from ekf_fpga_slam.softcore.local_maps import LocalMapper

Value = bool | int | float | str

SOFTCORE = 'softcore'
ACCELERATOR = 'accelerator'
BOTH = frozenset({SOFTCORE, ACCELERATOR})


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name, default, allowed values, documentation.

    :ivar name: parameter name
    :ivar default: default value (its type is the parameter's type)
    :ivar description: what it means, with its unit
    :ivar low: smallest allowed value (numbers), inclusive
    :ivar high: largest allowed value (numbers), inclusive
    :ivar choices: allowed values (strings)
    :ivar read_only: cannot change after start-up
    :ivar nodes: which nodes declare it
    """

    name: str
    default: Value
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    read_only: bool = False
    nodes: frozenset[str] = BOTH

    def check(self, value: object) -> Value:
        """Return ``value`` converted to this parameter's type, or raise.

        :param value: a candidate value
        :return: the value (an int given for a float parameter becomes a float)
        :raises ConfigError: on a wrong type, a value out of range or not among the choices
        """
        d = self.default
        if isinstance(d, bool):
            if not isinstance(value, bool):
                raise ConfigError(f'{self.name} must be a bool, not {value!r}')
            return value
        if isinstance(d, str):
            if not isinstance(value, str):
                raise ConfigError(f'{self.name} must be a string, not {value!r}')
            if self.choices and value not in self.choices:
                raise ConfigError(f'{self.name} must be one of {list(self.choices)}, '
                                  f'not {value!r}')
            return value
        out: int | float
        if isinstance(d, int):
            if isinstance(value, bool) or not isinstance(value, int | np.integer):
                raise ConfigError(f'{self.name} must be an integer, not {value!r}')
            out = int(value)
        else:
            if isinstance(value, bool) or not isinstance(value, int | float | np.number):
                raise ConfigError(f'{self.name} must be a number, not {value!r}')
            out = float(value)
            if not math.isfinite(out):
                raise ConfigError(f'{self.name} must be finite, not {value!r}')
        if self.low is not None and self.high is not None and not self.low <= out <= self.high:
            raise ConfigError(f'{self.name} must be in [{self.low}, {self.high}], not {value!r}')
        return out


_PI = math.pi
_S = SOFTCORE
_A = ACCELERATOR

#: Every parameter of the two nodes.
SPECS: tuple[ParamSpec, ...] = (
    # frames
    ParamSpec('map_frame', 'map', 'the global frame of slam/pose, slam/landmarks', read_only=True),
    ParamSpec('odom_frame', 'odom', 'the odometry frame (map -> odom transform)', read_only=True,
              nodes=frozenset({_S})),
    ParamSpec('base_frame', 'base_link', 'the robot base frame', read_only=True,
              nodes=frozenset({_S})),
    # sensor mounting pose in the base frame
    ParamSpec('sensor_x', 0.0, "sensor's forward offset in the base frame [m]", -100.0, 100.0,
              nodes=frozenset({_S})),
    ParamSpec('sensor_y', 0.0, "sensor's left offset in the base frame [m]", -100.0, 100.0,
              nodes=frozenset({_S})),
    ParamSpec('sensor_yaw', 0.0, "sensor's yaw in the base frame [rad]", -_PI, _PI,
              nodes=frozenset({_S})),
    # noise
    ParamSpec('range_std', 0.1, 'range noise std: R = diag(range_std², bearing_std²) [m]',
              1e-6, 100.0, nodes=frozenset({_S})),
    ParamSpec('bearing_std', 0.02, 'bearing noise std [rad]', 1e-6, _PI, nodes=frozenset({_S})),
    ParamSpec('range_std_per_m', 0.0, 'growth of the range noise std with the range r: '
              'variance range_std² + (range_std_per_m·r)² (0: constant) [m/m]', 0.0, 10.0,
              nodes=frozenset({_S})),
    ParamSpec('v_std', 0.1, 'std of each odometry sample\'s v over one odometry period T̄ '
              '(the median of recent intervals); carried as the density v_std²·T̄ [m/s]',
              0.0, 100.0, nodes=frozenset({_S})),
    ParamSpec('omega_std', 0.1, "std of each odometry sample's omega over T̄; carried as the "
              'density omega_std²·T̄ [rad/s]', 0.0, 100.0, nodes=frozenset({_S})),
    ParamSpec('v_density', 0.0, 'odometry noise density of v: adds v_density² to the '
              'density of v [m/s·√s]', 0.0, 100.0, nodes=frozenset({_S})),
    ParamSpec('omega_density', 0.0, 'noise density of omega: adds omega_density² to the '
              'density of omega [rad/s·√s]', 0.0, 100.0, nodes=frozenset({_S})),
    ParamSpec('v_density_per_v', 0.0, 'density of v per unit of |v|: adds '
              '(v_density_per_v·v)² to the density of v [√s]', 0.0, 100.0,
              nodes=frozenset({_S})),
    ParamSpec('omega_density_per_omega', 0.0, 'density of omega per unit of |omega|: adds '
              '(omega_density_per_omega·ω)² to the density of omega [√s]', 0.0, 100.0,
              nodes=frozenset({_S})),
    ParamSpec('landmark_noise_density', 0.0, 'landmark random walk: every prediction over '
              'dt adds landmark_noise_density·dt to each landmark coordinate\'s variance; '
              'a small value keeps long float32 runs positive definite [m²/s]', 0.0, 1.0,
              nodes=frozenset({_S})),
    # initial pose
    ParamSpec('init_x', 0.0, 'initial robot x in map [m]', -1e6, 1e6),
    ParamSpec('init_y', 0.0, 'initial robot y in map [m]', -1e6, 1e6),
    ParamSpec('init_yaw', 0.0, 'initial robot yaw in map [rad]', -_PI, _PI),
    ParamSpec('init_pos_std', 0.001, 'std of the initial x and y [m]', 0.0, 1e3),
    ParamSpec('init_yaw_std', 0.001, 'std of the initial yaw [rad]', 0.0, 2.0 * _PI),
    # accelerator configuration (the paper's platform by default)
    ParamSpec('pes', 4, 'processing elements', 1, 64, read_only=True, nodes=frozenset({_A})),
    ParamSpec('buffer', 8, "PE on-chip buffer j [words]", 1, 1024, read_only=True,
              nodes=frozenset({_A})),
    ParamSpec('banks', 4, 'external memory banks', 1, 16, read_only=True, nodes=frozenset({_A})),
    ParamSpec('clock_mhz', 70.0, 'accelerator clock [MHz]', 1.0, 10000.0, read_only=True,
              nodes=frozenset({_A})),
    ParamSpec('precision', 'float32', 'accelerator word type',
              choices=('float32', 'float64'), read_only=True, nodes=frozenset({_A})),
    ParamSpec('backend', 'emulate', "functional backend: 'emulate' (bit-exact PEs) or "
              "'host' (BLAS)", choices=('emulate', 'host'), read_only=True, nodes=frozenset({_A})),
    ParamSpec('schedule', 'paper', "update schedule: 'paper' (Table 2) or 'reuse'",
              choices=('paper', 'reuse'), read_only=True, nodes=frozenset({_A})),
    ParamSpec('capacity', 2000, 'max landmarks the external memory holds', 1, 100_000,
              read_only=True, nodes=frozenset({_A})),
    ParamSpec('rate_hz', 14.0, 'target EKF iteration rate (real-time margin) [Hz]',
              0.01, 10_000.0, nodes=frozenset({_A})),
    ParamSpec('mapping', 'global', "'global': one map (the paper's); 'local': bounded local "
              'maps joined into the global map (per-frame work bounded by the local map)',
              choices=('global', 'local'), read_only=True),
    ParamSpec('local_map_landmarks', 60, "mapping 'local': close a local map holding this many "
              'landmarks (0: never by count)', 0, 100_000, read_only=True),
    ParamSpec('local_map_distance', 0.0, "mapping 'local': close a local map when the robot is "
              'this far from its origin [m] (0: never by distance)', 0.0, 1e6, read_only=True),
    ParamSpec('autostart', True, 'configure and activate at start-up', read_only=True),
    # softcore_node only
    ParamSpec('request_timeout_s', 2.0, 'resend an unanswered offload request after this '
              '[s] (the accelerator answers a resend as a duplicate, never applies it twice)',
              0.01, 3600.0, nodes=frozenset({_S})),
    ParamSpec('path_max_length', 10_000, 'poses kept in slam/path, the oldest dropped beyond '
              '(0: all, growing without bound)', 0, 10_000_000, nodes=frozenset({_S})),
    ParamSpec('max_pending_inputs', 1000, 'inputs queued in the soft-core at most: when full, '
              'the oldest queued input is dropped and counted (dropped_inputs; it counts as '
              'processed). A lossless replay never fills it: it keeps at most its window of '
              'inputs unacknowledged (back-pressure)', 1, 10_000_000, nodes=frozenset({_S})),
    ParamSpec('path_period_s', 0.5, 'least time between slam/path messages [s]; the last '
              'path is always published when idle', 0.0, 3600.0, nodes=frozenset({_S})),
    ParamSpec('input_reliability', 'best_effort', "QoS of odom and landmarks: 'best_effort' "
              "(connects to best-effort sensor drivers and to reliable publishers alike) or "
              "'reliable' (lossless; replay uses it; a best-effort publisher then never "
              "connects)", choices=('reliable', 'best_effort'), read_only=True,
              nodes=frozenset({_S})),
    # the odom / TF contract
    ParamSpec('odom_source', 'message', "where the base pose in odom_frame comes from for "
              "map -> odom: 'message' (the Odometry messages' pose, the driver's odom -> "
              "base) or 'twist' (their twist integrated, for drivers that leave pose empty)",
              choices=('message', 'twist'), read_only=True, nodes=frozenset({_S})),
    ParamSpec('publish_tf', True, 'broadcast map -> odom on /tf (when tf2_ros is '
              'importable); slam/map_to_odom carries it either way', read_only=True,
              nodes=frozenset({_S})),
    ParamSpec('transform_publish_period', 0.05, 're-broadcast the latest map -> odom on '
              '/tf this often [s], stamped now, so it does not go stale while the robot '
              'stands still; 0 = only on new estimates', 0.0, 10.0, nodes=frozenset({_S})),
    ParamSpec('input_merge_timeout_s', 0.1, 'odom and landmarks are merged by stamp; a '
              'message waits at most this long [s] for the other topic to catch up',
              0.001, 60.0, nodes=frozenset({_S})),
    ParamSpec('input_depth', 1000, 'history depth of the odom and landmarks subscriptions',
              1, 1_000_000, read_only=True, nodes=frozenset({_S})),
    # softcore_node: input validation (docs/reliability.md)
    ParamSpec('reset_on_time_jump', False, 'when an input topic\'s stamps jump back (a bag '
              'looping): true resets the filter (accelerator Reset, maps cleared, initial '
              'pose) and carries on from the new stamps; false refuses those inputs',
              nodes=frozenset({_S})),
    ParamSpec('time_jump_threshold_s', 1.0, 'a stamp going back by more than this on one '
              'input topic is a clock jump (see reset_on_time_jump); a smaller step back is '
              'always refused as out of order [s]', 0.0, 1e6, nodes=frozenset({_S})),
    ParamSpec('max_points_per_frame', 10_000, 'a landmarks cloud with more points '
              '(width * height) is refused', 1, 10_000_000, nodes=frozenset({_S})),
    ParamSpec('max_point_range', 1e4, 'a landmarks cloud with a point farther than this from '
              'the sensor (hypot(x, y, z)) is refused [m]', 1.0, 1e7, nodes=frozenset({_S})),
    ParamSpec('max_speed', 100.0, 'an odom message with |twist.linear.x| above this is '
              'refused [m/s]', 0.001, 1e6, nodes=frozenset({_S})),
    ParamSpec('max_yaw_rate', 100.0, 'an odom message with |twist.angular.z| above this is '
              'refused [rad/s]', 0.001, 1e6, nodes=frozenset({_S})),
    # softcore_node: data association and landmark management (ekf_fpga_slam.softcore)
    ParamSpec('gate_confidence', 0.99, 'chi-square confidence of the association gate '
              '(2 dof)', 1e-6, 0.999999, nodes=frozenset({_S})),
    ParamSpec('new_landmark_confidence', 0.9999, 'an unassociated detection starts a '
              'landmark only beyond this larger chi-square threshold (> gate_confidence)',
              1e-6, 0.99999999, nodes=frozenset({_S})),
    ParamSpec('known_gate_confidence', 0.999, 'chi-square confidence (2 dof) of an innovation '
              'gate for known-id detections (those outside are not used, counted in '
              'total_known_gated); 0: use every one', 0.0, 0.999999,
              nodes=frozenset({_S})),
    ParamSpec('first_estimate_jacobians', False, 'linearise updates at the predicted pose '
              'and the landmarks\' first estimates, and F at the last predicted pose '
              '(FEJ-EKF); false: the textbook EKF', nodes=frozenset({_S})),
    ParamSpec('max_predict_period', 0.1, 'epoch prediction: the odometry between two frames '
              'is composed in the soft-core and sent as one prediction with the next frame, '
              'or after this much time without a frame; slam/pose still follows every '
              'odometry message (0: one prediction per odometry message) [s]', 0.0, 60.0,
              nodes=frozenset({_S})),
    ParamSpec('fej_max_shift', 5.0, 'first-estimate Jacobians re-linearise a landmark (and '
              'F after an update) whose estimate moved farther than this [m]', 1e-6, 1e6,
              nodes=frozenset({_S})),
    ParamSpec('tentative_mode', 'softcore', "where tentative landmarks live: 'softcore' (held "
              "in the soft-core until confirmed) or 'provisional' (augmented at once, deleted "
              "unless confirmed)", choices=('softcore', 'provisional'), nodes=frozenset({_S})),
    ParamSpec('ambiguity_margin', 0.0, 'nearest neighbour refuses a pair unless it beats '
              'every rival in its gate by this much in d² (0: plain nearest neighbour)',
              0.0, 1e6, nodes=frozenset({_S})),
    ParamSpec('tentative_hits', 2, 'sightings a new unknown-id landmark needs before it '
              'enters the map (1: at once)', 1, 1000, nodes=frozenset({_S})),
    ParamSpec('tentative_window', 5, 'frames within which those sightings must fall '
              '(>= tentative_hits)', 1, 100_000, nodes=frozenset({_S})),
    ParamSpec('delete_misses', 10, 'delete a landmark after this many frames predicted in '
              'view but not seen (0: never)', 0, 1_000_000, nodes=frozenset({_S})),
    ParamSpec('delete_known', False, 'the deletion policy also applies to known ids',
              nodes=frozenset({_S})),
    ParamSpec('max_range', 0.0, "the sensor's range [m] (0: unbounded)", 0.0, 1e6,
              nodes=frozenset({_S})),
    ParamSpec('fov', 2.0 * _PI, "the sensor's field of view, centred on its x axis [rad]",
              1e-3, 2.0 * _PI, nodes=frozenset({_S})),
    ParamSpec('view_margin', 0.5, 'margin of the candidate and in-view regions [m]',
              0.0, 1e3, nodes=frozenset({_S})),
    ParamSpec('use_jcbb', False, 'associate by joint compatibility branch and bound '
              '(else nearest neighbour)', nodes=frozenset({_S})),
    ParamSpec('jcbb_max_nodes', 10000, 'JCBB search budget per frame', 1, 1_000_000_000,
              nodes=frozenset({_S})),
    ParamSpec('grid_cell', 0.0, 'cell of the landmark spatial index [m] (0: max_range / 2)',
              0.0, 1e6, nodes=frozenset({_S})),
    ParamSpec('start', 'reset', "'reset': restart the accelerator's map from the initial "
              "pose; 'resume': carry on with the map it holds", choices=('reset', 'resume'),
              read_only=True, nodes=frozenset({_S})),
    # accelerator_node only
    ParamSpec('map_period_s', 0.5, 'least time between slam/landmarks messages [s]; the '
              'final map is always published when idle', 0.0, 3600.0, nodes=frozenset({_A})),
    ParamSpec('markers_period_s', 1.0, 'least time between slam/landmark_markers [s]',
              0.05, 3600.0, nodes=frozenset({_A})),
    ParamSpec('markers_max', 200, 'at most this many landmarks drawn (nearest the robot)',
              0, 100_000, nodes=frozenset({_A})),
    ParamSpec('diagnostics_period_s', 1.0, 'period of the health status on /diagnostics [s] '
              '(one DiagnosticArray per node; the per-iteration timing is on '
              'accelerator/timing)', 0.05, 3600.0, nodes=frozenset({_A, _S})),
    ParamSpec('diagnostics_window_s', 10.0, 'the health level reflects the events of this '
              'recent window: OK again once it holds none [s]', 0.1, 86_400.0,
              nodes=frozenset({_A, _S})),
)

SPEC_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in SPECS}


def specs_for(node: str) -> tuple[ParamSpec, ...]:
    """Return the parameters a node declares.

    :param node: :data:`SOFTCORE` or :data:`ACCELERATOR`
    :return: its specs
    :raises ConfigError: for an unknown node
    """
    if node not in BOTH:
        raise ConfigError(f'node must be one of {sorted(BOTH)}, not {node!r}')
    return tuple(s for s in SPECS if node in s.nodes)


def defaults(node: str) -> dict[str, Value]:
    """Return the default values of a node's parameters.

    :param node: :data:`SOFTCORE` or :data:`ACCELERATOR`
    :return: name → default
    """
    return {s.name: s.default for s in specs_for(node)}


# -- typed configs -------------------------------------------------------------------------
def _validate(obj: object) -> None:
    for f in fields(obj):  # type: ignore[arg-type]
        if f.name in SPEC_BY_NAME:
            object.__setattr__(obj, f.name, SPEC_BY_NAME[f.name].check(getattr(obj, f.name)))


@dataclass(frozen=True)
class SharedParams:
    """The parameters shared by the two nodes' configurations.

    Each node declares only the ones it reads (:func:`specs_for`).
    """

    map_frame: str = 'map'
    odom_frame: str = 'odom'
    base_frame: str = 'base_link'
    sensor_x: float = 0.0
    sensor_y: float = 0.0
    sensor_yaw: float = 0.0
    range_std: float = 0.1
    bearing_std: float = 0.02
    v_std: float = 0.1
    omega_std: float = 0.1
    init_x: float = 0.0
    init_y: float = 0.0
    init_yaw: float = 0.0
    init_pos_std: float = 0.001
    init_yaw_std: float = 0.001
    pes: int = 4
    buffer: int = 8
    banks: int = 4
    clock_mhz: float = 70.0
    precision: str = 'float32'
    backend: str = 'emulate'
    schedule: str = 'paper'
    capacity: int = 2000
    rate_hz: float = 14.0
    mapping: str = 'global'
    local_map_landmarks: int = 60
    local_map_distance: float = 0.0
    autostart: bool = True

    def __post_init__(self) -> None:
        """Check every value against its spec.

        :raises ConfigError: naming the field
        """
        _validate(self)

    @property
    def sensor(self) -> SensorPose:
        """The sensor's mounting pose."""
        return SensorPose(self.sensor_x, self.sensor_y, self.sensor_yaw)

    @property
    def init_mu_v(self) -> Array:
        """The initial pose (3,)."""
        return np.array([self.init_x, self.init_y, self.init_yaw])

    @property
    def init_Sigma_vv(self) -> Array:
        """The initial pose covariance (3, 3)."""
        return np.diag([self.init_pos_std ** 2, self.init_pos_std ** 2, self.init_yaw_std ** 2])

    @property
    def R(self) -> Array:
        """The measurement noise diag(range_std², bearing_std²)."""
        return np.diag([self.range_std ** 2, self.bearing_std ** 2])

    def accelerator_config(self) -> AcceleratorConfig:
        """Build the accelerator's configuration.

        :return: the AcceleratorConfig
        :raises ConfigError: if the accelerator refuses a value
        """
        from ekf_fpga_slam.accelerator.config import AcceleratorConfig
        return AcceleratorConfig(pes=self.pes, buffer=self.buffer, banks=self.banks,
                                 clock_mhz=self.clock_mhz, precision=self.precision,
                                 backend=self.backend, capacity=self.capacity,
                                 schedule=self.schedule, rate_hz=self.rate_hz,
                                 mapping=self.mapping, local_capacity=self.local_capacity)

    @property
    def local_capacity(self) -> int:
        """Landmarks the accelerator's local map holds (``mapping: local``).

        The closing count and a frame's worth more; ``capacity`` when local maps close by
        distance only.
        """
        n = self.local_map_landmarks
        return min(n + 64, self.capacity) if n > 0 else self.capacity

    def local_mapper(self) -> LocalMapper | None:
        """Return the local maps' closing rule (None with ``mapping: global``).

        :return: the rule
        :raises ConfigError: if both limits are 0 with ``mapping: local``
        """
        from ekf_fpga_slam.softcore.local_maps import LocalMapper
        if self.mapping != 'local':
            return None
        return LocalMapper(self.local_map_landmarks, self.local_map_distance)


#: the fields of SharedParams: the configs take them whichever node declares them
SHARED_NAMES = frozenset(f.name for f in fields(SharedParams))


def _split(values: Mapping[str, object], own: Iterable[str]) -> tuple[dict[str, Any],
                                                                      dict[str, Any]]:
    own_set = set(own)
    unknown = sorted(set(values) - SHARED_NAMES - own_set)
    if unknown:
        raise ConfigError(f'parameters must be among {sorted(SHARED_NAMES | own_set)}, '
                          f'not {unknown!r}')
    shared = {k: v for k, v in values.items() if k in SHARED_NAMES}
    mine = {k: v for k, v in values.items() if k in own_set}
    return shared, mine


@dataclass(frozen=True)
class SoftcoreNodeParams:
    """softcore_node's configuration.

    :ivar shared: the shared parameters
    :ivar request_timeout_s: resend an unanswered request after this [s]
    :ivar path_max_length: poses kept in slam/path (0 all)
    :ivar max_pending_inputs: inputs queued at most (drop-oldest beyond)
    :ivar path_period_s: least time between slam/path messages [s]
    :ivar diagnostics_period_s: health status period [s]
    :ivar diagnostics_window_s: the health level's window [s]
    :ivar reset_on_time_jump: reset the filter when an input stream's stamps jump back
        (else refuse those inputs)
    :ivar time_jump_threshold_s: a step back larger than this is a clock jump [s]
    :ivar max_points_per_frame: refuse a landmarks cloud with more points
    :ivar max_point_range: refuse a landmarks cloud with a point farther than this [m]
    :ivar max_speed: refuse odometry with |v| above this [m/s]
    :ivar max_yaw_rate: refuse odometry with |ω| above this [rad/s]
    :ivar input_reliability: QoS reliability of the odom and landmarks subscriptions
    :ivar odom_source: the base pose in odom from the messages' pose or their twist
    :ivar publish_tf: broadcast map -> odom on /tf
    :ivar transform_publish_period: re-broadcast period of map -> odom [s] (0 never)
    """

    shared: SharedParams = SharedParams()
    request_timeout_s: float = 2.0
    path_max_length: int = 10_000
    max_pending_inputs: int = 1000
    path_period_s: float = 0.5
    diagnostics_period_s: float = 1.0
    diagnostics_window_s: float = 10.0
    input_reliability: str = 'best_effort'
    odom_source: str = 'message'
    publish_tf: bool = True
    transform_publish_period: float = 0.05
    input_depth: int = 1000
    input_merge_timeout_s: float = 0.1
    reset_on_time_jump: bool = False
    time_jump_threshold_s: float = 1.0
    max_points_per_frame: int = 10_000
    max_point_range: float = 1e4
    max_speed: float = 100.0
    max_yaw_rate: float = 100.0
    gate_confidence: float = 0.99
    new_landmark_confidence: float = 0.9999
    known_gate_confidence: float = 0.999
    range_std_per_m: float = 0.0
    v_density: float = 0.0
    omega_density: float = 0.0
    v_density_per_v: float = 0.0
    omega_density_per_omega: float = 0.0
    landmark_noise_density: float = 0.0
    first_estimate_jacobians: bool = False
    fej_max_shift: float = 5.0
    max_predict_period: float = 0.1
    tentative_mode: str = 'softcore'
    ambiguity_margin: float = 0.0
    tentative_hits: int = 2
    tentative_window: int = 5
    delete_misses: int = 10
    delete_known: bool = False
    max_range: float = 0.0
    fov: float = 2.0 * _PI
    view_margin: float = 0.5
    use_jcbb: bool = False
    jcbb_max_nodes: int = 10000
    grid_cell: float = 0.0
    start: str = 'reset'

    def __post_init__(self) -> None:
        """Check every value against its spec, and the soft-core's cross-field rules.

        :raises ConfigError: naming the field
        """
        _validate(self)
        self.softcore_config()

    def softcore_config(self) -> SoftCoreConfig:
        """Build the soft-core's configuration.

        :return: the SoftCoreConfig
        :raises ConfigError: if the soft-core refuses a combination (e.g. tentative_window
            < tentative_hits)
        """
        from ekf_fpga_slam.softcore.config import SoftCoreConfig
        s = self.shared
        return SoftCoreConfig(
            range_std=s.range_std, bearing_std=s.bearing_std, v_std=s.v_std,
            omega_std=s.omega_std, sensor=s.sensor, init_x=s.init_x, init_y=s.init_y,
            init_yaw=s.init_yaw, init_pos_std=s.init_pos_std, init_yaw_std=s.init_yaw_std,
            gate_confidence=self.gate_confidence,
            new_landmark_confidence=self.new_landmark_confidence,
            known_gate_confidence=self.known_gate_confidence,
            range_std_per_m=self.range_std_per_m, v_density=self.v_density,
            omega_density=self.omega_density, v_density_per_v=self.v_density_per_v,
            omega_density_per_omega=self.omega_density_per_omega,
            landmark_noise_density=self.landmark_noise_density,
            first_estimate_jacobians=self.first_estimate_jacobians,
            fej_max_shift=self.fej_max_shift, max_predict_period=self.max_predict_period,
            tentative_mode=self.tentative_mode,
            ambiguity_margin=self.ambiguity_margin, tentative_hits=self.tentative_hits,
            tentative_window=self.tentative_window,
            delete_misses=self.delete_misses, delete_known=self.delete_known,
            max_range=self.max_range if self.max_range > 0.0 else math.inf, fov=self.fov,
            view_margin=self.view_margin, use_jcbb=self.use_jcbb,
            jcbb_max_nodes=self.jcbb_max_nodes, grid_cell=self.grid_cell, start=self.start,
            local_maps=s.local_mapper())

    @classmethod
    def from_values(cls, values: Mapping[str, object]) -> SoftcoreNodeParams:
        """Build from a name → value map (missing names take their defaults).

        :param values: parameter values
        :return: the config
        :raises ConfigError: on an unknown name or a bad value
        """
        shared, mine = _split(values, (f.name for f in fields(cls) if f.name != 'shared'))
        return cls(shared=SharedParams(**shared), **mine)


@dataclass(frozen=True)
class AcceleratorNodeParams:
    """accelerator_node's configuration.

    :ivar shared: the shared parameters
    :ivar map_period_s: least time between slam/landmarks messages [s]
    :ivar markers_period_s: least time between slam/landmark_markers messages [s]
    :ivar markers_max: landmarks drawn at most
    :ivar diagnostics_period_s: health status period [s]
    :ivar diagnostics_window_s: the health level's window [s]
    """

    shared: SharedParams = SharedParams()
    map_period_s: float = 0.5
    markers_period_s: float = 1.0
    markers_max: int = 200
    diagnostics_period_s: float = 1.0
    diagnostics_window_s: float = 10.0

    def __post_init__(self) -> None:
        """Check every value against its spec.

        :raises ConfigError: naming the field
        """
        _validate(self)

    @classmethod
    def from_values(cls, values: Mapping[str, object]) -> AcceleratorNodeParams:
        """Build from a name → value map (missing names take their defaults).

        :param values: parameter values
        :return: the config
        :raises ConfigError: on an unknown name or a bad value
        """
        shared, mine = _split(values, (f.name for f in fields(cls) if f.name != 'shared'))
        return cls(shared=SharedParams(**shared), **mine)


# -- ROS side ------------------------------------------------------------------------------
def descriptor(spec: ParamSpec) -> Any:
    """Return the rcl_interfaces ParameterDescriptor of a spec.

    :param spec: the parameter
    :return: a ParameterDescriptor with range, description and read_only
    """
    from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
    d = ParameterDescriptor(description=spec.description, read_only=spec.read_only)
    if spec.choices:
        d.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    if isinstance(spec.default, float):
        # Accept an integer in a params file for a float parameter; the callback converts.
        d.dynamic_typing = True
        if spec.low is not None and spec.high is not None:
            d.floating_point_range = [FloatingPointRange(
                from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
    elif isinstance(spec.default, int) and not isinstance(spec.default, bool):
        if spec.low is not None and spec.high is not None:
            d.integer_range = [IntegerRange(from_value=int(spec.low), to_value=int(spec.high),
                                            step=1)]
    return d


def check_parameters(params: Iterable[Parameter]) -> Any:
    """Check our parameters against their specs (the ``on_set_parameters`` callback).

    :param params: the parameters being set
    :return: a SetParametersResult, unsuccessful with the reason on the first bad value
    """
    from rcl_interfaces.msg import SetParametersResult
    for p in params:
        spec = SPEC_BY_NAME.get(p.name)
        if spec is None:
            continue
        try:
            spec.check(p.value)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
    return SetParametersResult(successful=True)


def declare(node: Node, role: str) -> None:
    """Declare a node's parameters (with descriptors) and install the checking callback.

    :param node: the rclpy node
    :param role: :data:`SOFTCORE` or :data:`ACCELERATOR`
    :raises rclpy.exceptions.InvalidParameterValueException: if an override is refused
    :raises rclpy.exceptions.InvalidParameterTypeException: on an override of a wrong type
    """
    node.add_on_set_parameters_callback(check_parameters)
    for spec in specs_for(role):
        node.declare_parameter(spec.name, spec.default, descriptor(spec))


def read(node: Node, role: str) -> dict[str, Value]:
    """Read a node's declared parameter values (converted to their spec types).

    :param node: the rclpy node
    :param role: :data:`SOFTCORE` or :data:`ACCELERATOR`
    :return: name → value
    :raises ConfigError: if a value does not fit its spec
    """
    return {s.name: s.check(node.get_parameter(s.name).value) for s in specs_for(role)}
