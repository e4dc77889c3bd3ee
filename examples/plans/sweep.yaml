# The bend sweep of issue 9 on the simulated bench (configs/sim.yaml): bend to 0, 5, ... deg,
# hold 10 s at each, five times over, all in one recorded session with an event per hold.
#
#   needlebench plan validate examples/plans/sweep.yaml --config configs/sim.yaml
#
# The issue asks for 0 ... 30 deg; this bench refuses references beyond 25 deg
# (controller.limits.bend_deg: FS I's tendon reaches its plateau stress at ~30.9 deg), so the
# sweep stops at 25. Add 30 to the list and the validation names the step that would go there.
name: bend sweep
description: bend to 0, 5, ... 25 deg and hold 10 s at each, recorded; 5 repeats
on_interlock: pause
metadata: {issue: 9, needle: FS I}
steps:
  - step: record_start
    name: bend-sweep
    notes: issue 9 sweep, 6 angles x 5 repeats
  - step: repeat
    times: 5
    steps:
      - step: sweep
        over:
          angle: [0, 5, 10, 15, 20, 25]
        steps:
          - step: set_reference
            reference: {waveform: constant, offset_deg: $angle}
          # the hold starts once the needle is there (within 1 deg for half a second)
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
  - step: record_stop
    notes: sweep complete
