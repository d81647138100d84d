# /etc/lsctl/target-stage1.yaml for a real stage: a CiA 402 servo drive on CANopen
# (docs/hardware.md). Every key is optional (target/config.py: TargetConfig, and
# Cia402Options for driver_options); unknown keys are errors, each named in the message.
kind: target
schema_version: 1
stage_id: stage1
driver: cia402
driver_options:
  node_id: 1                  # the drive's CANopen node id (its DIP switches / parameter)
  mode: cst                   # cyclic synchronous torque (10); csv (9) for drives without CST
  interface: socketcan        # python-can interface: socketcan, pcan, kvaser, socketcand, ...
  channel: can0               # `ip link set can0 up type can bitrate 1000000` first
  bitrate: 1000000
  bus_options: {}             # passed to python-can as they are (socketcand: host, port)
  # eds: /etc/lsctl/drive.eds # the drive's own EDS (default: the emulator's generic one)
  target_per_v: 300           # ‰ of rated torque per loop volt: 10 V = 3000 ‰ = peak torque
  target_limit: 3000          # |target torque| sent at most [‰]
  m_per_count: 1.0e-6         # position actual value 0x6064: 1 µm per count
  accel_index: 0x2205         # the tip accelerometer: the drive's analog input object
  accel_subindex: 1
  accel_v_per_unit: 0.001     # analog input in mV
  rpdo: 1                     # RPDO1: controlword + target torque, synchronous
  tpdo: 1                     # TPDO1: statusword + position + analog input, every SYNC
  io_timeout_ticks: 3         # 3 periods without a TPDO: sensor_fault
  tpdo_wait_s: 0.0005         # how long a read waits for a late TPDO
  heartbeat_ms: 50            # the drive's producer heartbeat (0x1017)
  heartbeat_timeout_ms: 150   # no heartbeat for this long: the drive is dead
  sdo_timeout_s: 0.3
  quick_stop_timeout_s: 0.5   # disable voltage if the drive has not stopped by then
listen: tcp/127.0.0.1:7447
connect: []
zenoh_config: /etc/lsctl/zenoh-peer.json5
data_dir: /var/lib/lsctl/target-stage1
rate_hz: 1000                 # = the SYNC period: the target is the SYNC producer
virtual_clock: false
plant: /etc/lsctl/plants/stage1.yaml   # the identified model of this stage (lsctl tune)
rt_priority: 80
rt_helper_priority: 70
cpus: [1]
switch_interval_us: 50
lease_ms: 1000
