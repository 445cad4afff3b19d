# The paper's case study (Neary et al., Sec. V), the sim-to-real fix: the gravel mission
# (missions/warthog-barricade-gravel.yaml, same site, same loose-gravel patch) with c8's
# entry and exit headings redefined so that c8 needs almost no turn on the gravel. The
# waypoints `south` (c7's exit, c8's entry) and `south-east` (c8's exit, c9's entry) are
# the only change, so c7, c8 and c9 are retrained and every other policy is reused
# (docs/case-study.md, section 3).
schema: vcrl.mission/1
name: warthog-barricade-gravel-fix

site:
  bounds: {xmin: -32.0, xmax: 32.0, ymin: -22.0, ymax: 22.0}
  buildings:
    - {name: central-building, rect: {xmin: -8.0, xmax: 8.0, ymin: -6.0, ymax: 6.0}}
  # A barricade across the north corridor, from the building to the site boundary:
  # c2 (north-west to north) can no longer be done, so the plan must go south.
  barricades:
    - {name: barricade, rect: {xmin: -6.5, xmax: -5.5, ymin: 6.0, ymax: 22.0}, height: 1.2}
  # Ground the low-fidelity simulator does not model; only the SIL vehicle uses it.
  # The loose gravel of warthog-barricade-gravel.yaml, unchanged: where the original c8
  # (south -> south-east) had to turn to heading 0.8, over the whole of c8's exit disk
  # (x 11..13, y -11..-9) and the 5 m before it. On gravel a
  # skid-steer robot struggles to turn because the ground resists the wheels' sideways
  # scrub; the SIL's Coulomb contact has one coefficient for that, and at 5.0 the
  # Husky's 50 N m wheel motors cannot scrub the wheels round any more: a commanded
  # turn gives yaw rate 0, straight driving still reaches 1.93 of 2 m/s. A low
  # coefficient is no stand-in here: at 0.03..0.5 c8 still succeeds (measurements in
  # docs/case-study.md, section 3).
  ground_patches:
    - {name: loose-gravel, rect: {xmin: 6.0, xmax: 14.0, ymin: -13.0, ymax: -8.5}, friction: 5.0}

robot:
  # Action bounds of the paper: v in [0, 2] m/s, omega in [-1, 1] rad/s.
  v_min: 0.0
  v_max: 2.0
  omega_min: -1.0
  omega_max: 1.0
  footprint_radius: 0.6
  dynamics:
    # First-order lag and acceleration limits: the stand-in for the wheel PID controllers.
    tau_v: 0.25
    tau_omega: 0.15
    accel_max: 1.5
    alpha_max: 3.0

tolerances:
  entry: {radius: 3.0, heading: 0.5}
  exit: {radius: 1.0, heading: 0.4}

# Named poses [x, y, heading]; each subtask goes from one to another, its entry
# region centred on the first and its exit region on the second.
waypoints:
  start: [-26.0, 0.0, 0.0]
  west: [-16.0, 0.0, 0.0]
  north-west: [-12.0, 11.0, 0.0]
  north: [0.0, 12.0, 0.0]
  north-east: [12.0, 11.0, 0.0]
  east: [16.0, 0.0, 0.0]
  south-west: [-12.0, -11.0, 0.0]
  # Was 0.0 and 0.8 (a 0.8 rad turn at the end of c8, on the gravel). The straight line
  # from south to south-east has bearing 0.165; with 0.15 and 0.25 c8 drives it and
  # needs no turn on the gravel, and c9 makes its left turn once off the patch.
  south: [0.0, -12.0, 0.15]
  south-east: [12.0, -10.0, 0.25]
  goal: [26.0, 0.0, 0.0]

subtasks:
  - {id: c0, from: start, to: west, max_duration: 20.0}
  - {id: c1, from: west, to: north-west, max_duration: 25.0}
  - {id: c2, from: north-west, to: north, max_duration: 20.0}
  - {id: c3, from: north, to: north-east, max_duration: 20.0}
  - {id: c4, from: north-east, to: east, max_duration: 25.0}
  - {id: c5, from: east, to: goal, max_duration: 20.0}
  - {id: c6, from: west, to: south-west, max_duration: 25.0}
  - {id: c7, from: south-west, to: south, max_duration: 20.0}
  - {id: c8, from: south, to: south-east, max_duration: 20.0}
  - {id: c9, from: south-east, to: east, max_duration: 25.0}

task:
  initial: start
  goal: goal
  # Allowed failure probability: the task specification is P(reach goal) >= 1 - delta.
  delta: 0.05

rates:
  control_hz: 80.0
  # Decision rate the policies are trained at (DESIGN.md 4: 10 Hz learns far faster
  # than 80 Hz and the policy holds up when run at 80 Hz).
  decision_hz: 10.0

reward:
  success: 5.0
  collision: -20.0
  # Per-step penalty weights: distance to the goal (per m), heading error to the goal
  # heading (per rad), change of heading since the last step (per rad).
  distance: 0.01
  heading: 0.01
  heading_change: 0.05

training:
  initial_steps: 100000
  steps_per_round: 50000
  max_steps: 400000
  estimation_rollouts: 100
