"""The parameter table: one row per node parameter, the only place a parameter is declared.

Each row of :class:`P` gives a parameter's name (the attribute's), type and default (the
default's), range (``low``/``high`` for numbers, ``choices`` for strings), unit, the nodes
that read it, whether it is read-only, and what it means. From this table:

- the nodes declare their ROS parameters (``ekf_fpga_slam.nodes.params``: descriptors with
  ``FloatingPointRange``/``IntegerRange`` and ``read_only``), each node only the rows naming it;
- the cores' typed configurations take their defaults (``SoftCoreConfig``,
  ``AcceleratorConfig``, ``HealthConfig``, ``ExtractorConfig``: ``x: float = P.x.default``)
  and are built from a node's values (:func:`softcore_config`, :func:`accelerator_config`,
  :func:`health_config`, :func:`extractor_config`);
- command-line options that set a parameter take its default and choices;
- the parameters table of ``docs/interface.md`` is generated (:func:`markdown_table`,
  ``python -m ekf_fpga_slam.parameters docs/interface.md``, ``make docs``).

Adding a parameter is one row here plus the code that reads it (``values[P.x]``).
This module imports no ROS and no core at import time (the cores import it for their
defaults).
"""
from __future__ import annotations

import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Generic, TypeVar, cast

import numpy as np

from ekf_fpga_slam.errors import ConfigError

if TYPE_CHECKING:
    from ekf_fpga_slam.accelerator.config import AcceleratorConfig
    from ekf_fpga_slam.accelerator.health import HealthConfig
    from ekf_fpga_slam.frontend.extractor import ExtractorConfig
    from ekf_fpga_slam.models import Array
    from ekf_fpga_slam.softcore.config import SoftCoreConfig
    from ekf_fpga_slam.softcore.hypotheses import MultiConfig
    from ekf_fpga_slam.softcore.local_maps import LocalMapper

Value = bool | int | float | str
T = TypeVar('T', bool, int, float, str)

#: the nodes, as named in a row's ``nodes``
SOFTCORE = 'softcore'
ACCELERATOR = 'accelerator'
EXTRACTOR = 'extractor'
NODES = (SOFTCORE, ACCELERATOR, EXTRACTOR)

_S = frozenset({SOFTCORE})
_A = frozenset({ACCELERATOR})
_E = frozenset({EXTRACTOR})
_SA = frozenset({SOFTCORE, ACCELERATOR})
_PI = math.pi


class Param(Generic[T]):
    """One parameter (a row of :class:`P`; its name is the attribute's).

    :param default: the default value; its type is the parameter's type
    :param description: what it means
    :param nodes: which nodes read (and so declare) it
    :param unit: its unit ('' for none)
    :param low: smallest allowed value (numbers), inclusive
    :param high: largest allowed value (numbers), inclusive
    :param choices: allowed values (strings)
    :param read_only: cannot change after start-up
    """

    def __init__(self, default: T, description: str, nodes: frozenset[str], unit: str = '',
                 low: float | None = None, high: float | None = None,
                 choices: tuple[str, ...] = (), read_only: bool = False) -> None:
        """Hold the row (the name is set when the class :class:`P` is built)."""
        self.name = ''
        self.default: T = default
        self.description = description
        self.nodes = nodes
        self.unit = unit
        self.low = low
        self.high = high
        self.choices = choices
        self.read_only = read_only

    def __set_name__(self, owner: type, name: str) -> None:
        """Take the attribute's name as the parameter's."""
        self.name = name

    def __repr__(self) -> str:
        """Return ``Param('name')``."""
        return f'Param({self.name!r})'

    @property
    def type_name(self) -> str:
        """The parameter's type: 'bool', 'int', 'float' or 'string'."""
        return 'string' if isinstance(self.default, str) else type(self.default).__name__

    def check(self, value: object) -> T:
        """Return ``value`` converted to this parameter's type, or raise.

        :param value: a candidate value
        :return: the value (an int given for a float parameter becomes a float)
        :raises ConfigError: on a wrong type, a value out of range or not among the choices
        """
        return cast(T, self._checked(value))

    def _checked(self, value: object) -> Value:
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


