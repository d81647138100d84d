# The seed's PD controller, eq. (2): C(z) = 2750 (z - 0.95) / z at 1 kHz,
# on base-position error [m], output [V].
kind: controller
name: seed-pd
sample_rate_hz: 1000
form: tf                  # z-domain, descending powers of z
num: [2750, -2612.5]
den: [1, 0]
output_limit_v: 10
