# The fleet server: zenoh router (robots connect to <host>:7447; plain TCP by default, mutual
# TLS with `run --zenoh tls/0.0.0.0:7447 --tls /tls` as deploy/compose.yaml runs it), fusion,
# the redb store in /data, the HTTP API and viewer on :8080. Built by deploy/build-images.sh from a staged
# rootfs (binary + the shared libraries ldd lists); FROM scratch: nothing else is inside.
FROM scratch
COPY rootfs/ /
# The store's directory, owned by the unprivileged user the server runs as (a named volume
# mounted here starts with this ownership).
COPY --chown=65532:65532 data/ /data/
USER 65532:65532
WORKDIR /data
VOLUME /data
EXPOSE 7447/tcp 8080/tcp
# No shell or curl in the image: the binary checks its own HTTP health endpoint.
HEALTHCHECK --interval=5s --timeout=4s --start-period=5s --retries=3 \
  CMD ["/usr/local/bin/fleetmap-server", "health", "--http", "127.0.0.1:8080"]
ENTRYPOINT ["/usr/local/bin/fleetmap-server"]
CMD ["run", "--zenoh", "tcp/0.0.0.0:7447", "--http", "0.0.0.0:8080", "--store", "/data/fleetmap.redb"]
