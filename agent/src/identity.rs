//! Which robot this agent is, when a deployment does not say (`fleetmap-agent run --robot-id auto`).
//!
//! A fleet of identical containers (`docker-compose up --scale agent=N`) or a Kubernetes
//! StatefulSet gives every replica the same command line; what differs is its name. Compose
//! names replicas `<project>_<service>_<n>` (v1) or `<project>-<service>-<n>` (v2) and Docker's
//! embedded DNS answers a reverse lookup of a replica's address with that name; a StatefulSet's
//! pods are called `<set>-<n>` in their hostname. So the robot id is `r<n>`, `<n>` being the
//! number that ends the first label of:
//! 1. the reverse-DNS name of the local address this agent uses to reach the server (asked
//!    without sending anything: a UDP socket `connect`ed to the server only picks the route);
//! 2. else the hostname (`$HOSTNAME`, else `/proc/sys/kernel/hostname`).
//!
//! The number is taken as written and must be at least 1, as compose counts (a StatefulSet
//! counts from 0: its pod `agent-0` is refused rather than silently renumbered, so that one name
//! means one robot whatever the orchestrator). The id is looked up once per start; a restarted
//! replica keeps its name, hence its id, and with `--state-root` its state directory.

use std::net::{IpAddr, SocketAddr, ToSocketAddrs, UdpSocket};

use anyhow::Context;
use fleetmap_proto as proto;

/// How an automatic robot id was found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DiscoveredId {
    /// The robot id, `r<n>`.
    pub robot_id: String,
    /// The name it was read from.
    pub name: String,
    /// Where the name came from (`reverse DNS of 172.18.0.3`, `hostname`).
    pub source: String,
}

/// The robot id a replica called `name` takes: `r<n>` where `<n>` is the number after the
/// last `_` or `-` of `name`'s first DNS label (`fleet_agent_3.fleet_default` → `r3`,
/// `fleet-agent-12` → `r12`). `None` if there is no such number, it is 0, or the id is not a
/// valid robot id.
pub fn robot_id_from_name(name: &str) -> Option<String> {
    let label = name.split('.').next()?;
    let (_, digits) = label.rsplit_once(['_', '-'])?;
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let n: u32 = digits.parse().ok()?;
    let id = format!("r{n}");
    (n >= 1 && proto::keys::valid_robot_id(&id)).then_some(id)
}

/// The `host:port` of a zenoh endpoint such as `tcp/server:7447` (`None` for other shapes).
fn endpoint_host_port(endpoint: &str) -> Option<&str> {
    let (_, rest) = endpoint.split_once('/')?;
    // Endpoint configuration after `#` (zenoh's `tcp/host:port#iface=eth0`) is not the address.
    Some(rest.split(['#', '?']).next().unwrap_or(rest))
}

/// The local address the kernel would use to reach `server`.
fn local_address_towards(server: SocketAddr) -> std::io::Result<IpAddr> {
    let bind: SocketAddr = if server.is_ipv4() { ([0, 0, 0, 0], 0).into() } else { ([0u16; 8], 0).into() };
    let socket = UdpSocket::bind(bind)?;
    socket.connect(server)?;
    Ok(socket.local_addr()?.ip())
}

/// This machine's hostname: `$HOSTNAME`, else the kernel's.
fn hostname() -> Option<String> {
    std::env::var("HOSTNAME")
        .ok()
        .or_else(|| std::fs::read_to_string("/proc/sys/kernel/hostname").ok())
        .map(|name| name.trim().to_owned())
        .filter(|name| !name.is_empty())
}

/// Finds this replica's robot id (see the module docs). The error lists every name tried.
pub fn discover_robot_id(connect: &[String]) -> anyhow::Result<DiscoveredId> {
    let mut tried = Vec::new();
    for endpoint in connect {
        let Some(host_port) = endpoint_host_port(endpoint) else {
            tried.push(format!("endpoint {endpoint:?}: not of the form proto/host:port"));
            continue;
        };
        let servers = match host_port.to_socket_addrs() {
            Ok(servers) => servers,
            Err(e) => {
                tried.push(format!("endpoint {endpoint:?}: cannot resolve {host_port}: {e}"));
                continue;
            }
        };
        for server in servers {
            let local = match local_address_towards(server) {
                Ok(local) => local,
                Err(e) => {
                    tried.push(format!("no route to {server}: {e}"));
                    continue;
                }
            };
            match dns_lookup::lookup_addr(&local) {
                Ok(name) => match robot_id_from_name(&name) {
                    Some(robot_id) => {
                        return Ok(DiscoveredId {
                            robot_id,
                            name,
                            source: format!("reverse DNS of {local}"),
                        });
                    }
                    None => {
                        tried.push(format!("reverse DNS of {local}: {name:?} does not end in _<n> or -<n>"))
                    }
                },
                Err(e) => tried.push(format!("reverse DNS of {local}: {e}")),
            }
        }
    }
    match hostname() {
        Some(name) => match robot_id_from_name(&name) {
            Some(robot_id) => return Ok(DiscoveredId { robot_id, name, source: "hostname".into() }),
            None => tried.push(format!("hostname {name:?} does not end in _<n> or -<n>")),
        },
        None => tried.push("no hostname".into()),
    }
    Err(anyhow::anyhow!("{}", tried.join("; ")))
        .context("--robot-id auto: no name of this machine ends in a robot number; give --robot-id rN")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replica_names_give_robot_ids() {
        assert_eq!(robot_id_from_name("fleetmap_agent_3.fleetmap_default").as_deref(), Some("r3"));
        assert_eq!(robot_id_from_name("fleetmap-agent-12").as_deref(), Some("r12"));
        assert_eq!(robot_id_from_name("site2_agent_1").as_deref(), Some("r1"));
        assert_eq!(robot_id_from_name("agent-0"), None, "robot numbers start at 1");
        assert_eq!(robot_id_from_name("77e0c8d8d85a"), None, "a container id is no replica name");
        assert_eq!(robot_id_from_name("172.18.0.3"), None, "an address is no name");
        assert_eq!(robot_id_from_name("agent_"), None);
        assert_eq!(robot_id_from_name("agent_3a"), None);
        assert_eq!(robot_id_from_name("agent_99999999999"), None, "does not fit a u32");
    }

    #[test]
    fn endpoints_give_their_address() {
        assert_eq!(endpoint_host_port("tcp/server:7447"), Some("server:7447"));
        assert_eq!(endpoint_host_port("tcp/10.0.0.1:7447#iface=eth0"), Some("10.0.0.1:7447"));
        assert_eq!(endpoint_host_port("server:7447"), None);
    }

    #[test]
    fn loopback_is_reached_from_loopback() {
        let local = local_address_towards(([127, 0, 0, 1], 7447).into()).unwrap();
        assert!(local.is_loopback(), "{local}");
    }
}
