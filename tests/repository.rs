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
    ("bps-py", 5),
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

/// The files of the repository: what git tracks plus new files it does not ignore, so a
/// document added in a change is checked before it is committed. Without git (an unpacked
/// source archive), every file under the root except `target/` and hidden folders.
fn repository_files(root: &Path) -> Vec<PathBuf> {
    let listed = Command::new("git")
        .args([
            "ls-files",
            "-z",
            "--cached",
            "--others",
            "--exclude-standard",
        ])
        .current_dir(root)
        .output()
        .ok()
        .filter(|output| output.status.success());
    let mut files: Vec<PathBuf> = match listed {
        Some(output) => String::from_utf8_lossy(&output.stdout)
            .split('\0')
            .filter(|name| !name.is_empty())
            .map(|name| root.join(name))
            .collect(),
        None => {
            let mut files = Vec::new();
            walk_skipping_build_output(root, &mut files);
            files
        }
    };
    // A tracked file deleted in the working tree is not there to be read.
    files.retain(|file| file.is_file());
    files.sort();
    files
}

fn walk_skipping_build_output(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if path.is_dir() {
            if name != "target" && !name.starts_with('.') {
                walk_skipping_build_output(&path, out);
            }
        } else {
            out.push(path);
        }
    }
}

/// The section numbers of the headings of a Markdown document ("## 3. BPG" gives "3",
/// "### 3.2 The update rule" gives "3.2"), outside fenced code blocks.
fn section_numbers(markdown: &str) -> Vec<String> {
    let mut sections = Vec::new();
    let mut in_code = false;
    for line in markdown.lines() {
        if line.trim_start().starts_with("```") {
            in_code = !in_code;
            continue;
        }
        let Some(title) = line.strip_prefix('#') else {
            continue;
        };
        if in_code {
            continue;
        }
        let number = leading_section_number(title.trim_start_matches('#').trim_start());
        if !number.is_empty() {
            sections.push(number.to_owned());
        }
    }
    sections
}

/// The section number `N` or `N.M...` at the start of `text` ("" if none); a trailing dot is
/// not part of it.
fn leading_section_number(text: &str) -> &str {
    let mut end = 0;
    let bytes = text.as_bytes();
    while end < bytes.len() {
        let digits = bytes[end..]
            .iter()
            .take_while(|b| b.is_ascii_digit())
            .count();
        if digits == 0 {
            break;
        }
        end += digits;
        if bytes.get(end) == Some(&b'.') && bytes.get(end + 1).is_some_and(u8::is_ascii_digit) {
            end += 1;
        } else {
            break;
        }
    }
    &text[..end]
}

/// Every section a line refers to with `§`: `§3`, `§7.4`, both ends of `§7.1–7.3` and
/// `§1–§2`.
fn section_references(line: &str) -> Vec<&str> {
    let mut references = Vec::new();
    for (i, _) in line.match_indices('§') {
        let rest = line[i + '§'.len_utf8()..].trim_start();
        let first = leading_section_number(rest);
        if first.is_empty() {
            continue;
        }
        references.push(first);
        // A range written without a second §: "§7.1–7.3".
        let after = &rest[first.len()..];
        if let Some(second) = after.strip_prefix('–').or_else(|| after.strip_prefix('-')) {
            let second = leading_section_number(second);
            if !second.is_empty() {
                references.push(second);
            }
        }
    }
    references
}

/// The targets of the inline Markdown links and images of a line, `[text](target)`, with
/// code spans removed first (they are not links).
fn link_targets(line: &str) -> Vec<String> {
    let mut text = String::with_capacity(line.len());
    for (i, piece) in line.split('`').enumerate() {
        if i % 2 == 0 {
            text.push_str(piece);
        }
    }
    let mut targets = Vec::new();
    for (i, _) in text.match_indices("](") {
        let rest = &text[i + 2..];
        let end = rest.find([')', ' ']).unwrap_or(rest.len());
        targets.push(rest[..end].trim_matches(['<', '>']).to_owned());
    }
    targets
}

