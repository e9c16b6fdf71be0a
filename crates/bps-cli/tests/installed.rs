//! An installed `bps` works outside the checkout: a copy of the binary, run from another
//! folder, finds the shipped policies by name (they are embedded), and the embedded copies are
//! exactly the files of `data/policies/`.

mod common;

use std::process::Command;

use common::{json, shipped};

#[test]
fn a_copy_of_the_binary_run_elsewhere_knows_the_shipped_policies() {
    let dir = tempfile::tempdir().unwrap();
    let binary = dir.path().join("bps");
    std::fs::copy(env!("CARGO_BIN_EXE_bps"), &binary).unwrap();
    let run = |args: &[&str]| {
        Command::new(&binary)
            .args(args)
            .current_dir(dir.path())
            .env_clear()
            .output()
            .unwrap()
    };
    for (domain, name) in [("gridworld", "pi1"), ("stochastic-gridworld", "pi2")] {
        let value = json(&run(&["ground-truth", domain, "--policy", name, "--json"]));
        let meta: serde_json::Value = serde_json::from_slice(
            &std::fs::read(shipped(&format!("{domain}-{name}.meta.json"))).unwrap(),
        )
        .unwrap();
        assert_eq!(value["value"], meta["value"], "{domain} {name}");
    }
    // A checkpoint by name: a short Monte Carlo run.
    let value = json(&run(&[
        "ground-truth",
        "acrobot",
        "--policy",
        "pie",
        "--rollouts",
        "20",
        "--json",
    ]));
    assert!(value["value"].as_f64().unwrap().is_finite());
    // exact-mse reads the shipped tables too.
    let command = "exact-mse --domain gridworld --eval pi1 --behavior pi2 --json";
    let mse = json(&run(&command.split_whitespace().collect::<Vec<_>>()));
    assert!(mse["mse_per_trajectory"].as_f64().unwrap() > 0.0);
}

#[test]
fn the_embedded_files_are_the_shipped_files() {
    let mut on_disk: Vec<String> = std::fs::read_dir(shipped(""))
        .unwrap()
        .map(|entry| entry.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    on_disk.sort();
    let mut embedded: Vec<String> = bps_cli::shipped::embedded_names()
        .map(String::from)
        .collect();
    embedded.sort();
    assert_eq!(
        embedded, on_disk,
        "every file of data/policies/ is embedded"
    );
    for name in &embedded {
        let bytes = bps_cli::shipped::ShippedPolicies::Embedded
            .read(name)
            .unwrap();
        assert!(
            *bytes == std::fs::read(shipped(name)).unwrap()[..],
            "{name}"
        );
    }
}
