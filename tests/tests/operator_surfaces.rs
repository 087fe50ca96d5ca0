//! The operator's views as a user meets them: the web panel driven in Debian's Chromium
//! (playwright-core) against the real demo, and Rerun recordings read back by PyPI's
//! rerun-sdk, an independent reader of the format.
//!
//! Needs what scripts/setup installs: node + web/node_modules (playwright-core), chromium,
//! and python3 with rerun-sdk==0.36.3.

use aerotouch_e2e::{binary, browser_command, log_tails, run_with_deadline, serial, Proc, TempDir};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// `vehicle`: in a fleet's recording, that vehicle's entities (under `NAME/`).
fn check_rrd(path: &Path, kind: &str, min_span_s: f64, vehicle: Option<&str>) -> serde_json::Value {
    let span = min_span_s.to_string();
    let mut args = vec!["--kind", kind, "--min-span", &span];
    if let Some(v) = vehicle {
        args.extend(["--vehicle", v]);
    }
    serde_json::from_str(&aerotouch_e2e::check_rrd(path, &args)).expect("check_rrd.py prints JSON")
}

#[test]
fn lockstep_recording_reads_back_with_rerun_sdk() {
    let _one = serial();
    let dir = TempDir::new("rrd-lockstep");
    let rrd = dir.path().join("recontact.rrd");
    let out = run_with_deadline(
        Command::new(binary("aerotouch-sim")).args([
            "run",
            "--scenario",
            "recontact",
            "--quiet",
            "--rerun",
            &format!("save:{}", rrd.display()),
        ]),
        Duration::from_secs(300),
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).contains("Rerun recording in"));
    let report = check_rrd(&rrd, "lockstep", 30.0, None);
    // 25 Hz series over the whole run (about 50 s of simulated time: the profile, the
    // supervisor's ramp-down at its end, the retreat).
    let f = report["entities"]["plots/force/f"].as_u64().expect("count") as f64;
    let span = report["span_s"].as_f64().expect("span");
    assert!((f - 25.0 * span).abs() <= 0.02 * 25.0 * span + 2.0, "{report}");

    // The lockstep runner writes files only.
    let out = run_with_deadline(
        Command::new(binary("aerotouch-sim")).args(["run", "--scenario", "recontact", "--rerun", "spawn"]),
        Duration::from_secs(60),
    );
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("save:PATH"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Waits for `needle` in the process's output; returns the rest of its line.
fn wait_for_line(p: &mut Proc, needle: &str, deadline: Duration) -> String {
    let start = Instant::now();
    loop {
        if let Some(rest) = p
            .log()
            .lines()
            .find_map(|l| l.split_once(needle).map(|(_, r)| r.to_string()))
        {
            return rest;
        }
        if let Some(status) = p.exited() {
            panic!("{} exited ({status}) before printing `{needle}`:\n{}", p.name, p.log());
        }
        assert!(
            start.elapsed() < deadline,
            "no `{needle}` within {deadline:?}:\n{}",
            p.log()
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The browser test's fleet: `demo --vehicles 3` names them so.
const VEHICLES: [&str; 3] = ["demo-1", "demo-2", "demo-3"];

#[test]
fn panel_flies_a_three_vehicle_demo_in_chromium_and_the_live_recording_reads_back() {
    let _one = serial();
    let web = repo().join("web");
    assert!(
        web.join("node_modules/playwright-core").is_dir(),
        "web/node_modules/playwright-core is missing: run scripts/setup (npm ci in web/)"
    );
    let dir = TempDir::new("panel");
    let rrd = dir.path().join("live.rrd");
    let token_file = dir.path().join("token");
    let read_token_file = dir.path().join("read-token");
    let args: Vec<String> = [
        "demo",
        "--vehicles",
        &VEHICLES.len().to_string(),
        "--zenoh-port",
        "0",
        "--panel",
        "127.0.0.1:0",
        "--panel-token-file",
        token_file.to_str().expect("utf-8"),
        "--panel-read-token-file",
        read_token_file.to_str().expect("utf-8"),
        "--rerun",
        &format!("save:{}", rrd.display()),
        "--logs",
        dir.path().join("logs").to_str().expect("utf-8"),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let mut ground = Proc::spawn("ground demo", &binary("aerotouch-ground"), &args);
    let rest = wait_for_line(&mut ground, "panel on http://", Duration::from_secs(60));
    let (addr, token_part) = rest.split_once("/#token=").expect("address and token");
    let token = token_part.split_whitespace().next().expect("token");
    assert_eq!(std::fs::read_to_string(&token_file).expect("token file"), token);
    let read_token = std::fs::read_to_string(&read_token_file).expect("read-token file");
    assert!(
        ground.log().contains(&format!("#token={read_token}")),
        "the observers' address is not printed:\n{}",
        ground.log()
    );
    // Reads need either token, commands the command token (the browser test checks the
    // refusals).
    let url = format!("http://{addr}/");

    let screenshot = dir.path().join("panel.png");
    let figures = dir.path().join("panel.json");
    let out = run_with_deadline(
        browser_command().arg(web.join("tests/panel.mjs")).args([
            "--url",
            &url,
            "--token",
            token,
            "--read-token",
            &read_token,
            "--screenshot",
            screenshot.to_str().expect("utf-8"),
            "--json",
            figures.to_str().expect("utf-8"),
        ]),
        Duration::from_secs(420),
    );
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    if !out.status.success() {
        panic!(
            "the browser test failed:\n{stdout}\n{stderr}\n--- ground ---\n{}\n{}",
            ground.log(),
            log_tails(&dir.path().join("logs"), 60)
        );
    }
    println!("{stdout}");
    // The processes' last status lines (the simulator's lag behind the wall clock, say).
    println!("{}", log_tails(&dir.path().join("logs"), 3));
    let png = std::fs::read(&screenshot).expect("screenshot written");
    assert!(png.starts_with(b"\x89PNG") && png.len() > 20_000, "{} bytes", png.len());
    // Keep the last screenshot and figures where a person can look at them.
    let keep = repo().join("target/panel-test");
    let _ = std::fs::create_dir_all(&keep);
    let _ = std::fs::copy(&screenshot, keep.join("panel.png"));
    let _ = std::fs::copy(&figures, keep.join("panel.json"));
    // The figures (rate, latencies) are printed and kept, not asserted: the machine is shared.
    let f: serde_json::Value = serde_json::from_slice(&std::fs::read(&figures).expect("figures")).expect("json");
    assert!(f["state_rate_hz"].as_f64().is_some_and(f64::is_finite), "{f}");

    ground.send_line("quit");
    let status = ground.wait(Duration::from_secs(30));
    assert!(status.success(), "{status}\n{}", ground.log());
    assert!(ground.log().contains("rerun: logged"), "{}", ground.log());
    // The flight from the panel lasts about 25 s from the first telemetry; the rates are
    // checked over whatever span there is.
    for v in VEHICLES {
        let report = check_rrd(&rrd, "live", 15.0, Some(v));
        println!("{v}: {report}");
    }
}
