//! Writing to stdout without panicking when the reader went away (`shearflow runs | head -3`).
//!
//! `println!` panics when a write fails; Rust ignores SIGPIPE, so a closed pipe is an
//! `EPIPE` write error. Every line the CLI prints on stdout goes through [`outln!`] or
//! [`out!`] instead: a closed stdout becomes [`StdoutClosed`], which `main` turns into a
//! quiet exit with status 0, as the reader stopped on purpose (the status a shell would show
//! for a process killed by SIGPIPE, 141, would fail `set -o pipefail` pipelines such as
//! `shearflow runs | head -3`, and restoring the signal's default needs `unsafe`).
//!
//! Messages for a person go to stderr through [`eoutln!`] and [`eout!`] (never `eprintln!`,
//! which panics as `println!` does): a failed write to stderr is ignored, since there is
//! nowhere left to report it, and the exit status still says how the command ended. The
//! logs (tracing) ignore a closed stderr too (`main::init_logging`). Clippy's `print_stdout`
//! and `print_stderr` lints, denied in `main.rs`, keep the std macros out.

use std::fmt;
use std::io::{self, Write};

/// stdout was closed by its reader; not an error to report.
#[derive(Debug)]
pub(crate) struct StdoutClosed;

impl fmt::Display for StdoutClosed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("stdout closed")
    }
}

impl std::error::Error for StdoutClosed {}

/// Writes `args` to stdout and flushes it, so that a closed pipe is seen at this line.
pub(crate) fn write(args: fmt::Arguments<'_>) -> anyhow::Result<()> {
    let mut stdout = io::stdout().lock();
    match stdout.write_fmt(args).and_then(|()| stdout.flush()) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == io::ErrorKind::BrokenPipe => Err(StdoutClosed.into()),
        Err(e) => Err(anyhow::Error::new(e).context("writing to stdout")),
    }
}

/// `print!` that returns `Err(StdoutClosed)` instead of panicking; use with `?`.
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::out::write(format_args!($($arg)*))
    };
}

/// `println!` that returns `Err(StdoutClosed)` instead of panicking; use with `?`.
macro_rules! outln {
    () => {
        $crate::out::write(format_args!("\n"))
    };
    ($($arg:tt)*) => {
        $crate::out::write(format_args!("{}\n", format_args!($($arg)*)))
    };
}

/// Writes `args` to stderr and flushes it, ignoring a failure (a closed or full stderr).
pub(crate) fn write_err(args: fmt::Arguments<'_>) {
    let mut stderr = io::stderr().lock();
    let _ = stderr.write_fmt(args).and_then(|()| stderr.flush());
}

/// `eprint!` that never panics: a failed write to stderr is ignored.
macro_rules! eout {
    ($($arg:tt)*) => {
        $crate::out::write_err(format_args!($($arg)*))
    };
}

/// `eprintln!` that never panics: a failed write to stderr is ignored.
macro_rules! eoutln {
    ($($arg:tt)*) => {
        $crate::out::write_err(format_args!("{}\n", format_args!($($arg)*)))
    };
}

pub(crate) use {eout, eoutln, out, outln};

/// Whether `error` is (or wraps) a closed stdout (a broken pipe elsewhere, a socket, is not).
pub(crate) fn is_closed(error: &anyhow::Error) -> bool {
    error.chain().any(|e| e.is::<StdoutClosed>())
}
