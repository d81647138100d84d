# What the target's safety layer enforces every tick, and what moves are checked against.
kind: limits
name: default
travel_min_m: -0.05
travel_max_m: 1.45
velocity_max_m_s: 1.25    # the PC-QUAD04 encoder card's limit (the stage itself: 1.5 m/s)
accel_max_m_s2: 20
output_limit_v: 10        # amplifier input range
following_error_max_m: 0.25
accel_stuck_s: 0.2        # tip accelerometer bit-identical this long during a move: trip (0: no accelerometer)
watchdog: {action: stop, timeout_s: 1.0}
