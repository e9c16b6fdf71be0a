//! Conjugate gradient on a matrix-free operator: the solver of natural-gradient and
//! trust-region steps, F x = g with F given only as the product v ↦ F v. Plain loops summed in
//! index order, so the bits do not depend on the machine or the number of threads.

/// The dot product Σ_i a_i b_i, summed in index order.
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Conjugate gradient with its buffers kept between solves, so that a solver called every
/// iteration allocates only when the dimension grows.
///
/// [`solve`](ConjugateGradient::solve) approximately solves A x = b for a symmetric
/// positive-definite A given as `apply(v, out)`: out = A v, by at most `iterations` steps from
/// x = 0, stopping early once the squared residual ‖b − A x‖² falls below
/// `residual_tolerance` (rllab's `cg` uses 1e-10), or when a search direction has no positive
/// finite curvature (A is not positive definite along it, or overflowed). In exact arithmetic n
/// steps solve an n×n system.
///
/// ```
/// use ope_core::linalg::ConjugateGradient;
/// // A = diag(2, 4): two steps give x = b / diag.
/// let mut cg = ConjugateGradient::default();
/// let apply = |v: &[f64], out: &mut [f64]| { out[0] = 2.0 * v[0]; out[1] = 4.0 * v[1]; };
/// let x = cg.solve(apply, &[1.0, 1.0], 10, 1e-10);
/// assert!((x[0] - 0.5).abs() < 1e-12 && (x[1] - 0.25).abs() < 1e-12);
/// ```
#[derive(Debug, Clone, Default)]
pub struct ConjugateGradient {
    solution: Vec<f64>,
    residual: Vec<f64>,
    direction: Vec<f64>,
    product: Vec<f64>,
}

impl ConjugateGradient {
    /// Solves A x = `rhs` as described on the type and returns x (valid until the next call).
    pub fn solve(
        &mut self,
        mut apply: impl FnMut(&[f64], &mut [f64]),
        rhs: &[f64],
        iterations: usize,
        residual_tolerance: f64,
    ) -> &[f64] {
        let n = rhs.len();
        self.solution.clear();
        self.solution.resize(n, 0.0);
        self.residual.clear();
        self.residual.extend_from_slice(rhs);
        self.direction.clear();
        self.direction.extend_from_slice(rhs);
        self.product.clear();
        self.product.resize(n, 0.0);
        let mut residual_norm2 = dot(&self.residual, &self.residual);
        for _ in 0..iterations {
            if residual_norm2 < residual_tolerance {
                break;
            }
            apply(&self.direction, &mut self.product);
            let curvature = dot(&self.direction, &self.product);
            if !(curvature > 0.0 && curvature.is_finite()) {
                break;
            }
            let step = residual_norm2 / curvature;
            for i in 0..n {
                self.solution[i] += step * self.direction[i];
                self.residual[i] -= step * self.product[i];
            }
            let next_norm2 = dot(&self.residual, &self.residual);
            let beta = next_norm2 / residual_norm2;
            for i in 0..n {
                self.direction[i] = self.residual[i] + beta * self.direction[i];
            }
            residual_norm2 = next_norm2;
        }
        &self.solution
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 3×3 symmetric positive-definite system solved by hand: A = [[4,1,0],[1,3,1],[0,1,2]],
    /// b = [1,2,3]. Rows 1 and 3 give x1 = (1 − x2)/4 and x3 = (3 − x2)/2; row 2 then gives
    /// 9 x2 = 1, so x = [2/9, 1/9, 13/9]. Three steps of CG solve it up to rounding.
    #[test]
    fn three_steps_solve_a_three_by_three_system() {
        let a = [[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]];
        let b = [1.0, 2.0, 3.0];
        let mut cg = ConjugateGradient::default();
        let x = cg
            .solve(
                |v, out| {
                    for i in 0..3 {
                        out[i] = (0..3).map(|j| a[i][j] * v[j]).sum();
                    }
                },
                &b,
                3,
                0.0,
            )
            .to_vec();
        let expected = [2.0 / 9.0, 1.0 / 9.0, 13.0 / 9.0];
        for i in 0..3 {
            assert!((x[i] - expected[i]).abs() < 1e-12, "x[{i}] = {}", x[i]);
        }
    }

    #[test]
    fn stops_on_a_direction_without_positive_curvature() {
        // A = −I: the first direction has negative curvature; x stays 0.
        let mut cg = ConjugateGradient::default();
        let x = cg.solve(
            |v, out| out.iter_mut().zip(v).for_each(|(o, x)| *o = -x),
            &[1.0, 1.0],
            5,
            0.0,
        );
        assert_eq!(x, &[0.0, 0.0]);
    }
}
