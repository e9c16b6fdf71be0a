//! The gridworlds against SPEC §4 and against independent computations: the uniform policy's
//! exact value pinned and cross-checked (forward propagation and brute-force enumeration with
//! this file's own geometry, Monte Carlo), dynamic programming against Monte Carlo for a random
//! softmax table, the layout, slips and walls, and bad configurations.

use ope_core::testing::{TablePolicy, UniformPolicy};
use ope_core::{Environment, ValueModel, seeding::rng_for};
use ope_envs::{Error, Gridworld, GridworldConfig, Outcome, monte_carlo_value};
use rand::RngExt;

/// The uniform random policy's exact value on the 4x4 gridworld (horizon 100), as printed by a
/// separate Python script (forward propagation over a dictionary of cell probabilities, the
/// geometry written from SPEC §4). This file's forward propagation and the crate's backward
/// induction (-72.41272259825371: the same terms summed in another order) agree within 1e-10.
const UNIFORM_VALUE_4X4: f64 = -72.412_722_598_253_01;

/// The same for the stochastic 10x10 gridworld; the Python script printed -126.04082121415023,
/// the crate's backward induction gives -126.0408212141468.
const UNIFORM_VALUE_10X10: f64 = -126.040_821_214_150_23;

const UNIFORM: UniformPolicy = UniformPolicy { n_actions: 4 };

/// SPEC §4's geometry, written again here independently of the crate: the cell reached from
/// (x, y) by direction d (0 north y+1, 1 south y−1, 2 west x−1, 3 east x+1) in an n x n grid.
fn spec_move(n: usize, (x, y): (usize, usize), direction: usize) -> (usize, usize) {
    match direction {
        0 if y + 1 < n => (x, y + 1),
        1 if y > 0 => (x, y - 1),
        2 if x > 0 => (x - 1, y),
        3 if x + 1 < n => (x + 1, y),
        _ => (x, y),
    }
}

/// A spec gridworld for this file's independent routes.
struct SpecGrid {
    n: usize,
    terminal: (usize, usize),
    plus_one: (usize, usize),
    slip: f64,
}

const SPEC_4X4: SpecGrid = SpecGrid {
    n: 4,
    terminal: (3, 3),
    plus_one: (1, 3),
    slip: 0.0,
};

const SPEC_10X10: SpecGrid = SpecGrid {
    n: 10,
    terminal: (9, 9),
    plus_one: (1, 9),
    slip: 0.1,
};

impl SpecGrid {
    fn reward(&self, cell: (usize, usize)) -> f64 {
        if cell == self.terminal {
            10.0
        } else if cell == (1, 1) {
            -10.0
        } else if cell == self.plus_one {
            1.0
        } else {
            -1.0
        }
    }

    /// (next cell, probability) of each intended-or-slipped move, unmerged.
    fn moves(&self, cell: (usize, usize), action: usize) -> [((usize, usize), f64); 3] {
        let sides = if action < 2 { [2, 3] } else { [0, 1] };
        [
            (spec_move(self.n, cell, action), 1.0 - self.slip),
            (spec_move(self.n, cell, sides[0]), self.slip / 2.0),
            (spec_move(self.n, cell, sides[1]), self.slip / 2.0),
        ]
    }

    /// The uniform policy's expected return over `horizon` steps by propagating the
    /// distribution of the current cell forwards — the opposite direction to the crate's
    /// backward induction.
    fn uniform_value_forward(&self, horizon: usize) -> f64 {
        let n = self.n;
        let mut distribution = vec![0.0; n * n];
        distribution[0] = 1.0;
        let mut expected_return = 0.0;
        for _ in 0..horizon {
            let mut next = vec![0.0; n * n];
            for (index, &p) in distribution.iter().enumerate() {
                let cell = (index % n, index / n);
                if p == 0.0 || cell == self.terminal {
                    continue;
                }
                for action in 0..4 {
                    for (to, q) in self.moves(cell, action) {
                        let mass = p * 0.25 * q;
                        expected_return += mass * self.reward(to);
                        next[to.0 + n * to.1] += mass;
                    }
                }
            }
            distribution = next;
        }
        expected_return
    }