class P:
    """The table: every parameter of softcore_node, accelerator_node and the extractor node."""

    # -- frames
    map_frame = Param('map', 'the global frame of slam/pose and slam/landmarks', _SA,
                      read_only=True)
    odom_frame = Param('odom', 'the odometry frame (map -> odom transform)', _S, read_only=True)
    base_frame = Param('base_link', 'the robot base frame', _S, read_only=True)
    # -- the sensor's mounting pose in the base frame
    sensor_x = Param(0.0, "the sensor's forward offset in the base frame", _S, 'm',
                     -100.0, 100.0)
    sensor_y = Param(0.0, "the sensor's left offset in the base frame", _S, 'm', -100.0, 100.0)
    sensor_yaw = Param(0.0, "the sensor's yaw in the base frame", _S, 'rad', -_PI, _PI)
    sensor_pose_source = Param('parameters', "where the sensor's pose in base_frame comes "
                               "from: 'parameters' (sensor_x, sensor_y, sensor_yaw) or 'tf' "
                               '(base_frame -> the landmarks\' frame_id on /tf_static or /tf, '
                               'looked up once, before the first frame is processed: inputs '
                               'wait for it; needs tf2_msgs)', _S,
                               choices=('parameters', 'tf'), read_only=True)
    # -- measurement and motion noise
    range_std = Param(0.1, 'range noise std at range 0: R = diag(range_std², bearing_std²)',
                      _S, 'm', 1e-6, 100.0)
    bearing_std = Param(0.02, 'bearing noise std', _S, 'rad', 1e-6, _PI)
    range_std_per_m = Param(0.0, 'growth of the range noise std with the range r: variance '
                            'range_std² + (range_std_per_m·r)², r predicted for updates and '
                            'gating, measured for a new landmark (0: constant)', _S, 'm/m',
                            0.0, 10.0)
    v_std = Param(0.1, "std of each odometry sample's v over one odometry period T̄ (the "
                  'median of the last positive odometry intervals), carried as the '
                  'white-noise density v_std²·T̄ on v; Q is the densities\' integral over each '
                  'predicted interval, so frames splitting an interval do not change its noise',
                  _S, 'm/s', 0.0, 100.0)
    omega_std = Param(0.1, "the same for ω: std of each sample's omega over T̄, density "
                      'omega_std²·T̄', _S, 'rad/s', 0.0, 100.0)
    v_density = Param(0.0, 'further odometry noise density of v: adds v_density² to the '
                      'density of v', _S, 'm/s·√s', 0.0, 100.0)
    omega_density = Param(0.0, 'further noise density of ω: adds omega_density² to the '
                          'density of ω', _S, 'rad/s·√s', 0.0, 100.0)
    v_density_per_v = Param(0.0, 'density of v per unit of |v|: adds (v_density_per_v·v)² to '
                            'the density of v', _S, '√s', 0.0, 100.0)
    omega_density_per_omega = Param(0.0, 'density of ω per unit of |ω|: adds '
                                    '(omega_density_per_omega·ω)² to the density of ω', _S,
                                    '√s', 0.0, 100.0)
    landmark_noise_density = Param(0.0, 'landmark random walk: each prediction over dt adds '
                                   'landmark_noise_density·dt to every landmark coordinate\'s '
                                   'variance (0: static landmarks, the textbook filter; a '
                                   'small value keeps long float32 runs positive definite)',
                                   _S, 'm²/s', 0.0, 1.0)
    # -- initial pose
    init_x = Param(0.0, 'initial robot x in map', _SA, 'm', -1e6, 1e6)
    init_y = Param(0.0, 'initial robot y in map', _SA, 'm', -1e6, 1e6)
    init_yaw = Param(0.0, 'initial robot yaw in map', _SA, 'rad', -_PI, _PI)
    init_pos_std = Param(0.001, 'std of the initial x and y', _SA, 'm', 0.0, 1e3)
    init_yaw_std = Param(0.001, 'std of the initial yaw', _SA, 'rad', 0.0, 2.0 * _PI)
    autostart = Param(True, 'configure and activate at start-up', _SA, read_only=True)
    executor = Param('events', "what runs the node's callbacks in its own process: events "
                     "(rclpy's C++ EventsExecutor, the faster) or single "
                     '(SingleThreadedExecutor, the fallback)', frozenset(NODES),
                     choices=('events', 'single'), read_only=True)
    # -- the accelerator (the paper's platform by default)
    pes = Param(4, 'processing elements', _A, '', 1, 64, read_only=True)
    buffer = Param(8, 'PE on-chip buffer j', _A, 'words', 1, 1024, read_only=True)
    banks = Param(4, 'external memory banks', _A, '', 1, 16, read_only=True)
    clock_mhz = Param(70.0, 'accelerator clock', _A, 'MHz', 1.0, 10000.0, read_only=True)
    precision = Param('float32', 'accelerator word type', _A,
                      choices=('float32', 'float64'), read_only=True)
    accumulator = Param('word', "emulate backend: precision of the PEs' products and sums, "
                        "'word' (rounded to the word type, the paper's) or 'float64' (rounded "
                        'to the word type only when written to a memory bank)', _A,
                        choices=('word', 'float64'), read_only=True)
    registers = Param('word', "emulate backend: precision of μ, Σ_vv and the on-chip registers "
                      "(S, S⁻¹, the gain's on-chip rows), 'word' or 'float64' (a "
                      'double-precision register file beside the banks)', _A,
                      choices=('word', 'float64'), read_only=True)
    backend = Param('emulate', "functional backend: 'emulate' (bit-exact PEs) or 'host' "
                    '(BLAS)', _A, choices=('emulate', 'host'), read_only=True)
    schedule = Param('paper', "update schedule: 'paper' (Table 2) or 'reuse' (reuse HΣ̄ of "
                     '(11) in (12))', _A, choices=('paper', 'reuse'), read_only=True)
    capacity = Param(2000, 'landmarks the external memory holds at most', _A, '', 1, 100_000,
                     read_only=True)
    rate_hz = Param(14.0, 'target EKF iteration rate (the real-time margin)', _A, 'Hz',
                    0.01, 10_000.0)
    # -- local maps (both nodes: the soft-core closes and joins them, the accelerator holds
    #    the global map and the open local map)
    mapping = Param('global', "'global': one map (the paper's); 'local': bounded local maps "
                    'joined into the global map (per-frame work bounded by the local map)',
                    _SA, choices=('global', 'local'), read_only=True)
    local_map_landmarks = Param(60, "mapping 'local': close a local map holding this many "
                                'landmarks (0: never by count)', _SA, '', 0, 100_000,
                                read_only=True)
    local_map_distance = Param(0.0, "mapping 'local': close a local map when the robot is this "
                               'far from its origin (0: never by distance)', _S, 'm', 0.0, 1e6,
                               read_only=True)
    # -- softcore_node: the offload channel, outputs and input queue
    request_timeout_s = Param(2.0, 'resend an unanswered offload request after this (the '
                              'accelerator answers a resend as a duplicate, never applies it '
                              'twice)', _S, 's', 0.01, 3600.0)
    path_max_length = Param(10_000, 'poses kept in slam/path, the oldest dropped beyond (0: '
                            'all, growing without bound)', _S, '', 0, 10_000_000)
    max_pending_inputs = Param(1000, 'inputs queued in the soft-core at most: when full, the '
                               'oldest queued input is dropped and counted '
                               '(total_dropped_inputs; it counts as processed). A lossless '
                               'replay never fills it', _S, '', 1, 10_000_000)
    path_period_s = Param(0.5, 'least time between slam/path messages; the last path is '
                          'always published when the inputs pause', _S, 's', 0.0, 3600.0)
    input_reliability = Param('best_effort', "QoS of odom and landmarks: 'best_effort' "
                              '(connects to best-effort sensor drivers and to reliable '
                              "publishers alike) or 'reliable' (lossless; replay uses it; a "
                              'best-effort publisher then never connects)', _S,
                              choices=('reliable', 'best_effort'), read_only=True)
    # -- softcore_node: the odom / TF contract
    odom_source = Param('message', "where the base pose in odom_frame comes from for map -> "
                        "odom: 'message' (the Odometry messages' pose, the driver's odom -> "
                        "base), 'twist' (their twist integrated, for drivers that leave "
                        "pose empty) or 'tf' (odom_frame -> base_frame on /tf, interpolated "
                        'to the estimate\'s stamp; needs tf2_msgs)', _S,
                        choices=('message', 'twist', 'tf'), read_only=True)
    tf_timeout_s = Param(0.5, "odom_source 'tf': an estimate waits at most this long for "
                         "odom_frame -> base_frame at its stamp to arrive on /tf; then its map "
                         '-> odom is not published (logged, counted in tf_missing)', _S, 's',
                         0.0, 60.0)
    publish_tf = Param(True, 'broadcast map -> odom on /tf (when tf2_ros or tf2_msgs is '
                       'importable); slam/map_to_odom carries it either way', _S,
                       read_only=True)
    transform_publish_period = Param(0.05, 're-broadcast the latest map -> odom on /tf this '
                                     'often, stamped now, so it does not go stale while the '
                                     'robot stands still (0: only on new estimates)', _S, 's',
                                     0.0, 10.0)
    input_merge_timeout_s = Param(0.1, 'odom and landmarks are merged by stamp; a message '
                                  'waits at most this long for the other topic to catch up',
                                  _S, 's', 0.001, 60.0)
    input_depth = Param(1000, 'history depth of the odom and landmarks subscriptions', _S, '',
                        1, 1_000_000, read_only=True)
    # -- softcore_node: input validation (docs/reliability.md)
    reset_on_time_jump = Param(False, "when an input topic's stamps jump back (a bag looping): "
                               'true resets the filter (accelerator Reset, maps cleared, '
                               'initial pose) and carries on from the new stamps; false '
                               'refuses those inputs', _S)
    time_jump_threshold_s = Param(1.0, 'a stamp going back by more than this on one input '
                                  'topic is a clock jump (see reset_on_time_jump); a smaller '
                                  'step back is always refused as out of order', _S, 's',
                                  0.0, 1e6)
    max_points_per_frame = Param(10_000, 'a landmarks cloud with more points (width · height) '
                                 'is refused', _S, '', 1, 10_000_000)
    max_point_range = Param(1e4, 'a landmarks cloud with a point farther than this from the '
                            'sensor (hypot(x, y, z)) is refused', _S, 'm', 1.0, 1e7)
    max_speed = Param(100.0, 'an odom message with |twist.linear.x| above this is refused', _S,
                      'm/s', 0.001, 1e6)
    max_yaw_rate = Param(100.0, 'an odom message with |twist.angular.z| above this is refused',
                         _S, 'rad/s', 0.001, 1e6)
    # -- softcore_node: association, linearisation and landmark management
    gate_confidence = Param(0.99, 'chi-square confidence of the association gate (2 dof)', _S,
                            '', 1e-6, 0.999999)
    new_landmark_confidence = Param(0.9999, 'an unassociated detection starts a landmark only '
                                    'beyond this larger chi-square threshold (> '
                                    'gate_confidence)', _S, '', 1e-6, 0.99999999)
    known_gate_confidence = Param(0.999, 'chi-square confidence (2 dof) of an innovation gate '
                                  'for known-id detections (those outside are not used, '
                                  'counted in total_known_gated); 0: use every one', _S, '',
                                  0.0, 0.999999)
    first_estimate_jacobians = Param(False, 'linearise updates at the predicted pose and the '
                                     "landmarks' first estimates, and F at the last predicted "
                                     'pose (FEJ-EKF), in place of the default '
                                     'observability-constrained linearisation', _S)
    observability_constrained = Param(True, 'linearise updates at the latest estimates, '
                                      'projected to the nearest Jacobians that leave global '
                                      'translation and rotation unobserved, and F at the '
                                      'last predicted pose (OC-EKF); false (and '
                                      'first_estimate_jacobians false): the textbook EKF',
                                      _S)
    max_predict_period = Param(0.1, 'epoch prediction: the odometry between two frames is '
                               'composed in the soft-core and sent as one prediction with the '
                               'next frame, or once it spans this much time (odometry stamps) '
                               'without a frame; '
                               'slam/pose still follows every odometry message (0: one '
                               'prediction per odometry message)', _S, 's', 0.0, 60.0)
    fej_max_shift = Param(5.0, 'first-estimate (and observability-constrained) Jacobians '
                          're-linearise a landmark (and F after an update) whose estimate '
                          'moved farther than this (a loop closure is not motion)', _S, 'm',
                          1e-6, 1e6)
    tentative_mode = Param('softcore', "where tentative landmarks live: 'softcore' (held in "
                           "the soft-core until confirmed) or 'provisional' (augmented at "
                           'once, deleted unless confirmed)', _S,
                           choices=('softcore', 'provisional'))
    ambiguity_margin = Param(0.0, 'nearest neighbour refuses a pair unless it beats every '
                             'rival in its gate by this much in d² (0: plain nearest '
                             'neighbour)', _S, '', 0.0, 1e6)
    tentative_hits = Param(2, 'sightings a new unknown-id landmark needs before it enters the '
                           'map (1: at once)', _S, '', 1, 1000)
    tentative_window = Param(5, 'frames within which those sightings must fall (>= '
                             'tentative_hits)', _S, '', 1, 100_000)
    delete_misses = Param(10, 'delete a landmark after this many frames predicted in view but '
                          'not seen (0: never)', _S, '', 0, 1_000_000)
    delete_known = Param(False, 'the deletion policy also applies to known ids', _S)
    max_range = Param(0.0, "the sensor's range (0: unbounded)", _S, 'm', 0.0, 1e6)
    fov = Param(2.0 * _PI, "the sensor's field of view, centred on its x axis", _S, 'rad',
                1e-3, 2.0 * _PI)
    view_margin = Param(0.5, 'margin of the candidate and in-view regions', _S, 'm', 0.0, 1e3)
    use_jcbb = Param(False, 'associate by joint compatibility branch and bound (else nearest '
                     'neighbour)', _S)
    jcbb_max_nodes = Param(10000, 'JCBB search budget per frame', _S, '', 1, 1_000_000_000)
    grid_cell = Param(0.0, 'cell of the landmark spatial index (0: max_range / 2)', _S, 'm',
                      0.0, 1e6)
    association = Param('single', "'single': one association per frame (nearest neighbour or "
                        "JCBB, as set above); 'multi': through an ambiguous frame keep several "
                        'hypotheses (each a full EKF state in one of the accelerator\'s '
                        'max_hypotheses slots), scored by their innovation likelihood; the '
                        "published pose and map are the most likely one's (mapping 'global' "
                        'only)', _S, choices=('single', 'multi'), read_only=True)
    max_hypotheses = Param(1, "the accelerator's hypothesis slots, and the hypotheses the "
                           "soft-core keeps at most with association 'multi' (>= 2 then; the "
                           "accelerator's must be >= the soft-core's; 1 with mapping 'local')",
                           _SA, '', 1, 64, read_only=True)
    mh_ratio = Param(100.0, "association 'multi': a frame branches when a detection's second "
                     "option is within this likelihood ratio of the chosen one", _S, '',
                     1.000001, 1e12, read_only=True)
    mh_prune = Param(1e-3, "association 'multi': a hypothesis less likely than this times the "
                     'best one is dropped', _S, '', 1e-12, 0.999999, read_only=True)
    start = Param('auto', "'auto': resume the session of a soft-core that died (its "
                  'snapshot left in session_dir) where it stopped, else as reset; '
                  "'reset': restart the accelerator's map from the initial pose; "
                  "'resume': carry on with the map it holds (read back)", _S,
                  choices=('auto', 'reset', 'resume'), read_only=True)
    session_dir = Param('', "directory of the soft-core's session snapshot ('' = "
                        '$ROS_HOME/ekf_fpga_slam/sessions/<node name>; replay passes '
                        'OUT/session): written while active, removed at a clean shutdown',
                        _S, read_only=True)
    session_snapshot_period_s = Param(0.5, "least time between two snapshots of the "
                                      "soft-core's state, taken between inputs (a crashed "
                                      'soft-core resumes from the last); 0: after every '
                                      'input', _S, 's', 0.0, 3600.0)
    # -- both nodes: health on /diagnostics
    diagnostics_period_s = Param(1.0, 'period of the health status on /diagnostics (one '
                                 'DiagnosticArray per node; the per-iteration timing is on '
                                 'accelerator/timing)', _SA, 's', 0.05, 3600.0)
    diagnostics_window_s = Param(10.0, 'the health level reflects the events of this recent '
                                 'window: OK again once it holds none', _SA, 's', 0.1, 86_400.0)
    # -- accelerator_node: outputs
    map_period_s = Param(0.5, 'least time between slam/landmarks messages; the final map is '
                         'always published when idle', _A, 's', 0.0, 3600.0)
    markers_period_s = Param(1.0, 'least time between slam/landmark_markers messages', _A, 's',
                             0.05, 3600.0)
    markers_max = Param(200, 'at most this many landmarks drawn (nearest the robot)', _A, '',
                        0, 100_000)
    map_file = Param('map.yaml', 'where the save_map service writes the map', _A)
    # -- accelerator_node: reliability (docs/reliability.md)
    checkpoints = Param(True, "checkpoint the accelerator's state (a killed accelerator "
                        'restarts from the newest valid one); false: never', _A, read_only=True)
    checkpoint_dir = Param('', "directory of the accelerator's checkpoints ('' = "
                           '$ROS_HOME/ekf_fpga_slam/checkpoints/<node name>, ROS_HOME '
                           'defaulting to ~/.ros; replay passes OUT/checkpoints); the newest '
                           'valid one is restored at start', _A, read_only=True)
    checkpoint_every_ops = Param(200, 'checkpoint after this many requests (0: only by time '
                                 'and at shutdown)', _A, '', 0, 100_000_000)
    checkpoint_period_s = Param(5.0, 'checkpoint at least this often while requests arrive '
                                '(0: never by time)', _A, 's', 0.0, 86_400.0)
    checkpoint_keep = Param(3, 'checkpoint files retained (the newest)', _A, '', 1, 1000,
                            read_only=True)
    health_every_ops = Param(50, 'check the covariance diagonal blocks every this many '
                             'requests (0: never)', _A, '', 0, 100_000_000, read_only=True)
    health_sweep_every = Param(20, 'sweep the whole covariance for symmetry every this many '
                               'checks (0: never)', _A, '', 0, 100_000_000, read_only=True)
    health_variance_floor = Param(1e-12, 'smallest variance / block eigenvalue kept by the '
                                  'health repair', _A, 'm², rad²', 1e-30, 1.0, read_only=True)
    # -- landmark_extractor_node: the scan front-end (docs/scan.md)
    min_diameter = Param(0.05, 'smallest pole or trunk diameter kept', _E, 'm', 0.0, 10.0)
    max_diameter = Param(0.6, 'largest pole or trunk diameter kept (> min_diameter)', _E, 'm',
                         1e-3, 10.0)
    jump_distance = Param(0.3, 'a range step larger than this between neighbouring beams '
                          'splits segments', _E, 'm', 1e-3, 100.0)
    max_missing_beams = Param(1, 'missing returns (or holes) bridged inside a segment', _E, '',
                              0, 100)
    min_beams = Param(2, 'a segment needs at least this many usable beams', _E, '', 1, 10_000)
    reflector_intensity = Param(0.0, 'keep only segments with a beam of at least this '
                                'intensity (0: intensities not used)', _E, '', 0.0, 1e9)
    fit_cut_segments = Param(False, 'keep a segment cut by an occluder, the scan edge or the '
                             'maximum range when a circle fit of its visible arc has an '
                             'admissible diameter and a well-conditioned centre (the fitted '
                             'centre is the landmark); false: drop cut segments', _E)


