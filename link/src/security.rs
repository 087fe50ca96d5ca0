//! Who may talk to whom over Zenoh (docs/security.md): the certificate a process presents
//! (mutual TLS over QUIC, one CA, one certificate per role), the access control its router enforces
//! (default deny; rules by the peer's certificate common name), the optional user/password
//! second factor, and the rule that plain text stays on loopback unless the user says
//! `--insecure`.
//!
//! A key directory (`aerotouch-ground keys init DIR`) holds `ca.pem` and, per role,
//! `<role>.pem` and `<role>.key`; the role is the certificate's common name: `ground`,
//! `vehicle-<name>`, `sim-<name>`.

use aerotouch_proto::keys::{Keys, VehicleId};
use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// The CA certificate's file in a key directory.
pub const CA_FILE: &str = "ca.pem";

/// A role that holds a certificate. Its name is the certificate's common name, which the
/// routers' access control matches.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Principal {
    /// The operator's station and its tools: commands, parameter queries, telemetry.
    Ground,
    /// A vehicle's agent (and its router): telemetry and liveliness under its own name.
    Vehicle(VehicleId),
    /// A vehicle's simulated hardware (and test fault injection, which is on the vehicle).
    Sim(VehicleId),
}

impl Principal {
    pub fn name(&self) -> String {
        match self {
            Principal::Ground => "ground".to_string(),
            Principal::Vehicle(v) => format!("vehicle-{v}"),
            Principal::Sim(v) => format!("sim-{v}"),
        }
    }
}

/// The files a process presents on its TLS links.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    pub principal: Principal,
    pub ca: PathBuf,
    pub certificate: PathBuf,
    pub private_key: PathBuf,
}

impl Identity {
    /// `principal`'s files in a key directory. Missing files, or a private key others may
    /// read, are refused with what to do.
    pub fn from_dir(dir: &Path, principal: Principal) -> Result<Self> {
        let name = principal.name();
        let id = Identity {
            ca: dir.join(CA_FILE),
            certificate: dir.join(format!("{name}.pem")),
            private_key: dir.join(format!("{name}.key")),
            principal,
        };
        for f in [&id.ca, &id.certificate, &id.private_key] {
            if !f.is_file() {
                bail!(
                    "{} is missing: the key directory {} has no `{name}` identity (make one with `aerotouch-ground keys init {} --vehicle NAME`, or `keys add`)",
                    f.display(),
                    dir.display(),
                    dir.display()
                );
            }
        }
        refuse_readable_by_others(&id.private_key, "private key")?;
        Ok(id)
    }
}

/// Refuses a secret file that anyone but its owner may read.
pub fn refuse_readable_by_others(path: &Path, what: &str) -> Result<()> {
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(path)
        .with_context(|| format!("the {what} {}", path.display()))?
        .permissions()
        .mode()
        & 0o777;
    if mode & 0o077 != 0 {
        bail!(
            "the {what} {} may be read by its group or others (mode {mode:03o}): chmod 600 it",
            path.display()
        );
    }
    Ok(())
}

/// The user/password second factor (Zenoh's usrpwd). It is all or nothing on a network:
/// a router given a users file asks everyone who connects for a login.
#[derive(Clone, PartialEq, Eq)]
pub struct Login {
    pub user: String,
    pub password: String,
}

impl std::fmt::Debug for Login {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Login")
            .field("user", &self.user)
            .finish_non_exhaustive()
    }
}

impl Login {
    /// A file of one `user:password` line, readable by its owner only.
    pub fn load(path: &Path) -> Result<Self> {
        refuse_readable_by_others(path, "Zenoh login")?;
        let text = std::fs::read_to_string(path).with_context(|| format!("the Zenoh login {}", path.display()))?;
        let line = text.lines().map(str::trim).find(|l| !l.is_empty()).unwrap_or("");
        match line.split_once(':') {
            Some((u, p)) if !u.trim().is_empty() && !p.trim().is_empty() => Ok(Login {
                user: u.trim().to_string(),
                password: p.trim().to_string(),
            }),
            _ => bail!("the Zenoh login {} must hold one line `user:password`", path.display()),
        }
    }
}