    /// The expected return of the policy `probabilities` (row-major over states x + n·y) over
    /// `steps_left` steps from `cell`, by enumerating every trajectory (no memoisation).
    fn enumerate(&self, probabilities: &[f64], cell: (usize, usize), steps_left: usize) -> f64 {
        if steps_left == 0 || cell == self.terminal {
            return 0.0;
        }
        let state = cell.0 + self.n * cell.1;
        let mut value = 0.0;
        for action in 0..4 {
            for (to, q) in self.moves(cell, action) {
                if q > 0.0 {
                    value += probabilities[state * 4 + action]
                        * q
                        * (self.reward(to) + self.enumerate(probabilities, to, steps_left - 1));
                }
            }
        }
        value
    }

    /// The smallest and largest return of any path from `cell` with `steps_left` actions, by
    /// enumerating every action and every outcome of positive probability.
    fn return_range(&self, cell: (usize, usize), steps_left: usize) -> [f64; 2] {
        if steps_left == 0 || cell == self.terminal {
            return [0.0, 0.0];
        }
        let mut range = [f64::INFINITY, f64::NEG_INFINITY];
        for action in 0..4 {
            for (to, q) in self.moves(cell, action) {
                if q > 0.0 {
                    let [lo, hi] = self.return_range(to, steps_left - 1);
                    range[0] = range[0].min(self.reward(to) + lo);
                    range[1] = range[1].max(self.reward(to) + hi);
                }
            }
        }
        range
    }
}

#[test]
fn the_return_range_matches_brute_force_enumeration_on_short_horizons() {
    for (gridworld, spec, horizon) in [
        (Gridworld::deterministic(), SPEC_4X4, 8),
        (Gridworld::stochastic(), SPEC_10X10, 4),
    ] {
        let mdp = gridworld.mdp().clone().with_horizon(horizon).unwrap();
        assert_eq!(mdp.return_range(), spec.return_range((0, 0), horizon));
    }
    // Eight actions on the 4x4 grid, by hand: at best −3 to reach (0, 3), +1 into (1, 3), two
    // bumps against the top wall there (+2), −1 into (2, 3) and +10 into the goal: 9; at worst
    // out of (0, 0) and into the −10 cell and out again, alternating: 4 · (−1) + 4 · (−10).
    let short = Gridworld::deterministic()
        .mdp()
        .clone()
        .with_horizon(8)
        .unwrap();
    assert_eq!(short.return_range(), [-44.0, 9.0]);
}

#[test]
fn the_uniform_policy_has_the_pinned_exact_value_on_both_gridworlds() {
    let deterministic = Gridworld::deterministic()
        .evaluate_policy(&UNIFORM)
        .unwrap();
    let stochastic = Gridworld::stochastic().evaluate_policy(&UNIFORM).unwrap();
    // Backward induction and forward propagation add the same terms in different orders.
    assert!((deterministic.value() - UNIFORM_VALUE_4X4).abs() < 1e-10);
    assert!((stochastic.value() - UNIFORM_VALUE_10X10).abs() < 1e-10);
    assert!((SPEC_4X4.uniform_value_forward(100) - UNIFORM_VALUE_4X4).abs() < 1e-10);
    assert!((SPEC_10X10.uniform_value_forward(100) - UNIFORM_VALUE_10X10).abs() < 1e-10);
}

#[test]
fn two_steps_of_the_uniform_policy_on_the_4x4_gridworld_by_hand() {
    // Step 1 from (0,0): north enters (0,1), east (1,0), south and west bump into (0,0): −1 each.
    // Step 2: from (0,1) east enters (1,1) (−10), the other three moves −1: mean −13/4; the same
    // from (1,0) (north enters (1,1)); from (0,0) all −1. So −1 + (¼·−13/4 + ½·−1 + ¼·−13/4)
    // = −1 − 2.125 = −3.125.
    let mdp = Gridworld::deterministic()
        .mdp()
        .clone()
        .with_horizon(2)
        .unwrap();
    let values = mdp.evaluate_policy(&UNIFORM).unwrap();
    assert_eq!(values.value(), -3.125);
    assert_eq!(values.state_value(&0, 1), -1.0);
    assert_eq!(values.state_value(&1, 1), -13.0 / 4.0); // (1,0)
    assert_eq!(values.action_value(&4, &Gridworld::EAST, 1), -10.0); // (0,1) east
}

