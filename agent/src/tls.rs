//! The fleet's TLS material on disk, and the zenoh `transport/link/tls` sections made from it.
//!
//! `fleetmap-server certs --out DIR` writes (see `server/src/certs.rs`):
//!
//! ```text
//! DIR/ca.pem                     the fleet CA's certificate: every node trusts only it
//! DIR/server/cert.pem, key.pem   the server's router (CN fleetmap-server, SANs its names)
//! DIR/robots/<id>/cert.pem, key.pem   one per robot, CN = the robot id
//! DIR/private/ca-key.pem         the CA's key: keep it off the fleet (it signs new robots)
//! ```
//!
//! Links are mutual TLS: the router accepts only clients with a certificate from the fleet CA,
//! and the server's access control (`server/src/server.rs`) lets the certificate with CN `rN`
//! publish only under `rN`'s keys. A robot needs `ca.pem` and its own directory; the server
//! needs `ca.pem`, `server/` and the robots' directory names (its access-control list is made
//! from them; their keys are not read).

use std::path::{Path, PathBuf};

use fleetmap_proto as proto;

/// The certificate directory of a fleet (see the module docs).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetTls {
    dir: PathBuf,
}

/// A robot's certificate and key in a [`FleetTls`] directory.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CertPair {
    /// The PEM certificate.
    pub cert: PathBuf,
    /// The PEM private key (PKCS#8).
    pub key: PathBuf,
}

impl FleetTls {
    /// The layout under `dir` (nothing is read yet).
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    /// The directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The fleet CA's certificate.
    pub fn ca(&self) -> PathBuf {
        self.dir.join("ca.pem")
    }

    /// The CA's private key.
    pub fn ca_key(&self) -> PathBuf {
        self.dir.join("private").join("ca-key.pem")
    }

    /// The server's certificate and key.
    pub fn server(&self) -> CertPair {
        pair(self.dir.join("server"))
    }

    /// Robot `robot_id`'s certificate and key.
    pub fn robot(&self, robot_id: &str) -> CertPair {
        pair(self.robots_dir().join(robot_id))
    }

    fn robots_dir(&self) -> PathBuf {
        self.dir.join("robots")
    }

    /// The robots that have a certificate: the names of `robots/*/` holding a `cert.pem`,
    /// sorted. An error names a directory that is not a valid robot id.
    pub fn robots(&self) -> anyhow::Result<Vec<String>> {
        let dir = self.robots_dir();
        let entries = std::fs::read_dir(&dir).map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
        let mut robots = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?;
            if !entry.path().join("cert.pem").is_file() {
                continue;
            }
            let name = entry.file_name().to_string_lossy().into_owned();
            anyhow::ensure!(
                proto::keys::valid_robot_id(&name),
                "{}: {name:?} is not a robot id ([A-Za-z0-9_-], at most 64)",
                entry.path().display()
            );
            robots.push(name);
        }
        robots.sort();
        Ok(robots)
    }

    /// The `transport/link/tls` section of robot `robot_id`'s client session: trust only the
    /// fleet CA, check the server's name, present the robot's certificate. Errors name a
    /// missing file.
    pub fn client_section(&self, robot_id: &str) -> anyhow::Result<serde_json::Value> {
        let ca = readable(self.ca())?;
        let own = self.robot(robot_id);
        Ok(serde_json::json!({
            "root_ca_certificate": ca,
            "connect_certificate": readable(own.cert)?,
            "connect_private_key": readable(own.key)?,
            "enable_mtls": true,
            "verify_name_on_connect": true,
            // A link outlives its certificate only until the certificate expires.
            "close_link_on_expiration": true,
        }))
    }

    /// The `transport/link/tls` section of the server's router: its certificate, and mutual
    /// TLS against the fleet CA (a client without a fleet certificate cannot open a link).
    pub fn router_section(&self) -> anyhow::Result<serde_json::Value> {
        let server = self.server();
        Ok(serde_json::json!({
            "root_ca_certificate": readable(self.ca())?,
            "listen_certificate": readable(server.cert)?,
            "listen_private_key": readable(server.key)?,
            "enable_mtls": true,
            "close_link_on_expiration": true,
        }))
    }
}

fn pair(dir: PathBuf) -> CertPair {
    CertPair { cert: dir.join("cert.pem"), key: dir.join("key.pem") }
}

/// `path` as a string for zenoh's configuration, once it is known to be a readable file.
fn readable(path: PathBuf) -> anyhow::Result<String> {
    std::fs::File::open(&path).map_err(|e| anyhow::anyhow!("TLS file {}: {e}", path.display()))?;
    path.to_str().map(str::to_owned).ok_or_else(|| anyhow::anyhow!("TLS file {}: not UTF-8", path.display()))
}

/// Checks that `endpoints` agree with whether TLS is on: every endpoint `tls/...` with it,
/// none without it (a `tcp/` endpoint next to a TLS one would be an unauthenticated way in).
pub fn check_endpoints(endpoints: &[String], tls: bool) -> anyhow::Result<()> {
    for endpoint in endpoints {
        let is_tls = endpoint.starts_with("tls/");
        if tls && !is_tls {
            anyhow::bail!("endpoint {endpoint:?}: with TLS every endpoint must be tls/HOST:PORT");
        }
        if !tls && is_tls {
            anyhow::bail!("endpoint {endpoint:?} is TLS: give the fleet's certificate directory (--tls DIR)");
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sections_name_the_layout_and_missing_files() {
        let dir = tempfile::tempdir().unwrap();
        let tls = FleetTls::new(dir.path());
        let missing = tls.client_section("r1").unwrap_err().to_string();
        assert!(missing.contains("ca.pem"), "{missing}");
        for file in [tls.ca(), tls.robot("r1").cert, tls.robot("r1").key, tls.server().cert, tls.server().key]
        {
            std::fs::create_dir_all(file.parent().unwrap()).unwrap();
            std::fs::write(&file, b"pem").unwrap();
        }
        std::fs::create_dir_all(dir.path().join("robots/not-a-robot-dir-without-cert")).unwrap();
        let client = tls.client_section("r1").unwrap();
        assert_eq!(client["enable_mtls"], true);
        assert!(client["connect_certificate"].as_str().unwrap().ends_with("robots/r1/cert.pem"));
        assert!(tls.client_section("r2").unwrap_err().to_string().contains("robots/r2/cert.pem"));
        assert!(
            tls.router_section().unwrap()["listen_certificate"]
                .as_str()
                .unwrap()
                .ends_with("server/cert.pem")
        );
        assert_eq!(tls.robots().unwrap(), vec!["r1"]);
        std::fs::create_dir_all(dir.path().join("robots/bad name")).unwrap();
        std::fs::write(dir.path().join("robots/bad name/cert.pem"), b"pem").unwrap();
        assert!(tls.robots().unwrap_err().to_string().contains("not a robot id"));
    }

    #[test]
    fn endpoints_must_match_the_tls_setting() {
        check_endpoints(&["tls/server:7447".into()], true).unwrap();
        check_endpoints(&["tcp/server:7447".into()], false).unwrap();
        assert!(check_endpoints(&["tls/a:1".into(), "tcp/b:2".into()], true).is_err());
        assert!(check_endpoints(&["tls/a:1".into()], false).unwrap_err().to_string().contains("--tls"));
    }
}
