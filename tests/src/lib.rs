//! Workspace-level live tests live in `tests/tests/`; this library holds what they share.
//!
//! - [`harness`]: servers (in process, or child processes to kill and stop), simulated agents
//!   with seeded send-path faults, the fault-free reference map and the checks of the
//!   fault-injection suite (`tests/tests/faults.rs`).
//! - [`accuracy`]: a served map's landmarks against the simulator's truth, and the fleet
//!   tests' bound.
//! - [`chaos`]: a chaos TCP proxy (pass, delay, stall, cut) for agents' zenoh links.
//! - [`netem`]: packet loss on a real veth link (network namespace + nftables), as root.
//!
//! The `fleetmap-fault-node` binary (`src/bin/`) is the server, agent and relay the suite
//! runs as processes.

pub mod accuracy;
pub mod chaos;
pub mod harness;
pub mod netem;