#[test]
fn dynamic_programming_matches_brute_force_enumeration_on_short_horizons() {
    let mut rng = rng_for(11, &[]);
    for (gridworld, spec, horizon) in [
        (Gridworld::deterministic(), SPEC_4X4, 8),
        (Gridworld::stochastic(), SPEC_10X10, 4),
    ] {
        let softmax = TablePolicy::random_softmax(gridworld.n_states(), 4, 1.0, &mut rng).unwrap();
        let uniform = vec![0.25; gridworld.n_states() * 4];
        let mdp = gridworld.mdp().clone().with_horizon(horizon).unwrap();
        for probabilities in [uniform, softmax.probabilities().to_vec()] {
            let dp = mdp.evaluate_table(&probabilities).unwrap();
            // Every step-k value, from every non-terminal cell.
            for k in 0..=horizon {
                for state in 0..gridworld.n_states() {
                    let cell = gridworld.cell(state);
                    let brute = spec.enumerate(&probabilities, cell, k);
                    let dp_value = dp.state_value(&state, k);
                    assert!(
                        (dp_value - brute).abs() < 1e-11,
                        "steps left {k}, cell {cell:?}: DP {dp_value}, enumeration {brute}"
                    );
                }
            }
            assert!((dp.value() - spec.enumerate(&probabilities, (0, 0), horizon)).abs() < 1e-11);
        }
    }
}

#[test]
fn monte_carlo_agrees_with_the_uniform_policys_exact_value() {
    // 5 standard errors: a two-sided normal tail of 6e-7, with a fixed seed (no flakes).
    for (gridworld, exact) in [
        (Gridworld::deterministic(), UNIFORM_VALUE_4X4),
        (Gridworld::stochastic(), UNIFORM_VALUE_10X10),
    ] {
        let estimate = monte_carlo_value(&gridworld, &UNIFORM, 40_000, 5).unwrap();
        assert!(
            (estimate.value - exact).abs() < 5.0 * estimate.std_error,
            "{estimate:?} vs {exact}"
        );
        assert!(estimate.std_error < 0.5, "{estimate:?}");
    }
}

#[test]
fn dynamic_programming_agrees_with_monte_carlo_for_a_random_softmax_table() {
    // A non-uniform policy (θ ~ N(0, 2²)); the bound is 4 standard errors, a two-sided normal
    // tail of 6e-5, and the seeds are fixed.
    for (index, gridworld) in [Gridworld::deterministic(), Gridworld::stochastic()]
        .into_iter()
        .enumerate()
    {
        let mut rng = rng_for(21, &[index as u64]);
        let policy = TablePolicy::random_softmax(gridworld.n_states(), 4, 2.0, &mut rng).unwrap();
        let exact = gridworld.evaluate_policy(&policy).unwrap().value();
        let estimate = monte_carlo_value(&gridworld, &policy, 40_000, 22).unwrap();
        assert!(
            (estimate.value - exact).abs() < 4.0 * estimate.std_error,
            "{estimate:?} vs {exact}"
        );
    }
}

#[test]
fn state_indices_actions_and_walls_follow_the_spec() {
    let gridworld = Gridworld::deterministic();
    assert_eq!(gridworld.state_index(1, 3), 1 + 4 * 3);
    assert_eq!(gridworld.cell(13), (1, 3));
    let mdp = gridworld.mdp();
    let s = |x, y| gridworld.state_index(x, y);
    // From (1,2): north enters (1,3) (+1), south (1,1) (−10), west (0,2), east (2,2) (−1).
    assert_eq!(
        mdp.outcomes(s(1, 2), Gridworld::NORTH),
        [Outcome::new(s(1, 3), 1.0, 1.0)]
    );
    assert_eq!(
        mdp.outcomes(s(1, 2), Gridworld::SOUTH),
        [Outcome::new(s(1, 1), 1.0, -10.0)]
    );
    assert_eq!(
        mdp.outcomes(s(1, 2), Gridworld::WEST),
        [Outcome::new(s(0, 2), 1.0, -1.0)]
    );
    assert_eq!(
        mdp.outcomes(s(1, 2), Gridworld::EAST),
        [Outcome::new(s(2, 2), 1.0, -1.0)]
    );
    // Against the top wall at (1,3), north re-enters (1,3) and earns +1 again.
    assert_eq!(
        mdp.outcomes(s(1, 3), Gridworld::NORTH),
        [Outcome::new(s(1, 3), 1.0, 1.0)]
    );
    // Entering the terminal cell pays +10 and ends the episode; it has no outcomes.
    assert_eq!(
        mdp.outcomes(s(3, 2), Gridworld::NORTH),
        [Outcome::new(s(3, 3), 1.0, 10.0)]
    );
    assert!(mdp.is_terminal(s(3, 3)) && mdp.outcomes(s(3, 3), 0).is_empty());
    let mut state = s(3, 2);
    let transition = gridworld
        .step(&mut state, &Gridworld::NORTH, &mut rng_for(0, &[]))
        .unwrap();
    assert!(transition.terminated && transition.reward == 10.0 && state == s(3, 3));
    assert_eq!(gridworld.horizon(), 100);
    assert_eq!(gridworld.discount(), 1.0);
    assert_eq!(mdp.start_distribution()[0], 1.0);
}

