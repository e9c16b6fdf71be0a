//! What the CLI tests share: running the built `bps` binary from a folder outside the
//! checkout, the paths of fixtures and shipped files, and the checks of a refused run.

#![allow(dead_code)] // each test file uses a part

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Runs `bps args...` with a fresh temporary folder as the current directory, so that nothing
/// can depend on being run from the checkout.
pub(crate) fn bps(args: &[&str]) -> Output {
    let dir = tempfile::tempdir().unwrap();
    bps_in(dir.path(), args)
}

/// Runs `bps args...` in `dir`.
pub(crate) fn bps_in(dir: &Path, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_bps"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap()
}

/// The repository's root.
pub(crate) fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// A file under `tests/fixtures/`, as an absolute path string.
pub(crate) fn fixture(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
        .display()
        .to_string()
}

/// A file of `data/policies/`.
pub(crate) fn shipped(name: &str) -> PathBuf {
    root().join("data/policies").join(name)
}

/// The JSON printed by a successful run: exactly one line.
pub(crate) fn json(output: &Output) -> serde_json::Value {
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8(output.stdout.clone()).unwrap();
    assert_eq!(stdout.lines().count(), 1, "exactly one line: {stdout}");
    serde_json::from_str(&stdout).unwrap()
}

/// A refused run: non-zero exit, nothing on standard output, and one line on standard error,
/// `error: ` and a message containing every one of `expected`. Returns the message.
pub(crate) fn assert_refused(output: &Output, expected: &[&str]) -> String {
    let stderr = String::from_utf8_lossy(&output.stderr).into_owned();
    assert!(!output.status.success(), "accepted; stderr: {stderr}");
    assert!(
        output.stdout.is_empty(),
        "stdout: {}",
        String::from_utf8_lossy(&output.stdout)
    );
    assert_eq!(stderr.lines().count(), 1, "one line: {stderr}");
    assert!(stderr.starts_with("error: "), "{stderr}");
    for part in expected {
        assert!(stderr.contains(part), "{stderr:?} should contain {part:?}");
    }
    stderr
}

/// Runs `bps` with the words of `command` (a command line without quoting) followed by
/// `extra` (paths, which may hold spaces).
pub(crate) fn bps_line(command: &str, extra: &[&str]) -> Output {
    let mut args: Vec<&str> = command.split_whitespace().collect();
    args.extend_from_slice(extra);
    bps(&args)
}
