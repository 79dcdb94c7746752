//! `stance bench` runs every path it is asked for and writes its tables and CSVs.

fn parse_rows(text: &str, skip_columns: usize) -> Vec<Vec<f64>> {
    text.lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .skip(skip_columns)
                .map(|v| v.parse().unwrap())
                .collect()
        })
        .collect()
}

#[test]
fn bench_measures_physics_in_process_grpc_and_concurrent_batches() {
    let dir = std::env::temp_dir();
    let csv = dir.join(format!("stance-bench-{}.csv", std::process::id()));
    let physics_csv = dir.join(format!("stance-bench-physics-{}.csv", std::process::id()));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_stance"))
        .args([
            "bench",
            "--sizes",
            "1,8",
            "--seconds",
            "0.05",
            "--rounds",
            "1",
            "--threads",
            "1",
            "--concurrent",
            "2",
            "--physics",
        ])
        .arg("--csv")
        .arg(&csv)
        .arg("--physics-csv")
        .arg(&physics_csv)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("| envs per batch |"), "{stdout}");
    assert!(
        stdout.contains("| robot | ground | substep (ns) |"),
        "{stdout}"
    );

    let rows = parse_rows(&std::fs::read_to_string(&csv).unwrap(), 0);
    assert_eq!(rows.len(), 2);
    for row in rows {
        assert_eq!(row.len(), 4, "envs, in-process, gRPC, concurrent: {row:?}");
        // Rates only: comparing them would be a timed assertion (one descheduled call on a
        // loaded machine turns 0.05 s of in-process stepping into 8 env-steps/s).
        assert!(row[1] > 0.0 && row[2] > 0.0 && row[3] > 0.0, "{row:?}");
    }

    assert!(stdout.contains("lane path: "), "{stdout}");
    // robot, ground, substep ns, env step µs, threads, batch env-steps/s (scalar, lanes),
    // lane width
    let text = std::fs::read_to_string(&physics_csv).unwrap();
    let combos: std::collections::BTreeSet<(String, String)> = text
        .lines()
        .skip(1)
        .map(|l| {
            let mut f = l.split(',');
            (f.next().unwrap().into(), f.next().unwrap().into())
        })
        .collect();
    assert_eq!(combos.len(), 4, "hopper and biped on two grounds: {text}");
    for row in parse_rows(&text, 2) {
        let (substep_ns, env_step_us, rate) = (row[0], row[1], row[3]);
        assert!(substep_ns > 0.0 && rate > 0.0 && row[4] > 0.0, "{row:?}");
        assert!(row[5] == 4.0 || row[5] == 8.0, "lane width: {row:?}");
        // A 10 ms step is 100 substeps plus control: it cannot cost less than 50 of them.
        assert!(env_step_us * 1e3 > 50.0 * substep_ns, "{row:?}");
    }
    let _ = std::fs::remove_file(csv);
    let _ = std::fs::remove_file(physics_csv);
}
