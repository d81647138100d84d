# /etc/lsctl/target-stage1.yaml: one stage (lsctl-target@stage1.service).
# Every key is optional (target/config.py, TargetConfig); unknown keys are errors.
kind: target
schema_version: 1
stage_id: stage1              # the unit passes --stage-id %i, which wins
driver: sim                   # hardware: the driver's registry name
driver_options: {}
# Peer to peer on one machine: listen here, the host connects.
listen: tcp/127.0.0.1:7447
connect: []
zenoh_config: /etc/lsctl/zenoh-peer.json5
data_dir: /var/lib/lsctl/target-stage1
rate_hz: 1000
virtual_clock: false
plant: /etc/lsctl/plants/sim-stage.yaml   # the stage's plant file (examples/sim-stage.yaml)
rt_priority: 80               # SCHED_FIFO (the unit grants CAP_SYS_NICE, LimitRTPRIO=90)
rt_helper_priority: 70
cpus: [1]                     # pin the loop; keep the host and the analysis off this core
switch_interval_us: 50
lease_ms: 1000
