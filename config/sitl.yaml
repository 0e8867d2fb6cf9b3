# SITL profile: the paper's simulation (docs/model.md section 8) flown against the bundled SITL.
# `sitl --profile config/sitl.yaml` reads only the `sitl:` section (the world);
# `companion run --profile config/sitl.yaml` reads everything else (the companion's belief).
# YAML anchors keep the camera and target the same on both sides, as a calibrated rig would.

camera: &camera
  focal_length_m: 2.8e-3        # lambda
  pixel_size_m: 1.4e-6          # square pixels: 2000 px focal length at full resolution
  sensor_px: [2592, 1944]
  binning: 4                    # streamed frames are 648x486, focal length 500 px

target: &target
  points_m: [[0.25, 0.2, 0.0], [-0.25, 0.2, 0.0], [-0.25, -0.2, 0.0], [0.25, -0.2, 0.0]]
  disc_radius_m: 0.03

sitl:
  vehicle:
    mass_kg: 1.2
    inertia_kg_m2: [0.013, 0.013, 0.023]
    physics_rate_hz: 250
    # Drag on the velocity relative to the air (docs/sitl-wind.md), per body FRD axis:
    # linear rotor drag (N per m/s) and quadratic parasitic drag 0.5 rho CdA |v| v (m^2).
    # 3 m/s of wind push this vehicle with about 0.3 m/s^2; in calm air the quadratic term is
    # below 0.005 m/s^2 at servoing speeds. Zero both for a drag-free vehicle.
    linear_drag_n_s_m: [0.05, 0.05, 0.08]
    drag_cd_area_m2: [0.04, 0.04, 0.06]
    air_density_kg_m3: 1.225
  disturbance:                 # an acceleration (m/s^2 NED) added to the dynamics
    type: none
  estimator:                   # what the autopilot flies on and reports: the truth with an EKF's
    enabled: true              # errors (false: truth plus sensor_noise's white noise only)
    preset: auto               # px4_sih (PX4 SIH's EKF2 as measured), ardupilot (ArduCopter SITL,
                               # much smaller), custom (none), auto (that of `sitl --autopilot`)
    seed: 3
    # Any key below overrides the preset's value (sitl/config.py EstimatorErrors; estimate minus
    # truth, NED). Gauss-Markov errors: *_sigma = stationary std, *_tau_s = correlation time.
    # px4_sih values:
    # position_sigma_m: 0.15             # GPS-like horizontal wander, per axis (m)
    # position_tau_s: 30.0
    # velocity_bias_sigma_m_s: 0.15      # horizontal velocity bias, per axis (m/s): the truth
    # velocity_bias_vertical_sigma_m_s: 0.05   # drifts at it while the estimate holds still
    # velocity_bias_tau_s: 20.0
    # velocity_transient_gain: 0.25      # e' = -e/tau + gain a_true: a 2 m/s^2 push for 1 s
    # velocity_transient_tau_s: 1.0      # leaves 0.3 m/s (positive: the estimate leads)
    # heading_gain: 0.05                 # rad of heading error per rad yawed, random sign
    # heading_tau_s: 30.0                # per manoeuvre, decays with this (mag fusion)
    # heading_manoeuvre_rate_rad_s: 0.1  # |yaw rate| that starts a manoeuvre
    # tilt_sigma_rad: 0.01               # roll and pitch, each (rad)
    # tilt_tau_s: 10.0
    # baro_offset_m: 0.3                 # altitude estimate above the truth at boot (m),
    # baro_tau_s: 35.0                   # settling exponentially
  wind:                        # the air's velocity (m/s NED), felt through the vehicle's drag;
                               # a scenario's wind: replaces this one (docs/sitl-wind.md)
    steady_m_s: [0.0, 0.0, 0.0]  # e.g. [3, 0, 0]: air moving north at 3 m/s
    turbulence: none           # Dryden: light | moderate | severe, or custom with
                               # turbulence_sigma_m_s: [su, sv, sw]
    turbulence_length_m: [200.0, 200.0, 50.0]  # L_u L_v L_w (low altitude)
    airspeed_m_s: null         # Dryden's speed V (time scales L/V); null: the vehicle's speed
    min_airspeed_m_s: 3.0      # through the steady wind, at least this (hover)
    gust_amplitude_m_s: [0.0, 0.0, 0.0]  # one 1-cosine gust, peak (m/s NED); with
    gust_start_s: null         # a start (s) and gust_duration_s (s) or gust_length_m (m)
    seed: 0
  camera:
    <<: *camera
    frame_rate_hz: 10
    noise_std: 2.0
    frame_port: 5600
    encoding: raw              # rows as a CSI camera delivers them; jpeg: an MJPEG camera
  target:
    <<: *target
  params:
    COM_OF_LOSS_T: 1.0
    COM_OBL_RC_ACT: 5          # offboard loss -> Hold (AUTO_LOITER)
    MIS_TAKEOFF_ALT: 3.0
    MPC_XY_VEL_MAX: 12.0
    MPC_Z_VEL_MAX_UP: 3.0
    MPC_Z_VEL_MAX_DN: 1.5
  scenarios:
    ground:                    # landed and disarmed at the origin, for takeoff tests
      position_m: [0.0, 0.0, 0.0]
      yaw_rad: 0.0
      airborne: false
    paper:                     # hovering at rest where the paper's printed s(0) is seen
      position_m: [-1.0, -0.6, -3.0]
      yaw_rad: -0.174
      airborne: true
      disturbance:
        type: bounded_random
        w_bar: 0.015
        process: piecewise_constant
        hold_s: 0.5
        seed: 7
    desired:                   # hovering at rest at the desired pose, for `companion teach`
      position_m: [0.0, 0.0, -1.0]
      yaw_rad: 0.0
      airborne: true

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
  design_file: design/sitl.json   # written by `companion design --profile config/sitl.yaml`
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
    v_max: [0.45, 0.45, 0.43]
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
    mode: attitude
    hover_thrust: 0.5

