//! `cargo xtask train-policies --check` end to end on the tabular policies (the continuous
//! ones take about a minute in a release build, so `.ci/run` checks them with the release
//! binary instead): the committed files pass, and a copy of them with one byte changed fails,
//! naming the file and the command that regenerates it.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn check(data: &Path, domain: &str) -> Output {
    Command::new(env!("CARGO_BIN_EXE_xtask"))
        .args(["train-policies", "--check", "--only", domain, "--data"])
        .arg(data)
        .output()
        .unwrap()
}

fn shipped_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/policies")
}

#[test]
fn the_committed_gridworld_policies_are_regenerated_bit_for_bit() {
    let output = check(&shipped_dir(), "gridworld");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn a_changed_byte_is_detected_and_named() {
    let copy = std::env::temp_dir().join(format!("bps-train-check-cli-{}", std::process::id()));
    std::fs::create_dir_all(&copy).unwrap();
    for entry in std::fs::read_dir(shipped_dir()).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, copy.join(path.file_name().unwrap())).unwrap();
    }
    // One digit of one preference of π1.
    let target = copy.join("gridworld-pi1.json");
    let mut bytes = std::fs::read(&target).unwrap();
    let at = bytes.iter().rposition(u8::is_ascii_digit).unwrap();
    bytes[at] = if bytes[at] == b'1' { b'2' } else { b'1' };
    std::fs::write(&target, &bytes).unwrap();

    let output = check(&copy, "gridworld");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(stderr.contains("gridworld-pi1.json differs"), "{stderr}");
    assert!(
        !stderr.contains("gridworld-pi2.json"),
        "only the changed file: {stderr}"
    );
    assert!(
        stderr.contains("cargo xtask train-policies --only gridworld"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&copy).unwrap();
}
