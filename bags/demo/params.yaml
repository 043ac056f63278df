/**:
  ros__parameters:
    sensor_x: 0.0
    sensor_y: 0.0
    sensor_yaw: 0.0
    range_std: 0.1
    bearing_std: 0.01
    v_std: 0.1
    omega_std: 0.05
    init_x: 7.73203176718465
    init_y: 0.0
    init_yaw: 1.5873480739464685
    init_pos_std: 0.001
    init_yaw_std: 0.001
