//! The vectorised kernels of the regression models and their SIMD dispatch: √2·cos over a
//! slice of arguments in branch-free arithmetic that the compiler vectorises, for the random
//! Fourier features, whose cosines dominated the cost of the value models when computed one
//! `libm::cos` call at a time.
//!
//! The bits are a function of the argument alone: the same on every x86-64 CPU and under every
//! instruction set pulp dispatches to (Rust never fuses `a * b + c`, and the loops vectorise
//! across independent elements only), and the same whether an argument is computed in a batch
//! or alone.

use std::f64::consts::SQRT_2;

/// 2/π.
const TWO_OVER_PI: f64 = std::f64::consts::FRAC_2_PI;
// π/2 in three parts (fdlibm's pio2_1, pio2_2, pio2_2t): the first two have 33 significant
// bits, so k·PIO2_1 and k·PIO2_2 are exact for |k| < 2^20.
const PIO2_1: f64 = f64::from_bits(0x3ff9_21fb_5440_0000); // 1.57079632673412561417e+00
const PIO2_2: f64 = f64::from_bits(0x3dd0_b461_1a60_0000); // 6.07710050630396597660e-11
const PIO2_2T: f64 = f64::from_bits(0x3ba3_198a_2e03_7073); // 2.02226624879595063154e-21
// 1.5 · 2^52: adding it rounds a number of magnitude < 2^51 to the nearest integer, which then
// sits in the low bits of the sum's representation.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;
/// Arguments up to this size take the fast reduction (|k| < 2^20); larger ones, which the
/// features meet only for observations far outside the data, take `libm::cos`.
const FAST_LIMIT: f64 = 1.0e6;

// fdlibm's __kernel_sin and __kernel_cos on [−π/4, π/4], bit for bit.
const S1: f64 = f64::from_bits(0xbfc5_5555_5555_5549); // -0.16666666666666632
const S2: f64 = f64::from_bits(0x3f81_1111_1110_f8a6); // 0.00833333333332249
const S3: f64 = f64::from_bits(0xbf2a_01a0_19c1_61d5); // -0.0001984126982985795
const S4: f64 = f64::from_bits(0x3ec7_1de3_57b1_fe7d); // 2.7557313707070068e-06
const S5: f64 = f64::from_bits(0xbe5a_e5e6_8a2b_9ceb); // -2.5050760253406863e-08
const S6: f64 = f64::from_bits(0x3de5_d93a_5acf_d57c); // 1.58969099521155e-10
const C1: f64 = f64::from_bits(0x3fa5_5555_5555_554c); // 0.0416666666666666
const C2: f64 = f64::from_bits(0xbf56_c16c_16c1_5177); // -0.001388888888887411
const C3: f64 = f64::from_bits(0x3efa_01a0_19cb_1590); // 2.480158728947673e-05
const C4: f64 = f64::from_bits(0xbe92_7e4f_809c_52ad); // -2.7557314351390663e-07
const C5: f64 = f64::from_bits(0x3e21_ee9e_bdb4_b1c4); // 2.087572321298175e-09
const C6: f64 = f64::from_bits(0xbda8_fae9_be88_38d4); // -1.1359647557788195e-11

/// cos(x) for |x| ≤ [`FAST_LIMIT`], within 2.3·10⁻¹⁶ of libm's: x = k·π/2 + r with
/// |r| ≤ π/4 (Cody–Waite reduction in three parts), then ±cos r or ±sin r by the quadrant k
/// mod 4, each by fdlibm's polynomial. Branch-free, so a loop over it vectorises.
#[inline(always)]
fn fast_cos(x: f64) -> f64 {
    let t = x * TWO_OVER_PI + ROUND_MAGIC;
    let k = t - ROUND_MAGIC;
    let r = ((x - k * PIO2_1) - k * PIO2_2) - k * PIO2_2T;
    let z = r * r;
    let sin = r + (z * r) * (S1 + z * (S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)))));
    let half = 0.5 * z;
    let w = 1.0 - half;
    let cos = w
        + (((1.0 - w) - half) + z * z * (C1 + z * (C2 + z * (C3 + z * (C4 + z * (C5 + z * C6))))));
    // cos x = cos r, −sin r, −cos r, sin r in quadrants 0, 1, 2, 3 (k's low bits).
    let quadrant = t.to_bits();
    let value = if quadrant & 1 == 0 { cos } else { sin };
    let negate = (quadrant.wrapping_add(1) & 2) << 62;
    f64::from_bits(value.to_bits() ^ negate)
}

/// √2·cos(x), the same bits for a given x on every path.
#[inline(always)]
fn feature(x: f64) -> f64 {
    let cos = if x.abs() <= FAST_LIMIT {
        fast_cos(x)
    } else {
        libm::cos(x)
    };
    SQRT_2 * cos
}

