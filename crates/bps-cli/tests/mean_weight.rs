//! The collapse that looks healthy, flagged by the mean importance weight (issue 25's case).
//!
//! Before the natural rule's Fisher matrix covered every step of a batch, its default on the
//! gridworlds took 2,500 evenly spaced states ([`bps::NaturalConfig::sampled`], still the
//! continuous domains' rule), and on π2 with seed 62 the behavior policy collapsed onto πe's
//! main path: every batch's weights nearly equal, its effective sample size near k, the
//! estimate 92.16 against the truth 93.875 (dynamic programming). The command line no longer
//! reaches that rule on a table, so the case is run here through the same `run_search` that
//! `bps bpg` calls.

use bps::{NaturalConfig, UpdateConfig, WarningKind};
use bps_cli::domains::{Domain, Loaded, ShippedPolicies, resolve_policy};
use bps_cli::search::{MethodKind, RunSpec, run_search};

#[test]
fn the_collapse_that_looks_healthy_is_flagged_by_the_mean_weight() {
    let policy = resolve_policy(Domain::Gridworld, "pi2", ShippedPolicies::Embedded).unwrap();
    let loaded = Loaded::new(Domain::Gridworld, policy).unwrap();
    let spec = RunSpec {
        kind: MethodKind::Bpg {
            update: UpdateConfig::Natural(NaturalConfig::sampled()),
        },
        iterations: 100,
        batch_size: 100,
        seed: 62,
    };
    let report = run_search(&loaded, &spec, &mut |_| {}).unwrap();
    let diagnostics = &report.diagnostics;
    // The weights alone look healthy ...
    assert!(diagnostics.min_batch_ess > 50.0, "{diagnostics:?}");
    // ... but their mean, 1 in expectation under a covering behavior policy, is hundreds of
    // standard errors short, and the run is unreliable.
    let shortfall = (1.0 - diagnostics.mean_weight) / diagnostics.mean_weight_std_error;
    assert!(shortfall > 100.0, "{diagnostics:?}");
    assert!(!diagnostics.reliable);
    let warning = diagnostics
        .warnings
        .iter()
        .find(|w| w.kind == WarningKind::MeanWeightShortfall)
        .unwrap_or_else(|| panic!("{:?}", diagnostics.warnings));
    assert!(
        warning.message.contains("standard errors below 1"),
        "{}",
        warning.message
    );
    // The estimate is off the truth by far more than its reported standard error.
    let last = report.last();
    assert!((93.875 - last.estimate) > 10.0 * last.std_error, "{last:?}");
}
