//! The numeric kernels of the Gaussian MLP: a fast, accurate tanh and the dense-layer products.
//!
//! Matrices are row-major slices. A layer's weights are stored input-major, `weights[i·out + j]`
//! connecting input `i` to output `j`, so the forward product is a sequence of contiguous axpy
//! updates the compiler vectorises without reordering any sum.
//!
//! The loops are register-blocked and run under run-time SIMD dispatch (pulp) without fused
//! multiply-add, in a fixed order of operations: every row of a batch gets bit-identical
//! results whatever the batch size and grouping, and on every x86-64 CPU, because results must
//! not depend on how work is split over threads or on the machine.

const LOG2_E: f64 = std::f64::consts::LOG2_E;
// Cody–Waite split of ln 2 (fdlibm): LN2_HI has trailing zero bits, so k · LN2_HI is exact for
// the |k| ≤ 58 used here.
const LN2_HI: f64 = f64::from_bits(0x3fe6_2e42_fee0_0000); // 6.93147180369123816490e-01
const LN2_LO: f64 = f64::from_bits(0x3dea_39ef_3579_3c76); // 1.90821492927058770002e-10
// 1.5 · 2^52: adding it rounds a number of magnitude < 2^51 to the nearest integer, which then
// sits in the low bits of the sum's representation.
const ROUND_MAGIC: f64 = 6_755_399_441_055_744.0;
// tanh(20) rounds to 1 in f64 (1 − tanh 20 ≈ 8.5e-18 < ulp(1)/2), so 2|x| is clamped to 40.
const MAX_TWICE_ABS: f64 = 40.0;

/// tanh(x), to within 4 ulp of the standard library's (checked over a dense grid), in
/// branch-free arithmetic that the compiler vectorises: the Gaussian MLP's hidden layers use it,
/// because `f64::tanh` over a batch costs more than the matrix products.
///
/// tanh|x| = u / (u + 2) with u = expm1(2|x|); expm1 is computed by the usual reduction
/// 2|x| = k ln 2 + r, |r| ≤ ln 2 / 2, a degree-13 Taylor polynomial for expm1(r) (truncation
/// below 1.2e-17 relative) and u = 2^k expm1(r) + (2^k − 1). NaN propagates.
#[inline(always)]
fn tanh(x: f64) -> f64 {
    let y = 2.0 * x.abs();
    let y = if y > MAX_TWICE_ABS { MAX_TWICE_ABS } else { y };
    let t = y * LOG2_E + ROUND_MAGIC;
    let k = t - ROUND_MAGIC;
    let r = (y - k * LN2_HI) - k * LN2_LO;
    // expm1(r) = r (1 + r/2 (1 + r/3 (1 + ... (1 + r/13)))), written with the 1/n! coefficients.
    const C: [f64; 12] = [
        1.0 / 2.0,
        1.0 / 6.0,
        1.0 / 24.0,
        1.0 / 120.0,
        1.0 / 720.0,
        1.0 / 5040.0,
        1.0 / 40320.0,
        1.0 / 362_880.0,
        1.0 / 3_628_800.0,
        1.0 / 39_916_800.0,
        1.0 / 479_001_600.0,
        1.0 / 6_227_020_800.0,
    ];
    let mut p = C[11];
    for &c in C[..11].iter().rev() {
        p = p * r + c;
    }
    let expm1_r = r * (p * r + 1.0);
    // 2^k from the integer k in the low bits of t: its exponent field is k + 1023.
    let scale = f64::from_bits(t.to_bits().wrapping_add(1023) << 52);
    let u = scale * expm1_r + (scale - 1.0);
    (u / (u + 2.0)).copysign(x)
}

/// Runs `op` compiled for the widest SIMD instruction set the CPU has (AVX-512 or AVX2 on most
/// x86-64 machines, SSE2 otherwise), passing it the width of a vector register in bytes (64,
/// 32 or 16) so that it can choose how many independent accumulators to keep. The loops run
/// here use no fused multiply-add and no reordering, so their results are the same bits
/// whatever the instruction set.
#[inline(always)]
fn with_simd<R>(op: impl FnOnce(usize) -> R) -> R {
    pulp::Arch::new().dispatch(WithWidth(op))
}

