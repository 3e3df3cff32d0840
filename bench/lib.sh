# Shared by the bench scripts; source it from the repository root.

# private_binaries SERVER_PATH AGENT_PATH: copies fleetmap-server and fleetmap-agent to the
# given paths, private to this run, so that another build into a shared target directory
# cannot swap a binary mid-run. FLEETMAP_BIN and FLEETMAP_AGENT_BIN (both set) name already
# built binaries of this checkout; otherwise both are built in release mode first.
private_binaries() {
  local server=$1 agent=$2
  if [ -n "${FLEETMAP_BIN:-}" ] && [ -n "${FLEETMAP_AGENT_BIN:-}" ]; then
    cp "$FLEETMAP_BIN" "$server"
    cp "$FLEETMAP_AGENT_BIN" "$agent"
  else
    cargo build --release -p fleetmap-server -p fleetmap-agent >&2
    cp "${CARGO_TARGET_DIR:-target}/release/fleetmap-server" "$server"
    cp "${CARGO_TARGET_DIR:-target}/release/fleetmap-agent" "$agent"
  fi
  chmod +x "$server" "$agent"
}

# private_agent_pair TOOL SCRATCH BASE CANDIDATE: checks that BASE and CANDIDATE are
# executables and copies them to SCRATCH/a and SCRATCH/b, for the A/B scripts (ab_grid.sh,
# cachegrind_grid.sh). Private copies, so that a rebuild into the target directory cannot swap
# a binary mid-run; names of equal length, because the length of argv[0] moves the initial stack
# and, with it, the run time by up to 10 % (docs/BENCHMARKS.md, session 17).
private_agent_pair() {
  local tool=$1 scratch=$2 bin
  for bin in "$3" "$4"; do
    [ -x "$bin" ] || { echo "$tool: $bin is not an executable" >&2; return 2; }
  done
  cp "$3" "$scratch/a"
  cp "$4" "$scratch/b"
}
