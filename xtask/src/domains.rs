//! The names of domains and policies, shared with the `bps` command line
//! ([`bps_cli::domains`]), and where this checkout keeps its shipped policies: xtask's
//! experiments and training read and write `data/policies/` on disk, where `bps` uses the
//! copies embedded in its binary.

use std::path::{Path, PathBuf};

use anyhow::Result;
use bps_cli::domains::ShippedPolicies;
pub(crate) use bps_cli::domains::{
    Domain, DomainPolicy, GROUND_TRUTH_SEED, Loaded, exact_value, monte_carlo,
};

/// The repository's root (xtask lives one folder below it).
pub(crate) fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask lives inside the workspace")
        .to_path_buf()
}

/// `data/policies/` of the repository: where the shipped evaluation policies live.
pub(crate) fn shipped_policies_dir() -> PathBuf {
    workspace_root().join("data").join("policies")
}

/// [`bps_cli::domains::resolve_policy`] with the shipped policies read from `policies_dir`.
pub(crate) fn resolve_policy(
    domain: Domain,
    policy: &str,
    policies_dir: &Path,
) -> Result<DomainPolicy> {
    bps_cli::domains::resolve_policy(domain, policy, ShippedPolicies::Dir(policies_dir))
}

/// The ground truth in `data/policies/<domain>-<name>.meta.json`: value and standard error.
pub(crate) fn shipped_truth(domain: Domain, name: &str) -> Result<(f64, f64)> {
    let dir = shipped_policies_dir();
    bps_cli::domains::shipped_truth(domain, name, ShippedPolicies::Dir(&dir))
}
