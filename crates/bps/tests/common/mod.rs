//! Problems shared by the integration tests of this crate.

use ope_envs::{Outcome, TabularMdp};

/// gymnasium's FrozenLake-v1 with its default 4x4 map SFFF/FHFH/FFFH/HFFG and
/// `is_slippery=True`: state row·4 + column, actions left, down, right, up; each goes the
/// intended way or to either perpendicular direction with probability 1/3 each (a move off the
/// grid stays); entering G pays 1; holes and G end the episode; `gymnasium.make` caps an
/// episode at 100 steps.
pub(crate) fn frozen_lake() -> TabularMdp {
    const MAP: [&[u8; 4]; 4] = [b"SFFF", b"FHFH", b"FFFH", b"HFFG"];
    let cell = |s: usize| MAP[s / 4][s % 4];
    let mut builder = TabularMdp::builder(16, 4);
    builder.horizon(100).start_state(0);
    for s in 0..16 {
        if matches!(cell(s), b'H' | b'G') {
            builder.terminal(s);
            continue;
        }
        let (row, column) = (s / 4, s % 4);
        for action in 0..4 {
            for direction in [(action + 3) % 4, action, (action + 1) % 4] {
                let (r, c) = match direction {
                    0 => (row, column.saturating_sub(1)),
                    1 => ((row + 1).min(3), column),
                    2 => (row, (column + 1).min(3)),
                    _ => (row.saturating_sub(1), column),
                };
                let next = 4 * r + c;
                let reward = if cell(next) == b'G' { 1.0 } else { 0.0 };
                builder.outcome(s, action, Outcome::new(next, 1.0 / 3.0, reward));
            }
        }
    }
    builder.build().unwrap()
}

/// Q*(s, a) of `mdp` with discount γ, by value iteration to a fixed point (the infinite-horizon
/// values a user would compute for FrozenLake).
pub(crate) fn optimal_action_values(mdp: &TabularMdp, gamma: f64) -> Vec<f64> {
    let (n_states, n_actions) = (mdp.n_states(), mdp.n_actions());
    let mut values = vec![0.0; n_states];
    let mut q = vec![0.0; n_states * n_actions];
    loop {
        for s in (0..n_states).filter(|&s| !mdp.is_terminal(s)) {
            for a in 0..n_actions {
                q[s * n_actions + a] = mdp
                    .outcomes(s, a)
                    .iter()
                    .map(|o| o.probability * (o.reward + gamma * values[o.next_state]))
                    .sum();
            }
        }
        let mut change: f64 = 0.0;
        for s in (0..n_states).filter(|&s| !mdp.is_terminal(s)) {
            let best = q[s * n_actions..(s + 1) * n_actions]
                .iter()
                .copied()
                .fold(f64::NEG_INFINITY, f64::max);
            change = change.max((best - values[s]).abs());
            values[s] = best;
        }
        if change < 1e-13 {
            return q;
        }
    }
}
