//! `stance rollout` end to end: the binary runs, reports, and writes what its flags promise.

use std::path::PathBuf;
use std::process::Command;

fn stance() -> Command {
    Command::new(env!("CARGO_BIN_EXE_stance"))
}

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("stance-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn rollout_writes_report_trace_plots_and_json() {
    let dir = scratch("outputs");
    let trace = dir.join("nested/trace.csv");
    let plots = dir.join("plots");
    let json = dir.join("report.json");
    let output = stance()
        .args(["rollout", "--duration", "6", "--speed", "0.5"])
        .arg("--trace")
        .arg(&trace)
        .arg("--plot")
        .arg(&plots)
        .arg("--json")
        .arg(&json)
        .output()
        .expect("the stance binary runs");
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "rollout failed: {stdout}\n{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(
        stdout.contains("cost of transport"),
        "no energy table in:\n{stdout}"
    );
    assert!(stdout.contains("without falling"), "{stdout}");

    let csv = std::fs::read_to_string(&trace).expect("trace written, parent folder created");
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    assert_eq!(header, stance_env::rollout::TRACE_COLUMNS);
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 6000, "one row per 1 ms tick");
    assert!(rows.iter().all(|r| r.split(',').count() == header.len()));

    for name in [
        "height.png",
        "speed.png",
        "energy_per_hop.png",
        "foot_phase.png",
    ] {
        let bytes = std::fs::read(plots.join(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{name} is not a PNG");
        assert!(
            bytes.len() > 10_000,
            "{name} is suspiciously small ({} B)",
            bytes.len()
        );
    }

    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert!(report["fell_at"].is_null());
    assert!(report["hops"].as_array().is_some_and(|h| h.len() > 5));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn same_seed_same_report_to_the_last_digit() {
    let run = || {
        let out = stance()
            .args(["rollout", "--duration", "4", "--seed", "7"])
            .output()
            .unwrap();
        assert!(out.status.success());
        out.stdout
    };
    assert_eq!(run(), run());
}

#[test]
fn bad_flags_are_refused_with_the_flag_named() {
    let cases: [(&[&str], &str); 6] = [
        (&["--duration", "-1"], "--duration"),
        // Past a day, and past an hour when every tick is kept: refused before it runs
        // (1e12 s asked for 176 PB of trace and aborted).
        (&["--duration", "1e12"], "--duration"),
        (&["--duration", "inf"], "--duration"),
        (&["--duration", "4000", "--plot", "/nonexistent"], "--plot"),
        (&["--schedule", "2:1.0"], "TIME:SPEED:HEIGHT"),
        (&["--leg-config", "3"], "--leg-config"),
    ];
    for (flags, named) in cases {
        let out = stance().arg("rollout").args(flags).output().unwrap();
        assert!(!out.status.success(), "{flags:?} was accepted");
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            stderr.contains(named),
            "{flags:?}: error does not name {named}: {stderr}"
        );
    }
}

#[test]
fn ground_presets_take_the_names_the_help_gives() {
    for name in ["experiment-1", "experiment-2", "experiment2"] {
        let out = stance()
            .args(["rollout", "--duration", "0.5", "--ground", name])
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "--ground {name}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}

#[test]
fn a_height_the_leg_cannot_reach_is_refused() {
    let out = stance()
        .args(["rollout", "--height", "5"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("height"));
}

#[test]
fn sweep_help_explains_the_matrix_and_the_holding_criteria() {
    let out = stance().args(["sweep", "--help"]).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8(out.stdout).unwrap();
    for needle in [
        "96 runs",
        "0.05 m/s",
        "0.03 m",
        "--csv",
        "--plot",
        "scheduled",
    ] {
        assert!(
            text.contains(needle),
            "`stance sweep --help` lacks {needle:?}:\n{text}"
        );
    }
}
