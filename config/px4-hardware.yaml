# Hardware profile: a PX4 quadrotor with a companion computer (Raspberry Pi class) on TELEM2
# and a downward camera, tuned as the paper's experiment (docs/model.md section 8). Every key is
# documented in docs/configuration.md. Values marked CALIBRATE come from your rig.
# Bench test first, propellers off:  companion check --profile config/px4-hardware.yaml
# Teach the desired pose:            companion teach --profile config/px4-hardware.yaml

camera:                         # CALIBRATE: lens and sensor of your camera
  focal_length_m: 3.04e-3       # lambda (Raspberry Pi Camera v2 lens)
  pixel_size_m: 1.12e-6         # square pixels, unbinned: 2714 px focal length at full size
  sensor_px: [3280, 2464]       # full sensor (width, height)
  binning: 4                    # frames as delivered: 820x616 px
  principal_point_px: null      # (col, row) at the binning above; null = image centre
  distortion: null              # OpenCV k1, k2, p1, p2[, k3] from a calibration; null = none
  camera_to_body_rpy_rad: [0.0, 0.0, 0.0]   # mounting: looking down along body z, x forward

target:                         # the paper's target: four white discs on the ground (NED, m)
  points_m: [[0.25, 0.2, 0.0], [-0.25, 0.2, 0.0], [-0.25, -0.2, 0.0], [0.25, -0.2, 0.0]]
  disc_radius_m: 0.03

desired:
  height_m: 1.35                # z*: the paper's experiment
  yaw_rad: 0.0
  a_star_m2: null               # null: from the target geometry; or a measured value
  # taught_file: px4-hardware.taught.yaml   # after `companion teach` (replaces a_star_m2)

vision:                         # pixel sizes are in delivered (binned) pixels
  source:
    kind: video                 # cv2.VideoCapture
    uri: /dev/video0            # V4L2 device; or "0", or an RTSP URL (rtsp://HOST:8554/PATH)
    timeout_s: 1.0              # no frame this long: the supervisor sees the target as lost
    capture_latency_s: 0.03     # CALIBRATE: the stream's *minimum* latency, exposure to read()
    timestamps: stream          # capture = PTS (V4L2 buffer time) mapped onto the autopilot clock
                                # - capture_latency_s; `arrival`: read time - a typical latency
    realtime: true
  detector:
    polarity: bright            # white discs on a darker floor
    threshold: null             # automatic: halfway between the region's median and peak
    min_area_px: 12             # a 0.03 m disc is about 50 px at 4 m, 600 px at 1.35 m here
    max_area_px: 8000
    max_area_ratio: 3.0
    min_fill: 0.5
  roi:
    enabled: true
    margin_px: 10
    radius_scale: 2.0
  attitude:
    history_s: 2.0
    max_extrapolation_s: 0.05

control:                        # the paper's experiment tuning (docs/model.md section 8)
  design_file: design/px4-hardware.json   # companion design --profile config/px4-hardware.yaml --out config/design/px4-hardware.json
  horizon_s: 0.4                # T
  delta_s: 0.1                  # delta
  substeps: 2
  w_bar: 0.015
  weights:
    q_diag: [200, 200, 200, 2, 10, 10, 10]
    r_diag: [1, 1, 1, 1]
  bounds:                       # xmax = (2, 2, 5, 3.14, 0.5, 0.5, 0.5), umax = (0.06, 2, 2, 2)
    s_max: [2.0, 2.0, 5.0, 3.14]
    v_max: [0.5, 0.5, 0.5]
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
    margin_px: 20
    level_margin_px: 200        # level-room rows: ~4 deg of tilt at f = 2714 px, as the SITL's 150
  design:
    kappa_fraction: 0.1
    lipschitz_samples: 20000
    lipschitz_margin: 1.05
  output:
    mode: velocity              # SET_POSITION_TARGET_LOCAL_NED: velocity + acceleration
    hover_thrust: 0.5           # (attitude mode only) CALIBRATE: PX4's MPC_THR_HOVER

link:
  url: serial:///dev/ttyAMA0:921600   # TELEM2 (MAV_1_CONFIG = TELEM 2, SER_TEL2_BAUD = 921600)
  target_system: 1
  target_component: 1
  own_component: 191            # MAV_COMP_ID_ONBOARD_COMPUTER
  autopilot: px4
  backend: pymavlink             # or mavsdk (MAVSDK 4: no MAVLink signing)
  setpoint_rate_hz: 20.0
  heartbeat_rate_hz: 1.0
  timesync_rate_hz: 1.0
  command_timeout_s: 1.0
  command_retries: 3
  connect_timeout_s: 10.0
  mode_timeout_s: 3.0
  telemetry_stale_s: 0.5
  offboard_prime_s: 0.5
  stream_rates_hz:
    HEARTBEAT: 5.0              # the mode: a GCS takeover seen within 0.2 s, not 1 s
    ATTITUDE_QUATERNION: 50.0
    LOCAL_POSITION_NED: 30.0
    EXTENDED_SYS_STATE: 5.0
    HOME_POSITION: 0.5
  signing_key_file: null
  tlog_path: null

supervisor:
  auto: false                   # never arm or take off: the pilot does, and switches to OFFBOARD
  takeoff_altitude_m: 3.0
  prime_s: 1.0
  t_lost_s: 0.5
  t_abort_s: 5.0
  abort_action: hold
  search_climb_m_s: 0.0         # engaged without the target: hold (no climb of its own)
  resume_after_link_loss: false # after a link loss the pilot decides
  max_solver_failures: 3
  converged_dwell_s: 1.0
  on_converged: hold
  linger_s: 1.0

servo:
  predict_latency: true
  # The next three: measure them in flight with `companion calibrate-lag --profile THIS`
  # (docs/operator.md), which prints the lines to paste here.
  actuation_delay_s: 0.01       # pure delay before a command acts (link; add the solve time)
  attitude_lag_s: 0.10          # tilt step's mean delay (commanded -> ATTITUDE) minus that delay
  attitude_lag_t2_s2: 0.0       # its T2 (second order; 0 = first-order lag)
  thrust_lag_s: 0.05            # vertical acceleration's mean delay minus that delay
  late_fraction: 0.5
  prepare_next_solve: true
  status_rate_hz: 2.0
