# The bend sweep of issue 9 at three insertion depths, on the simulated steering bench
# (configs/sim-steering.yaml: an insertion stage and a spin axis besides the tendons; sim.yaml
# has no insertion axis, and validating this plan against it says so).
#
#   needlebench plan validate examples/plans/steering-depths.yaml --config configs/sim-steering.yaml
#
# At each depth: bend to 0, 5, ... 25 deg (the bench's limit) and hold 10 s at each, 5 times
# over; the needle straightens before it moves. One recorded session, an event per hold.
name: bend sweep at three depths
description: insert to 40, 60, 80 mm; at each, bend to 0 ... 25 deg and hold 10 s; 5 repeats
on_interlock: abort
steps:
  - step: home
    axes: [insertion, spin]
  - step: record_start
    name: bend-sweep-depths
  - step: sweep
    over:
      depth: [40, 60, 80]
    steps:
      - step: set_reference
        reference: {waveform: constant, offset_deg: 0.0}
      - step: insert
        depth_mm: $depth
        speed_mm_s: 5.0
      - step: event
        label: at depth
      - step: repeat
        times: 5
        steps:
          - step: sweep
            over:
              angle: [0, 5, 10, 15, 20, 25]
            steps:
              - step: set_reference
                reference: {waveform: constant, offset_deg: $angle}
              - step: wait_angle
                tolerance_deg: 1.0
                settle_s: 0.5
                timeout_s: 10.0
              - step: event
                label: holding
              - step: hold
                duration_s: 10.0
  - step: ramp
    to_deg: 0.0
    duration_s: 5.0
  - step: insert
    depth_mm: 0.0
    speed_mm_s: 5.0
  - step: record_stop
