//! REINFORCE on the 4x4 gridworld with the shipped settings (seed 1, `ReinforceConfig`'s
//! defaults), evaluated exactly by ope-envs' dynamic programming: the run converges, π1 and π2
//! exist with value(uniform) < value(π1) < value(π2), the values are pinned, and they agree with
//! independent routes (the uniform value pinned in ope-envs' tests from a separate script, the
//! farming bound worked out by hand, Monte Carlo roll-outs of π2) and with the shipped files.

use ope_envs::{Gridworld, monte_carlo_value};
use ope_policies::SoftmaxTable;
use ope_policies::training::{ReinforceConfig, reinforce};

/// ρ(π) by backward induction on the table's own probabilities.
fn exact(gridworld: &Gridworld, table: &SoftmaxTable) -> Result<f64, ope_envs::Error> {
    Ok(gridworld
        .mdp()
        .evaluate_table(table.probability_matrix())?
        .value())
}

/// The values of the shipped run, as `cargo xtask train-policies` printed them (and as
/// data/policies/gridworld-pi{1,2}.meta.json record them).
const UNIFORM_VALUE: f64 = -72.41272259825371;
const PI1_ITERATION: usize = 160;
const PI1_VALUE: f64 = 10.870021188908543;
const PI2_ITERATION: usize = 2874;
const PI2_VALUE: f64 = 93.87520077131532;

#[test]
fn reinforce_finds_pi1_and_pi2_on_the_4x4_gridworld() {
    let gridworld = Gridworld::deterministic();
    let config = ReinforceConfig {
        seed: 1,
        ..ReinforceConfig::default()
    };
    let run = reinforce(&gridworld, 16, 4, &config, |t| exact(&gridworld, t)).unwrap();
    assert!(run.converged);
    let pi1 = run.midpoint_iteration().expect("π1 exists");
    let pi2 = run.final_iteration();
    let value = |i: usize| run.records[i].value;
    assert_eq!((pi1, pi2), (PI1_ITERATION, PI2_ITERATION));
    assert_eq!(value(0), UNIFORM_VALUE);
    assert_eq!(value(pi1), PI1_VALUE);
    assert_eq!(value(pi2), PI2_VALUE);
    assert!(value(0) < value(pi1) && value(pi1) < value(pi2));

    // The uniform value against ope-envs' pinned one (a separate script's forward propagation).
    assert!((value(0) - -72.41272259825301).abs() < 1e-9);
    // π1 is the first iterate past the midpoint.
    let midpoint = 0.5 * (value(0) + value(pi2));
    assert!(value(pi1) > midpoint && (0..pi1).all(|i| value(i) <= midpoint));
    // "Monotonically enough": after π1 the value never falls back below the midpoint.
    assert!((pi1..=pi2).all(|i| value(i) > midpoint));

    // π2 farms the +1 cell (1,3) against the top wall. The best return is −1 −1 −1 (north to
    // (0,3)), +1 (east into (1,3)), then +1 for each of the remaining 96 actions: 94.
    assert!(value(pi2) < 94.0 && value(pi2) > 93.0);
    let table = run.policy(pi2);
    let greedy = |x: usize, y: usize| {
        let p = table.probabilities(gridworld.state_index(x, y));
        (0..4).max_by(|&a, &b| p[a].total_cmp(&p[b])).unwrap()
    };
    for y in 0..3 {
        assert_eq!(
            greedy(0, y),
            Gridworld::NORTH,
            "up the left column at (0,{y})"
        );
    }
    assert_eq!(greedy(0, 3), Gridworld::EAST);
    assert_eq!(greedy(1, 3), Gridworld::NORTH, "bump the top wall at (1,3)");
    // Monte Carlo agrees: 20,000 roll-outs, five standard errors (a 1-in-1.7-million miss for
    // an exact mean; the seed is fixed).
    let estimate = monte_carlo_value(&gridworld, &table, 20_000, 3).unwrap();
    assert!((estimate.value - value(pi2)).abs() < 5.0 * estimate.std_error);

    // The shipped files hold these tables.
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for (name, iteration) in [("pi1", pi1), ("pi2", pi2)] {
        let path = root.join(format!("data/policies/gridworld-{name}.json"));
        let shipped = SoftmaxTable::load_json(&path).unwrap();
        assert_eq!(shipped, run.policy(iteration), "{}", path.display());
        let meta: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(path.with_extension("meta.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(meta["value"].as_f64(), Some(value(iteration)));
    }
}
