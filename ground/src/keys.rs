//! `aerotouch-ground keys`: the certificates of a deployment (docs/security.md). `init`
//! makes a CA and one X.509 v3 certificate per role (ECDSA P-256, subject-alt-names for
//! the addresses the routers are reached at; rustls refuses v1); `add` signs more roles
//! with an existing CA (a new vehicle, or a rotated certificate).
//!
//! The directory then holds `ca.pem` and `ca.key` (the CA's secret: keep it off the
//! vehicles), and `<role>.pem`, `<role>.key` for `ground`, `vehicle-<name>`, `sim-<name>`.
//! A vehicle needs `ca.pem` and its own two roles' files only.

use aerotouch_link::security::{Principal, CA_FILE};
use aerotouch_proto::keys::VehicleId;
use anyhow::{bail, Context, Result};
use rcgen::{BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, KeyPair, KeyUsagePurpose};
use std::path::{Path, PathBuf};

/// The CA key's file.
pub const CA_KEY_FILE: &str = "ca.key";

/// The CA's lifetime, and so the longest a role certificate may be valid.
pub const CA_DAYS: u32 = 3650;

/// What to make.
#[derive(Debug, Clone)]
pub struct Request {
    /// The vehicles: each gets a `vehicle-<name>` and a `sim-<name>` certificate.
    pub vehicles: Vec<VehicleId>,
    /// Also a `ground` certificate.
    pub ground: bool,
    /// Names and addresses the routers are reached at, besides localhost and 127.0.0.1
    /// (a connecting side checks the router's certificate names the address it dialled).
    pub hosts: Vec<String>,
    /// How long the role certificates are valid.
    pub days: u32,
}

/// The CA: its parameters are fixed (so `add` can sign with the key alone) and it is
/// trusted by its key, not its name.
fn ca_params(days: u32) -> Result<CertificateParams> {
    let mut p = CertificateParams::new(Vec::<String>::new())?;
    p.distinguished_name = rcgen::DistinguishedName::new();
    p.distinguished_name.push(DnType::CommonName, "aerotouch CA");
    p.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    p.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    validity(&mut p, days)?;
    Ok(p)
}

fn validity(p: &mut CertificateParams, days: u32) -> Result<()> {
    if !(1..=CA_DAYS).contains(&days) {
        bail!("--days {days}: a certificate is valid for 1 to {CA_DAYS} days (the CA's lifetime)");
    }
    let now = time::OffsetDateTime::now_utc();
    // A day's slack for clocks behind ours.
    p.not_before = now - time::Duration::days(1);
    p.not_after = now + time::Duration::days(i64::from(days));
    Ok(())
}

fn role_params(principal: &Principal, hosts: &[String], days: u32) -> Result<CertificateParams> {
    let mut names = vec!["localhost".to_string(), "127.0.0.1".to_string(), "::1".to_string()];
    for h in hosts {
        let dns = !h.is_empty()
            && h.len() <= 253
            && h.split('.').all(|label| {
                !label.is_empty()
                    && label.len() <= 63
                    && label.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-')
                    && !label.starts_with('-')
                    && !label.ends_with('-')
            });
        if h.parse::<std::net::IpAddr>().is_err() && !dns {
            bail!("--host `{h}` is neither an IP address nor a DNS name");
        }
        if !names.contains(h) {
            names.push(h.clone());
        }
    }
    let mut p = CertificateParams::new(names)?;
    p.distinguished_name = rcgen::DistinguishedName::new();
    p.distinguished_name.push(DnType::CommonName, principal.name());
    p.is_ca = IsCa::ExplicitNoCa;
    p.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    // Every role both listens (a router) and connects.
    p.extended_key_usages = vec![ExtendedKeyUsagePurpose::ServerAuth, ExtendedKeyUsagePurpose::ClientAuth];
    p.use_authority_key_identifier_extension = true;
    validity(&mut p, days)?;
    Ok(p)
}

