//! Repository rules, checked by `cargo test`: the crate layering of docs/ARCHITECTURE.md, and a
//! module doc at the top of every source file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

/// The layer of each workspace crate: a crate may depend only on crates of a lower layer.
const LAYERS: &[(&str, u32)] = &[
    ("ope-core", 0),
    ("ope-data", 1),
    ("ope-envs", 1),
    ("ope-policies", 1),
    ("ope-models", 2),
    ("bps", 3),
    ("bps-cli", 4),
    ("xtask", 5),
    ("bps-integration-tests", 5),
];

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

#[test]
fn no_crate_depends_on_a_crate_above_it() {
    let output = Command::new(env!("CARGO"))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(workspace_root())
        .output()
        .expect("cargo metadata runs");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let metadata: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let layers: BTreeMap<&str, u32> = LAYERS.iter().copied().collect();
    let mut seen = 0;
    for package in metadata["packages"].as_array().unwrap() {
        let name = package["name"].as_str().unwrap();
        let layer = *layers
            .get(name)
            .unwrap_or_else(|| panic!("crate {name} has no layer in tests/repository.rs"));
        seen += 1;
        for dependency in package["dependencies"].as_array().unwrap() {
            let dep = dependency["name"].as_str().unwrap();
            if let Some(&dep_layer) = layers.get(dep) {
                let dev = dependency["kind"].as_str() == Some("dev");
                // Dev-dependencies may reach sideways or up only from the top layer's tests.
                assert!(
                    dep_layer < layer || (dev && layer >= 5),
                    "{name} (layer {layer}) depends on {dep} (layer {dep_layer}); \
                     see docs/ARCHITECTURE.md"
                );
            }
        }
    }
    assert_eq!(seen, LAYERS.len(), "every workspace crate is listed");
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

#[test]
fn every_source_file_starts_with_a_module_doc() {
    let root = workspace_root();
    let mut files = Vec::new();
    for dir in ["crates", "xtask", "tests"] {
        rust_files(&root.join(dir), &mut files);
    }
    let files: Vec<_> = files
        .into_iter()
        .filter(|f| !f.components().any(|c| c.as_os_str() == "target"))
        .collect();
    assert!(files.len() > 5);
    for file in files {
        let text = std::fs::read_to_string(&file).unwrap();
        assert!(
            text.trim_start().starts_with("//!"),
            "{} does not start with a module doc (//!)",
            file.display()
        );
    }
}
