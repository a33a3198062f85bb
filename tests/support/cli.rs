//! Shared by the tests that run the `blind` binary.

use std::process::Output;

/// The standard output of a run that must have succeeded; the failure message shows both
/// streams.
#[track_caller]
pub fn stdout_ok(out: &Output) -> String {
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}
