# ekf_fpga_slam parameters, read by BOTH softcore_node and accelerator_node.
# Each node declares the shared parameters and its own; it ignores the other node's.
# Units SI, angles in radians, REP-103 axes. Write floats with a decimal point.
/**:
  ros__parameters:
    # frames
    map_frame: map
    odom_frame: odom
    base_frame: base_link
    # the sensor's pose in the robot base frame
    sensor_x: 0.0
    sensor_y: 0.0
    sensor_yaw: 0.0
    # measurement noise R = diag(range_std^2 + (range_std_per_m * r)^2, bearing_std^2)
    range_std: 0.1
    bearing_std: 0.02
    range_std_per_m: 0.0          # softcore_node; 0: constant range noise
    # odometry noise: std of each sample's v and omega over one odometry period T (the
    # median of recent intervals), carried as the densities v_std^2 * T, omega_std^2 * T
    # on (v, omega); Q is their integral over each predicted interval
    v_std: 0.1
    omega_std: 0.1
    # softcore_node: further odometry noise densities, d^2 + (d_per * u)^2 added to the
    # densities of v and omega (0: the per-sample model alone)
    v_density: 0.0
    omega_density: 0.0
    v_density_per_v: 0.0
    omega_density_per_omega: 0.0
    # softcore_node: landmark random walk [m^2/s] added to every landmark variance per
    # second (0: static landmarks; a small value keeps long float32 runs positive definite)
    landmark_noise_density: 0.0
    # softcore_node: first-estimate Jacobians (FEJ-EKF); false: the textbook EKF
    first_estimate_jacobians: false
    fej_max_shift: 5.0            # [m] re-linearise an estimate that moved farther than this
    max_predict_period: 0.1       # [s] odometry composed into one prediction per frame (0: per message)
    # initial robot pose in map and its standard deviations
    init_x: 0.0
    init_y: 0.0
    init_yaw: 0.0
    init_pos_std: 0.001
    init_yaw_std: 0.001
    # the emulated accelerator (the paper's platform)
    pes: 4
    buffer: 8
    banks: 4
    clock_mhz: 70.0
    precision: float32        # float32 | float64
    backend: emulate          # emulate (bit-exact PEs) | host (BLAS)
    schedule: paper           # paper (Table 2) | reuse
    capacity: 2000            # landmarks the external memory holds
    rate_hz: 14.0             # target iteration rate for the real-time margin
    autostart: true           # configure + activate at start-up
    # softcore_node
    request_timeout_s: 2.0
    path_max_length: 10000        # poses kept in slam/path (0: all)
    max_pending_inputs: 1000      # queued inputs at most; when full the oldest is dropped (counted)
    path_period_s: 0.5
    input_reliability: best_effort  # best_effort (any publisher connects) | reliable
    odom_source: message          # map -> odom against the Odometry pose | twist (integrated)
    publish_tf: true              # broadcast map -> odom on /tf (when tf2_ros is importable)
    transform_publish_period: 0.05  # re-broadcast map -> odom this often [s]; 0: only on estimates
    input_depth: 1000
    input_merge_timeout_s: 0.1
    reset_on_time_jump: false     # true: a stamp jump back (bag loop) resets the filter
    time_jump_threshold_s: 1.0    # a step back > this is a jump; smaller ones are refused
    max_points_per_frame: 10000   # larger landmarks clouds are refused
    max_point_range: 10000.0      # a cloud with a point farther from the sensor is refused [m]
    max_speed: 100.0              # odom |v| above this is refused [m/s]
    max_yaw_rate: 100.0           # odom |omega| above this is refused [rad/s]
    gate_confidence: 0.99
    new_landmark_confidence: 0.9999
    known_gate_confidence: 0.999  # innovation gate for known ids (0: off)
    tentative_mode: softcore      # softcore | provisional
    ambiguity_margin: 0.0         # nearest neighbour: required lead over rivals in d^2
    tentative_hits: 2
    tentative_window: 5
    delete_misses: 10
    delete_known: false
    max_range: 0.0            # 0: unbounded
    fov: 6.283185307179586
    view_margin: 0.5
    use_jcbb: false
    jcbb_max_nodes: 10000
    grid_cell: 0.0
    start: reset              # reset | resume
    # accelerator_node
    map_period_s: 0.5
    markers_period_s: 1.0
    markers_max: 200
    # both
    diagnostics_period_s: 1.0     # one DiagnosticArray per node per period
    diagnostics_window_s: 10.0    # levels from this recent window: OK once it is clean
