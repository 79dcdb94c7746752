//! `stance serve`'s flags: `--exit-with-parent` stops a server started by another program
//! when that program closes the server's stdin (or dies, which closes it too); limits that
//! would refuse everything are refused at start, naming the flag.

use std::io::{BufRead, BufReader, Read};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn exit_with_parent_stops_at_stdin_eof() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_stance"))
        .args(["serve", "--addr", "127.0.0.1:0", "--exit-with-parent"])
        .env("RUST_LOG", "info")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting stance serve");
    let mut line = String::new();
    BufReader::new(child.stdout.take().expect("stdout piped"))
        .read_line(&mut line)
        .expect("reading the address line");
    assert!(line.starts_with("stance serve: listening on "), "{line}");
    assert!(
        child.try_wait().expect("polling").is_none(),
        "serving while the pipe is open"
    );

    drop(child.stdin.take()); // the starter goes away
    let deadline = Instant::now() + Duration::from_secs(20);
    let status = loop {
        if let Some(status) = child.try_wait().expect("polling") {
            break status;
        }
        if Instant::now() > deadline {
            child.kill().expect("killing the server");
            panic!("the server kept running after its stdin closed");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(status.success(), "a graceful stop, got {status}");
    // Its log, not a terminal, is plain text: no colour escapes.
    let mut log = String::new();
    child
        .stderr
        .take()
        .expect("stderr piped")
        .read_to_string(&mut log)
        .expect("reading the log");
    assert!(log.contains("INFO"), "{log}");
    assert!(
        !log.contains('\x1b'),
        "colour escapes in a redirected log: {log:?}"
    );
}

#[test]
fn zero_limits_are_refused_at_start_naming_the_flag() {
    for (flag, value) in [
        ("--max-streams-per-connection", "0"),
        ("--max-connections", "0"),
        ("--max-connections-per-client", "0"),
        ("--max-envs-per-batch", "0"),
        ("--max-batches-per-client", "0"),
        ("--request-timeout", "0"),
        ("--keepalive", "0"),
        ("--idle-timeout", "0"),
        ("--threads", "0"),
        ("--threads", "100000"),
    ] {
        let output = Command::new(env!("CARGO_BIN_EXE_stance"))
            .args(["serve", "--addr", "127.0.0.1:0", flag, value])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .output()
            .expect("running stance serve");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{flag} {value} was served");
        assert!(stderr.contains(flag), "{flag}: {stderr}");
        assert!(
            String::from_utf8_lossy(&output.stdout).is_empty(),
            "{flag} {value}: nothing listened"
        );
    }
}

#[test]
fn a_bad_tls_key_fails_the_start_before_the_listening_line() {
    let folder = std::env::temp_dir().join(format!("stance-bad-tls-{}", std::process::id()));
    std::fs::create_dir_all(&folder).expect("a temporary folder");
    let not_pem = folder.join("not.pem");
    std::fs::write(&not_pem, "not a key\n").expect("writing the file");
    let output = Command::new(env!("CARGO_BIN_EXE_stance"))
        .args(["serve", "--addr", "127.0.0.1:0", "--tls-cert"])
        .arg(&not_pem)
        .arg("--tls-key")
        .arg(&not_pem)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .output()
        .expect("running stance serve");
    std::fs::remove_dir_all(&folder).ok();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(stderr.contains("--tls-cert/--tls-key"), "{stderr}");
    assert!(
        String::from_utf8_lossy(&output.stdout).is_empty(),
        "a server that cannot serve TLS said it was listening"
    );
}