/// Replaces every x by √2·cos(x). Call it from code compiled for the wanted instruction set
/// (it is always inlined): a slice whose arguments are all within [`FAST_LIMIT`] runs the
/// branch-free loop, any other falls back element by element to the same function.
#[inline(always)]
pub(crate) fn sqrt2_cos_in_place(values: &mut [f64]) {
    // NaN fails the comparison and takes the branch-free loop, where it stays NaN. The test
    // does not stop early, so that it vectorises too.
    let any_large = values
        .iter()
        .fold(false, |any, x| any | (x.abs() > FAST_LIMIT));
    if !any_large {
        for x in values {
            *x = SQRT_2 * fast_cos(*x);
        }
    } else {
        for x in values {
            *x = feature(*x);
        }
    }
}

/// Runs `op` compiled for the widest SIMD instruction set the CPU has (AVX-512, AVX2 or SSE2 on
/// x86-64). The loops run here use no fused multiply-add and no reordering, so their results
/// are the same bits whatever the instruction set.
#[inline(always)]
pub(crate) fn with_simd<R>(op: impl FnOnce() -> R) -> R {
    pulp::Arch::new().dispatch(Vectorised(op))
}

/// Adapts a closure to pulp's [`pulp::WithSimd`].
struct Vectorised<F>(F);

impl<R, F: FnOnce() -> R> pulp::WithSimd for Vectorised<F> {
    type Output = R;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> R {
        (self.0)()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Within 2.3·10⁻¹⁶ (two ulp of numbers just below 1) of `libm::cos`, itself within an ulp
    /// of the exact value, over a dense grid of [−10⁴, 10⁴], at the multiples of π/4 where the
    /// reduction switches quadrant, and at large arguments up to the fast path's limit; beyond
    /// it the feature is libm's.
    #[test]
    fn fast_cosine_matches_libm() {
        let mut worst = 0.0f64;
        let mut check = |x: f64| {
            let exact = libm::cos(x);
            if x.abs() > FAST_LIMIT {
                assert_eq!(feature(x), SQRT_2 * exact);
                return;
            }
            let fast = fast_cos(x);
            assert_eq!(feature(x), SQRT_2 * fast);
            let error = (fast - exact).abs();
            worst = worst.max(error);
            assert!(
                error <= 2.3e-16,
                "cos({x:e}) = {fast:e}, libm gives {exact:e}"
            );
        };
        for i in -1_000_000..=1_000_000 {
            check(i as f64 * 1e-2);
        }
        for k in -4000..=4000 {
            let quarter = k as f64 * std::f64::consts::FRAC_PI_4;
            for x in [quarter, quarter.next_up(), quarter.next_down()] {
                check(x);
            }
        }
        for i in 0..100_000 {
            let x = (i as f64 * 0.618_033_988_749_895).fract() * FAST_LIMIT;
            check(x);
            check(-x);
        }
        for x in [0.0, -0.0, FAST_LIMIT, 1.5e6, 1e10, 1e300, f64::MAX] {
            check(x);
            check(-x);
        }
        assert!(worst <= 2.3e-16);
        let mut nan = [f64::NAN, f64::INFINITY];
        sqrt2_cos_in_place(&mut nan);
        assert!(nan.iter().all(|x| x.is_nan()));
    }

    /// The slice function gives the bits of the scalar one under every instruction set, and on
    /// the fast and the fallback path.
    #[test]
    fn slices_give_the_scalar_bits_under_every_instruction_set() {
        use pulp::Simd;
        let arguments: Vec<f64> = (0..203)
            .map(|i| ((i as f64 + 0.5) * 0.618_033_988_749_895).sin() * 40.0)
            .collect();
        let scalar: Vec<f64> = arguments.iter().map(|&x| feature(x)).collect();
        let mut with_large = arguments.clone();
        with_large[17] = 3e7;
        let scalar_large: Vec<f64> = with_large.iter().map(|&x| feature(x)).collect();
        let run = |values: &[f64]| {
            let mut out = values.to_vec();
            sqrt2_cos_in_place(&mut out);
            out
        };
        let mut results = vec![(
            pulp::Scalar::new().vectorize(
                #[inline(always)]
                || run(&arguments),
            ),
            pulp::Scalar::new().vectorize(
                #[inline(always)]
                || run(&with_large),
            ),
        )];
        results.push((
            with_simd(
                #[inline(always)]
                || run(&arguments),
            ),
            with_simd(
                #[inline(always)]
                || run(&with_large),
            ),
        ));
        #[cfg(target_arch = "x86_64")]
        if let Some(v3) = pulp::x86::V3::try_new() {
            results.push((
                v3.vectorize(
                    #[inline(always)]
                    || run(&arguments),
                ),
                v3.vectorize(
                    #[inline(always)]
                    || run(&with_large),
                ),
            ));
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(v4) = pulp::x86::V4::try_new() {
            results.push((
                v4.vectorize(
                    #[inline(always)]
                    || run(&arguments),
                ),
                v4.vectorize(
                    #[inline(always)]
                    || run(&with_large),
                ),
            ));
        }
        for (fast, large) in results {
            assert_eq!(fast, scalar);
            assert_eq!(large, scalar_large);
        }
    }
}
