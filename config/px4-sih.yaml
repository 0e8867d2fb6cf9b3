# PX4 SITL with its SIH quadrotor (no Gazebo), flown by scripts/fly_real.py: the companion
# arms, takes off and servoes; the camera is `sitl camera` following SIH's ground truth (its
# display link, HIL_STATE_QUATERNION on UDP 19410). The control section is the paper's
# experiment tuning with its own design file, a velocity bound and an image margin that leave
# room for PX4's tracking; the rest is what PX4 does: its lags (`companion calibrate-lag` on
# PX4 SIH), its hover thrust, its estimator (velocity error taken from the image), its streams.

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
  height_m: 1.35               # z*: the paper's experiment's desired height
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
control:                        # the paper's experiment tuning (docs/model.md section 8)
  design_file: design/px4-sih.json   # companion design --profile config/px4-sih.yaml --out config/design/px4-sih.json
  horizon_s: 0.4                # T
  delta_s: 0.1                  # delta
  substeps: 2
  w_bar: 0.015
  weights:
    q_diag: [200, 200, 200, 2, 10, 10, 10]
    r_diag: [1, 1, 1, 1]
  bounds:                       # the paper's xmax = (2, 2, 5, 3.14, 0.5, 0.5, 0.5), umax = (0.06, 2, 2, 2)
    s_max: [2.0, 2.0, 5.0, 3.14]
    v_max: [0.45, 0.45, 0.45]   # 0.05 below 0.5: PX4's velocity loop overshoots a target by 0.01-0.04
    h_max: [2.0, 2.0, 2.0]
    yaw_rate_max: 0.06
  terminal:
    mode: "off"                 # the experiment had no terminal constraint ...
  dual_mode: false              # ... and no dual mode
  solver:
    method: sqpmethod
    qpsol: qpoases
    shift_tail: local_law       # the warm start ends with K (x_N - xr), not the last input
    jit: true                   # needs gcc on the companion computer; else interpreted
  visibility:
    enabled: true               # keep the target in the real image (camera:, target: above)
    margin_px: 120              # full-resolution px (30 of the stream): PX4's tilt strays 0.05 rad
                                # (25 px) from what the NMPC planned; 60 let the discs touch the border
    level_margin_px: 150
  design:
    kappa_fraction: 0.1
    lipschitz_samples: 20000
    lipschitz_margin: 1.05
  output:
    mode: velocity              # SET_POSITION_TARGET_LOCAL_NED: velocity + acceleration
    hover_thrust: 0.485         # attitude mode: PX4 SIH holds its height at 0.485


link:                             # PX4's API link: it sends to 127.0.0.1:14540
  url: udpin://0.0.0.0:14540
  target_system: 1
  target_component: 1
  own_component: 191
  autopilot: px4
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
  stream_rates_hz:                # PX4 refuses an interval for HEARTBEAT (1 Hz stays)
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
  actuation_delay_s: 0.01
  # `companion calibrate-lag` on PX4 SIH: tilt mean delay 0.151 s, T2 0.0111 s^2, thrust
  # 0.039 s (its attitude loop is about 50 % slower than the bundled SITL's).
  attitude_lag_s: 0.141
  attitude_lag_t2_s2: 0.0111
  thrust_lag_s: 0.039
  velocity_window_s: 0.0          # EKF2's output is smooth; its error comes from the image
  late_fraction: 0.5
  prepare_next_solve: true
  status_rate_hz: 2.0
  velocity_aid:                   # EKF2 on SIH: 0.14-0.27 m/s off in flight, up to 0.95
    enabled: true
    window_s: 0.5
    tau_s: 1.5
    max_error_m_s: 1.5
