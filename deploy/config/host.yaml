# /etc/lsctl/host.yaml: the host (lsctl-host.service); keys of host/core/config.py
# (Settings). Precedence: flags > LSCTL_* environment > this file > defaults.
# The token is not written here: LSCTL_TOKEN in /etc/lsctl/host.env (0600).
bind_host: 127.0.0.1          # another address needs a token (refused without)
port: 8000
# Peer to peer: the stages' listen endpoints. Routed site: the router(s), with
# zenoh_config: /etc/lsctl/zenoh-client.json5.
zenoh: [tcp/127.0.0.1:7447]
zenoh_config: /etc/lsctl/zenoh-peer.json5
data_dir: /var/lib/lsctl/host
host_id: cell1-host
command_timeout_s: 5
deploy_timeout_s: 30
offline_after_s: 1.5
run_wait_s: 20
telemetry_rate_hz: 50
log_level: info
switch_interval_us: 500   # GIL hand-over to the event loop (Python default 5000)
