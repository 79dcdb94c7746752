//! `stance bench` runs both paths and writes its table and CSV.

#[test]
fn bench_measures_in_process_and_grpc() {
    let csv = std::env::temp_dir().join(format!("stance-bench-{}.csv", std::process::id()));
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
        ])
        .arg("--csv")
        .arg(&csv)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("| envs per batch |"), "{stdout}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let rows: Vec<Vec<f64>> = text
        .lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 2);
    for row in rows {
        assert!(row[1] > 0.0 && row[2] > 0.0, "{row:?}");
        assert!(
            row[2] < row[1] * 1.5,
            "gRPC cannot beat in-process by much: {row:?}"
        );
    }
    let _ = std::fs::remove_file(csv);
}
