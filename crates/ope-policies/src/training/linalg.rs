//! The small linear algebra training needs: a ridge-regularised Cholesky solve of normal
//! equations (the linear baseline) and conjugate gradient on a matrix-free operator (TRPO's
//! natural gradient). Plain loops in a fixed order, so the bits do not depend on the machine.

/// Solves (A + ridge·I) x = b for a symmetric n×n matrix A (row-major; only the lower triangle
/// is read) by a Cholesky factorisation. `None` if A + ridge·I is not positive definite (a pivot
/// is not a positive finite number).
///
/// # Panics
/// If `matrix.len() != n²` or `rhs.len() != n`.
pub(crate) fn cholesky_solve(
    matrix: &[f64],
    n: usize,
    rhs: &[f64],
    ridge: f64,
) -> Option<Vec<f64>> {
    assert_eq!(matrix.len(), n * n, "an n×n matrix");
    assert_eq!(rhs.len(), n, "one right-hand side entry per row");
    // L, lower triangular, with A + ridge·I = L Lᵀ.
    let mut lower = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut sum = matrix[i * n + j];
            if i == j {
                sum += ridge;
            }
            for k in 0..j {
                sum -= lower[i * n + k] * lower[j * n + k];
            }
            if i == j {
                if !(sum > 0.0 && sum.is_finite()) {
                    return None;
                }
                lower[i * n + i] = sum.sqrt();
            } else {
                lower[i * n + j] = sum / lower[j * n + j];
            }
        }
    }
    // L y = b, then Lᵀ x = y.
    let mut x = rhs.to_vec();
    for i in 0..n {
        for k in 0..i {
            x[i] -= lower[i * n + k] * x[k];
        }
        x[i] /= lower[i * n + i];
    }
    for i in (0..n).rev() {
        for k in i + 1..n {
            x[i] -= lower[k * n + i] * x[k];
        }
        x[i] /= lower[i * n + i];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// The dot product Σ_i a_i b_i, summed in index order.
pub(crate) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Approximately solves A x = b for a symmetric positive-definite A given only as the product
/// `apply(v, out)`: out = A v, by at most `iterations` steps of conjugate gradient from x = 0,
/// stopping early once the squared residual ‖b − A x‖² falls below `residual_tolerance`
/// (rllab's `cg`, whose tolerance is 1e-10). In exact arithmetic n steps solve an n×n system.
pub(crate) fn conjugate_gradient(
    mut apply: impl FnMut(&[f64], &mut [f64]),
    rhs: &[f64],
    iterations: usize,
    residual_tolerance: f64,
) -> Vec<f64> {
    let n = rhs.len();
    let mut x = vec![0.0; n];
    let mut residual = rhs.to_vec();
    let mut direction = rhs.to_vec();
    let mut product = vec![0.0; n];
    let mut residual_norm2 = dot(&residual, &residual);
    for _ in 0..iterations {
        if residual_norm2 < residual_tolerance {
            break;
        }
        apply(&direction, &mut product);
        let curvature = dot(&direction, &product);
        if !(curvature > 0.0 && curvature.is_finite()) {
            // Not positive definite along this direction (or overflow): stop where we are.
            break;
        }
        let step = residual_norm2 / curvature;
        for i in 0..n {
            x[i] += step * direction[i];
            residual[i] -= step * product[i];
        }
        let next_norm2 = dot(&residual, &residual);
        let beta = next_norm2 / residual_norm2;
        for i in 0..n {
            direction[i] = residual[i] + beta * direction[i];
        }
        residual_norm2 = next_norm2;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_two_by_two_system_is_solved_as_by_hand() {
        // [[4, 2], [2, 3]] x = [2, 1]: det 8, x = [(3·2 − 2·1)/8, (4·1 − 2·2)/8] = [0.5, 0].
        let x = cholesky_solve(&[4.0, 2.0, 2.0, 3.0], 2, &[2.0, 1.0], 0.0).unwrap();
        assert!((x[0] - 0.5).abs() < 1e-15 && x[1].abs() < 1e-15, "{x:?}");
        // [[1, 2], [2, 1]] has eigenvalues 3 and −1: not positive definite.
        assert!(cholesky_solve(&[1.0, 2.0, 2.0, 1.0], 2, &[1.0, 1.0], 0.0).is_none());
        // A = diag(2, 4): two steps of conjugate gradient give x = b / diag.
        let apply = |v: &[f64], out: &mut [f64]| {
            out[0] = 2.0 * v[0];
            out[1] = 4.0 * v[1];
        };
        let x = conjugate_gradient(apply, &[1.0, 1.0], 10, 1e-10);
        assert!(
            (x[0] - 0.5).abs() < 1e-12 && (x[1] - 0.25).abs() < 1e-12,
            "{x:?}"
        );
    }

    #[test]
    fn cholesky_and_conjugate_gradient_solve_a_hand_solved_system() {
        // A = [[4, 1, 0], [1, 3, 1], [0, 1, 2]], b = A·[1, −1, 2] = [3, 0, 3].
        let a = [4.0, 1.0, 0.0, 1.0, 3.0, 1.0, 0.0, 1.0, 2.0];
        let b = [3.0, 0.0, 3.0];
        let x = cholesky_solve(&a, 3, &b, 0.0).unwrap();
        let cg = conjugate_gradient(
            |v, out| {
                for i in 0..3 {
                    out[i] = (0..3).map(|j| a[i * 3 + j] * v[j]).sum();
                }
            },
            &b,
            10,
            1e-20,
        );
        for (found, expected) in [(&x, [1.0, -1.0, 2.0]), (&cg, [1.0, -1.0, 2.0])] {
            for (f, e) in found.iter().zip(expected) {
                assert!((f - e).abs() < 1e-12, "{found:?}");
            }
        }
        // With a ridge of 1 the system is (A + I) x = b; checked by multiplying back.
        let x = cholesky_solve(&a, 3, &b, 1.0).unwrap();
        for i in 0..3 {
            let row: f64 = (0..3).map(|j| a[i * 3 + j] * x[j]).sum::<f64>() + x[i];
            assert!((row - b[i]).abs() < 1e-12);
        }
    }
}
