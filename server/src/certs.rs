//! `fleetmap-server certs`: a fleet's certificate authority and its certificates, in the layout
//! of [`FleetTls`] (`agent/src/tls.rs`).
//!
//! One CA per fleet (ECDSA P-256, self-signed, path length 0: it signs only end entities); the
//! server's certificate (CN `fleetmap-server`, the names and addresses robots connect to as
//! subject alternative names, server and client authentication); one certificate per robot
//! (CN = the robot id, which the router's access control matches; client authentication).
//! Private keys are PKCS#8 PEM files of mode 0600 (`--owner UID:GID` hands them to the user a
//! container runs as). Run again with more robots, the command keeps the CA (it reads
//! `private/ca-key.pem` and `ca.pem`) and every existing file, and adds what is missing:
//! existing robots keep their certificates.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};

use anyhow::Context;
use fleetmap_agent::tls::FleetTls;
use fleetmap_proto as proto;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

/// Arguments of `fleetmap-server certs`.
#[derive(Debug, Clone, clap::Args)]
pub struct CertsArgs {
    /// Directory to write (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Robots `r1`..`rN`.
    #[arg(long, value_name = "N", required_unless_present = "robot", conflicts_with = "robot")]
    pub robots: Option<usize>,
    /// A robot id (repeatable), instead of `--robots N`.
    #[arg(long, value_name = "ID")]
    pub robot: Vec<String>,
    /// Names and addresses robots reach the server by (repeatable; default `server`,
    /// `localhost`, `127.0.0.1`): the server certificate's subject alternative names, which
    /// robots check.
    #[arg(long, value_name = "NAME")]
    pub server_name: Vec<String>,
    /// Validity of new certificates (days).
    #[arg(long, default_value_t = 825)]
    pub days: u32,
    /// Give the private keys to this `UID:GID` (e.g. `65532:65532`, the images' user), so a
    /// container that mounts the directory can read them; needs root.
    #[arg(long, value_name = "UID:GID")]
    pub owner: Option<String>,
}

/// What [`run`] wrote.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct CertsReport {
    /// Files created.
    pub created: Vec<PathBuf>,
    /// Files that existed and were kept.
    pub kept: Vec<PathBuf>,
}

impl CertsArgs {
    fn robot_ids(&self) -> anyhow::Result<Vec<String>> {
        let ids: Vec<String> = match self.robots {
            Some(n) => (1..=n).map(|k| format!("r{k}")).collect(),
            None => self.robot.clone(),
        };
        anyhow::ensure!(!ids.is_empty(), "no robots: give --robots N or --robot ID");
        for id in &ids {
            anyhow::ensure!(
                proto::keys::valid_robot_id(id),
                "--robot {id:?}: not a robot id ([A-Za-z0-9_-], at most 64)"
            );
        }
        Ok(ids)
    }

    fn owner(&self) -> anyhow::Result<Option<(u32, u32)>> {
        let Some(owner) = &self.owner else { return Ok(None) };
        let parse = || -> Option<(u32, u32)> {
            let (uid, gid) = owner.split_once(':')?;
            Some((uid.parse().ok()?, gid.parse().ok()?))
        };
        parse()
            .map(Some)
            .ok_or_else(|| anyhow::anyhow!("--owner {owner:?}: expected UID:GID, e.g. 65532:65532"))
    }
}

/// Writes the CA (unless present) and every missing certificate (see the module docs).
pub fn run(args: &CertsArgs) -> anyhow::Result<CertsReport> {
    let robots = args.robot_ids()?;
    let owner = args.owner()?;
    anyhow::ensure!(args.days > 0, "--days must be at least 1");
    let server_names = if args.server_name.is_empty() {
        vec!["server".to_owned(), "localhost".to_owned(), "127.0.0.1".to_owned()]
    } else {
        args.server_name.clone()
    };
    let tls = FleetTls::new(&args.out);
    let mut report = CertsReport::default();
    let validity = Validity::days_from_now(args.days);

    let issuer = if tls.ca_key().exists() && tls.ca().exists() {
        report.kept.extend([tls.ca(), tls.ca_key()]);
        load_ca(&tls)?
    } else {
        anyhow::ensure!(
            !tls.ca().exists() && !tls.ca_key().exists(),
            "{}: holds only one of ca.pem and private/ca-key.pem; remove it or restore the other",
            args.out.display()
        );
        let key = KeyPair::generate().context("generating the CA key")?;
        let mut params = CertificateParams::new(Vec::<String>::new())?;
        params.distinguished_name.push(DnType::CommonName, "fleetmap fleet CA");
        params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
        params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
        // The CA outlives the certificates it signs.
        Validity::days_from_now(args.days.saturating_mul(4)).apply(&mut params);
        let cert = params.self_signed(&key).context("self-signing the CA")?;
        write_key(&tls.ca_key(), &key, owner, &mut report)?;
        write_public(&tls.ca(), &cert.pem(), &mut report)?;
        Issuer::new(params, key)
    };

    let server = tls.server();
    if server.cert.exists() && server.key.exists() {
        report.kept.extend([server.cert.clone(), server.key.clone()]);
    } else {
        let mut params = CertificateParams::new(server_names.clone())
            .with_context(|| format!("--server-name {server_names:?}"))?;
        params.distinguished_name.push(DnType::CommonName, "fleetmap-server");
        params.extended_key_usages =
            vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
        sign(&params, &validity, &issuer, &server.cert, &server.key, owner, &mut report)?;
    }
    for robot in &robots {
        let pair = tls.robot(robot);
        if pair.cert.exists() && pair.key.exists() {
            report.kept.extend([pair.cert.clone(), pair.key.clone()]);
            continue;
        }
        let mut params = CertificateParams::new(Vec::<String>::new())?;
        params.distinguished_name.push(DnType::CommonName, robot.as_str());
        params.extended_key_usages = vec![ExtendedKeyUsagePurpose::ClientAuth];
        sign(&params, &validity, &issuer, &pair.cert, &pair.key, owner, &mut report)?;
    }
    Ok(report)
}