/// Adapts a closure taking the register width to pulp's [`pulp::WithSimd`].
struct WithWidth<F>(F);

impl<R, F: FnOnce(usize) -> R> pulp::WithSimd for WithWidth<F> {
    type Output = R;

    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _simd: S) -> R {
        (self.0)(std::mem::size_of::<S::f64s>())
    }
}

/// Applies [`tanh`] to every value in place, compiled for the widest SIMD instruction set the
/// CPU has: what the Gaussian MLP's hidden layers run.
pub(crate) fn tanh_in_place(values: &mut [f64]) {
    with_simd(
        #[inline(always)]
        |_| {
            for v in values {
                *v = tanh(*v);
            }
        },
    )
}

/// delta\[i\] *= 1 − a\[i\]², the derivative of tanh at the pre-activation whose tanh is a\[i\].
pub(crate) fn times_tanh_derivative(delta: &mut [f64], activations: &[f64]) {
    with_simd(
        #[inline(always)]
        |_| {
            for (d, &a) in delta.iter_mut().zip(activations) {
                *d *= 1.0 - a * a;
            }
        },
    )
}

/// output (n × out) = input (n × in) · weights (in × out) + bias, row by row.
pub(crate) fn dense_forward(
    input: &[f64],
    n: usize,
    weights: &[f64],
    bias: &[f64],
    output: &mut [f64],
) {
    let d_out = bias.len();
    let d_in = weights.len() / d_out;
    debug_assert_eq!(input.len(), n * d_in);
    debug_assert_eq!(output.len(), n * d_out);
    // The accumulators start from the bias in registers: the same sums as copying the bias
    // into each row first, without a call to memmove per row.
    with_simd(
        #[inline(always)]
        |width| {
            accumulate_rows(
                width,
                input,
                d_in,
                weights,
                d_out,
                output,
                Start::Bias(bias),
            )
        },
    )
}

/// output (n × d_out) += input (n × in) · weights (in × d_out).
pub(crate) fn dense_accumulate(
    input: &[f64],
    n: usize,
    weights: &[f64],
    d_out: usize,
    output: &mut [f64],
) {
    let d_in = weights.len() / d_out;
    debug_assert_eq!(input.len(), n * d_in);
    debug_assert_eq!(output.len(), n * d_out);
    with_simd(
        #[inline(always)]
        |width| accumulate_rows(width, input, d_in, weights, d_out, output, Start::Output),
    )
}

/// What the portable kernels' accumulators start from, for each output row.
#[derive(Clone, Copy)]
enum Start<'a> {
    /// The output's current values (y += x · W).
    Output,
    /// Zero (y = x · W).
    Zero,
    /// The bias (y = b + x · W).
    Bias(&'a [f64]),
}

impl Start<'_> {
    #[inline(always)]
    fn value(self, output: &[f64], j: usize) -> f64 {
        match self {
            Start::Output => output[j],
            Start::Zero => 0.0,
            Start::Bias(bias) => bias[j],
        }
    }
}

/// Columns per register block of the portable kernels: 16 f64 accumulators, four AVX2 or
/// eight SSE2 registers.
const BLOCK: usize = 16;

/// Rows per tile of the portable outer-product kernel: the tile's inputs and upstream
/// gradients stay in L1 while every weight's gradient is updated over its rows.
const ROW_TILE: usize = 16;

