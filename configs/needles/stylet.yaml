# MR-tracked deflectable stylet (seed 003, section II-B).
kind: stylet
name: deflectable stylet
source: "seed 003: nitinol tube ID 0.90 / OD 1.40 mm, 4 cutouts 3.17 mm long, 1.72 mm apart, 0.76 mm deep"
tube:
  outer_radius_mm: 0.70
  inner_radius_mm: 0.45
  youngs_modulus_gpa: 38.0
  plateau_stress_mpa: 540.0          # upper plateau (section II-B)
  lower_plateau_stress_mpa: -750.0   # lower plateau, "for both the tube and tendon"
cutouts:
  count: 4
  length_mm: 3.17
  spacing_mm: 1.72
  depth_mm: 0.76
tendon:
  diameter_mm: 0.25
  length_mm: 390.0   # "the total tendon wire length is 390 mm" (section IV-A)
  youngs_modulus_gpa: 42.0
  plateau_stress_mpa: 540.0
catheter:             # the plastic brachytherapy catheter around the stylet
  inner_diameter_mm: 1.45
  outer_diameter_mm: 1.96
  youngs_modulus_gpa: 1.20
  # the paper prints "85 and -90 GPa": MPa, as a 1.2 GPa plastic yields far below its modulus
  plateau_stress_mpa: 85.0
  lower_plateau_stress_mpa: -90.0
# a: guide to the first cutout; b: last cutout to the tip, past the two 12.70 mm MR-coil grooves.
# Neither is given as a number in the paper: set them for your stylet and template.
base_to_cutouts_mm: 5.0
cutouts_to_tip_mm: 28.0
friction_coefficient: 0.1  # mu of eta = exp(-mu gamma); the paper leaves eta open
