//! The processes' logs as a user reads them: text by default, JSON lines with
//! `--log-json` (or `AEROTOUCH_LOG_FORMAT=json`), filtered by `RUST_LOG`, each event of
//! the agent naming its vehicle and mode.

use aerotouch_e2e::{binary, free_tcp_port, free_udp_port, run_with_deadline};
use std::process::{Command, Output};
use std::time::Duration;

/// The agent started and stopped at once (its stdin is closed), with `envs` set.
fn agent(json_flag: bool, envs: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(binary("aerotouch-onboard"));
    if json_flag {
        cmd.arg("--log-json");
    }
    cmd.args(["run", "--vehicle", "v9", "--exit-on-stdin-close", "--fc"])
        .arg(format!("127.0.0.1:{}", free_udp_port()))
        .arg("--listen")
        .arg(format!("tcp/127.0.0.1:{}", free_tcp_port()))
        .env_remove("RUST_LOG")
        .env_remove("AEROTOUCH_LOG_FORMAT");
    for (k, v) in envs {
        cmd.env(k, v);
    }
    let out = run_with_deadline(&mut cmd, Duration::from_secs(60));
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    out
}

fn json_lines(out: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&out.stderr)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not a JSON line ({e}): {l}")))
        .collect()
}

#[test]
fn the_agent_logs_json_lines_with_its_vehicle_and_mode() {
    for out in [agent(true, &[]), agent(false, &[("AEROTOUCH_LOG_FORMAT", "json")])] {
        let events = json_lines(&out);
        assert!(events.len() >= 2, "{events:?}");
        for e in &events {
            assert_eq!(e["fields"]["vehicle"], "v9", "{e}");
            assert_eq!(e["fields"]["mode"], "hover", "{e}");
            assert!(e["level"].is_string() && e["timestamp"].is_string(), "{e}");
        }
        let messages: Vec<&str> = events.iter().filter_map(|e| e["fields"]["message"].as_str()).collect();
        assert!(messages.iter().any(|m| m.starts_with("vehicle v9 up")), "{messages:?}");
        assert!(messages.iter().any(|m| m.starts_with("stopped after")), "{messages:?}");
    }
}

#[test]
fn rust_log_filters_and_a_bad_one_is_reported() {
    let text = |o: &Output| String::from_utf8_lossy(&o.stderr).into_owned();
    let quiet = agent(false, &[("RUST_LOG", "warn")]);
    assert!(!text(&quiet).contains("vehicle v9 up"), "{}", text(&quiet));
    let plain = agent(false, &[]);
    assert!(text(&plain).contains("vehicle v9 up"), "{}", text(&plain));
    assert!(
        text(&plain).contains("vehicle=\"v9\" mode=\"hover\""),
        "{}",
        text(&plain)
    );
    let bad = agent(false, &[("RUST_LOG", "aerotouch_onboard=loud")]);
    assert!(text(&bad).contains("does not parse"), "{}", text(&bad));
    assert!(
        text(&bad).contains("vehicle v9 up"),
        "the default filter applies: {}",
        text(&bad)
    );
}
