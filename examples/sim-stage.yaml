# The simulated stage (the `sim` driver's default): Table 2 of the seed as the
# model, and the physics that made the lab's stage differ from it.
# Every key is documented, with units and defaults, in docs/simulated-stage.md.
kind: plant
schema_version: 1
name: sim-stage
model: flexible-two-mass
description: Table 2 of the seed; the simulated stage of docs/simulated-stage.md
params:            # the identified linear model, eq. (3) (SI units)
  m_b: 12.8        # base mass [kg]
  m_t: 1.5         # tip mass [kg]
  b_b: 45.0        # base (track) damping [N s/m], approximate: depends on base velocity
  k_t: 333.0       # spring rate [N/m]
  b_t: 3.2         # spring damping [N s/m]
  k_m: 13.0        # amplifier/motor gain [N/V]
sim:
  substeps: 1                  # integration steps per loop period (1: within 1% of 8)
  tip_mass_kg: 1.481           # true (weighed) tip mass [kg]; loads add 0.289, 0.291, 0.538
  true_params:                 # the stage's true values where Table 2 is approximate
    b_b: 70.0                  # linear part of the track's viscous friction [N s/m]
    b_t: 0.83                  # spring's structural damping [N s/m]
    k_t: 365.0                 # spring rate [N/m] (2.50 Hz with the base held)
  friction:
    coulomb_n: 4.0             # kinetic (Coulomb) friction [N]
    stiction_n: 6.0            # break-away force [N]
    stribeck_velocity_m_s: 0.005
    viscous_quadratic_n_s2_m2: 10.0   # effective viscous b_b + 10 |v| [N s/m]
  amplifier:
    limit_v: 10.0              # command saturation [V]
    no_load_speed_m_s: 3.5     # back-EMF: no driving force left at this speed; null = ideal
  encoder:
    resolution_m: 1.0e-6       # 1 um quadrature counts
    max_speed_m_s: 1.25        # PC-QUAD04 counter limit: fault above
  accelerometer:
    calibration_m_s2_per_v: 9.81
    bias_v: 0.002
    noise_v_rms: 0.01
    highpass_hz: null          # piezo AC coupling corner [Hz]; null = DC-coupled
    range_v: 10.0              # A/D input range [V]
  support:                     # frame on a spring to ground; null disables
    freq_hz: 9.5
    zeta: 0.03
    mass_kg: 60.0
  noise_seed: 0