/// The documents a line names: path-like words ending in `.md` that lie under `docs/` or are
/// one of the project's documents by file name. URLs are not documents of the repository.
fn document_mentions(line: &str) -> Vec<&str> {
    const DOCUMENTS: [&str; 4] = [
        "ARCHITECTURE.md",
        "CLUSTER.md",
        "DEPENDENCIES.md",
        "SPEC.md",
    ];
    let is_path_char = |c: char| c.is_ascii_alphanumeric() || "_-./".contains(c);
    let mut mentions = Vec::new();
    for word in line.split(|c: char| !is_path_char(c)) {
        let word = word.trim_end_matches('.');
        if !word.ends_with(".md") || word.starts_with("//") {
            continue;
        }
        let file_name = word.rsplit('/').next().unwrap_or(word);
        if word.starts_with("docs/") || word.contains("/docs/") || DOCUMENTS.contains(&file_name) {
            mentions.push(word);
        }
    }
    mentions
}

/// Whether a document named `mention` in `file` exists: relative to the file's folder, to the
/// root, or, for a bare file name, in `docs/`.
fn mention_resolves(root: &Path, file: &Path, mention: &str) -> bool {
    let folder = file.parent().unwrap_or(root);
    let mut candidates = vec![folder.join(mention), root.join(mention)];
    if !mention.contains('/') {
        candidates.push(root.join("docs").join(mention));
    }
    candidates.iter().any(|candidate| candidate.exists())
}