/// output (n × d_out) = start + input (n × d_in) · weights (d_in × d_out), each output element
/// accumulated from its start over i = 0, 1, …, d_in − 1 in order, so the bits depend neither
/// on the blocking nor on the number of rows. `width` is the vector register width in bytes:
/// a block of [`BLOCK`] columns of 4 rows (AVX-512), 2 rows (AVX2) or 1 row (SSE2) stays in
/// registers over the whole sum, enough independent accumulators to hide the latency of the
/// additions; the remaining columns are done four rows at a time.
#[inline(always)]
fn accumulate_rows(
    width: usize,
    input: &[f64],
    d_in: usize,
    weights: &[f64],
    d_out: usize,
    output: &mut [f64],
    start: Start<'_>,
) {
    let n = output.len() / d_out;
    let done = match width {
        64.. => accumulate_row_blocks::<4>(input, d_in, weights, d_out, output, start),
        32.. => accumulate_row_blocks::<2>(input, d_in, weights, d_out, output, start),
        _ => 0,
    };
    accumulate_row_blocks::<1>(
        &input[done * d_in..],
        d_in,
        weights,
        d_out,
        &mut output[done * d_out..],
        start,
    );
    let full = d_out / BLOCK * BLOCK;
    if full == d_out {
        return;
    }
    let mut rows = input.chunks_exact(d_in).zip(output.chunks_exact_mut(d_out));
    while let (Some((x0, y0)), Some((x1, y1)), Some((x2, y2)), Some((x3, y3))) =
        (rows.next(), rows.next(), rows.next(), rows.next())
    {
        for j in full..d_out {
            let mut acc = [
                start.value(y0, j),
                start.value(y1, j),
                start.value(y2, j),
                start.value(y3, j),
            ];
            for i in 0..d_in {
                let w = weights[i * d_out + j];
                acc[0] += x0[i] * w;
                acc[1] += x1[i] * w;
                acc[2] += x2[i] * w;
                acc[3] += x3[i] * w;
            }
            [y0[j], y1[j], y2[j], y3[j]] = acc;
        }
    }
    // The last n mod 4 rows (the iterator stopped at the first missing one, so recompute).
    for r in n / 4 * 4..n {
        let (x, y) = (
            &input[r * d_in..(r + 1) * d_in],
            &mut output[r * d_out..(r + 1) * d_out],
        );
        for j in full..d_out {
            let mut acc = start.value(y, j);
            for (i, &xi) in x.iter().enumerate() {
                acc += xi * weights[i * d_out + j];
            }
            y[j] = acc;
        }
    }
}

/// The full column blocks of [`accumulate_rows`] for as many whole groups of `R` rows as there
/// are; returns the number of rows done.
#[inline(always)]
fn accumulate_row_blocks<const R: usize>(
    input: &[f64],
    d_in: usize,
    weights: &[f64],
    d_out: usize,
    output: &mut [f64],
    start: Start<'_>,
) -> usize {
    let full = d_out / BLOCK * BLOCK;
    let groups = input
        .chunks_exact(R * d_in)
        .zip(output.chunks_exact_mut(R * d_out));
    let n_groups = groups.len();
    if full == 0 {
        return n_groups * R;
    }
    for (x, y) in groups {
        for j0 in (0..full).step_by(BLOCK) {
            let mut acc = [[0.0; BLOCK]; R];
            for (q, acc_row) in acc.iter_mut().enumerate() {
                for (k, a) in acc_row.iter_mut().enumerate() {
                    *a = start.value(&y[q * d_out..], j0 + k);
                }
            }
            for (i, w_row) in weights.chunks_exact(d_out).enumerate() {
                let w = &w_row[j0..j0 + BLOCK];
                for (q, acc_row) in acc.iter_mut().enumerate() {
                    let xi = x[q * d_in + i];
                    for (a, &wk) in acc_row.iter_mut().zip(w) {
                        *a += xi * wk;
                    }
                }
            }
            for (q, acc_row) in acc.iter().enumerate() {
                y[q * d_out + j0..q * d_out + j0 + BLOCK].copy_from_slice(acc_row);
            }
        }
    }
    n_groups * R
}

/// The backward pass of a dense layer for a batch whose upstream gradient with respect to the
/// outputs is `delta` (n × out): adds inputᵀ · delta to `grad_weights` (in × out) and the column
/// sums of `delta` to `grad_bias`; if `delta_input` is given, writes delta · weightsᵀ (n × in)
/// into it. The weights come transposed (out × in), which makes delta · weightsᵀ contiguous
/// row updates.
pub(crate) fn dense_backward(
    input: &[f64],
    n: usize,
    weights_transposed: &[f64],
    delta: &[f64],
    grad_weights: &mut [f64],
    grad_bias: &mut [f64],
    delta_input: Option<&mut [f64]>,
) {
    let d_out = grad_bias.len();
    let d_in = weights_transposed.len() / d_out;
    debug_assert_eq!(input.len(), n * d_in);
    debug_assert_eq!(delta.len(), n * d_out);
    with_simd(
        #[inline(always)]
        |width| {
            add_column_sums(delta, grad_bias);
            accumulate_outer_products(width, input, d_in, delta, d_out, grad_weights);
            if let Some(delta_input) = delta_input {
                accumulate_rows(
                    width,
                    delta,
                    d_out,
                    weights_transposed,
                    d_in,
                    delta_input,
                    Start::Zero,
                );
            }
        },
    )
}