/// How a session protects its links.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Security {
    /// Mutual TLS with this identity; `None`: plain TCP only.
    pub tls: Option<Identity>,
    /// The access control a router enforces (the `access_control` block).
    pub acl: Option<serde_json::Value>,
    /// This process's login, when connecting to a router that asks for one.
    pub login: Option<Login>,
    /// The `user:password` lines a router checks those who connect against.
    pub users: Option<PathBuf>,
    /// Plain-text endpoints off loopback are allowed.
    pub insecure: bool,
    /// Zenoh's shared memory off: every payload crosses the link, also between processes
    /// that share `/dev/shm`.
    pub no_shared_memory: bool,
}

impl Security {
    /// Inserts the TLS and authentication keys into a Zenoh configuration.
    pub(crate) fn apply(&self, set: &mut dyn FnMut(&str, String) -> Result<()>) -> Result<()> {
        if self.no_shared_memory {
            set("transport/shared_memory/enabled", "false".into())?;
        }
        if let Some(id) = &self.tls {
            set("transport/link/tls/root_ca_certificate", json_path(&id.ca)?)?;
            set("transport/link/tls/listen_certificate", json_path(&id.certificate)?)?;
            set("transport/link/tls/listen_private_key", json_path(&id.private_key)?)?;
            set("transport/link/tls/connect_certificate", json_path(&id.certificate)?)?;
            set("transport/link/tls/connect_private_key", json_path(&id.private_key)?)?;
            set("transport/link/tls/enable_mtls", "true".into())?;
            set("transport/link/tls/verify_name_on_connect", "true".into())?;
            // A certificate that expires ends its links (rotation takes effect).
            set("transport/link/tls/close_link_on_expiration", "true".into())?;
        }
        if let Some(login) = &self.login {
            set("transport/auth/usrpwd/user", json_string(&login.user))?;
            set("transport/auth/usrpwd/password", json_string(&login.password))?;
        }
        if let Some(users) = &self.users {
            refuse_readable_by_others(users, "Zenoh users file")?;
            set("transport/auth/usrpwd/dictionary_file", json_path(users)?)?;
        }
        if let Some(acl) = &self.acl {
            set("access_control", acl.to_string())?;
        }
        Ok(())
    }
}

fn json_string(s: &str) -> String {
    serde_json::Value::String(s.to_string()).to_string()
}

/// A file's absolute path as a JSON string (Zenoh reads the file itself, later).
fn json_path(p: &Path) -> Result<String> {
    let abs = std::fs::canonicalize(p).with_context(|| format!("{}", p.display()))?;
    let s = abs.to_str().with_context(|| format!("{}: not UTF-8", p.display()))?;
    Ok(json_string(s))
}

/// An endpoint as the user may give it: `quic/…`, `tls/…`, `tcp/…`, or `host:port`, which
/// takes `quic/` (mutual TLS 1.3 over UDP) when the process has certificates and `tcp/`
/// when it has none.
pub fn resolve_endpoint(given: &str, tls: bool) -> String {
    if given.contains('/') {
        given.to_string()
    } else if tls {
        format!("quic/{given}")
    } else {
        format!("tcp/{given}")
    }
}

