//! Continuous actions: what the Gaussian policy needs from an action type.

/// A real action vector the Gaussian policy can read and write in place: `[f64; N]` (stored
/// inline, the domains use `[f64; 1]`) or `Vec<f64>`.
pub trait ContinuousAction: Clone + Send + Sync {
    /// The action's components.
    fn as_slice(&self) -> &[f64];

    /// An action with the given components.
    ///
    /// # Panics
    /// For a fixed-size type, if `values.len()` is not its size.
    fn from_slice(values: &[f64]) -> Self;

    /// Overwrites the action with `values`, reusing its storage (no allocation for arrays, nor
    /// for a `Vec` with enough capacity).
    ///
    /// # Panics
    /// For a fixed-size type, if `values.len()` is not its size.
    fn assign(&mut self, values: &[f64]);
}

impl<const N: usize> ContinuousAction for [f64; N] {
    fn as_slice(&self) -> &[f64] {
        self
    }

    fn from_slice(values: &[f64]) -> Self {
        let mut action = [0.0; N];
        action.assign(values);
        action
    }

    fn assign(&mut self, values: &[f64]) {
        assert_eq!(
            values.len(),
            N,
            "an action of type [f64; {N}] cannot hold {} components",
            values.len()
        );
        self.copy_from_slice(values);
    }
}

impl ContinuousAction for Vec<f64> {
    fn as_slice(&self) -> &[f64] {
        self
    }

    fn from_slice(values: &[f64]) -> Self {
        values.to_vec()
    }

    fn assign(&mut self, values: &[f64]) {
        self.clear();
        self.extend_from_slice(values);
    }
}
