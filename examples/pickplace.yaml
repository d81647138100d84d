# The seed's shaper (lab report, "Input Shaping" and the MATLAB appendix): ZV at the
# unloaded-tip mode convolved with ZVD at the nominally loaded mode, damped
# frequencies and damping ratios from Table 3.
kind: shaper
name: pickplace
modes:
  - {method: zv,  damped_freq_hz: 2.500, zeta: 0.0178}
  - {method: zvd, damped_freq_hz: 1.829, zeta: 0.0582}