/// Every document the repository cites exists, and so does every section it cites: every
/// relative link of a Markdown file, every mention of a document (under `docs/`, or
/// ARCHITECTURE.md, CLUSTER.md, DEPENDENCIES.md, SPEC.md) in any file — READMEs, Cargo.toml,
/// source comments, clap help strings — and every `§N` or `§N.M` (all of the repository's `§`
/// references are to docs/SPEC.md), which must be a heading of docs/SPEC.md.
#[test]
fn every_cited_document_and_spec_section_exists() {
    let root = workspace_root();
    let spec = std::fs::read_to_string(root.join("docs/SPEC.md"))
        .expect("docs/SPEC.md exists: the code cites it as SPEC §N");
    let sections = section_numbers(&spec);
    for required in ["1", "2", "3", "4", "5", "6", "7"] {
        assert!(
            sections.iter().any(|s| s == required),
            "docs/SPEC.md has no section {required}"
        );
    }
    let files = repository_files(&root);
    assert!(files.iter().any(|f| f.ends_with("README.md")));
    let mut problems = Vec::new();
    let mut n_references = 0;
    for file in &files {
        // Binary files (fonts, checkpoints, figures) are not UTF-8 and cite nothing.
        let Ok(text) = std::fs::read_to_string(file) else {
            continue;
        };
        let shown = file.strip_prefix(&root).unwrap_or(file).display();
        let markdown = file.extension().is_some_and(|e| e == "md");
        let mut in_code = false;
        for (index, line) in text.lines().enumerate() {
            let at = format!("{shown}:{}", index + 1);
            if markdown && line.trim_start().starts_with("```") {
                in_code = !in_code;
            }
            if markdown && !in_code {
                for target in link_targets(line) {
                    let path = target.split('#').next().unwrap_or("");
                    let external = ["http://", "https://", "mailto:"]
                        .iter()
                        .any(|scheme| target.starts_with(scheme));
                    if external || path.is_empty() {
                        continue;
                    }
                    n_references += 1;
                    if !file.parent().unwrap().join(path).exists() {
                        problems.push(format!("{at}: the link target {target} does not exist"));
                    }
                }
            }
            for mention in document_mentions(line) {
                n_references += 1;
                if !mention_resolves(&root, file, mention) {
                    problems.push(format!("{at}: the document {mention} does not exist"));
                }
            }
            for section in section_references(line) {
                n_references += 1;
                if !sections.iter().any(|s| s == section) {
                    problems.push(format!("{at}: §{section} is not a section of docs/SPEC.md"));
                }
            }
        }
    }
    // The tree cites SPEC and its documents well over a hundred times; far fewer means the
    // scan itself is broken.
    assert!(n_references > 100, "only {n_references} references found");
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn reference_scanning_finds_what_it_should() {
    assert_eq!(leading_section_number("3.2 The update rule"), "3.2");
    assert_eq!(leading_section_number("7. The experiments"), "7");
    assert_eq!(leading_section_number("Index"), "");
    assert_eq!(
        section_references("(SPEC §7.1–7.3), SPEC §4. and §1–§2"),
        ["7.1", "7.3", "4", "1", "2"]
    );
    assert_eq!(
        link_targets("see [a](docs/SPEC.md#x), ![b](<b.png>) and `[c](not-a-link)`"),
        ["docs/SPEC.md#x", "b.png"]
    );
    assert_eq!(
        document_mentions("(DEPENDENCIES.md), docs/CLUSTER.md. https://x.org/docs/Y.md README.md"),
        ["DEPENDENCIES.md", "docs/CLUSTER.md"]
    );
    assert_eq!(
        section_numbers("# Title\n## 1. One\n```\n## 9. code\n```\n### 1.2 Two\n"),
        ["1", "1.2"]
    );
}

/// The fenced block that follows each `<!-- example: NAME -->` marker of a Markdown document,
/// by name.
fn marked_examples(markdown: &str) -> BTreeMap<String, String> {
    let mut examples = BTreeMap::new();
    let mut lines = markdown.lines();
    while let Some(line) = lines.next() {
        let Some(name) = line
            .trim()
            .strip_prefix("<!-- example:")
            .and_then(|rest| rest.strip_suffix("-->"))
        else {
            continue;
        };
        let opening = lines.next().unwrap_or_default();
        assert!(
            opening.starts_with("```"),
            "docs/SPEC.md: the example {name} is not followed by a fenced block"
        );
        let body: Vec<&str> = lines
            .by_ref()
            .take_while(|l| !l.starts_with("```"))
            .collect();
        examples.insert(name.trim().to_owned(), body.join("\n"));
    }
    examples
}

/// The file-format examples of docs/SPEC.md are what the code reads and writes: each is
/// decoded by the crate that owns the format and checked against values worked out by hand in
/// the document (a softmax, an MLP's mean and density, the bytes of a checkpoint).
#[test]
fn the_file_format_examples_of_the_spec_are_what_the_code_reads_and_writes() {
    use ope_core::Policy;
    use ope_policies::{GaussianMlp, SoftmaxTable, checkpoint};

    let spec = std::fs::read_to_string(workspace_root().join("docs/SPEC.md")).unwrap();
    let examples = marked_examples(&spec);
    let example = |name: &str| {
        examples
            .get(name)
            .unwrap_or_else(|| panic!("docs/SPEC.md has no example {name}"))
    };

    // §4.4: π(·|0) = softmax(0.5, −0.25), π(·|1) uniform.
    let table = SoftmaxTable::from_json(example("softmax-table")).unwrap();
    assert_eq!((table.n_states(), table.n_actions()), (2, 2));
    let (a, b) = (0.5f64.exp(), (-0.25f64).exp());
    assert!((table.probabilities(0)[0] - a / (a + b)).abs() < 1e-15);
    assert!(
        (table.probabilities(0)[0] - 0.679).abs() < 5e-4,
        "the document rounds to 0.679"
    );
    assert_eq!(table.probabilities(1), [0.5, 0.5]);

    // §8.1: a time-dependent table that takes action 1 with probability ¼ at t = 0, ¾ later.
    let timed =
        ope_policies::TimeDependentTable::from_json(example("time-dependent-table")).unwrap();
    assert!((timed.probabilities(0, 0)[1] - 0.25).abs() < 1e-15);
    assert!((timed.probabilities(7, 0)[1] - 0.75).abs() < 1e-15);

    // §8.2: μ(o) = 0.25 + 2 tanh(o) + tanh(0.5 − o), σ = e^−0.5, at o = 0.3 and a = 1.
    let mlp: GaussianMlp = serde_json::from_str(example("gaussian-mlp")).unwrap();
    assert_eq!(mlp.n_parameters(), 8);
    let mean = 0.25 + 2.0 * 0.3f64.tanh() + 0.2f64.tanh();
    let sigma = (-0.5f64).exp();
    let z = (1.0 - mean) / sigma;
    let expected = -0.5 * z * z - sigma.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
    let mut workspace = ope_policies::MlpWorkspace::default();
    let log_prob = mlp.log_prob(&[0.3], &[1.0], &mut workspace);
    // The MLP's tanh is within a few ulp of the standard library's.
    assert!(
        (log_prob - expected).abs() < 1e-12,
        "{log_prob} against {expected}"
    );

    // §8.2: the categorical MLP's logits are (o, −o), so π(0|o) = 1 / (1 + e^(−2o)).
    let categorical: ope_policies::CategoricalMlp =
        serde_json::from_str(example("categorical-mlp")).unwrap();
    assert_eq!(categorical.n_parameters(), 4);
    let probabilities = categorical.probabilities(&[0.3], &mut workspace).unwrap();
    let expected = 1.0 / (1.0 + (-0.6f64).exp());
    assert!((probabilities[0] - expected).abs() < 1e-15);

    // §8.3: the hex dump, byte for byte, is the checkpoint of θ = [[0.5, −0.25]].
    let bytes: Vec<u8> = example("checkpoint")
        .lines()
        .flat_map(|line| {
            let hex = line.split("  ").next().unwrap_or_default();
            hex.split_whitespace()
                .map(|pair| u8::from_str_radix(pair, 16).unwrap())
                .collect::<Vec<_>>()
        })
        .collect();
    assert_eq!(bytes.len(), 66);
    let one_state = SoftmaxTable::new(1, 2, 1.0, vec![0.5, -0.25]).unwrap();
    assert_eq!(checkpoint::to_bytes(&one_state).unwrap(), bytes);
    assert_eq!(
        checkpoint::from_bytes::<SoftmaxTable>(&bytes).unwrap(),
        one_state
    );

    // §8.5 and §8.6: the logged data is one JSON object with "steps" per line, and the results
    // example is JSON with the documented top-level fields.
    for line in example("logged-data").lines() {
        let value: serde_json::Value = serde_json::from_str(line).unwrap();
        assert!(value["steps"].as_array().is_some_and(|s| !s.is_empty()));
    }
    // §8.7: under the uniform policy ρ = 1; action 1 of state 0 pays a random reward of mean 1
    // and variance 5 − 1² = 4; state 1 returns to 0 or ends with probability ½ each.
    let mdp = ope_envs::TabularMdp::from_json(example("tabular-mdp")).unwrap();
    assert_eq!((mdp.n_states(), mdp.n_actions(), mdp.horizon()), (3, 2, 2));
    let uniform = vec![0.5; 6];
    assert!((mdp.evaluate_table(&uniform).unwrap().value() - 1.0).abs() < 1e-15);
    assert_eq!(mdp.outcomes(0, 1)[0].reward_variance, 4.0);
    assert_eq!(mdp.outcomes(1, 1).len(), 2);
    assert!(mdp.is_terminal(2));

    let results: serde_json::Value = serde_json::from_str(example("results")).unwrap();
    let mut fields: Vec<&str> = results
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    fields.sort_unstable();
    assert_eq!(
        fields,
        [
            "config",
            "exact",
            "experiment",
            "method_order",
            "methods",
            "truth",
            "unbiasedness"
        ]
    );
}
