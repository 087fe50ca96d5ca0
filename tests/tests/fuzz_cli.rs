//! The fuzzing harness as a user runs it, briefly: every decoder's seeds pass and a few
//! thousand mutated inputs per decoder crash nothing, with the figures printed. (The full
//! run, 10⁶ cases per decoder, is `aerotouch-fuzz` with its defaults; docs/security.md
//! has its figures.)

use aerotouch_e2e::{binary, run_with_deadline, TempDir};
use std::process::Command;
use std::time::Duration;

fn fuzz(args: &[&str]) -> (bool, String, String) {
    let out = run_with_deadline(
        Command::new(binary("aerotouch-fuzz")).args(args),
        Duration::from_secs(300),
    );
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).to_string(),
        String::from_utf8_lossy(&out.stderr).to_string(),
    )
}

#[test]
fn a_short_fuzzing_run_crashes_no_decoder() {
    let dir = TempDir::new("fuzz");
    let crashes = dir.path().join("crashes");
    let crashes = crashes.to_str().expect("utf-8");
    let (ok, listed, _) = fuzz(&["--list"]);
    assert!(ok);
    let targets: Vec<&str> = listed.lines().collect();
    for must in [
        "wire: cmd/force",
        "wire: cmd/mode",
        "wire: param_request",
        "wire: telemetry/state",
        "camera frame header",
        "MAVLink, unsigned link",
        "MAVLink, signed link",
        "scenario TOML",
        "agent config TOML",
        "profile CSV",
    ] {
        assert!(
            targets.iter().any(|t| t.starts_with(must)),
            "no target {must}: {listed}"
        );
    }
    let (ok, out, err) = fuzz(&["--cases", "3000", "--seed", "7", "--crashes", crashes]);
    println!("{out}");
    assert!(ok, "{out}\n{err}");
    let total = out.lines().find(|l| l.starts_with("all ")).expect("a total line");
    assert!(total.contains("crashes 0"), "{total}");
    let n = targets.len() as u64 * 3000;
    assert!(total.contains(&format!(" {n} cases")), "{total}");
    assert!(!std::path::Path::new(crashes).exists(), "crash inputs were written");
    // Bad arguments are refused with a reason.
    let (ok, _, err) = fuzz(&["--target", "no such decoder"]);
    assert!(!ok && err.contains("--list"), "{err}");
}
