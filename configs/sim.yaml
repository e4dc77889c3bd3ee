# The embedded simulated bench: every device is emulated against the digital twin.
name: simulated bench (FS I, EM feedback, in air)
description: >
  Two RE 8 / GP 8 S tendon drives, a two-sensor EM tracker closing the loop, and the other
  trackers of the bench (ultrasound, FBG, MRI coils) streaming alongside.
needle: needles/fs1.yaml

twin:
  seed: 1
  medium: air
  # The real needle is never the nominal design: 8 % stiffer, 10 % more compliant tendons.
  mismatch:
    stiffness_scale: 1.08
    compliance_scale: 1.10
  actuators: [tendon_pos, tendon_neg]
  # RE 8 + GP 8 S 16:1 + M3 x 0.5 spindle (maxon catalogue values, see MotorPlantConfig); the
  # nut runs into the ends of its travel 6 mm out and 9 mm in from home
  motor: {hard_stops_mm: [-6.0, 9.0]}
  # the FBG needle of seed 001, inserted 125 mm into a single-layer phantom
  fbg_needle:
    insertion_depth_mm: 125.0
    model: single
    kappa_c_per_mm: [0.002]
    omega_init_per_mm: [0.0015, 0.0002]
    modulation: 0.3
    modulation_period_s: 20.0

devices:
  # the real EPOS4 CANopen driver, talking to emulated EPOS4 nodes on a virtual CAN bus
  - name: motor_pos
    kind: motor
    backend: epos4
    params: &tendon_axis
      bus: virtual:tendons
      node_id: 1
      min_position: -5.0
      max_position: 8.0
      homing: {method: current_threshold, direction: negative, current_threshold_a: 0.15,
               speed: 0.5, offset: 6.0}
    emulator:
      backend: epos4-emulator
      params: {bus: virtual:tendons, node_id: 1, actuator: tendon_pos}
  - name: motor_neg
    kind: motor
    backend: epos4
    params: {<<: *tendon_axis, node_id: 2}
    emulator:
      backend: epos4-emulator
      params: {bus: virtual:tendons, node_id: 2, actuator: tendon_neg}
  - name: em
    kind: pose_tracker
    backend: em-sim
    params:
      rate_hz: 100
      latency_s: 0.008
      # seed 000 section 4: the EM angle fluctuates about +/-2 deg; 0.7 deg per sensor and
      # axis gives a bend-angle standard deviation of 1.0 deg.
      angle_noise_deg: 0.7
  # the real capture driver (cv2.VideoCapture) reading the emulated scanner's screen, both in
  # processes of their own: rendering a frame on the loop's thread cost it 1-2 ms, 30 times a
  # second, and most of its overruns. The screen at 30 fps, the B-mode image refreshed at 20 Hz
  # (as sim-us.yaml): the driver drops the repeats.
  - name: ultrasound
    kind: frame_source
    backend: ultrasound
    params: {}
    emulator:
      backend: ultrasound-emulator
      params: {fps: 30, bmode_fps: 20, plane_z_mm: 118.0}
  - name: fbg
    kind: fbg_interrogator
    # the real si155 driver, talking TCP to an emulated si155 on loopback
    backend: hyperion
    params: {scan_speed_hz: 1000}
    emulator:
      backend: hyperion-emulator
      params:
        rate_hz: 1000
        # the emulated needle as built: fibres a few degrees off 120 deg, gratings a few
        # percent off nominal gain (channels x areas, row by row). The shipped calibration of
        # needles/fbg-3ch-4aa.yaml was fitted from a jig session on exactly this needle.
        fiber_angle_offsets_deg: [2.0, -1.5, 3.0, -2.5, -1.0, 2.5, -3.0, 1.5, 1.5, -2.0, 0.5, 2.0]
        gains: [1.02, 0.98, 1.01, 0.97, 0.99, 1.03, 0.98, 1.02, 1.01, 0.99, 1.02, 0.98]
        noise_pm: 0.5
  - name: mri
    kind: pose_tracker
    backend: mri-sim
    params: {rate_hz: 15}

estimators:
  - name: em_angle
    kind: em_bend_angle
    device: em
    distal: distal
    proximal: proximal
  # the EM bend fused with the tendon encoders through eqs 6-11: the encoders' precision at the
  # loop rate, the tracker's truth (about 5x less error than em_angle on this bench)
  - name: em_fused
    kind: fused_angle
    tracker: em_angle
    tracker_noise_deg: 1.0
    # the flexure's nominal bending dynamics in air (the twin's, see MEDIUM_DYNAMICS)
    flexure_dynamics: {natural_frequency_hz: 6.0, damping_ratio: 0.25}
  - name: fbg_shape
    kind: fbg_shape
    device: fbg
    needle: needles/fbg-3ch-4aa.yaml
    model: single
    insertion_depth_mm: 125.0

controller:
  rate_hz: 500
  # switchable while idle (console, PUT /api/controller/feedback); em_angle is the paper's raw
  # EM angle
  feedback: em_fused
  gains: {kp: 0.3, ki: 3.0, kd: 0.0, derivative_filter_hz: 10.0, output_limit_deg: 8.0}
  # FS I with its looped 0.10 mm tendon reaches its plateau stress at ~30.9 deg (eq. 11).
  limits: {bend_deg: 25.0, trip_bend_deg: 30.0, stale_feedback_s: 0.1}
  tendons: {positive: motor_pos, negative: motor_neg, pretension_n: 0.3}
  telemetry_hz: 60
  # SCHED_FIFO for the loop thread (needs root or CAP_SYS_NICE; refused quietly otherwise).
  # On a 2-core VM it takes the loop's p99 period jitter from ~2 ms to ~0.4 ms. The kernel's
  # real-time throttling still leaves 5 % of each second to everything else.
  realtime_priority: 20

server:
  host: 127.0.0.1
  port: 8000
  viser_port: 8080
  data_dir: data
