# ArduCopter SITL (its built-in physics), flown by scripts/fly_real.py: the companion
# connects on SERIAL0 (TCP 5760), arms in GUIDED once the EKF uses GPS (about 42 s after boot),
# takes off and servoes; the camera is `sitl camera` following SIM_STATE on SERIAL1. The
# control section is the SITL profile's but for its vertical velocity bound (its own design file).

camera: &camera
  focal_length_m: 2.8e-3        # lambda
  pixel_size_m: 1.4e-6          # square pixels: 2000 px focal length at full resolution
  sensor_px: [2592, 1944]
  binning: 4                    # streamed frames are 648x486, focal length 500 px

target: &target
  points_m: [[0.25, 0.2, 0.0], [-0.25, 0.2, 0.0], [-0.25, -0.2, 0.0], [0.25, -0.2, 0.0]]
  disc_radius_m: 0.03

# The follower camera's world (`sitl camera`): only its camera and target are read.
sitl:
  camera:
    <<: *camera
    frame_rate_hz: 10
    noise_std: 2.0
    frame_port: 5600
    encoding: raw
  target:
    <<: *target

# ---------------------------------------------------------------- companion sections
desired:
  height_m: 1.0                # z*: the paper's desired pose (0, 0, -1), yaw 0
  yaw_rad: 0.0
  a_star_m2: null              # computed from the target geometry (3.2144e-6 m^2)

vision:                        # pixel sizes below are in streamed (binned) pixels
  source:
    kind: sitl_udp             # or `video` with `uri:` (device "0", /dev/video0, rtsp://..., file),
                               # `capture_latency_s` (the stream's minimum latency) and
                               # `timestamps: stream | arrival` (companion/vision/config.py)
    host: 127.0.0.1
    port: 5600                 # the SITL's camera.frame_port
    timeout_s: 1.0
  detector:
    polarity: bright           # white discs on darker ground
    threshold: null            # automatic: halfway between the region's median and peak
    min_area_px: 12            # a 0.03 m disc is 44 px at 4 m, 707 px at 1 m (binned by 4)
    max_area_px: 5000
    max_area_ratio: 3.0
    min_fill: 0.5
  roi:
    enabled: true
    margin_px: 10
    radius_scale: 2.0
  attitude:
    history_s: 2.0
    max_extrapolation_s: 0.05

# ---------------------------------------------------------------- control (robust NMPC)
control:
  design_file: design/ardupilot-sitl.json   # companion design --profile config/ardupilot-sitl.yaml --out config/design/ardupilot-sitl.json
  horizon_s: 0.4                  # T
  delta_s: 0.1                    # sampling interval delta
  substeps: 2                     # RK4 sub-steps per interval in the prediction
  w_bar: 0.015                    # disturbance bound (2-norm)
  weights:
    q_diag: [100, 100, 100, 100, 100, 100, 100]
    r_diag: [50, 50, 50, 50]
  bounds:                         # the paper's xmax and umax (0.3 read as the yaw-rate bound)
    s_max: [1.0, 1.0, 4.0, 3.14]
    # Below the paper's 0.5: the SITL's attitude loop lags (about 0.1 s) where the model's
    # acceleration is instant; the flight is judged against 0.5 in the truth log. Vertically
    # 0.07: braking a 2 m/s^2 descent through the thrust's ~0.02 s lag overshoots by 0.04 m/s,
    # and with 0.45 one flight of 218 crossed 0.5 by 0.005 (campaign, seed 1).
    # ArduCopter SITL, vertically: its velocity loop overshot the 0.43 of the SITL profile by
    # 0.08-0.11 m/s (4 of 4 flights, 1 s into the servo's first descent). Horizontally: its
    # velocity loop flew 0.45 up to 0.51 m/s (3 of 10 flights past 0.5, 2-3 s into the servo).
    v_max: [0.42, 0.42, 0.35]
    h_max: [2.0, 2.0, 2.0]
    yaw_rate_max: 0.3
  terminal:
    mode: penalty                 # Omega(eps) as an exact penalty (hard: infeasible from s(0))
    penalty_weight: 1000.0
  dual_mode: true
  solver:
    method: sqpmethod             # exact-Hessian SQP, compiled; `ipopt` = the reference
    qpsol: qpoases                # qrqp is faster without visibility but fails with it
    shift_tail: local_law         # the warm start ends with K (x_N - xr), not the last input
    jit: true
    max_iter: 15                  # bounded SQP iterations: a late solve is worse than a rougher one
  visibility:                     # keep the target in the *real* image (camera:, target: above)
    enabled: true
    margin_px: 60                 # full-resolution px (15 of the stream) beyond each disc's edge
    soft: true                    # a slack per step, exact L1 penalty: never infeasible
    slack_weight: 5000            # cost per px, ~90x the hard rows' largest multiplier
    level_margin_px: 150          # level-room rows: in view at level attitude, 150 px to spare
    level_slack_weight: 500       # (about 4 deg of tilt at f = 2000 px); a preference, own slack
  design:
    kappa_fraction: 0.1
    lipschitz_samples: 20000
    lipschitz_margin: 1.05
  output:
    mode: velocity
    hover_thrust: 0.39            # attitude mode: MOT_THST_HOVER of ArduCopter SITL