#[test]
fn the_stochastic_gridworld_slips_perpendicularly() {
    let gridworld = Gridworld::stochastic();
    let mdp = gridworld.mdp();
    let s = |x, y| gridworld.state_index(x, y);
    let outcomes = |x, y, a| mdp.outcomes(s(x, y), a).to_vec();
    // North from (5,5): (5,6) w.p. 0.9, west (4,5) and east (6,5) w.p. 0.05 each.
    let slip = 0.1 / 2.0;
    assert_eq!(
        outcomes(5, 5, Gridworld::NORTH),
        [
            Outcome::new(s(5, 6), 0.9, -1.0),
            Outcome::new(s(4, 5), slip, -1.0),
            Outcome::new(s(6, 5), slip, -1.0)
        ]
    );
    // East from (0,1): (1,1) w.p. 0.9 for −10; slips north to (0,2), south to (0,0).
    assert_eq!(
        outcomes(0, 1, Gridworld::EAST),
        [
            Outcome::new(s(1, 1), 0.9, -10.0),
            Outcome::new(s(0, 2), slip, -1.0),
            Outcome::new(s(0, 0), slip, -1.0)
        ]
    );
    // West from the corner (0,0): the intended move and the south slip are blocked, so the
    // agent stays w.p. 0.9 + 0.05 (merged) and slips north w.p. 0.05.
    assert_eq!(
        outcomes(0, 0, Gridworld::WEST),
        [
            Outcome::new(s(0, 0), 0.9 + slip, -1.0),
            Outcome::new(s(0, 1), slip, -1.0)
        ]
    );
    // (1,9) pays +1, (9,9) is terminal.
    assert_eq!(
        outcomes(1, 8, Gridworld::NORTH)[0],
        Outcome::new(s(1, 9), 0.9, 1.0)
    );
    assert_eq!(
        outcomes(9, 8, Gridworld::NORTH)[0],
        Outcome::new(s(9, 9), 0.9, 10.0)
    );
    assert!(mdp.is_terminal(s(9, 9)));
    // Every pair's probabilities sum to 1.
    for state in 0..100 {
        for action in 0..4 {
            let total: f64 = mdp
                .outcomes(state, action)
                .iter()
                .map(|o| o.probability)
                .sum();
            assert!(mdp.is_terminal(state) || (total - 1.0).abs() < 1e-15);
        }
    }
}

#[test]
fn the_stochastic_gridworld_samples_its_slip_probabilities() {
    // 100,000 steps north from (5,5); the count of each outcome is binomial. The bound is
    // 5 standard deviations (two-sided tail 6e-7), with a fixed seed.
    let gridworld = Gridworld::stochastic();
    let mut rng = rng_for(3, &[]);
    let n = 100_000;
    let mut counts = [0usize; 3];
    for _ in 0..n {
        let mut state = gridworld.state_index(5, 5);
        gridworld
            .step(&mut state, &Gridworld::NORTH, &mut rng)
            .unwrap();
        let i = [
            gridworld.state_index(5, 6),
            gridworld.state_index(4, 5),
            gridworld.state_index(6, 5),
        ]
        .iter()
        .position(|&s| s == state)
        .expect("north from (5,5) reaches (5,6), (4,5) or (6,5)");
        counts[i] += 1;
    }
    for (count, p) in counts.into_iter().zip([0.9, 0.05, 0.05]) {
        let sd = (n as f64 * p * (1.0 - p)).sqrt();
        assert!((count as f64 - n as f64 * p).abs() < 5.0 * sd, "{counts:?}");
    }
}

