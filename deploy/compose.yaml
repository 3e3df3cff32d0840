# A fleet on one Docker host: the server and N simulated robot agents on a private network.
#
#   deploy/build-images.sh                          # images fleetmap-server, fleetmap-agent
#   sudo target/release/fleetmap-server certs --out deploy/tls --robots 5 --owner 65532:65532
#   docker-compose -f deploy/compose.yaml up -d --scale agent=5
#   open http://127.0.0.1:8080/                     # the viewer
#
# Robots reach the router only over mutual TLS: every agent presents its own certificate
# (robots/r<n>/ of the certificate folder, CN = robot id) signed by the fleet CA, and the
# router's access control lets r<n> publish only under r<n>'s keys (server/src/access.rs). The
# keys in the folder are mode 0600 and must belong to the images' user (65532), hence
# `--owner`. The server reads the robots from the folder when it starts: after adding
# certificates for more robots, restart it.
#
# Each agent replica derives its robot id from its name (`<project>_agent_<n>` -> r<n>, via
# Docker's DNS; see agent/src/identity.rs), so `--scale agent=N` needs no per-robot
# configuration; FLEETMAP_ROBOTS must be at least N (the scenario is laid out for that many
# robots). On a real fleet each robot runs only the agent (with --robot-id and a real sensor
# source) and connects to the server's router on a site machine: see README "Deploy a fleet".
#
# Variables (from the environment or a .env file next to this one):
#   FLEETMAP_IMAGE_TAG   image tag (latest)
#   FLEETMAP_TLS_HOST_DIR  the certificate folder on the host (./tls, i.e. deploy/tls)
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
    # The router is the server's own (zenoh `mode: router`): one process per site, no zenohd.
    # Zenoh over mutual TLS only (a plain tcp/ endpoint beside it would be a way in without a
    # certificate); HTTP on :8080; the store in /data.
    command:
      - run
      - --zenoh
      - tls/0.0.0.0:7447
      - --tls
      - /tls
      - --http
      - 0.0.0.0:8080
      - --store
      - /data/fleetmap.redb
    environment:
      RUST_LOG: ${RUST_LOG:-info,zenoh=warn}
    ports:
      - "${FLEETMAP_HTTP_BIND:-127.0.0.1:8080}:8080"
    volumes:
      # The durable store: back up this volume (README "Back up the store").
      - server-store:/data
      # The CA certificate, the server's certificate and key, the robots' names.
      - ${FLEETMAP_TLS_HOST_DIR:-./tls}:/tls:ro
    restart: unless-stopped
    # SIGTERM: the server commits what it has, closes the router and exits.
    stop_grace_period: 10s
    networks: [fleet]

  agent:
    image: fleetmap-agent:${FLEETMAP_IMAGE_TAG:-latest}
    environment:
      # `server` is in the server certificate's names, which the agent checks.
      FLEETMAP_CONNECT: tls/server:7447
      FLEETMAP_TLS_DIR: /tls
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
      # Every replica sees every robot's key, since a replica learns which robot it is only
      # when it starts; on a real fleet each robot holds only ca.pem and its own directory.
      - ${FLEETMAP_TLS_HOST_DIR:-./tls}:/tls:ro
    # Agents wait for the router themselves (they retry forever), so no start order is needed.
    restart: unless-stopped
    stop_grace_period: 5s
    networks: [fleet]

networks:
  fleet: {}

volumes:
  server-store: {}
  agent-state: {}
