# The seed's flexible two-mass model, eq. (3), with the Table 2 parameters (SI).
kind: plant
name: table2
model: flexible-two-mass
params: {m_b: 12.8, m_t: 1.5, b_b: 45, k_t: 333, b_t: 3.2, k_m: 13}