/// Checks a session's endpoints against its security: `quic/` and `tls/` need
/// certificates (and `tls/` is warned against: Zenoh 1.10.2 reads and writes one TLS
/// stream from two tasks at once, which rustls does not support, and such links drop
/// under two-way traffic: eclipse-zenoh/zenoh#2557); `tcp/`
/// (plain text, unauthenticated) is refused off loopback unless the user said
/// `--insecure`. Returns the warnings to log.
pub fn check_endpoints(listen: &[String], connect: &[String], security: &Security) -> Result<Vec<String>> {
    let mut warnings = Vec::new();
    for (what, e) in listen
        .iter()
        .map(|e| ("listen", e))
        .chain(connect.iter().map(|e| ("connect", e)))
    {
        let (proto, addr) = e.split_once('/').with_context(|| {
            format!("Zenoh endpoint `{e}`: expected quic/HOST:PORT, tls/HOST:PORT or tcp/HOST:PORT")
        })?;
        match proto {
            "quic" | "tls" => {
                if security.tls.is_none() {
                    bail!("{what} {e}: a {proto} endpoint needs certificates (--keys DIR; `aerotouch-ground keys init DIR` makes them)");
                }
                if proto == "quic"
                    && addr
                        .split('#')
                        .next()
                        .is_some_and(|l| l.contains("multistream=") && !l.contains("multistream=0"))
                {
                    warnings.push(format!(
                        "{what} {e}: one QUIC stream per priority lets data overtake the declarations before it (a fresh session's first messages may be lost); without `multistream` the link keeps one stream"
                    ));
                }
                if proto == "tls" {
                    warnings.push(format!(
                        "{what} {e}: Zenoh 1.10.2's TLS link drops under two-way traffic (it reads and writes one TLS stream at once, eclipse-zenoh/zenoh#2557); quic/ carries the same certificates safely"
                    ));
                }
            }
            "tcp" => {
                if !is_loopback(addr) && !security.insecure {
                    bail!(
                        "{what} {e}: plain-text Zenoh off loopback lets anyone on that network read and command the vehicle; use quic/ with --keys DIR, or say --insecure"
                    );
                }
                if security.tls.is_some() {
                    warnings.push(format!(
                        "{what} {e} is plain TCP: it carries no certificate, so a router's access control lets nothing in through it, and its other end is not authenticated"
                    ));
                } else if is_loopback(addr) {
                    warnings.push(format!(
                        "{what} {e} is plain TCP without certificates: any process on this host can read and command the vehicle (--keys DIR for mutual TLS)"
                    ));
                } else {
                    warnings.push(format!(
                        "{what} {e} is plain TCP off loopback (--insecure): anyone on that network can read and command the vehicle"
                    ));
                }
            }
            other => bail!("Zenoh endpoint `{e}`: protocol `{other}` is not built in (quic, tls or tcp)"),
        }
    }
    Ok(warnings)
}

/// `HOST:PORT` (IPv6 in brackets, metadata after `?` and options after `#` ignored)
/// names a loopback address.
fn is_loopback(addr: &str) -> bool {
    let addr = addr.split(['?', '#']).next().unwrap_or(addr);
    let host = match addr.rsplit_once(':') {
        Some((h, _)) => h,
        None => addr,
    };
    let host = host.trim_start_matches('[').trim_end_matches(']');
    host == "localhost" || host.parse::<std::net::IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// The command-line options every process shares for its Zenoh security.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct SecurityArgs {
    /// The key directory (`aerotouch-ground keys init DIR`): mutual TLS with this
    /// process's certificate, and, on a router, access control by certificate. Endpoints
    /// given as HOST:PORT then take quic/ (mutual TLS 1.3 over UDP).
    #[arg(long, value_name = "DIR")]
    pub keys: Option<PathBuf>,
    /// Allow plain-text Zenoh (tcp/) on an address other than loopback: anyone on that
    /// network can then read and command the vehicle.
    #[arg(long)]
    pub insecure: bool,
    /// A second factor: this process's Zenoh login, a file of one `user:password` line
    /// (mode 0600), for a router that asks for one.
    #[arg(long, value_name = "FILE")]
    pub zenoh_login: Option<PathBuf>,
    /// On a router: the `user:password` lines (mode 0600) everyone who connects must
    /// match (every process of the network then needs --zenoh-login).
    #[arg(long, value_name = "FILE")]
    pub zenoh_users: Option<PathBuf>,
    /// Turn Zenoh's shared memory off: every payload goes over the network. Needed where
    /// hosts share /dev/shm without sharing a network, as the namespaces of
    /// `aerotouch-netlab` do: Zenoh would otherwise hand large payloads (camera frames)
    /// across through memory, around the emulated link.
    #[arg(long)]
    pub no_shared_memory: bool,
}

