//! Packet loss on a real link: a network namespace joined to the host by a veth pair, with
//! nftables rules in the netdev *ingress* hook of both ends dropping `numgen random mod 100 <
//! P` of the packets each end receives.
//!
//! This machine's kernel has no `tc netem`, so this is how packet-level loss is made: the
//! drop happens below IP, before TCP sees the packet, so zenoh's TCP retransmits it, as on a
//! lossy radio link. (Delay, duplication and reordering of fleetmap messages come from
//! [`crate::chaos`] and `fleetmap_agent::faults` instead.) The kernel's `numgen random` is not
//! seeded: which packets are lost differs between runs, the rate does not.
//!
//! Needs root and the `ip` and `nft` tools ([`Netns::available`] says why not, so a test can
//! skip loudly); `.ci/run` installs `nftables`. Names carry the process id, so concurrent
//! test processes do not collide, and [`Netns`]'s `Drop` removes the namespace (and with it
//! the veth pair) and the host-side table even when a test fails.

use std::process::Command;

/// A namespace `fm<pid>` with address `10.<a>.<b>.2/30`, joined by a veth pair to the host
/// end `10.<a>.<b>.1/30`.
#[derive(Debug)]
pub struct Netns {
    name: String,
    host_if: String,
    ns_if: String,
    host_ip: String,
    ns_ip: String,
}

/// Runs `program args`, failing with its stderr.
fn run(program: &str, args: &[&str]) -> Result<(), String> {
    let output = Command::new(program).args(args).output().map_err(|e| format!("{program}: {e}"))?;
    if output.status.success() {
        Ok(())
    } else {
        Err(format!("{program} {}: {}", args.join(" "), String::from_utf8_lossy(&output.stderr).trim()))
    }
}

impl Netns {
    /// `Ok` if this process can build a namespace with nftables rules, else why not.
    pub fn available() -> Result<(), String> {
        let uid = Command::new("id").arg("-u").output().map_err(|e| format!("id -u: {e}"))?;
        if String::from_utf8_lossy(&uid.stdout).trim() != "0" {
            return Err("not running as root".into());
        }
        run("ip", &["-V"]).map_err(|e| format!("no usable `ip`: {e}"))?;
        run("nft", &["--version"]).map_err(|e| format!("no usable `nft` (install nftables): {e}"))?;
        Ok(())
    }

    /// Creates the namespace and the veth pair; `index` (0–63) tells apart several per process.
    pub fn create(index: u32) -> Result<Self, String> {
        let pid = std::process::id();
        // A /30 per (process, index) in 10.64.0.0/10, away from common LAN ranges.
        let block = ((pid % 4096) * 64 + index % 64) * 4;
        let (a, b, c) = (64 + (block >> 16) % 64, (block >> 8) & 0xff, block & 0xff);
        let id = format!("{}x{index}", pid % 100_000);
        let netns = Self {
            name: format!("fm{id}"),
            host_if: format!("fmh{id}"),
            ns_if: format!("fmn{id}"),
            host_ip: format!("10.{a}.{b}.{}", c + 1),
            ns_ip: format!("10.{a}.{b}.{}", c + 2),
        };
        // From here on, Drop cleans up whatever was made.
        run("ip", &["netns", "add", &netns.name])?;
        run("ip", &["link", "add", &netns.host_if, "type", "veth", "peer", "name", &netns.ns_if])?;
        run("ip", &["link", "set", &netns.ns_if, "netns", &netns.name])?;
        run("ip", &["addr", "add", &format!("{}/30", netns.host_ip), "dev", &netns.host_if])?;
        run("ip", &["link", "set", &netns.host_if, "up"])?;
        netns.exec_ok("ip", &["addr", "add", &format!("{}/30", netns.ns_ip), "dev", &netns.ns_if])?;
        netns.exec_ok("ip", &["link", "set", &netns.ns_if, "up"])?;
        netns.exec_ok("ip", &["link", "set", "lo", "up"])?;
        Ok(netns)
    }

    /// Drops `percent` % of the packets each end of the veth receives (replacing earlier rules).
    pub fn set_loss(&self, percent: u32) -> Result<(), String> {
        for (in_ns, device) in [(false, &self.host_if), (true, &self.ns_if)] {
            let table = format!("table netdev {}", self.name);
            let script = format!(
                "{table} {{}}\ndelete {table}\n{table} {{\n  chain ingress {{\n    type filter hook ingress device \"{device}\" priority 0; policy accept;\n    numgen random mod 100 < {percent} counter drop\n  }}\n}}\n"
            );
            let path = std::env::temp_dir().join(format!("{}-{in_ns}.nft", self.name));
            std::fs::write(&path, script).map_err(|e| format!("{}: {e}", path.display()))?;
            let path = path.to_string_lossy().into_owned();
            if in_ns { self.exec_ok("nft", &["-f", &path])? } else { run("nft", &["-f", &path])? }
        }
        Ok(())
    }

    /// Packets dropped so far by the rules at (host end, namespace end).
    pub fn dropped(&self) -> (u64, u64) {
        let count = |in_ns: bool| {
            let args = ["list", "table", "netdev", self.name.as_str()];
            let output = if in_ns {
                Command::new("ip").args(["netns", "exec", self.name.as_str(), "nft"]).args(args).output()
            } else {
                Command::new("nft").args(args).output()
            };
            let text = output.map(|o| String::from_utf8_lossy(&o.stdout).into_owned()).unwrap_or_default();
            // "counter packets N bytes M drop"
            text.split_whitespace()
                .skip_while(|w| *w != "packets")
                .nth(1)
                .and_then(|n| n.parse().ok())
                .unwrap_or(0)
        };
        (count(false), count(true))
    }

    /// The host end's address (what a process in the namespace connects to).
    pub fn host_ip(&self) -> &str {
        &self.host_ip
    }

    /// The namespace end's address.
    pub fn ns_ip(&self) -> &str {
        &self.ns_ip
    }

    /// A command that runs `program` inside the namespace.
    pub fn command(&self, program: &str) -> Command {
        let mut command = Command::new("ip");
        command.args(["netns", "exec", self.name.as_str(), program]);
        command
    }

    fn exec_ok(&self, program: &str, args: &[&str]) -> Result<(), String> {
        let mut all = vec!["netns", "exec", self.name.as_str(), program];
        all.extend_from_slice(args);
        run("ip", &all)
    }
}

impl Drop for Netns {
    fn drop(&mut self) {
        // Errors are expected for what was never made.
        let _ = run("nft", &["delete", "table", "netdev", &self.name]);
        let _ = run("ip", &["link", "del", &self.host_if]);
        let _ = run("ip", &["netns", "del", &self.name]);
    }
}