/// The not-before / not-after of new certificates.
struct Validity {
    not_before: time::OffsetDateTime,
    not_after: time::OffsetDateTime,
}

impl Validity {
    fn days_from_now(days: u32) -> Self {
        // An hour back: a robot whose clock is a little behind still accepts a new certificate.
        let now = time::OffsetDateTime::now_utc();
        Self {
            not_before: now - time::Duration::hours(1),
            not_after: now + time::Duration::days(i64::from(days)),
        }
    }

    fn apply(&self, params: &mut CertificateParams) {
        params.not_before = self.not_before;
        params.not_after = self.not_after;
    }
}

fn sign(
    params: &CertificateParams,
    validity: &Validity,
    issuer: &Issuer<'_, KeyPair>,
    cert_path: &Path,
    key_path: &Path,
    owner: Option<(u32, u32)>,
    report: &mut CertsReport,
) -> anyhow::Result<()> {
    let mut params = params.clone();
    validity.apply(&mut params);
    params.use_authority_key_identifier_extension = true;
    let key = KeyPair::generate().context("generating a key")?;
    let cert = params.signed_by(&key, issuer).with_context(|| format!("signing {}", cert_path.display()))?;
    write_key(key_path, &key, owner, report)?;
    write_public(cert_path, &cert.pem(), report)
}

/// Reads the CA back: its key, and its certificate's subject and key identifier to sign with.
fn load_ca(tls: &FleetTls) -> anyhow::Result<Issuer<'static, KeyPair>> {
    let key_pem = std::fs::read_to_string(tls.ca_key())
        .with_context(|| format!("reading {}", tls.ca_key().display()))?;
    let key = KeyPair::from_pem(&key_pem)
        .with_context(|| format!("{}: not a PEM private key", tls.ca_key().display()))?;
    let cert_pem =
        std::fs::read_to_string(tls.ca()).with_context(|| format!("reading {}", tls.ca().display()))?;
    Issuer::from_ca_cert_pem(&cert_pem, key)
        .with_context(|| format!("{}: not a PEM CA certificate", tls.ca().display()))
}

fn create_parent(path: &Path) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    Ok(())
}

fn write_public(path: &Path, pem: &str, report: &mut CertsReport) -> anyhow::Result<()> {
    create_parent(path)?;
    std::fs::write(path, pem).with_context(|| format!("writing {}", path.display()))?;
    report.created.push(path.to_owned());
    Ok(())
}

/// Writes a private key readable by its owner only (created 0600, never world-readable even
/// for a moment), then hands it to `owner`.
fn write_key(
    path: &Path,
    key: &KeyPair,
    owner: Option<(u32, u32)>,
    report: &mut CertsReport,
) -> anyhow::Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    create_parent(path)?;
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .with_context(|| format!("creating {}", path.display()))?;
    file.write_all(key.serialize_pem().as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))?;
    if let Some((uid, gid)) = owner {
        std::os::unix::fs::chown(path, Some(uid), Some(gid))
            .with_context(|| format!("--owner {uid}:{gid} of {} (needs root)", path.display()))?;
    }
    report.created.push(path.to_owned());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(out: &Path, robots: usize) -> CertsArgs {
        CertsArgs {
            out: out.to_owned(),
            robots: Some(robots),
            robot: vec![],
            server_name: vec![],
            days: 30,
            owner: None,
        }
    }

    #[test]
    fn writes_the_layout_and_adds_robots_keeping_what_exists() {
        let dir = tempfile::tempdir().unwrap();
        let first = run(&args(dir.path(), 2)).unwrap();
        let tls = FleetTls::new(dir.path());
        assert_eq!(first.created.len(), 2 + 2 + 4, "{first:?}");
        assert_eq!(tls.robots().unwrap(), vec!["r1", "r2"]);
        let mode = std::fs::metadata(tls.robot("r1").key).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        let r1_cert = std::fs::read(tls.robot("r1").cert).unwrap();
        let ca = std::fs::read(tls.ca()).unwrap();

        let second = run(&args(dir.path(), 3)).unwrap();
        assert_eq!(second.created, vec![tls.robot("r3").key, tls.robot("r3").cert]);
        assert_eq!(std::fs::read(tls.robot("r1").cert).unwrap(), r1_cert, "r1 keeps its certificate");
        assert_eq!(std::fs::read(tls.ca()).unwrap(), ca, "the CA is kept");
        assert!(String::from_utf8(r1_cert).unwrap().starts_with("-----BEGIN CERTIFICATE-----"));
    }

    #[test]
    fn bad_arguments_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let mut bad = args(dir.path(), 1);
        bad.robots = None;
        bad.robot = vec!["r 1".into()];
        assert!(run(&bad).unwrap_err().to_string().contains("not a robot id"));
        let mut owner = args(dir.path(), 1);
        owner.owner = Some("nobody".into());
        assert!(run(&owner).unwrap_err().to_string().contains("UID:GID"));
        std::fs::write(dir.path().join("ca.pem"), "x").unwrap();
        assert!(run(&args(dir.path(), 1)).unwrap_err().to_string().contains("only one of"));
    }
}