impl SecurityArgs {
    /// The security of a process acting as `principal`; `acl`: the access control to
    /// enforce when it is a router with certificates.
    pub fn security(&self, principal: Principal, acl: Option<serde_json::Value>) -> Result<Security> {
        let tls = match &self.keys {
            Some(dir) => Some(Identity::from_dir(dir, principal)?),
            None => None,
        };
        let login = self.zenoh_login.as_deref().map(Login::load).transpose()?;
        Ok(Security {
            acl: if tls.is_some() { acl } else { None },
            tls,
            login,
            users: self.zenoh_users.clone(),
            insecure: self.insecure,
            no_shared_memory: self.no_shared_memory,
        })
    }

    /// An endpoint as given (HOST:PORT takes quic/ with keys, tcp/ without).
    pub fn endpoint(&self, given: &str) -> String {
        resolve_endpoint(given, self.keys.is_some())
    }
}

/// One end of a conversation, as a router sees it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum End {
    Ground,
    Vehicle,
    Sim,
}

/// How the conversation goes: who sends what and who answers with what.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pattern {
    /// `from` puts, `to` declares a subscriber.
    PubSub,
    /// `from` queries, `to` declares the queryable and replies.
    Query,
    /// `from` holds the token, `to` subscribes to it (and asks for the current ones).
    Liveliness,
}

impl Pattern {
    /// The messages the `from` end sends and the `to` end sends.
    fn messages(self) -> (&'static [&'static str], &'static [&'static str]) {
        match self {
            Pattern::PubSub => (&["put", "delete"], &["declare_subscriber"]),
            Pattern::Query => (&["query"], &["declare_queryable", "reply"]),
            Pattern::Liveliness => (
                &["liveliness_token"],
                &["declare_liveliness_subscriber", "liveliness_query"],
            ),
        }
    }
}

/// Every conversation of one vehicle (proto's key table): the only traffic any router lets
/// through.
fn conversations(keys: &Keys) -> Vec<(String, Pattern, End, End)> {
    use End::*;
    use Pattern::*;
    let telemetry = keys.telemetry_all();
    vec![
        (keys.cmd_force(), PubSub, Ground, Vehicle),
        (keys.cmd_mode(), PubSub, Ground, Vehicle),
        (keys.cmd_lease(), PubSub, Ground, Vehicle),
        (keys.cmd_params(), Query, Ground, Vehicle),
        (telemetry, PubSub, Vehicle, Ground),
        (keys.alive_onboard(), Liveliness, Vehicle, Ground),
        (keys.alive_grounds(), Liveliness, Ground, Vehicle),
        (keys.sim_camera(), PubSub, Sim, Vehicle),
        (keys.sim_force(), PubSub, Sim, Vehicle),
        (keys.sim_arm_state(), PubSub, Sim, Vehicle),
        (keys.sim_arm_cmd(), PubSub, Vehicle, Sim),
        // Ground truth for scoring leaves the vehicle; nothing sim/* enters it from off it.
        (keys.sim_truth(), PubSub, Sim, Ground),
        // Faults are injected on the vehicle (a test harness with the simulator's identity).
        (keys.sim_fault(), PubSub, Sim, Sim),
    ]
}

/// Which router enforces the rules.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RouterKind {
    /// The ground station's: the ground's own tools, and the vehicles that connect to it.
    Ground,
    /// A vehicle's: its agent is local; the ground and its simulator connect to it.
    Vehicle,
}

