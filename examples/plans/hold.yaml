# A small plan: bend to 10 deg, hold 5 s, come back, recorded. Validates on every shipped
# simulated bench:
#
#   needlebench plan validate examples/plans/hold.yaml --config configs/sim.yaml
name: hold 10 deg
description: bend to 10 deg, hold it 5 s, straighten
steps:
  - step: record_start
  - step: set_reference
    reference: {waveform: constant, offset_deg: 10.0}
  - step: wait_angle
    tolerance_deg: 1.0
    timeout_s: 10.0
  - step: event
    label: holding 10 deg
  - step: hold
    duration_s: 5.0
  - step: ramp
    to_deg: 0.0
    duration_s: 2.0
  - step: record_stop
