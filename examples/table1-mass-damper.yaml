# The seed's preliminary mass-damper model, eq. (1): Y_b/U = K_m / (M s^2 + b s),
# with the Table 1 parameters (SI).
kind: plant
name: table1-mass-damper
model: mass-damper
params: {m: 13, b: 61, k_m: 31}
