//! The `worker` binary as a shell user meets it.

use std::io::Read;
use std::process::{Command, Stdio};

/// `worker sample ... | head -c 100`: the reader goes away after a few bytes, and the worker
/// ends quietly with success, as any Unix tool does, instead of reporting the closed pipe.
#[test]
fn a_reader_that_stops_early_ends_the_run_quietly() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_worker"))
        .args([
            "sample",
            "--problem",
            "quadcopter",
            "--n",
            "200000",
            "--seed",
            "0",
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the worker binary runs");
    let mut head = [0u8; 100];
    child
        .stdout
        .take()
        .expect("stdout is piped")
        .read_exact(&mut head)
        .expect("the first bytes arrive");
    // The read end is dropped here: 200,000 cases (tens of MB) cannot fit in the pipe.
    let output = child.wait_with_output().expect("the worker exits");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(output.status.success(), "{:?}: {stderr}", output.status);
    assert!(stderr.is_empty(), "{stderr}");
    assert!(
        head.starts_with(b"{\"cases\":["),
        "{}",
        String::from_utf8_lossy(&head)
    );
}
