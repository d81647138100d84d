# /etc/lsctl/host.yaml of a cell host on a routed site: one host per cell, a
# client of the cell's router; serves the LAN, so it needs LSCTL_TOKEN.
bind_host: 0.0.0.0
port: 8000
zenoh: [tcp/cell1-router:7447]
zenoh_config: /etc/lsctl/zenoh-client.json5
data_dir: /var/lib/lsctl/host
host_id: cell1-host