#: every row, in table order
SPECS: tuple[Param[bool] | Param[int] | Param[float] | Param[str], ...] = tuple(
    v for v in vars(P).values() if isinstance(v, Param))
#: name → row
SPEC_BY_NAME: dict[str, Param[bool] | Param[int] | Param[float] | Param[str]] = {
    s.name: s for s in SPECS}


def specs_for(node: str) -> tuple[Param[bool] | Param[int] | Param[float] | Param[str], ...]:
    """Return the rows a node declares (the parameters it reads).

    :param node: :data:`SOFTCORE`, :data:`ACCELERATOR` or :data:`EXTRACTOR`
    :return: its rows, in table order
    :raises ConfigError: for an unknown node
    """
    if node not in NODES:
        raise ConfigError(f'node must be one of {list(NODES)}, not {node!r}')
    return tuple(s for s in SPECS if node in s.nodes)


def names_for(node: str) -> frozenset[str]:
    """Return the names of the parameters a node declares.

    :param node: :data:`SOFTCORE`, :data:`ACCELERATOR` or :data:`EXTRACTOR`
    :return: the names
    :raises ConfigError: for an unknown node
    """
    return frozenset(s.name for s in specs_for(node))


class Values:
    """Checked parameter values (one node's, or any nodes'), read by row: ``values[P.x]``.

    Missing names take their defaults.

    :param values: name → value
    :param node: the node whose parameters these are (only its rows may be given and read);
        None: any row
    :raises ConfigError: on an unknown name, another node's parameter or a bad value
    """

    def __init__(self, values: Mapping[str, object] | None = None,
                 node: str | None = None) -> None:
        """Check every value against its row."""
        allowed = names_for(node) if node is not None else frozenset(SPEC_BY_NAME)
        given = dict(values or {})
        unknown = sorted(set(given) - allowed)
        if unknown:
            where = f"{node}'s parameters" if node is not None else 'the parameters'
            raise ConfigError(f'names must be among {where} {sorted(allowed)}, not {unknown!r}')
        self.node = node
        self._values: dict[str, Value] = {
            s.name: s.check(given[s.name]) if s.name in given else s.default
            for s in SPECS if s.name in allowed}

    def __getitem__(self, p: Param[T]) -> T:
        """Return a row's value, typed as the row.

        :param p: the row (``P.x``)
        :return: its value
        :raises ConfigError: if ``p`` is not a parameter of this node
        """
        if p.name not in self._values:
            raise ConfigError(f'{p.name} must be a parameter of {self.node}, which declares '
                              f'{sorted(self._values)}')
        return cast(T, self._values[p.name])

    def __repr__(self) -> str:
        """Return ``Values({...}, node)``."""
        return f'Values({self._values!r}, {self.node!r})'

    def as_dict(self) -> dict[str, Value]:
        """Return name → value (every name, defaults included).

        :return: a new dict
        """
        return dict(self._values)

    def replace(self, **changes: object) -> Values:
        """Return these values with some changed.

        :param changes: name → new value
        :return: the new values (checked)
        :raises ConfigError: as the constructor
        """
        return Values({**self._values, **changes}, self.node)


