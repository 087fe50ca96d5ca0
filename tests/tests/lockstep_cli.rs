//! The lockstep runner and the profile tool as a user runs them: separate processes,
//! files on disk, exit codes.

use aerotouch_e2e::{binary, run_with_deadline, TempDir};
use std::process::Command;
use std::time::Duration;

const DEADLINE: Duration = Duration::from_secs(120);

fn sim(args: &[&str]) -> std::process::Output {
    run_with_deadline(Command::new(binary("aerotouch-sim")).args(args), DEADLINE)
}

#[test]
fn run_writes_the_contract_json_traces_and_plots() {
    let dir = TempDir::new("run");
    let json = dir.path().join("out.json");
    let out_dir = dir.path().join("out");
    let out = sim(&[
        "run",
        "--scenario",
        "comparison-sine",
        "--json",
        json.to_str().expect("utf-8"),
        "--out",
        out_dir.to_str().expect("utf-8"),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}\n{}",
        stdout,
        String::from_utf8_lossy(&out.stderr)
    );
    // The human table names every run.
    for label in ["baseline", "risate l3=1e-1"] {
        assert!(stdout.contains(label), "{stdout}");
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).expect("json written")).expect("json");
    assert_eq!(report["scenario"], "comparison-sine");
    assert_eq!(report["seed"], 1);
    assert!(report["sim_s"].as_f64().expect("sim_s") > 10.0);
    assert!(report["wall_s"].as_f64().expect("wall_s") > 0.0);
    let runs = report["runs"].as_array().expect("runs");
    let filters: Vec<&str> = runs.iter().filter_map(|r| r["filter"].as_str()).collect();
    assert!(
        filters.contains(&"baseline") && filters.contains(&"risate"),
        "{filters:?}"
    );
    // One table row per run.
    assert_eq!(stdout.lines().filter(|l| l.contains(" | ")).count(), runs.len() + 1);
    for run in runs {
        let filter = run["filter"].as_str().expect("filter");
        assert!(filter == "risate" || filter == "baseline");
        assert!(run["label"].is_string() && run["gains"]["lambda1"].as_f64() == Some(10.0));
        for key in ["metrics", "metrics_true"] {
            for m in [
                "max_abs_error_n",
                "mean_abs_error_n",
                "std_abs_error_n",
                "contact_lost_s",
            ] {
                assert!(run[key][m].as_f64().is_some_and(f64::is_finite), "{key}.{m} in {run}");
            }
        }
        // `--out` names each run's files after its `file_stem`.
        let slug = run["file_stem"].as_str().expect("file_stem");
        let csv = std::fs::read_to_string(out_dir.join(format!("{slug}.csv"))).expect("trace written");
        assert!(csv.starts_with("t_s,t_rel_s,mode,f_d_n,f_meas_n,f_true_n,s_z,s_z_d"));
        assert!(csv.lines().count() > 1000);
        let svg = std::fs::read_to_string(out_dir.join(format!("{slug}.svg"))).expect("plot written");
        assert!(svg.starts_with("<svg") && svg.contains("s_z,d"));
    }
    assert!(out_dir.join("force.svg").exists());
}

#[test]
fn seed_makes_separate_processes_bit_identical() {
    let dir = TempDir::new("seed");
    let trace = |seed: &str, tag: &str| {
        let d = dir.path().join(tag);
        let out = sim(&[
            "run",
            "--scenario",
            "recontact",
            "--seed",
            seed,
            "--quiet",
            "--out",
            d.to_str().expect("utf-8"),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        std::fs::read(d.join("recontact.csv")).expect("trace")
    };
    let a = trace("7", "a");
    let b = trace("7", "b");
    let c = trace("8", "c");
    assert_eq!(a, b, "same seed, same trace");
    assert_ne!(a, c, "another seed, another trace");
}

#[test]
fn bad_scenarios_fail_with_a_clear_message() {
    let dir = TempDir::new("bad");
    let file = dir.path().join("bad.toml");
    std::fs::write(&file, "name = \"bad\"\n[controller.gains]\nlambda9 = 1.0\n").expect("write");
    let out = sim(&["run", "--scenario", file.to_str().expect("utf-8")]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("lambda9"), "{err}");

    let out = sim(&["run", "--scenario", "no-such-scenario"]);
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("reproducibility-markers"), "lists the built-ins: {err}");

    std::fs::write(&file, "name = \"bad\"\n[world.camera]\nrate_hz = 33.0\n").expect("write");
    let out = sim(&["run", "--scenario", file.to_str().expect("utf-8")]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("must divide world.physics_hz"));
}

#[test]
fn list_and_defaults_describe_the_scenarios() {
    let out = sim(&["list"]);
    assert!(out.status.success());
    let list = String::from_utf8_lossy(&out.stdout);
    for name in [
        "reproducibility-markers",
        "comparison-sine",
        "comparison-trapezoid",
        "lambda3-sweep",
    ] {
        assert!(list.contains(name), "{list}");
    }
    let out = sim(&["defaults"]);
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).expect("utf-8");
    let table: toml::Table = text.parse().expect("the reference parses as TOML");
    assert!(table.contains_key("controller") && table.contains_key("world"));
}

#[test]
fn ground_profile_checks_and_previews() {
    let dir = TempDir::new("profile");
    let csv = dir.path().join("trapezoid.csv");
    let out = run_with_deadline(
        Command::new(binary("aerotouch-ground")).args([
            "profile",
            "trapezoid",
            "--lambda1",
            "10",
            "--csv",
            csv.to_str().expect("utf-8"),
        ]),
        DEADLINE,
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rows = std::fs::read_to_string(&csv).expect("csv");
    assert_eq!(rows.lines().count(), 1 + 2001, "header + 20 s at 100 Hz");
    let out = run_with_deadline(
        Command::new(binary("aerotouch-ground")).args(["profile", "sine", "--duration", "2.5"]),
        DEADLINE,
    );
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("does not end flat"));
}

/// Parallel runs do not change results: `--jobs 1` and `--jobs 2` write the same traces and
/// the same metrics.
#[test]
fn jobs_do_not_change_results() {
    let dir = TempDir::new("jobs");
    let run = |jobs: &str| {
        let d = dir.path().join(format!("j{jobs}"));
        let json = dir.path().join(format!("j{jobs}.json"));
        let out = sim(&[
            "run",
            "--scenario",
            "lambda3-sweep",
            "--quiet",
            "--jobs",
            jobs,
            "--out",
            d.to_str().expect("utf-8"),
            "--json",
            json.to_str().expect("utf-8"),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).expect("json")).expect("json");
        let metrics: Vec<String> = report["runs"]
            .as_array()
            .expect("runs")
            .iter()
            .map(|r| format!("{} {} {}", r["label"], r["metrics"], r["metrics_true"]))
            .collect();
        let traces: Vec<Vec<u8>> = report["runs"]
            .as_array()
            .expect("runs")
            .iter()
            .map(|r| std::fs::read(d.join(format!("{}.csv", r["file_stem"].as_str().expect("stem")))).expect("trace"))
            .collect();
        (metrics, traces)
    };
    let one = run("1");
    let two = run("2");
    assert_eq!(one.0, two.0);
    assert!(one.1 == two.1, "traces differ between --jobs 1 and --jobs 2");
}