fn principals(req: &Request) -> Vec<Principal> {
    let mut out = Vec::new();
    if req.ground {
        out.push(Principal::Ground);
    }
    for v in &req.vehicles {
        out.push(Principal::Vehicle(v.clone()));
        out.push(Principal::Sim(v.clone()));
    }
    out
}

/// Writes a new file; `secret`: mode 0600. An existing file is never overwritten.
fn write_new(path: &Path, text: &str, secret: bool) -> Result<()> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(if secret { 0o600 } else { 0o644 })
        .open(path)
        .with_context(|| format!("creating {} (an existing file is not overwritten)", path.display()))?;
    f.write_all(text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// The vehicles that have a certificate in `dir` (`vehicle-<name>.pem`), in name order.
pub fn vehicles_in(dir: &Path) -> Result<Vec<VehicleId>> {
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("reading {}", dir.display()))? {
        let name = entry?.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(v) = name
            .strip_prefix("vehicle-")
            .and_then(|n| n.strip_suffix(".pem"))
            .and_then(|n| VehicleId::new(n).ok())
        {
            found.push(v);
        }
    }
    found.sort();
    Ok(found)
}

/// `keys init DIR`: a new CA and the requested roles. DIR must not hold a CA already.
pub fn init(dir: &Path, req: &Request) -> Result<Vec<PathBuf>> {
    if dir.join(CA_FILE).exists() || dir.join(CA_KEY_FILE).exists() {
        bail!(
            "{} already holds a CA: `aerotouch-ground keys add {}` signs more roles with it, or choose a new directory",
            dir.display(),
            dir.display()
        );
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let ca_key = KeyPair::generate()?;
    let ca = ca_params(CA_DAYS)?.self_signed(&ca_key)?;
    check_roles_are_new(dir, req)?;
    write_new(&dir.join(CA_KEY_FILE), &ca_key.serialize_pem(), true)?;
    write_new(&dir.join(CA_FILE), &ca.pem(), false)?;
    let mut made = vec![dir.join(CA_FILE), dir.join(CA_KEY_FILE)];
    made.extend(sign_roles(dir, &ca, &ca_key, req)?);
    Ok(made)
}

/// `keys add DIR`: more roles signed by DIR's CA (its `ca.key` must be there).
pub fn add(dir: &Path, req: &Request) -> Result<Vec<PathBuf>> {
    let key_path = dir.join(CA_KEY_FILE);
    aerotouch_link::security::refuse_readable_by_others(&key_path, "CA key")?;
    let pem = std::fs::read_to_string(&key_path).with_context(|| format!("reading {}", key_path.display()))?;
    let ca_key = KeyPair::from_pem(&pem).with_context(|| format!("{}: not a PEM private key", key_path.display()))?;
    // The same name and key as the CA in ca.pem: what a peer checks a signature against.
    let ca = ca_params(CA_DAYS)?.self_signed(&ca_key)?;
    let ca_pem_path = dir.join(CA_FILE);
    let ca_pem = std::fs::read_to_string(&ca_pem_path).with_context(|| format!("reading {}", ca_pem_path.display()))?;
    if !pem_der(&ca_pem)?
        .windows(ca_key.public_key_der().len())
        .any(|w| w == ca_key.public_key_der())
    {
        bail!(
            "{} is not the key of {}: certificates signed with it would not verify",
            key_path.display(),
            ca_pem_path.display()
        );
    }
    check_roles_are_new(dir, req)?;
    sign_roles(dir, &ca, &ca_key, req)
}

/// The DER bytes of a one-block PEM file.
fn pem_der(text: &str) -> Result<Vec<u8>> {
    Ok(pem::parse(text).context("ca.pem is not PEM")?.into_contents())
}

/// Refuses before writing anything when any requested role exists already.
fn check_roles_are_new(dir: &Path, req: &Request) -> Result<()> {
    for principal in principals(req) {
        let name = principal.name();
        if dir.join(format!("{name}.pem")).exists() || dir.join(format!("{name}.key")).exists() {
            bail!(
                "{} already has `{name}` (remove its .pem and .key to make it anew); nothing written",
                dir.display()
            );
        }
    }
    Ok(())
}

fn sign_roles(dir: &Path, ca: &rcgen::Certificate, ca_key: &KeyPair, req: &Request) -> Result<Vec<PathBuf>> {
    let mut made = Vec::new();
    for principal in principals(req) {
        let name = principal.name();
        let (cert_path, key_path) = (dir.join(format!("{name}.pem")), dir.join(format!("{name}.key")));
        let key = KeyPair::generate()?;
        let cert = role_params(&principal, &req.hosts, req.days)?.signed_by(&key, ca, ca_key)?;
        write_new(&key_path, &key.serialize_pem(), true)?;
        write_new(&cert_path, &cert.pem(), false)?;
        made.push(cert_path);
        made.push(key_path);
    }
    Ok(made)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("aerotouch-keys-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn init_makes_a_ca_and_each_role_and_never_overwrites() {
        let d = dir("init");
        let req = Request {
            vehicles: vec![VehicleId::new("uav").expect("name")],
            ground: true,
            hosts: vec!["10.0.0.7".into(), "station.lab".into()],
            days: 30,
        };
        let made = init(&d, &req).expect("init");
        assert_eq!(made.len(), 2 + 3 * 2);
        for p in ["ground", "vehicle-uav", "sim-uav"] {
            let id = aerotouch_link::security::Identity::from_dir(
                &d,
                match p {
                    "ground" => Principal::Ground,
                    "vehicle-uav" => Principal::Vehicle(VehicleId::new("uav").expect("name")),
                    _ => Principal::Sim(VehicleId::new("uav").expect("name")),
                },
            )
            .expect("identity");
            let pem = std::fs::read_to_string(&id.certificate).expect("pem");
            assert!(pem.starts_with("-----BEGIN CERTIFICATE-----"), "{pem}");
        }
        let e = init(&d, &req).expect_err("a second init");
        assert!(e.to_string().contains("keys add"), "{e}");
        let e = add(&d, &req).expect_err("ground exists");
        assert!(e.to_string().contains("already has `ground`"), "{e}");
        let more = Request {
            vehicles: vec![VehicleId::new("b").expect("name")],
            ground: false,
            ..req
        };
        assert_eq!(add(&d, &more).expect("add").len(), 4);
        // Nothing is written when one of the roles exists.
        let e = add(
            &d,
            &Request {
                vehicles: vec![VehicleId::new("c").expect("name"), VehicleId::new("b").expect("name")],
                ..more.clone()
            },
        )
        .expect_err("b exists");
        assert!(e.to_string().contains("nothing written"), "{e}");
        assert!(!d.join("vehicle-c.pem").exists());
        // Another CA's key is refused.
        let other = dir("other");
        init(&other, &more).expect("another CA");
        std::fs::copy(other.join(CA_KEY_FILE), d.join(CA_KEY_FILE)).expect("swap the key");
        let e = add(
            &d,
            &Request {
                vehicles: vec![VehicleId::new("d").expect("name")],
                ..more.clone()
            },
        )
        .expect_err("a foreign key");
        assert!(e.to_string().contains("is not the key of"), "{e}");
        for bad in ["a b", "-x.lab", "", "x..y"] {
            let e = role_params(&Principal::Ground, &[bad.to_string()], 30).expect_err(bad);
            assert!(e.to_string().contains("neither an IP address"), "{e}");
        }
        assert!(role_params(&Principal::Ground, &[], 0).is_err());
        assert!(role_params(&Principal::Ground, &[], CA_DAYS + 1).is_err());
        let _ = std::fs::remove_dir_all(&d);
        let _ = std::fs::remove_dir_all(&other);
    }
}