def initial_pose(v: Values) -> tuple[Array, Array]:
    """Return the initial pose and its covariance.

    :param v: values (of either node)
    :return: μ_v (3,), Σ_vv (3, 3)
    """
    pos = v[P.init_pos_std] ** 2
    return (np.array([v[P.init_x], v[P.init_y], v[P.init_yaw]]),
            np.diag([pos, pos, v[P.init_yaw_std] ** 2]))


def softcore_config(v: Values) -> SoftCoreConfig:
    """Build the soft-core's configuration from softcore_node's values.

    :param v: the values
    :return: the SoftCoreConfig (``max_range`` 0 becomes inf, unbounded)
    :raises ConfigError: if the soft-core refuses a combination (e.g. tentative_window <
        tentative_hits)
    """
    from ekf_fpga_slam.models import SensorPose
    from ekf_fpga_slam.softcore.config import SoftCoreConfig
    max_range = v[P.max_range]
    return SoftCoreConfig(
        range_std=v[P.range_std], bearing_std=v[P.bearing_std],
        v_std=v[P.v_std], omega_std=v[P.omega_std],
        sensor=SensorPose(v[P.sensor_x], v[P.sensor_y], v[P.sensor_yaw]),
        init_x=v[P.init_x], init_y=v[P.init_y], init_yaw=v[P.init_yaw],
        init_pos_std=v[P.init_pos_std], init_yaw_std=v[P.init_yaw_std],
        gate_confidence=v[P.gate_confidence],
        new_landmark_confidence=v[P.new_landmark_confidence],
        known_gate_confidence=v[P.known_gate_confidence],
        range_std_per_m=v[P.range_std_per_m], v_density=v[P.v_density],
        omega_density=v[P.omega_density], v_density_per_v=v[P.v_density_per_v],
        omega_density_per_omega=v[P.omega_density_per_omega],
        landmark_noise_density=v[P.landmark_noise_density],
        first_estimate_jacobians=v[P.first_estimate_jacobians],
        observability_constrained=v[P.observability_constrained],
        fej_max_shift=v[P.fej_max_shift], max_predict_period=v[P.max_predict_period],
        tentative_mode=v[P.tentative_mode], ambiguity_margin=v[P.ambiguity_margin],
        tentative_hits=v[P.tentative_hits], tentative_window=v[P.tentative_window],
        delete_misses=v[P.delete_misses], delete_known=v[P.delete_known],
        max_range=max_range if max_range > 0.0 else math.inf, fov=v[P.fov],
        view_margin=v[P.view_margin], use_jcbb=v[P.use_jcbb],
        jcbb_max_nodes=v[P.jcbb_max_nodes], grid_cell=v[P.grid_cell],
        start=v[P.start], local_maps=local_mapper(v))