/// sums (d) += the column sums of `rows` (n × d), each column summed over the rows in order.
#[inline(always)]
fn add_column_sums(rows: &[f64], sums: &mut [f64]) {
    for row in rows.chunks_exact(sums.len()) {
        for (g, &d) in sums.iter_mut().zip(row) {
            *g += d;
        }
    }
}

/// grad (d_in × d_out) += Σ_r input_rᵀ delta_r, each element accumulated over the rows
/// r = 0, 1, …, n − 1 in order: the same bits as adding the rows' outer products one call at
/// a time. Rows are taken [`ROW_TILE`] at a time; within a tile, a block of [`BLOCK`] columns of
/// 4 (AVX-512), 2 (AVX2) or 1 (SSE2) gradient rows stays in registers.
#[inline(always)]
fn accumulate_outer_products(
    width: usize,
    input: &[f64],
    d_in: usize,
    delta: &[f64],
    d_out: usize,
    grad: &mut [f64],
) {
    let full = d_out / BLOCK * BLOCK;
    for (x_tile, d_tile) in input
        .chunks(ROW_TILE * d_in)
        .zip(delta.chunks(ROW_TILE * d_out))
    {
        if full > 0 {
            let done = match width {
                64.. => outer_product_blocks::<4>(x_tile, d_in, d_tile, d_out, grad, 0),
                32.. => outer_product_blocks::<2>(x_tile, d_in, d_tile, d_out, grad, 0),
                _ => 0,
            };
            outer_product_blocks::<1>(x_tile, d_in, d_tile, d_out, grad, done);
        }
        if full == d_out {
            continue;
        }
        // Remaining columns (the output layer's single column, for one): row by row, so that
        // for one column the update runs over contiguous inputs and gradient entries.
        for (x, d) in x_tile.chunks_exact(d_in).zip(d_tile.chunks_exact(d_out)) {
            if d_out == 1 {
                let dj = d[0];
                for (g, &xi) in grad.iter_mut().zip(x) {
                    *g += xi * dj;
                }
            } else {
                for (&xi, g_row) in x.iter().zip(grad.chunks_exact_mut(d_out)) {
                    for (g, &dj) in g_row[full..].iter_mut().zip(&d[full..]) {
                        *g += xi * dj;
                    }
                }
            }
        }
    }
}

