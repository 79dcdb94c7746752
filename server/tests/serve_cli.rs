//! `stance serve --exit-with-parent`: a server started by another program stops when that
//! program closes the server's stdin (or dies, which closes it too).

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

#[test]
fn exit_with_parent_stops_at_stdin_eof() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_stance"))
        .args(["serve", "--addr", "127.0.0.1:0", "--exit-with-parent"])
        .env("RUST_LOG", "warn")
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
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
}