def multi_config(v: Values) -> MultiConfig | None:
    """Return the multi-hypothesis settings from softcore_node's values (None: 'single').

    :param v: the values
    :return: the MultiConfig with association 'multi', else None
    :raises ConfigError: if association is 'multi' with mapping 'local', with the sensor pose
        from TF, or with max_hypotheses < 2
    """
    from ekf_fpga_slam.softcore.hypotheses import MultiConfig
    if v[P.association] != 'multi':
        return None
    if v[P.mapping] != 'global':
        raise ConfigError(f"association 'multi' needs mapping 'global', not "
                          f'{v[P.mapping]!r} (local maps keep one hypothesis)')
    if v[P.sensor_pose_source] != 'parameters':
        raise ConfigError(f"association 'multi' needs sensor_pose_source 'parameters', not "
                          f'{v[P.sensor_pose_source]!r} (every hypothesis is built with the '
                          f'sensor pose at configuration)')
    if v[P.max_hypotheses] < 2:
        raise ConfigError(f"association 'multi' needs max_hypotheses >= 2 (the accelerator's "
                          f"hypothesis slots and the soft-core's cap), not "
                          f'{v[P.max_hypotheses]}')
    return MultiConfig(max_hypotheses=v[P.max_hypotheses], ratio=v[P.mh_ratio],
                       prune=v[P.mh_prune])


