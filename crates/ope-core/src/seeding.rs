//! Seeding in one place: every unit of work (a trajectory, a trial) gets its own generator,
//! derived from a run seed and the unit's coordinates, so results do not depend on how work is
//! scheduled over threads.

use rand::SeedableRng;

/// The random number generator used throughout the workspace: ChaCha with 8 rounds, fast, with
/// reproducible output across platforms.
pub type SeedRng = rand_chacha::ChaCha8Rng;

/// One step of SplitMix64, a bijective mixer with good avalanche.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A seed for the unit of work at `path` (for example `[trial, iteration, trajectory]`) within
/// the run seeded by `seed`. Distinct paths give unrelated seeds; the same path always gives the
/// same seed.
///
/// ```
/// use ope_core::seeding::derive_seed;
/// assert_eq!(derive_seed(1, &[2, 3]), derive_seed(1, &[2, 3]));
/// assert_ne!(derive_seed(1, &[2, 3]), derive_seed(1, &[3, 2]));
/// ```
pub fn derive_seed(seed: u64, path: &[u64]) -> u64 {
    let mut state = splitmix64(seed);
    for &coordinate in path {
        state = splitmix64(state ^ splitmix64(coordinate.wrapping_add(0x632b_e59b_d9b4_e019)));
    }
    state
}

/// The generator for the unit of work at `path` within the run seeded by `seed`.
pub fn rng_for(seed: u64, path: &[u64]) -> SeedRng {
    SeedRng::seed_from_u64(derive_seed(seed, path))
}