link:                             # companion <-> autopilot (companion/link); --instance N adds N
  url: udpin://0.0.0.0:14540      # PX4's API link sends here; udpout://127.0.0.1:14580 also works
  target_system: 1
  target_component: 1
  own_component: 191              # MAV_COMP_ID_ONBOARD_COMPUTER; own_system null = the vehicle's
  autopilot: auto                 # from the HEARTBEAT: px4 or arducopter (sitl --autopilot)
  backend: pymavlink              # or mavsdk (MAVSDK 4: cannot sign, re-sends setpoints itself)
  arducopter_hold: brake          # ArduCopter's hold / hand-back; loiter flies the RC throttle
  watchdog_s: 0.3                 # mavsdk: a setpoint not renewed this long (autopilot s) -> hold
  setpoint_rate_hz: 20.0          # rates are Hz of the autopilot's clock
  heartbeat_rate_hz: 1.0
  timesync_rate_hz: 1.0
  command_timeout_s: 1.0          # timeouts are local (wall) seconds
  command_retries: 3
  connect_timeout_s: 10.0
  mode_timeout_s: 3.0
  telemetry_stale_s: 0.5
  offboard_prime_s: 0.5           # setpoints streamed this long before asking for OFFBOARD
  stream_rates_hz:
    HEARTBEAT: 5.0                  # the mode: a GCS takeover seen within 0.2 s, not 1 s
    ATTITUDE_QUATERNION: 50.0
    LOCAL_POSITION_NED: 50.0        # the velocity the NMPC starts from: as fresh as it gets
    EXTENDED_SYS_STATE: 5.0
    HOME_POSITION: 0.5
  signing_key_file: null          # MAVLink 2 signing key file (hex, raw or passphrase)
  tlog_path: null                 # e.g. logs/companion.tlog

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
  predict_latency: true           # bring s from capture time to now (velocity estimate, yaw)
  actuation_delay_s: 0.01         # ... and the state over the delay before a command acts,
  # in coordinates where the inner loops' lags are settled (companion/profile.py ServoConfig).
  # `companion calibrate-lag` on the SITL: tilt mean delay T1 0.103-0.107 s and T2 0.0049-
  # 0.0053 s^2 (a second-order loop), thrust mean delay 0.016-0.022 s, no pure delay resolved.
  # With 0.01 s of it here (link, solve): T1' = 0.107 - 0.01, T2' = T2 - d T1' - d^2/2.
  attitude_lag_s: 0.097
  attitude_lag_t2_s2: 0.0039
  thrust_lag_s: 0.01
  velocity_window_s: 0.05         # mean of 3 estimates at 50 Hz: the SITL's white noise / 1.7
  late_fraction: 0.5              # a solve slower than this fraction of delta is late
  max_state_age_s: 0.25           # no new input from a frame or velocity older than this (s)
  max_open_loop_s: 0.5            # a plan flown at most this long past its state's measurement
  prepare_next_solve: true        # between frames, solve from the plan's next state (warm start)
  status_rate_hz: 2.0
