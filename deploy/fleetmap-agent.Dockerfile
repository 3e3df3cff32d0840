# A robot agent: sensor source (the simulator here) -> local SLAM -> messages to the server's
# zenoh router. Its robot id comes from the replica's name (`--robot-id auto`), its state
# (epoch, seq reservation, outbox, status) from /state/<robot id>. Plain TCP by default; with
# FLEETMAP_CONNECT=tls/server:7447 and FLEETMAP_TLS_DIR (as deploy/compose.yaml sets them)
# mutual TLS with the robot's certificate. Built by
# deploy/build-images.sh; FROM scratch.
FROM scratch
COPY rootfs/ /
COPY --chown=65532:65532 data/ /state/
USER 65532:65532
VOLUME /state
ENV FLEETMAP_CONNECT=tcp/server:7447 \
    FLEETMAP_ROBOT_ID=auto \
    FLEETMAP_STATE_ROOT=/state
# Healthy while the server acknowledges this robot (its status file, rewritten on every ack
# answer, every 2 s while connected).
HEALTHCHECK --interval=5s --timeout=4s --start-period=20s --retries=3 \
  CMD ["/usr/local/bin/fleetmap-agent", "health", "--max-age-s", "15"]
ENTRYPOINT ["/usr/local/bin/fleetmap-agent"]
CMD ["run"]