#: landmarks a local map holds beyond its closing count (a frame's worth of new ones)
LOCAL_CAPACITY_MARGIN = 64


def local_capacity(v: Values) -> int:
    """Return the landmarks the accelerator's local map holds (``mapping: local``).

    The closing count and :data:`LOCAL_CAPACITY_MARGIN` more; ``capacity`` when local maps
    close by distance only.

    :param v: the values
    :return: the local map's capacity
    """
    n, cap = v[P.local_map_landmarks], v[P.capacity]
    return min(n + LOCAL_CAPACITY_MARGIN, cap) if n > 0 else cap


def local_mapper(v: Values) -> LocalMapper | None:
    """Return the local maps' closing rule (None with ``mapping: global``).

    :param v: the values
    :return: the rule
    :raises ConfigError: if both limits are 0 with ``mapping: local``
    """
    from ekf_fpga_slam.softcore.local_maps import LocalMapper
    if v[P.mapping] != 'local':
        return None
    return LocalMapper(v[P.local_map_landmarks], v[P.local_map_distance])


def accelerator_config(v: Values) -> AcceleratorConfig:
    """Build the accelerator's configuration from accelerator_node's values.

    :param v: the values
    :return: the AcceleratorConfig
    :raises ConfigError: if the accelerator refuses a value
    """
    from ekf_fpga_slam.accelerator.config import AcceleratorConfig
    return AcceleratorConfig(pes=v[P.pes], buffer=v[P.buffer], banks=v[P.banks],
                             clock_mhz=v[P.clock_mhz], precision=v[P.precision],
                             accumulator=v[P.accumulator], registers=v[P.registers],
                             backend=v[P.backend], capacity=v[P.capacity],
                             schedule=v[P.schedule], rate_hz=v[P.rate_hz],
                             mapping=v[P.mapping], local_capacity=local_capacity(v))


