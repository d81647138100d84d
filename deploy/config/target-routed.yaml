# /etc/lsctl/target-stage2.yaml: a stage on a routed site. It is a Zenoh client
# of the cell's router (zenohd or lsctl router) and listens on nothing itself.
kind: target
stage_id: stage2
driver: sim
listen: ""
connect: [tcp/cell1-router:7447]
zenoh_config: /etc/lsctl/zenoh-client.json5   # deploy/zenoh/client.json5 (or client-tls.json5)
data_dir: /var/lib/lsctl/target-stage2
rate_hz: 1000
rt_priority: 80
cpus: [1]
