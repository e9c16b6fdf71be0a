//! `cargo xtask train-policies` end to end on the tabular policies (the continuous ones take
//! about a minute in a release build, so `.ci/run` checks them with the release binary
//! instead): `--check` passes on the committed files and fails on a copy with one byte changed,
//! naming the file and the command that regenerates it; the command refuses, before training,
//! to replace any existing file (the shipped policies included) unless given `--force`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn train(args: &[&str], data: Option<&Path>, current_dir: &Path) -> Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_xtask"));
    command
        .arg("train-policies")
        .args(args)
        .current_dir(current_dir);
    if let Some(data) = data {
        command.arg("--data").arg(data);
    }
    command.output().unwrap()
}

fn check(data: &Path, domain: &str) -> Output {
    train(&["--check", "--only", domain], Some(data), Path::new("."))
}

fn shipped_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../data/policies")
}

/// Every file directly in `dir` with its bytes (empty when `dir` does not exist).
fn files(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return BTreeMap::new();
    };
    entries
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file())
        .map(|p| (p.clone(), std::fs::read(&p).unwrap()))
        .collect()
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
    let copy = tempfile::tempdir().unwrap();
    for path in files(&shipped_dir()).into_keys() {
        std::fs::copy(&path, copy.path().join(path.file_name().unwrap())).unwrap();
    }
    // One digit of one preference of π1.
    let target = copy.path().join("gridworld-pi1.json");
    let mut bytes = std::fs::read(&target).unwrap();
    let at = bytes.iter().rposition(u8::is_ascii_digit).unwrap();
    bytes[at] = if bytes[at] == b'1' { b'2' } else { b'1' };
    std::fs::write(&target, &bytes).unwrap();

    let output = check(copy.path(), "gridworld");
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
}

#[test]
fn existing_files_are_replaced_only_with_force() {
    let scratch = tempfile::tempdir().unwrap();
    let (data, out) = (scratch.path().join("data"), scratch.path().join("curves"));
    let out_flag = ["--only", "gridworld", "--out", out.to_str().unwrap()];
    std::fs::create_dir_all(&data).unwrap();
    std::fs::create_dir_all(&out).unwrap();
    // (what is in the way, the existing file, the flags and data folder of the run)
    let shipped = shipped_dir().join("gridworld-pi1.json");
    let cases: [(&str, PathBuf, Vec<&str>, Option<&Path>); 3] = [
        (
            "a policy in --data",
            data.join("gridworld-pi2.meta.json"),
            out_flag.to_vec(),
            Some(&data),
        ),
        (
            "a learning curve in --out",
            out.join("gridworld-reinforce.csv"),
            out_flag.to_vec(),
            Some(&data),
        ),
        // Without --data the policies go to data/policies, and the curves to
        // results/training below the current folder.
        (
            "the shipped policies",
            shipped.canonicalize().unwrap(),
            vec!["--only", "gridworld"],
            None,
        ),
    ];
    for (what, existing, flags, data_flag) in cases {
        if !existing.exists() {
            std::fs::write(&existing, "the user's file\n").unwrap();
        }
        let before = [files(&data), files(&out), files(&shipped_dir())];
        let output = train(&flags, data_flag, scratch.path());
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(!output.status.success(), "{what}: {stderr}");
        for line in [
            "and has trained nothing:".to_owned(),
            format!("\n  {}", existing.display()),
            "pass --force to replace them".to_owned(),
        ] {
            assert!(stderr.contains(&line), "{what}: {line:?} in {stderr}");
        }
        assert!(
            [files(&data), files(&out), files(&shipped_dir())] == before,
            "{what}: a file changed"
        );
        assert!(!scratch.path().join("results").exists(), "{what}");
        if existing.starts_with(&data) || existing.starts_with(&out) {
            std::fs::remove_file(&existing).unwrap();
        }
    }
    // With --force the user's file is replaced, here by the shipped policy's metadata.
    let existing = data.join("gridworld-pi2.meta.json");
    std::fs::write(&existing, "the user's file\n").unwrap();
    let output = train(
        &[&out_flag[..], &["--force"]].concat(),
        Some(&data),
        scratch.path(),
    );
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(
        std::fs::read(&existing).unwrap()
            == std::fs::read(shipped_dir().join("gridworld-pi2.meta.json")).unwrap()
    );
    assert!(out.join("gridworld-reinforce.svg").is_file());
}