/// The full column blocks of [`accumulate_outer_products`] over one tile of rows, for the
/// gradient rows `first..` in whole groups of `R`; returns the first gradient row not done.
#[inline(always)]
fn outer_product_blocks<const R: usize>(
    x_tile: &[f64],
    d_in: usize,
    d_tile: &[f64],
    d_out: usize,
    grad: &mut [f64],
    first: usize,
) -> usize {
    let full = d_out / BLOCK * BLOCK;
    let n_groups = (d_in - first) / R;
    for group in 0..n_groups {
        let i0 = first + group * R;
        let g = &mut grad[i0 * d_out..(i0 + R) * d_out];
        for j0 in (0..full).step_by(BLOCK) {
            let mut acc = [[0.0; BLOCK]; R];
            for (q, acc_row) in acc.iter_mut().enumerate() {
                acc_row.copy_from_slice(&g[q * d_out + j0..q * d_out + j0 + BLOCK]);
            }
            for (x, d) in x_tile.chunks_exact(d_in).zip(d_tile.chunks_exact(d_out)) {
                let d = &d[j0..j0 + BLOCK];
                for (q, acc_row) in acc.iter_mut().enumerate() {
                    let xi = x[i0 + q];
                    for (a, &dj) in acc_row.iter_mut().zip(d) {
                        *a += xi * dj;
                    }
                }
            }
            for (q, acc_row) in acc.iter().enumerate() {
                g[q * d_out + j0..q * d_out + j0 + BLOCK].copy_from_slice(acc_row);
            }
        }
    }
    first + n_groups * R
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The fast tanh agrees with the standard library's to a few ulp over a dense grid that
    /// covers the reduction's branch points, tiny and huge arguments and both signs.
    #[test]
    fn fast_tanh_matches_std_to_a_few_ulp() {
        let mut worst = 0.0f64;
        let mut check = |x: f64| {
            let (fast, exact) = (tanh(x), x.tanh());
            let ulp = f64::EPSILON * exact.abs().max(f64::MIN_POSITIVE);
            let err = (fast - exact).abs() / ulp;
            worst = worst.max(err);
            assert!(err <= 4.0, "tanh({x:e}) = {fast:e}, std gives {exact:e}");
        };
        for i in -200_000..=200_000 {
            check(i as f64 * 1e-4); // [-20, 20] in steps of 1e-4
        }
        for e in -320..3 {
            check(10f64.powi(e));
            check(-10f64.powi(e));
        }
        for x in [
            0.0,
            -0.0,
            19.0,
            19.5,
            20.0,
            25.0,
            1e300,
            f64::MAX,
            f64::INFINITY,
        ] {
            check(x);
            check(-x);
        }
        assert!(tanh(f64::NAN).is_nan());
        assert!(tanh(-0.0).is_sign_negative());
        assert!(worst <= 4.0);
    }

    /// On inputs that are small integers divided by 8 every product and sum is exact, so each
    /// kernel must equal the textbook sum entry by entry, whatever its blocking and order.
    #[test]
    fn kernels_equal_the_textbook_sums_on_exact_arithmetic() {
        // Shapes that exercise the register blocks, the column tail, the 4-row groups and the
        // leftover rows.
        for (n, d_in, d_out) in [(13, 5, 7), (13, 6, 35), (3, 4, 16), (9, 32, 1)] {
            check_against_textbook_sums(n, d_in, d_out);
        }
    }

    /// The portable kernels give the same bits whichever instruction set pulp dispatches to,
    /// and whichever row blocking the register width selects (1 row of 16 columns for SSE2, 2
    /// for AVX2, 4 for AVX-512): the loops are run here under pulp's scalar fallback with every
    /// blocking, under the dispatched level, and, where the CPU has them, under AVX2+FMA
    /// (x86-64-v3) and AVX-512 (x86-64-v4). Rust never contracts `a * b + c` into a fused
    /// multiply-add and the loops vectorise across independent outputs only, so no sum is
    /// reordered; this test checks that on inputs whose products and sums all round.
    #[test]
    fn portable_kernels_do_not_depend_on_the_instruction_set() {
        use pulp::Simd;
        let mut scalar = IsaJob::new();
        pulp::Scalar::new().vectorize(
            #[inline(always)]
            || scalar.run(8),
        );
        for width in [32, 64] {
            let mut job = IsaJob::new();
            pulp::Scalar::new().vectorize(
                #[inline(always)]
                || job.run(width),
            );
            assert_eq!(
                scalar, job,
                "the blocking for {width}-byte registers differs"
            );
        }
        let mut job = IsaJob::new();
        with_simd(
            #[inline(always)]
            |width| job.run(width),
        );
        assert_eq!(scalar, job, "pulp's dispatched level differs from scalar");
        #[cfg(target_arch = "x86_64")]
        if let Some(v3) = pulp::x86::V3::try_new() {
            let mut job = IsaJob::new();
            v3.vectorize(
                #[inline(always)]
                || job.run(32),
            );
            assert_eq!(scalar, job, "AVX2+FMA differs from scalar");
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(v4) = pulp::x86::V4::try_new() {
            let mut job = IsaJob::new();
            v4.vectorize(
                #[inline(always)]
                || job.run(64),
            );
            assert_eq!(scalar, job, "AVX-512 differs from scalar");
        }
    }

    /// The buffers of the instruction-set test; `run` is inlined into each dispatch so that
    /// its loops are compiled for that instruction set.
    #[derive(Debug, Clone, PartialEq)]
    struct IsaJob {
        input: Vec<f64>,
        weights: Vec<f64>,
        delta: Vec<f64>,
        output: Vec<f64>,
        grad: Vec<f64>,
        activations: Vec<f64>,
    }

    impl IsaJob {
        const N: usize = 13;
        const D_IN: usize = 35;
        const D_OUT: usize = 37;

        fn new() -> Self {
            // Irrational-looking values: every product and sum rounds.
            let value = |i: usize| ((i as f64 + 0.5) * 0.618_033_988_749_895).sin() * 1.7;
            let (n, d_in, d_out) = (Self::N, Self::D_IN, Self::D_OUT);
            Self {
                input: (0..n * d_in).map(value).collect(),
                weights: (0..d_in * d_out).map(|i| value(i + 1000)).collect(),
                delta: (0..n * d_out).map(|i| value(i + 5000)).collect(),
                output: vec![0.25; n * d_out],
                grad: vec![0.5; d_in * d_out],
                activations: (0..n * d_out).map(|i| value(i + 9000) * 12.0).collect(),
            }
        }

        #[inline(always)]
        fn run(&mut self, width: usize) {
            let (d_in, d_out) = (Self::D_IN, Self::D_OUT);
            accumulate_rows(
                width,
                &self.input,
                d_in,
                &self.weights,
                d_out,
                &mut self.output,
                Start::Output,
            );
            accumulate_outer_products(width, &self.input, d_in, &self.delta, d_out, &mut self.grad);
            for a in self.activations.iter_mut() {
                *a = tanh(*a);
            }
        }
    }

    fn check_against_textbook_sums(n: usize, d_in: usize, d_out: usize) {
        let value = |i: usize| ((i * 7919) % 17) as f64 / 8.0 - 1.0;
        let input: Vec<f64> = (0..n * d_in).map(value).collect();
        let weights: Vec<f64> = (0..d_in * d_out).map(|i| value(i + 3)).collect();
        let bias: Vec<f64> = (0..d_out).map(|i| value(i + 5)).collect();
        let delta: Vec<f64> = (0..n * d_out).map(|i| value(i + 11)).collect();
        let mut transposed = vec![0.0; d_in * d_out];
        for i in 0..d_in {
            for j in 0..d_out {
                transposed[j * d_in + i] = weights[i * d_out + j];
            }
        }
        let mut output = vec![0.0; n * d_out];
        dense_forward(&input, n, &weights, &bias, &mut output);
        let mut accumulated = vec![0.25; n * d_out];
        dense_accumulate(&input, n, &weights, d_out, &mut accumulated);
        let mut grad_w = vec![0.5; d_in * d_out];
        let mut grad_b = vec![0.25; d_out];
        let mut delta_in = vec![0.0; n * d_in];
        dense_backward(
            &input,
            n,
            &transposed,
            &delta,
            &mut grad_w,
            &mut grad_b,
            Some(&mut delta_in),
        );
        let shape = format!("n {n}, d_in {d_in}, d_out {d_out}");
        for r in 0..n {
            for j in 0..d_out {
                let product: f64 = (0..d_in)
                    .map(|k| input[r * d_in + k] * weights[k * d_out + j])
                    .sum();
                assert_eq!(output[r * d_out + j], bias[j] + product, "{shape}");
                assert_eq!(accumulated[r * d_out + j], 0.25 + product, "{shape}");
            }
            for i in 0..d_in {
                let back: f64 = (0..d_out)
                    .map(|k| delta[r * d_out + k] * weights[i * d_out + k])
                    .sum();
                assert_eq!(delta_in[r * d_in + i], back, "{shape}");
            }
        }
        for j in 0..d_out {
            let column: f64 = (0..n).map(|q| delta[q * d_out + j]).sum();
            assert_eq!(grad_b[j], 0.25 + column, "{shape}");
            for i in 0..d_in {
                let outer: f64 = (0..n)
                    .map(|q| input[q * d_in + i] * delta[q * d_out + j])
                    .sum();
                assert_eq!(grad_w[i * d_out + j], 0.5 + outer, "{shape}");
            }
        }
    }
}
