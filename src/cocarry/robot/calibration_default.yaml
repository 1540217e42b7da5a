# cocarry robot calibration: the simulator's 1200 x 600 px world laid on a 6 x 3 m floor.
# Frames: floor = motion capture (m, z up, yaw counter-clockwise from +x); planner = cocarry's
# world (px, y down). See cocarry.robot.calibration for every field.
pixels_per_metre: 200.0        # planner px per floor metre (1200 x 600 px = 6 x 3 m)
origin_m: [0.0, 3.0]           # floor point (m) of planner pixel (0, 0): the window's top-left corner
axes: {x: "+x", y: "-y"}       # planner +x along floor +x, planner +y (down) along floor -y
heading_offset_rad: 0.0        # planner theta = mapped floor yaw + this
table: {handle_offset_m: 0.39} # the simulator's 78 px handle offset at 200 px/m
bases:                         # the base holding each end, at the handle, facing along the table
  robot: {cmd_vel: /robot/cmd_vel}
  human: {cmd_vel: /human/cmd_vel}
topics: {pose: /mocap/table/pose, joy: /joy, estop: /estop}
joy: {axis_x: 0, axis_y: 1, deadman_button: 4, invert_y: true}
limits: {linear_mps: 0.5, angular_rps: 1.5, linear_accel_mps2: 1.0, angular_accel_rps2: 3.0}
admittance: {mps_per_unit_force: 0.25, rad_per_s_per_unit_torque: 0.625}  # the simulated
                               # table's steady state (cocarry.robot.admittance.simulator_gains)
watchdog_s: 0.1                # a pose or teleop input older than this -> zero twists
fence_m: [[0.1, 0.1], [5.9, 2.9]]  # workspace (floor, m): every base and the table centre stay inside
# goal_m: [5.0, 1.5]           # optional: the goal on the floor (else the map's)
# obstacles_m: [{centre: [3.0, 1.5], size: [0.25, 0.25]}]  # optional (else the map's)