/// The `access_control` block of a router serving `vehicles` (one for a vehicle's router):
/// default deny, and for each subject exactly the messages its conversations need, in
/// each direction (ingress: what it may send; egress: what it may be sent).
pub fn access_control(kind: RouterKind, vehicles: &[VehicleId]) -> serde_json::Value {
    use serde_json::json;
    let mut rules = Vec::new();
    // subject name → rule ids
    let mut policies: std::collections::BTreeMap<String, Vec<String>> = Default::default();
    for v in vehicles {
        let keys = Keys::new(v.clone());
        // Who an end is on this router: `None` for the local session (not filtered).
        let subject = |end: End| -> Option<String> {
            match (kind, end) {
                (_, End::Ground) => Some(Principal::Ground.name()),
                (RouterKind::Vehicle, End::Vehicle) => None,
                (RouterKind::Vehicle, End::Sim) => Some(Principal::Sim(v.clone()).name()),
                // Through the vehicle's router: its simulator's traffic comes with it.
                (RouterKind::Ground, End::Vehicle | End::Sim) => Some(Principal::Vehicle(v.clone()).name()),
            }
        };
        for (key, pattern, from, to) in conversations(&keys) {
            if kind == RouterKind::Ground && from != End::Ground && to != End::Ground {
                continue; // on the vehicle only
            }
            let (sent, answered) = pattern.messages();
            let mut allow = |who: Option<String>, flow: &str, messages: &[&str]| {
                if let Some(who) = who {
                    let id = format!("r{}", rules.len());
                    rules.push(json!({
                        "id": id,
                        "messages": messages,
                        "flows": [flow],
                        "permission": "allow",
                        "key_exprs": [key],
                    }));
                    policies.entry(who).or_default().push(id);
                }
            };
            allow(subject(from), "ingress", sent);
            allow(subject(to), "egress", sent);
            allow(subject(to), "ingress", answered);
            allow(subject(from), "egress", answered);
        }
    }
    let subjects: Vec<_> = policies
        .keys()
        .map(|name| json!({ "id": name, "cert_common_names": [name], "link_protocols": ["quic", "tls"] }))
        .collect();
    let policies: Vec<_> = policies
        .iter()
        .map(|(name, ids)| json!({ "id": format!("{name}-policy"), "rules": ids, "subjects": [name] }))
        .collect();
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn v(name: &str) -> VehicleId {
        VehicleId::new(name).expect("valid")
    }

    /// The rules of `subject` for `flow` and `message`, as key expressions.
    fn allowed(acl: &serde_json::Value, subject: &str, flow: &str, message: &str) -> Vec<String> {
        let policy = acl["policies"]
            .as_array()
            .expect("policies")
            .iter()
            .find(|p| p["subjects"][0] == subject);
        let Some(policy) = policy else { return Vec::new() };
        let ids: Vec<&str> = policy["rules"]
            .as_array()
            .expect("ids")
            .iter()
            .filter_map(|r| r.as_str())
            .collect();
        let mut keys: Vec<String> = acl["rules"]
            .as_array()
            .expect("rules")
            .iter()
            .filter(|r| ids.contains(&r["id"].as_str().unwrap_or("")))
            .filter(|r| {
                r["flows"][0] == flow && r["messages"].as_array().is_some_and(|m| m.iter().any(|x| x == message))
            })
            .map(|r| r["key_exprs"][0].as_str().unwrap_or("").to_string())
            .collect();
        keys.sort();
        keys
    }

    #[test]
    fn only_the_ground_commands_and_queries_and_only_the_vehicle_reports() {
        let acl = access_control(RouterKind::Vehicle, &[v("uav")]);
        assert_eq!(acl["default_permission"], "deny");
        assert_eq!(
            allowed(&acl, "ground", "ingress", "put"),
            [
                "aerotouch/uav/cmd/force",
                "aerotouch/uav/cmd/lease",
                "aerotouch/uav/cmd/mode"
            ]
        );
        assert_eq!(
            allowed(&acl, "ground", "ingress", "query"),
            ["aerotouch/uav/cmd/params"]
        );
        assert_eq!(
            allowed(&acl, "ground", "ingress", "liveliness_token"),
            ["aerotouch/uav/alive/ground/*"]
        );
        assert!(allowed(&acl, "ground", "ingress", "declare_queryable").is_empty());
        assert_eq!(
            allowed(&acl, "ground", "egress", "put"),
            ["aerotouch/uav/sim/truth", "aerotouch/uav/telemetry/**"]
        );
        // The simulator: its sensors in, the arm's command out, faults on the vehicle only.
        assert_eq!(
            allowed(&acl, "sim-uav", "ingress", "put"),
            [
                "aerotouch/uav/sim/arm/state",
                "aerotouch/uav/sim/camera",
                "aerotouch/uav/sim/fault",
                "aerotouch/uav/sim/force",
                "aerotouch/uav/sim/truth"
            ]
        );
        // Nobody else: another vehicle's identity matches no subject (default deny).
        assert!(allowed(&acl, "vehicle-uav", "ingress", "put").is_empty());

        let acl = access_control(RouterKind::Ground, &[v("uav"), v("b")]);
        assert_eq!(
            allowed(&acl, "vehicle-uav", "ingress", "put"),
            ["aerotouch/uav/sim/truth", "aerotouch/uav/telemetry/**"]
        );
        assert_eq!(
            allowed(&acl, "vehicle-uav", "ingress", "liveliness_token"),
            ["aerotouch/uav/alive/onboard"]
        );
        assert_eq!(
            allowed(&acl, "vehicle-b", "ingress", "reply"),
            ["aerotouch/b/cmd/params"]
        );
        // Nothing of the simulator's reaches the ground's router except the truth.
        assert!(allowed(&acl, "sim-uav", "ingress", "put").is_empty());
        assert!(allowed(&acl, "ground", "ingress", "put")
            .iter()
            .all(|k| k.contains("/cmd/")));
    }

    #[test]
    fn plain_text_stays_on_loopback_unless_the_user_says_insecure() {
        let none = Security::default();
        let ok = |l: &str, s: &Security| check_endpoints(&[l.to_string()], &[], s);
        assert!(ok("tcp/127.0.0.1:7447", &none).is_ok());
        assert!(ok("tcp/[::1]:7447", &none).is_ok());
        assert!(ok("tcp/localhost:7447", &none).is_ok());
        let e = ok("tcp/0.0.0.0:7447", &none).expect_err("refused");
        assert!(e.to_string().contains("--insecure"), "{e}");
        assert!(ok("tcp/192.168.1.5:7447", &none).is_err());
        assert!(check_endpoints(&[], &["tcp/10.0.0.2:7447".into()], &none).is_err());
        let insecure = Security {
            insecure: true,
            ..Security::default()
        };
        assert!(ok("tcp/0.0.0.0:7447", &insecure).is_ok());
        let e = ok("tls/0.0.0.0:7447", &insecure).expect_err("no keys");
        assert!(e.to_string().contains("--keys"), "{e}");
        assert!(ok("udp/127.0.0.1:7447", &none).is_err());
        assert_eq!(resolve_endpoint("127.0.0.1:7447", true), "quic/127.0.0.1:7447");
        assert!(ok("quic/127.0.0.1:7447", &insecure).is_err(), "quic without keys");
        assert_eq!(resolve_endpoint("127.0.0.1:7447", false), "tcp/127.0.0.1:7447");
        assert_eq!(resolve_endpoint("tcp/127.0.0.1:7447", true), "tcp/127.0.0.1:7447");
        // A QUIC endpoint that asks for a stream per priority is warned about.
        let keyed = Security {
            tls: Some(Identity {
                principal: Principal::Ground,
                ca: "ca.pem".into(),
                certificate: "ground.pem".into(),
                private_key: "ground.key".into(),
            }),
            ..Security::default()
        };
        let warned = |l: &str| {
            ok(l, &keyed)
                .expect("allowed")
                .iter()
                .any(|w| w.contains("per priority"))
        };
        assert!(warned("quic/127.0.0.1:7447?multistream=auto"));
        assert!(warned("quic/127.0.0.1:7447?iface=lo;multistream=1#x=1"));
        assert!(!warned("quic/127.0.0.1:7447"));
        assert!(!warned("quic/127.0.0.1:7447?multistream=0"));
    }
}
