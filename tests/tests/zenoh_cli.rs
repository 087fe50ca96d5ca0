//! The Zenoh security options as a user meets them: `aerotouch-ground keys`, and the
//! refusals a process gives before it opens anything (plain text off loopback, TLS without
//! certificates, an identity the key directory lacks, a private key others may read).

use aerotouch_e2e::{binary, free_tcp_port, free_udp_port, run_with_deadline, TempDir};
use std::process::{Command, Output};
use std::time::Duration;

fn run(exe: &str, args: &[&str]) -> Output {
    run_with_deadline(Command::new(binary(exe)).args(args), Duration::from_secs(30))
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[test]
fn keys_are_made_once_and_each_process_refuses_what_it_cannot_secure() {
    let dir = TempDir::new("zenoh-cli");
    let keys = dir.path().join("keys");
    let k = keys.to_str().expect("utf-8 path");
    let made = run(
        "aerotouch-ground",
        &["keys", "init", k, "--vehicle", "uav-1", "--host", "10.1.2.3"],
    );
    assert!(made.status.success(), "{}", stderr(&made));
    let listed = String::from_utf8_lossy(&made.stdout).lines().count();
    assert_eq!(listed, 8, "ca.pem, ca.key and three roles' .pem and .key");
    let again = run("aerotouch-ground", &["keys", "init", k]);
    assert!(
        !again.status.success() && stderr(&again).contains("keys add"),
        "{}",
        stderr(&again)
    );
    let added = run("aerotouch-ground", &["keys", "add", k, "--vehicle", "uav-2"]);
    assert!(added.status.success(), "{}", stderr(&added));
    assert!(keys.join("vehicle-uav-2.pem").is_file() && keys.join("sim-uav-2.key").is_file());

    let fc = format!("127.0.0.1:{}", free_udp_port());
    let agent = |extra: &[&str]| {
        let mut args = vec!["run", "--vehicle", "uav-1", "--fc", &fc, "--exit-on-stdin-close"];
        args.extend_from_slice(extra);
        run("aerotouch-onboard", &args)
    };
    // Plain text on every interface: refused, unless the user says --insecure.
    let open = format!("tcp/0.0.0.0:{}", free_tcp_port());
    let out = agent(&["--listen", &open]);
    assert!(
        !out.status.success() && stderr(&out).contains("--insecure"),
        "{}",
        stderr(&out)
    );
    let out = agent(&["--listen", &open, "--insecure"]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(stderr(&out).contains("plain TCP off loopback"), "{}", stderr(&out));
    // TLS without certificates.
    let tls = format!("tls/127.0.0.1:{}", free_tcp_port());
    let out = agent(&["--listen", &tls]);
    assert!(
        !out.status.success() && stderr(&out).contains("--keys"),
        "{}",
        stderr(&out)
    );
    // A vehicle the directory has no certificate for.
    let out = run(
        "aerotouch-onboard",
        &[
            "run",
            "--vehicle",
            "uav-9",
            "--keys",
            k,
            "--fc",
            &fc,
            "--exit-on-stdin-close",
        ],
    );
    assert!(
        !out.status.success() && stderr(&out).contains("no `vehicle-uav-9` identity"),
        "{}",
        stderr(&out)
    );
    // A private key others may read.
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(keys.join("ground.key"), std::fs::Permissions::from_mode(0o644)).expect("chmod");
    let out = run(
        "aerotouch-ground",
        &[
            "station",
            "--keys",
            k,
            "--vehicle",
            "uav-1",
            "--rerun",
            "off",
            "--panel",
            "off",
        ],
    );
    assert!(
        !out.status.success() && stderr(&out).contains("chmod 600"),
        "{}",
        stderr(&out)
    );
    // With its keys, the agent's endpoints default to QUIC (mutual TLS 1.3) on loopback.
    let port = free_udp_port();
    let listen = format!("127.0.0.1:{port}");
    let out = agent(&["--keys", k, "--listen", &listen]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(!stderr(&out).contains("plain TCP"), "{}", stderr(&out));
}
