# The simulator and the companion as two containers sharing the host's loopback,
# exactly as `corridor sitl` runs them as two processes:
#   docker compose -f docker/compose.yaml up --build
# The companion is the Zenoh hub (listens on tcp/127.0.0.1:7447) and listens for
# MAVLink on udp 14540; the simulator connects to both, as PX4 SITL would.
services:
  companion:
    build: { context: .., dockerfile: docker/Dockerfile }
    network_mode: host
    volumes: ["../runs:/app/runs"]
    command: ["companion", "missions/reference.toml", "--mavlink", "udpin:127.0.0.1:14540", "--out", "runs/compose"]
  sim:
    build: { context: .., dockerfile: docker/Dockerfile }
    network_mode: host
    volumes: ["../runs:/app/runs"]
    command: ["sim", "missions/reference.toml", "--mavlink", "udpout:127.0.0.1:14540",
              "--truth-out", "runs/compose/truth.jsonl", "--rerun-out", "runs/compose/sim.rrd"]
