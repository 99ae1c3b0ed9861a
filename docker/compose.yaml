# The simulator and the companion as two containers sharing the host's loopback,
# exactly as `corridor sitl` runs them as two processes:
#   mkdir -p runs && podman-compose -f docker/compose.yaml up --build --abort-on-container-exit --exit-code-from companion
#   (docker compose: the same arguments)
# The companion is the Zenoh hub (listens on tcp/127.0.0.1:7447) and listens for
# MAVLink on udp 14540 (or CORRIDOR_MAVLINK_PORT); the simulator connects to both, as PX4 SITL would. When the
# flight ends the companion scores it against the simulator's ground truth
# (runs/compose/truth.jsonl), writes runs/compose/summary.json and exits 0 only if
# the mission completed; --exit-code-from companion makes that the run's exit code
# (with --abort-on-container-exit alone podman-compose always exits 0).
# The recordings (companion.rrd, sim.rrd) land in the same folder: ${CORRIDOR_RUNS}
# (default ../runs, i.e. runs/ of this repository), writable by uid 1000.
# One image, built once (by the companion's service) and used by both.
x-corridor: &corridor
  image: localhost/corridor:latest
  network_mode: host
  volumes: ["${CORRIDOR_RUNS:-../runs}:/app/runs"]
  environment:
    CORRIDOR_MISSION: "${CORRIDOR_MISSION:-missions/reference.toml}"

services:
  companion:
    <<: *corridor
    build: { context: .., dockerfile: docker/Dockerfile, network: host }
    command: ["companion", "--mavlink", "udpin:127.0.0.1:${CORRIDOR_MAVLINK_PORT:-14540}", "--out", "runs/compose",
              "--recording-id", "${CORRIDOR_RECORDING_ID:-corridor-compose}",
              "--truth", "runs/compose/truth.jsonl"]
  sim:
    <<: *corridor
    pull_policy: never
    depends_on: [companion]
    command: ["sim", "${CORRIDOR_MISSION:-missions/reference.toml}", "--mavlink", "udpout:127.0.0.1:${CORRIDOR_MAVLINK_PORT:-14540}",
              "--recording-id", "${CORRIDOR_RECORDING_ID:-corridor-compose}",
              "--truth-out", "runs/compose/truth.jsonl", "--rerun-out", "runs/compose/sim.rrd"]