def health_config(v: Values) -> HealthConfig:
    """Build the accelerator's numerical health checks from accelerator_node's values.

    :param v: the values
    :return: the HealthConfig
    """
    from ekf_fpga_slam.accelerator.health import HealthConfig
    return HealthConfig(every_ops=v[P.health_every_ops],
                        sweep_every=v[P.health_sweep_every],
                        variance_floor=v[P.health_variance_floor])


def extractor_config(v: Values) -> ExtractorConfig:
    """Build the scan front-end's configuration from the extractor node's values.

    :param v: the values
    :return: the ExtractorConfig
    :raises ConfigError: if min_diameter >= max_diameter
    """
    from ekf_fpga_slam.frontend.extractor import ExtractorConfig
    return ExtractorConfig(min_diameter=v[P.min_diameter],
                           max_diameter=v[P.max_diameter],
                           jump_distance=v[P.jump_distance],
                           max_missing_beams=v[P.max_missing_beams],
                           min_beams=v[P.min_beams],
                           reflector_intensity=v[P.reflector_intensity],
                           fit_cut_segments=v[P.fit_cut_segments])


def only(values: Mapping[str, object], node: str) -> dict[str, object]:
    """Return the entries of a params file that a node declares (rclpy ignores the others).

    :param values: name → value (e.g. a bag's params.yaml)
    :param node: :data:`SOFTCORE`, :data:`ACCELERATOR` or :data:`EXTRACTOR`
    :return: the node's entries
    """
    mine = names_for(node)
    return {k: v for k, v in values.items() if k in mine}


# -- the docs' table ----------------------------------------------------------------------
#: the marker line in docs/interface.md after which the generated table stands
MARKER = '<!-- parameters table: generated from ekf_fpga_slam/parameters.py -->'


