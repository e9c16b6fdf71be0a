//! `cargo xtask estimate`, `ground-truth`, `bpg`, `exact-mse` and `best-behavior` still work:
//! they are forwarded to the `bps` command line's code (crates/bps-cli, where their own tests
//! live).

use std::path::Path;
use std::process::Command;

fn xtask(args: &[&str]) -> serde_json::Value {
    let output = Command::new(env!("CARGO_BIN_EXE_xtask"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    serde_json::from_slice(&output.stdout).unwrap()
}

#[test]
fn the_user_commands_are_forwarded() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let logs = root.join("data/examples/logs.jsonl");
    // With π1's exact model on the deterministic grid, DR gives ρ(π1) on every trajectory
    // (see crates/bps-cli/tests/examples.rs); ρ(π1) is pinned in gridworld-pi1.meta.json.
    let dr = xtask(&[
        "estimate",
        "--data",
        logs.to_str().unwrap(),
        "--estimator",
        "dr",
        "--json",
    ]);
    assert!((dr["estimate"].as_f64().unwrap() - 10.870021188908543).abs() < 1e-9);
    let truth = xtask(&["ground-truth", "gridworld", "--policy", "pi1", "--json"]);
    assert_eq!(truth["value"], 10.870021188908543);
    let command = "exact-mse --domain gridworld --eval pi1 --behavior pi1 --json";
    let mse = xtask(&command.split_whitespace().collect::<Vec<_>>());
    assert_eq!(mse["value"], truth["value"]);
    // MC's first batch of 10 from the documented generators: its estimate is a plain mean of
    // returns, the same through either command line.
    let command =
        "bpg --domain gridworld --policy pi1 --method mc --iterations 1 --batch 10 --json";
    let run = xtask(&command.split_whitespace().collect::<Vec<_>>());
    assert_eq!(run["method"], "mc");
    assert_eq!(run["n_trajectories"], 10);
}
