//! The feature extractor as a user checks it on image files: `aerotouch-sim render`
//! writes frames and their truth, `aerotouch-onboard features --images DIR --json`
//! reads them back (the contract in docs/design.md), as separate processes.

use aerotouch_e2e::{binary, run_with_deadline, TempDir};
use std::process::Command;
use std::time::Duration;

const DEADLINE: Duration = Duration::from_secs(120);

fn run(bin: &str, args: &[&str]) -> std::process::Output {
    let out = run_with_deadline(Command::new(binary(bin)).args(args), DEADLINE);
    assert!(
        out.status.success(),
        "{bin} {args:?}\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn lines(bytes: &[u8]) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(bytes)
        .lines()
        .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
        .collect()
}

fn check_board(board: &str) {
    let dir = TempDir::new(&format!("features-{board}"));
    let frames = dir.path().join("frames");
    let frames_s = frames.to_str().expect("utf-8");
    run(
        "aerotouch-sim",
        &[
            "render",
            "--board",
            board,
            "--frames",
            "24",
            "--occlude",
            "--out",
            frames_s,
        ],
    );
    let truth = lines(&std::fs::read(frames.join("truth.jsonl")).expect("truth written"));
    // A file that is not an image is reported, not fatal.
    std::fs::write(frames.join("zz_broken.png"), b"not a png").expect("write");
    let out = run(
        "aerotouch-onboard",
        &["features", "--images", frames_s, "--board", board, "--json"],
    );
    let got = lines(&out.stdout);
    assert_eq!(got.len(), truth.len() + 1, "one line per image file");
    let (mut found, mut lost) = (0, 0);
    for (g, t) in got.iter().zip(&truth) {
        assert_eq!(g["file"], t["file"]);
        match g["points_px"].as_array() {
            Some(points) => {
                found += 1;
                assert!(g["reason"].is_null());
                assert!(
                    !t["occluder_over_a_point"].as_bool().expect("bool"),
                    "{}: points reported under the occluder",
                    g["file"]
                );
                for (p, q) in points.iter().zip(t["points_px"].as_array().expect("truth")) {
                    let d = |i: usize| p[i].as_f64().expect("x") - q[i].as_f64().expect("y");
                    let err = d(0).hypot(d(1));
                    // The command assumes an undistorted camera; the renderer's lens has
                    // k1 = −0.05: the points still land within 0.5 px near the centre.
                    assert!(err < 0.5, "{board} {}: {err:.3} px off", g["file"]);
                }
            }
            None => {
                lost += 1;
                assert!(g["reason"].is_string(), "a loss says why: {g}");
            }
        }
    }
    assert!(found >= 14 && lost >= 2, "{board}: {found} found, {lost} lost");
    let broken = got.last().expect("broken file line");
    assert_eq!(broken["file"], "zz_broken.png");
    assert!(broken["points_px"].is_null());
    assert!(broken["reason"].as_str().expect("reason").starts_with("unreadable"));

    // The human table says the same, with a summary on stderr.
    let out = run(
        "aerotouch-onboard",
        &["features", "--images", frames_s, "--board", board],
    );
    let summary = String::from_utf8_lossy(&out.stderr);
    assert!(
        summary.contains(&format!("{found} found, {lost} lost")) && summary.contains("1 unreadable"),
        "{summary}"
    );
}

#[test]
fn rendered_markers_are_found_where_they_are() {
    check_board("markers");
}

#[test]
fn rendered_grid_corners_are_found_where_they_are() {
    check_board("grid");
}

#[test]
fn rendered_aruco_markers_are_found_where_they_are() {
    check_board("aruco");
}

#[test]
fn an_empty_or_missing_directory_is_a_clear_error() {
    let dir = TempDir::new("features-empty");
    let path = dir.path().to_str().expect("utf-8").to_string();
    let out = run_with_deadline(
        Command::new(binary("aerotouch-onboard")).args(["features", "--images", &path]),
        DEADLINE,
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no image files"));
    let missing = format!("{path}/nope");
    let out = run_with_deadline(
        Command::new(binary("aerotouch-onboard")).args(["features", "--images", &missing]),
        DEADLINE,
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read"));
}