def _num(x: float) -> str:
    for k, text in ((1, 'π'), (2, '2π'), (-1, '−π')):
        if x != 0.0 and abs(x - k * _PI) < 1e-12:
            return text
    if float(x).is_integer() and abs(x) < 1e5:
        return str(int(x)).replace('-', '−')
    return f'{x:g}'.replace('e+0', 'e').replace('e-0', 'e−').replace('e+', 'e') \
        .replace('e-', 'e−').replace('-', '−')


def _default(p: Param[bool] | Param[int] | Param[float] | Param[str]) -> str:
    d = p.default
    if isinstance(d, bool):
        return 'true' if d else 'false'
    if isinstance(d, str):
        return d if d else "''"
    if isinstance(d, float) and d != 0.0 and (abs(d) < 1e-3 or abs(d) >= 1e4
                                              or abs(abs(d) - 2 * _PI) < 1e-12):
        return _num(d)
    return repr(d)


def _range(p: Param[bool] | Param[int] | Param[float] | Param[str]) -> str:
    if p.choices:
        return ', '.join(p.choices)
    if p.low is not None and p.high is not None:
        return f'[{_num(p.low)}, {_num(p.high)}]'
    return ''


def markdown_table() -> str:
    """Return the docs' parameters table (Markdown), one line per row of :class:`P`.

    :return: the table, ending with a newline
    """
    lines = ['| name | type | default | range / choices | unit | node | RO | meaning |',
             '|---|---|---|---|---|---|---|---|']
    for p in SPECS:
        nodes = ', '.join(n for n in NODES if n in p.nodes)
        desc = p.description.replace('|', '\\|')
        lines.append(f'| `{p.name}` | {p.type_name} | {_default(p)} | {_range(p)} | {p.unit} '
                     f'| {nodes} | {"RO" if p.read_only else ""} | {desc} |')
    return '\n'.join(lines) + '\n'


def rewrite_docs(text: str) -> str:
    """Return a document with the table after :data:`MARKER` replaced by :func:`markdown_table`.

    The table is the block of lines starting with ``|`` right after the marker.

    :param text: the document (docs/interface.md)
    :return: the document with the current table
    :raises ConfigError: if the marker is missing
    """
    lines = text.splitlines(keepends=True)
    try:
        at = next(i for i, line in enumerate(lines) if line.strip() == MARKER)
    except StopIteration:
        raise ConfigError(f'the document must hold the line {MARKER!r}') from None
    end = at + 1
    while end < len(lines) and lines[end].startswith('|'):
        end += 1
    return ''.join(lines[:at + 1]) + markdown_table() + ''.join(lines[end:])


def _yaml_value(p: Param[bool] | Param[int] | Param[float] | Param[str]) -> str:
    d = p.default
    if isinstance(d, bool):
        return 'true' if d else 'false'
    if isinstance(d, str):
        return d if d else "''"
    if isinstance(d, float):
        text = repr(d)
        if 'e' in text and '.' not in text.split('e')[0]:   # YAML reads 1e-12 as a string
            mant, exp = text.split('e')
            text = f'{mant}.0e{exp}'
        return text
    return str(d)


def default_yaml() -> str:
    """Return config/default.yaml: every parameter of the three nodes at its default.

    :return: the params file (``/**:`` → ``ros__parameters:``), one commented line per row
    """
    lines = ['# ekf_fpga_slam parameters at their defaults, one file for softcore_node,',
             '# accelerator_node and landmark_extractor_node (each declares its own rows and',
             '# ignores the others).',
             '# Generated from ekf_fpga_slam/parameters.py by `make docs`: edit the table, not',
             '# this file. Units SI, angles in radians, REP-103 axes.',
             '/**:', '  ros__parameters:']
    for p in SPECS:
        unit = f' [{p.unit}]' if p.unit else ''
        nodes = ', '.join(n for n in NODES if n in p.nodes)
        lines.append(f'    # {nodes}: {p.description}{unit}'.replace('\n', ' '))
        lines.append(f'    {p.name}: {_yaml_value(p)}')
    return '\n'.join(lines) + '\n'


def main(argv: Sequence[str] | None = None) -> int:
    """Rewrite a generated file (``--check``: only compare).

    A ``.md`` file gets its parameters table rewritten (:func:`rewrite_docs`); a ``.yaml``
    file becomes :func:`default_yaml`.

    :param argv: ``[--check] FILE``
    :return: 0, or 1 when ``--check`` finds the file out of date
    """
    args = list(sys.argv[1:] if argv is None else argv)
    check = '--check' in args
    files = [a for a in args if a != '--check']
    if len(files) != 1:
        print('usage: python -m ekf_fpga_slam.parameters [--check] FILE', file=sys.stderr)
        return 2
    path = Path(files[0])
    text = path.read_text(encoding='utf-8') if path.is_file() else ''
    new = default_yaml() if path.suffix == '.yaml' else rewrite_docs(text)
    if check:
        if new != text:
            print(f'{path}: differs from ekf_fpga_slam/parameters.py; run make docs',
                  file=sys.stderr)
            return 1
        return 0
    if new != text:
        path.write_text(new, encoding='utf-8')
    return 0


if __name__ == '__main__':
    sys.exit(main())
