# A fleet on one Docker host: the server and N simulated robot agents on a private network.
#
#   deploy/build-images.sh                          # images fleetmap-server, fleetmap-agent
#   docker-compose -f deploy/compose.yaml up -d --scale agent=5
#   open http://127.0.0.1:8080/                     # the viewer
#
# Each agent replica derives its robot id from its name (`<project>_agent_<n>` -> r<n>, via
# Docker's DNS; see agent/src/identity.rs), so `--scale agent=N` needs no per-robot
# configuration; FLEETMAP_ROBOTS must be at least N (the scenario is laid out for that many
# robots). On a real fleet each robot runs only the agent (with --robot-id and a real sensor
# source) and connects to the server's router on a site machine: see README "Deploy a fleet".
#
# Variables (from the environment or a .env file next to this one):
#   FLEETMAP_IMAGE_TAG   image tag (latest)
#   FLEETMAP_HTTP_BIND   host address:port of the HTTP API and viewer (127.0.0.1:8080)
#   FLEETMAP_ROBOTS      robots the simulated scenario is laid out for (5)
#   FLEETMAP_SCENARIO    shipped scenario name (fleet_4_200)
#   FLEETMAP_FILTER      local SLAM filter: seif, ekf, fastslam1, fastslam2 (seif)
#   FLEETMAP_SPEED       simulated seconds per second (1)
#   FLEETMAP_DURATION_S  simulated seconds each robot runs (3600)
#   RUST_LOG             log filter (info,zenoh=warn)
version: "3.8"

services:
  server:
    image: fleetmap-server:${FLEETMAP_IMAGE_TAG:-latest}
    # The image's default command: router on :7447, HTTP on :8080, store /data/fleetmap.redb.
    # The router is the server's own (zenoh `mode: router`): one process per site, no zenohd.
    environment:
      RUST_LOG: ${RUST_LOG:-info,zenoh=warn}
    ports:
      - "${FLEETMAP_HTTP_BIND:-127.0.0.1:8080}:8080"
    volumes:
      # The durable store: back up this volume (README "Back up the store").
      - server-store:/data
    restart: unless-stopped
    # SIGTERM: the server commits what it has, closes the router and exits.
    stop_grace_period: 10s
    networks: [fleet]

  agent:
    image: fleetmap-agent:${FLEETMAP_IMAGE_TAG:-latest}
    environment:
      FLEETMAP_CONNECT: tcp/server:7447
      FLEETMAP_ROBOT_ID: auto
      FLEETMAP_STATE_ROOT: /state
      FLEETMAP_SCENARIO: ${FLEETMAP_SCENARIO:-fleet_4_200}
      FLEETMAP_FILTER: ${FLEETMAP_FILTER:-seif}
      FLEETMAP_ROBOTS: ${FLEETMAP_ROBOTS:-5}
      FLEETMAP_SPEED: ${FLEETMAP_SPEED:-1}
      FLEETMAP_DURATION_S: ${FLEETMAP_DURATION_S:-3600}
      RUST_LOG: ${RUST_LOG:-info,zenoh=warn}
    volumes:
      # One volume for all replicas, a directory per robot inside (/state/r<n>): the epoch,
      # seq reservation and outbox survive a restart of the container or of the host.
      - agent-state:/state
    # Agents wait for the router themselves (they retry forever), so no start order is needed.
    restart: unless-stopped
    stop_grace_period: 5s
    networks: [fleet]

networks:
  fleet: {}

volumes:
  server-store: {}
  agent-state: {}