link:                             # ArduPilot SITL's SERIAL0, as MAVProxy connects to it
  url: tcp://127.0.0.1:5760
  target_system: 1
  target_component: 1
  own_component: 191
  autopilot: arducopter
  backend: pymavlink
  watchdog_s: 0.3
  setpoint_rate_hz: 20.0
  heartbeat_rate_hz: 1.0
  timesync_rate_hz: 1.0
  command_timeout_s: 1.0
  command_retries: 3
  connect_timeout_s: 20.0
  mode_timeout_s: 3.0
  telemetry_stale_s: 0.5
  offboard_prime_s: 0.5
  stream_rates_hz:                # ArduPilot streams nothing until asked
    HEARTBEAT: 5.0
    ATTITUDE_QUATERNION: 50.0
    LOCAL_POSITION_NED: 50.0
    EXTENDED_SYS_STATE: 5.0
    HOME_POSITION: 0.5
  signing_key_file: null
  tlog_path: null

supervisor:                       # times are seconds of the autopilot's clock
  auto: true                      # SITL: the companion may arm, take off and enter OFFBOARD
  takeoff_altitude_m: 3.0         # search height when starting from the ground
  prime_s: 1.0                    # hold setpoints streamed before asking for OFFBOARD
  t_lost_s: 0.5                   # no valid frame for this long: hold (zero velocity / level)
  t_abort_s: 5.0                  # lost this long: abort_action
  abort_action: hold              # hold = hand back in AUTO_LOITER; land
  search_climb_m_s: 0.3           # engaged with the target out of view (a restart, a resume
                                  # after a link loss): climb to takeoff_altitude_m to look for
                                  # it; at 3 m every s with |s1|, |s2| <= 1 is wholly in view
  resume_after_link_loss: true
  max_solver_failures: 3          # consecutive fallbacks before holding
  converged_dwell_s: 1.0          # at the pose (servo.converged_*) this long = converged
  on_converged: hold              # hold (hand back), land, or continue servoing
  linger_s: 1.0

servo:
  predict_latency: true
  # `companion calibrate-lag` on ArduCopter SITL (scripts/fly_real.py --calibrate-lag): tilt
  # mean delay 0.170 s (pure delay 0.002 s), T2 0.0054 s^2, thrust 0.005 s; the pure delay plus
  # the solve's ~10 ms is the actuation delay.
  actuation_delay_s: 0.01
  attitude_lag_s: 0.168
  attitude_lag_t2_s2: 0.0054
  thrust_lag_s: 0.002
  velocity_window_s: 0.0
  late_fraction: 0.5
  prepare_next_solve: true
  status_rate_hz: 2.0
  velocity_aid:
    enabled: true
    window_s: 0.5
    tau_s: 1.5
    max_error_m_s: 1.5