#[test]
fn random_numbers_are_consumed_as_documented() {
    // The deterministic gridworld consumes none; the stochastic one one f64 per step.
    let deterministic = Gridworld::deterministic();
    let stochastic = Gridworld::stochastic();
    let mut rng = rng_for(9, &[]);
    let mut copy = rng.clone();
    let mut state = deterministic.reset(&mut rng);
    deterministic
        .step(&mut state, &Gridworld::EAST, &mut rng)
        .unwrap();
    assert_eq!(rng.random::<u64>(), copy.random::<u64>());

    let mut state = stochastic.reset(&mut rng);
    stochastic
        .step(&mut state, &Gridworld::EAST, &mut rng)
        .unwrap();
    let _: f64 = copy.random();
    assert_eq!(rng.random::<u64>(), copy.random::<u64>());
}

#[test]
fn values_are_zero_with_no_steps_left_and_at_the_terminal_state() {
    let values = Gridworld::deterministic()
        .evaluate_policy(&UNIFORM)
        .unwrap();
    assert_eq!(values.horizon(), 100);
    assert!(values.state_values(0).iter().all(|&v| v == 0.0));
    assert!(values.action_values(0).iter().all(|&q| q == 0.0));
    for k in 0..=100 {
        assert_eq!(values.state_value(&15, k), 0.0);
        assert_eq!(values.action_value(&15, &2, k), 0.0);
    }
    assert_eq!(values.value(), values.state_value(&0, 100));
}

#[test]
fn out_of_range_actions_are_invalid() {
    let gridworld = Gridworld::deterministic();
    let mut state = 0;
    let error = gridworld
        .step(&mut state, &4, &mut rng_for(0, &[]))
        .unwrap_err();
    assert!(
        matches!(error, ope_core::Error::InvalidAction { .. }),
        "{error}"
    );
    assert_eq!(state, 0);
}

#[test]
fn bad_configurations_are_errors() {
    let bad = |edit: fn(&mut GridworldConfig)| {
        let mut config = GridworldConfig::stochastic();
        edit(&mut config);
        match Gridworld::new(config) {
            Err(Error::InvalidParameter { name, .. }) => name,
            other => panic!("expected an invalid parameter, got {other:?}"),
        }
    };
    assert_eq!(bad(|c| c.slip = -0.1), "slip");
    assert_eq!(bad(|c| c.slip = 1.5), "slip");
    assert_eq!(bad(|c| c.slip = f64::NAN), "slip");
    assert_eq!(bad(|c| c.horizon = 0), "horizon");
    assert_eq!(bad(|c| c.width = 0), "width");
    assert_eq!(bad(|c| c.terminal = (10, 9)), "terminal");
    assert_eq!(bad(|c| c.start = (9, 9)), "start");
    assert_eq!(bad(|c| c.reward_cells.push(((1, 1), 3.0))), "reward_cells");
    assert_eq!(bad(|c| c.reward_cells.push(((0, 10), 3.0))), "reward_cells");
    assert_eq!(bad(|c| c.default_reward = f64::INFINITY), "default_reward");
    assert_eq!(bad(|c| c.discount = 1.5), "discount");
    let message = Gridworld::new(GridworldConfig {
        slip: 2.0,
        ..GridworldConfig::stochastic()
    })
    .unwrap_err()
    .to_string();
    assert_eq!(
        message,
        "invalid gridworld parameter `slip`: must be a probability in [0, 1], got 2"
    );
}

#[test]
fn a_full_slip_is_valid_and_never_moves_the_intended_way() {
    let gridworld = Gridworld::new(GridworldConfig {
        slip: 1.0,
        ..GridworldConfig::stochastic()
    })
    .unwrap();
    let s = |x, y| gridworld.state_index(x, y);
    assert_eq!(
        gridworld.mdp().outcomes(s(5, 5), Gridworld::NORTH),
        [
            Outcome::new(s(4, 5), 0.5, -1.0),
            Outcome::new(s(6, 5), 0.5, -1.0)
        ]
    );
}
