//! Helpers shared by the end-to-end tests that start `shearflow up` as a real process.

use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::Duration;

/// Spawns `cmd` (a `shearflow up …` command) with stdout piped and waits until it has printed
/// `shearflow: serving URL …` and `shearflow: ready`; returns the child and the URL.
pub(crate) fn start_up(cmd: Command) -> (Child, String) {
    start_up_with_stderr(cmd, Stdio::inherit())
}

/// [`start_up`] with `stderr` as the child's stderr.
#[allow(dead_code)] // not every test binary uses it
pub(crate) fn start_up_with_stderr(mut cmd: Command, stderr: Stdio) -> (Child, String) {
    let mut child = cmd
        .stdout(Stdio::piped())
        .stderr(stderr)
        .spawn()
        .expect("starting shearflow up");
    let stdout = child.stdout.take().unwrap();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines().map_while(Result::ok) {
            if tx.send(line).is_err() {
                break;
            }
        }
    });
    let mut url = None;
    loop {
        let line = rx
            .recv_timeout(Duration::from_secs(30))
            .expect("shearflow up printed its URL and `ready`");
        if let Some(rest) = line.strip_prefix("shearflow: serving ") {
            url = Some(rest.split_whitespace().next().unwrap().to_string());
        }
        if line == "shearflow: ready" {
            break;
        }
    }
    (child, url.expect("a serving line"))
}
