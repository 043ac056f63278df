# ekf_fpga_slam parameters at their defaults, one file for softcore_node,
# accelerator_node and landmark_extractor_node (each declares its own rows and
# ignores the others).
# Generated from ekf_fpga_slam/parameters.py by `make docs`: edit the table, not
# this file. Units SI, angles in radians, REP-103 axes.
/**:
  ros__parameters:
    # softcore, accelerator: the global frame of slam/pose and slam/landmarks
    map_frame: map
    # softcore: the odometry frame (map -> odom transform)
    odom_frame: odom
    # softcore: the robot base frame
    base_frame: base_link
    # softcore: the sensor's forward offset in the base frame [m]
    sensor_x: 0.0
    # softcore: the sensor's left offset in the base frame [m]
    sensor_y: 0.0
    # softcore: the sensor's yaw in the base frame [rad]
    sensor_yaw: 0.0
    # softcore: where the sensor's pose in base_frame comes from: 'parameters' (sensor_x, sensor_y, sensor_yaw) or 'tf' (base_frame -> the landmarks' frame_id on /tf_static or /tf, looked up once, before the first frame is processed: inputs wait for it; needs tf2_msgs)
    sensor_pose_source: parameters
    # softcore: range noise std at range 0: R = diag(range_std², bearing_std²) [m]
    range_std: 0.1
    # softcore: bearing noise std [rad]
    bearing_std: 0.02
    # softcore: growth of the range noise std with the range r: variance range_std² + (range_std_per_m·r)², r predicted for updates and gating, measured for a new landmark (0: constant) [m/m]
    range_std_per_m: 0.0
    # softcore: std of each odometry sample's v over one odometry period T̄ (the median of the last positive odometry intervals), carried as the white-noise density v_std²·T̄ on v; Q is the densities' integral over each predicted interval, so frames splitting an interval do not change its noise [m/s]
    v_std: 0.1
    # softcore: the same for ω: std of each sample's omega over T̄, density omega_std²·T̄ [rad/s]
    omega_std: 0.1
    # softcore: further odometry noise density of v: adds v_density² to the density of v [m/s·√s]
    v_density: 0.0
    # softcore: further noise density of ω: adds omega_density² to the density of ω [rad/s·√s]
    omega_density: 0.0
    # softcore: density of v per unit of |v|: adds (v_density_per_v·v)² to the density of v [√s]
    v_density_per_v: 0.0
    # softcore: density of ω per unit of |ω|: adds (omega_density_per_omega·ω)² to the density of ω [√s]
    omega_density_per_omega: 0.0
    # softcore: landmark random walk: each prediction over dt adds landmark_noise_density·dt to every landmark coordinate's variance (0: static landmarks, the textbook filter; a small value keeps long float32 runs positive definite) [m²/s]
    landmark_noise_density: 0.0
    # softcore, accelerator: initial robot x in map [m]
    init_x: 0.0
    # softcore, accelerator: initial robot y in map [m]
    init_y: 0.0
    # softcore, accelerator: initial robot yaw in map [rad]
    init_yaw: 0.0
    # softcore, accelerator: std of the initial x and y [m]
    init_pos_std: 0.001
    # softcore, accelerator: std of the initial yaw [rad]
    init_yaw_std: 0.001
    # softcore, accelerator: configure and activate at start-up
    autostart: true
    # softcore, accelerator, extractor: what runs the node's callbacks in its own process: events (rclpy's C++ EventsExecutor, the faster) or single (SingleThreadedExecutor, the fallback)
    executor: events
    # accelerator: processing elements
    pes: 4
    # accelerator: PE on-chip buffer j [words]
    buffer: 8
    # accelerator: external memory banks
    banks: 4
    # accelerator: accelerator clock [MHz]
    clock_mhz: 70.0
    # accelerator: accelerator word type
    precision: float32
    # accelerator: emulate backend: precision of the PEs' products and sums, 'word' (rounded to the word type, the paper's) or 'float64' (rounded to the word type only when written to a memory bank)
    accumulator: word
    # accelerator: emulate backend: precision of μ, Σ_vv and the on-chip registers (S, S⁻¹, the gain's on-chip rows), 'word' or 'float64' (a double-precision register file beside the banks)
    registers: word
    # accelerator: functional backend: 'emulate' (bit-exact PEs) or 'host' (BLAS)
    backend: emulate
    # accelerator: update schedule: 'paper' (Table 2) or 'reuse' (reuse HΣ̄ of (11) in (12))
    schedule: paper
    # accelerator: landmarks the external memory holds at most
    capacity: 2000
    # accelerator: target EKF iteration rate (the real-time margin) [Hz]
    rate_hz: 14.0
    # softcore, accelerator: 'global': one map (the paper's); 'local': bounded local maps joined into the global map (per-frame work bounded by the local map)
    mapping: global
    # softcore, accelerator: mapping 'local': close a local map holding this many landmarks (0: never by count)
    local_map_landmarks: 60
    # softcore: mapping 'local': close a local map when the robot is this far from its origin (0: never by distance) [m]
    local_map_distance: 0.0
    # softcore: resend an unanswered offload request after this (the accelerator answers a resend as a duplicate, never applies it twice) [s]
    request_timeout_s: 2.0
    # softcore: poses kept in slam/path, the oldest dropped beyond (0: all, growing without bound)
    path_max_length: 10000
    # softcore: inputs queued in the soft-core at most: when full, the oldest queued input is dropped and counted (total_dropped_inputs; it counts as processed). A lossless replay never fills it
    max_pending_inputs: 1000
    # softcore: least time between slam/path messages; the last path is always published when the inputs pause [s]
    path_period_s: 0.5
    # softcore: QoS of odom and landmarks: 'best_effort' (connects to best-effort sensor drivers and to reliable publishers alike) or 'reliable' (lossless; replay uses it; a best-effort publisher then never connects)
    input_reliability: best_effort
    # softcore: where the base pose in odom_frame comes from for map -> odom: 'message' (the Odometry messages' pose, the driver's odom -> base), 'twist' (their twist integrated, for drivers that leave pose empty) or 'tf' (odom_frame -> base_frame on /tf, interpolated to the estimate's stamp; needs tf2_msgs)
    odom_source: message
    # softcore: odom_source 'tf': an estimate waits at most this long for odom_frame -> base_frame at its stamp to arrive on /tf; then its map -> odom is not published (logged, counted in tf_missing) [s]
    tf_timeout_s: 0.5
    # softcore: broadcast map -> odom on /tf (when tf2_ros or tf2_msgs is importable); slam/map_to_odom carries it either way
    publish_tf: true
    # softcore: re-broadcast the latest map -> odom on /tf this often, stamped now, so it does not go stale while the robot stands still (0: only on new estimates) [s]
    transform_publish_period: 0.05
    # softcore: odom and landmarks are merged by stamp; a message waits at most this long for the other topic to catch up [s]
    input_merge_timeout_s: 0.1
    # softcore: history depth of the odom and landmarks subscriptions
    input_depth: 1000
    # softcore: when an input topic's stamps jump back (a bag looping): true resets the filter (accelerator Reset, maps cleared, initial pose) and carries on from the new stamps; false refuses those inputs
    reset_on_time_jump: false
    # softcore: a stamp going back by more than this on one input topic is a clock jump (see reset_on_time_jump); a smaller step back is always refused as out of order [s]
    time_jump_threshold_s: 1.0
    # softcore: a landmarks cloud with more points (width · height) is refused
    max_points_per_frame: 10000
    # softcore: a landmarks cloud with a point farther than this from the sensor (hypot(x, y, z)) is refused [m]
    max_point_range: 10000.0
    # softcore: an odom message with |twist.linear.x| above this is refused [m/s]
    max_speed: 100.0
    # softcore: an odom message with |twist.angular.z| above this is refused [rad/s]
    max_yaw_rate: 100.0
    # softcore: chi-square confidence of the association gate (2 dof)
    gate_confidence: 0.99
    # softcore: an unassociated detection starts a landmark only beyond this larger chi-square threshold (> gate_confidence)
    new_landmark_confidence: 0.9999
    # softcore: chi-square confidence (2 dof) of an innovation gate for known-id detections (those outside are not used, counted in total_known_gated); 0: use every one
    known_gate_confidence: 0.999
    # softcore: linearise updates at the predicted pose and the landmarks' first estimates, and F at the last predicted pose (FEJ-EKF), in place of the default observability-constrained linearisation
    first_estimate_jacobians: false
    # softcore: linearise updates at the latest estimates, projected to the nearest Jacobians that leave global translation and rotation unobserved, and F at the last predicted pose (OC-EKF); false (and first_estimate_jacobians false): the textbook EKF
    observability_constrained: true
    # softcore: epoch prediction: the odometry between two frames is composed in the soft-core and sent as one prediction with the next frame, or once it spans this much time (odometry stamps) without a frame; slam/pose still follows every odometry message (0: one prediction per odometry message) [s]
    max_predict_period: 0.1
    # softcore: first-estimate (and observability-constrained) Jacobians re-linearise a landmark (and F after an update) whose estimate moved farther than this (a loop closure is not motion) [m]
    fej_max_shift: 5.0
    # softcore: where tentative landmarks live: 'softcore' (held in the soft-core until confirmed) or 'provisional' (augmented at once, deleted unless confirmed)
    tentative_mode: softcore
    # softcore: nearest neighbour refuses a pair unless it beats every rival in its gate by this much in d² (0: plain nearest neighbour)
    ambiguity_margin: 0.0
    # softcore: sightings a new unknown-id landmark needs before it enters the map (1: at once)
    tentative_hits: 2
    # softcore: frames within which those sightings must fall (>= tentative_hits)
    tentative_window: 5
    # softcore: delete a landmark after this many frames predicted in view but not seen (0: never)
    delete_misses: 10
    # softcore: the deletion policy also applies to known ids
    delete_known: false
    # softcore: the sensor's range (0: unbounded) [m]
    max_range: 0.0
    # softcore: the sensor's field of view, centred on its x axis [rad]
    fov: 6.283185307179586
    # softcore: margin of the candidate and in-view regions [m]
    view_margin: 0.5
    # softcore: associate by joint compatibility branch and bound (else nearest neighbour)
    use_jcbb: false
    # softcore: JCBB search budget per frame
    jcbb_max_nodes: 10000
    # softcore: cell of the landmark spatial index (0: max_range / 2) [m]
    grid_cell: 0.0
    # softcore: 'single': one association per frame (nearest neighbour or JCBB, as set above); 'multi': through an ambiguous frame keep several hypotheses (each a full EKF state in one of the accelerator's max_hypotheses slots), scored by their innovation likelihood; the published pose and map are the most likely one's (mapping 'global' only)
    association: single
    # softcore, accelerator: the accelerator's hypothesis slots, and the hypotheses the soft-core keeps at most with association 'multi' (>= 2 then; the accelerator's must be >= the soft-core's; 1 with mapping 'local')
    max_hypotheses: 1
    # softcore: association 'multi': a frame branches when a detection's second option is within this likelihood ratio of the chosen one
    mh_ratio: 100.0
    # softcore: association 'multi': a hypothesis less likely than this times the best one is dropped
    mh_prune: 0.001
    # softcore: 'auto': resume the session of a soft-core that died (its snapshot left in session_dir) where it stopped, else as reset; 'reset': restart the accelerator's map from the initial pose; 'resume': carry on with the map it holds (read back)
    start: auto
    # softcore: directory of the soft-core's session snapshot ('' = $ROS_HOME/ekf_fpga_slam/sessions/<node name>; replay passes OUT/session): written while active, removed at a clean shutdown
    session_dir: ''
    # softcore: least time between two snapshots of the soft-core's state, taken between inputs (a crashed soft-core resumes from the last); 0: after every input [s]
    session_snapshot_period_s: 0.5
    # softcore, accelerator: period of the health status on /diagnostics (one DiagnosticArray per node; the per-iteration timing is on accelerator/timing) [s]
    diagnostics_period_s: 1.0
    # softcore, accelerator: the health level reflects the events of this recent window: OK again once it holds none [s]
    diagnostics_window_s: 10.0
    # accelerator: least time between slam/landmarks messages; the final map is always published when idle [s]
    map_period_s: 0.5
    # accelerator: least time between slam/landmark_markers messages [s]
    markers_period_s: 1.0
    # accelerator: at most this many landmarks drawn (nearest the robot)
    markers_max: 200
    # accelerator: where the save_map service writes the map
    map_file: map.yaml
    # accelerator: checkpoint the accelerator's state (a killed accelerator restarts from the newest valid one); false: never
    checkpoints: true
    # accelerator: directory of the accelerator's checkpoints ('' = $ROS_HOME/ekf_fpga_slam/checkpoints/<node name>, ROS_HOME defaulting to ~/.ros; replay passes OUT/checkpoints); the newest valid one is restored at start
    checkpoint_dir: ''
    # accelerator: checkpoint after this many requests (0: only by time and at shutdown)
    checkpoint_every_ops: 200
    # accelerator: checkpoint at least this often while requests arrive (0: never by time) [s]
    checkpoint_period_s: 5.0
    # accelerator: checkpoint files retained (the newest)
    checkpoint_keep: 3
    # accelerator: check the covariance diagonal blocks every this many requests (0: never)
    health_every_ops: 50
    # accelerator: sweep the whole covariance for symmetry every this many checks (0: never)
    health_sweep_every: 20
    # accelerator: smallest variance / block eigenvalue kept by the health repair [m², rad²]
    health_variance_floor: 1.0e-12
    # extractor: smallest pole or trunk diameter kept [m]
    min_diameter: 0.05
    # extractor: largest pole or trunk diameter kept (> min_diameter) [m]
    max_diameter: 0.6
    # extractor: a range step larger than this between neighbouring beams splits segments [m]
    jump_distance: 0.3
    # extractor: missing returns (or holes) bridged inside a segment
    max_missing_beams: 1
    # extractor: a segment needs at least this many usable beams
    min_beams: 2
    # extractor: keep only segments with a beam of at least this intensity (0: intensities not used)
    reflector_intensity: 0.0
    # extractor: keep a segment cut by an occluder, the scan edge or the maximum range when a circle fit of its visible arc has an admissible diameter and a well-conditioned centre (the fitted centre is the landmark); false: drop cut segments
    fit_cut_segments: false
