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

/// A uniform index in `0..n`, drawn exactly as `rng.random_range(0..n)` draws it (rand 0.10's
/// Canon's method on 32-bit words for n ≤ 2³²: one word, and a second one only when the first
/// falls in the biased zone), written out so that a bootstrap's inner loop inlines it; larger n
/// calls `random_range`. The same generator gives the same indices either way, so a bootstrap
/// interval does not change.
///
/// ```
/// use ope_core::seeding::{index_below, rng_for};
/// use rand::RngExt;
/// let (mut a, mut b) = (rng_for(1, &[]), rng_for(1, &[]));
/// for n in [1, 7, 100, 1 << 31] {
///     assert_eq!(index_below(&mut a, n), b.random_range(0..n));
/// }
/// ```
///
/// # Panics
/// If `n` is 0.
#[inline(always)]
pub fn index_below<R: rand::Rng + ?Sized>(rng: &mut R, n: usize) -> usize {
    use rand::RngExt;
    assert!(n > 0, "index_below needs a non-empty range");
    let Ok(range) = u32::try_from(n) else {
        return rng.random_range(0..n);
    };
    let wide = u64::from(rng.next_u32()) * u64::from(range);
    let (mut index, low) = ((wide >> 32) as u32, wide as u32);
    if low > range.wrapping_neg() {
        let next = ((u64::from(rng.next_u32()) * u64::from(range)) >> 32) as u32;
        index += u32::from(low.checked_add(next).is_none());
    }
    index as usize
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, RngExt};

    #[test]
    fn index_below_draws_what_random_range_draws() {
        // Ranges from 1 to past 2³², small ones (the biased zone is rare) and ones near 2³²
        // (where the second word is drawn often), each over many draws from one generator.
        let ranges = [
            1,
            2,
            3,
            7,
            100,
            1_000,
            65_537,
            (1 << 31) + 1,
            u32::MAX as usize - 1,
            u32::MAX as usize,
            u32::MAX as usize + 1,
            1 << 40,
        ];
        for (r, &n) in ranges.iter().enumerate() {
            let (mut a, mut b) = (rng_for(7, &[r as u64]), rng_for(7, &[r as u64]));
            for _ in 0..20_000 {
                assert_eq!(index_below(&mut a, n), b.random_range(0..n), "n = {n}");
            }
            // And the two generators are in the same place afterwards.
            assert_eq!(a.next_u64(), b.next_u64());
        }
    }
}
