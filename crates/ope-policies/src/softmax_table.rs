//! The tabular softmax policy of the gridworlds: π(a|s) = softmax(θ_s / τ).
//!
//! BPG calls `sample`, `log_prob` and the gradient tens of millions of times, so the table keeps
//! π, log π and the cumulative probabilities of every state, recomputed whenever θ changes:
//! `log_prob` is a lookup and `sample` is one uniform draw and a scan of at most A entries.

use std::path::Path;

use ope_core::space::Space;
use ope_core::{DifferentiablePolicy, Policy};
use rand::{Rng, RngExt};
use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The `kind` tag of a softmax table in files.
pub const SOFTMAX_TABLE_KIND: &str = "softmax-table";

/// A softmax policy over a finite state and action space:
/// π(a|s) = exp(θ_sa/τ) / Σ_a' exp(θ_sa'/τ).
///
/// **Parameter layout.** θ is one flat row-major vector of length S·A: θ\[s·A + a\] is the
/// preference for action `a` in state `s`. Gradients use the same layout.
///
/// **Out-of-range indices.** [`Policy::log_prob`] returns `-inf` for an action ≥ A or a state
/// ≥ S (the policy never takes such an action, and knows no such state). Everything that must
/// produce an action or a gradient for a state or action ([`Policy::sample`],
/// [`DifferentiablePolicy::add_grad_log_prob`], [`SoftmaxTable::probabilities`],
/// [`Policy::kl_divergence`]) panics with a message naming the index: such a call is a
/// programming error (a table built for another environment), and no number would be right.
///
/// ```
/// use ope_core::{DifferentiablePolicy, Policy};
/// use ope_policies::SoftmaxTable;
/// use rand::SeedableRng;
///
/// // Two states, two actions: state 0 prefers action 1 by ln 3, state 1 is uniform.
/// let policy = SoftmaxTable::new(2, 2, 1.0, vec![0.0, 3f64.ln(), 0.0, 0.0])?;
/// assert!((policy.probabilities(0)[1] - 0.75).abs() < 1e-15); // 3 / (1 + 3)
/// assert!((policy.log_prob(&1, &0, &mut ()) - 0.5f64.ln()).abs() < 1e-15);
///
/// // ∂ log π(1|0)/∂θ_0· = e_1 − π(·|0) = (−0.25, 0.25); state 1 is untouched.
/// let mut grad = vec![0.0; policy.n_parameters()];
/// policy.add_grad_log_prob(&0, &1, 1.0, &mut grad, &mut ());
/// assert!((grad[0] + 0.25).abs() < 1e-15 && (grad[1] - 0.25).abs() < 1e-15);
/// assert_eq!(&grad[2..], &[0.0, 0.0]);
///
/// let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
/// let (action, log_prob) = policy.sample(&0, &mut rng, &mut ());
/// assert_eq!(log_prob, policy.log_prob(&0, &action, &mut ()));
/// # Ok::<(), ope_policies::Error>(())
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SoftmaxTableFile", into = "SoftmaxTableFile")]
pub struct SoftmaxTable {
    n_states: usize,
    n_actions: usize,
    temperature: f64,
    theta: Vec<f64>,
    /// π(a|s), S×A row-major.
    probabilities: Vec<f64>,
    /// log π(a|s), S×A row-major.
    log_probabilities: Vec<f64>,
    /// Σ_{b≤a} π(b|s) / Σ_b π(b|s), S×A row-major; the last entry of each row is exactly 1.
    cumulative: Vec<f64>,
}

/// The file format of SPEC §4, also the serde form of [`SoftmaxTable`]:
/// `{"kind": "softmax-table", "n_states": S, "n_actions": A, "temperature": τ, "theta": [[...], ...]}`
/// with one row of A preferences per state, in state-index order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SoftmaxTableFile {
    /// Always `"softmax-table"`.
    pub kind: String,
    /// S, the number of states.
    pub n_states: usize,
    /// A, the number of actions.
    pub n_actions: usize,
    /// τ > 0.
    pub temperature: f64,
    /// θ, one row per state.
    pub theta: Vec<Vec<f64>>,
}

fn invalid(reason: String) -> Error {
    Error::InvalidPolicy {
        policy: SOFTMAX_TABLE_KIND,
        reason,
    }
}

impl TryFrom<SoftmaxTableFile> for SoftmaxTable {
    type Error = Error;

    fn try_from(file: SoftmaxTableFile) -> Result<Self> {
        if file.kind != SOFTMAX_TABLE_KIND {
            return Err(Error::WrongKind {
                expected: SOFTMAX_TABLE_KIND,
                found: file.kind,
            });
        }
        if file.theta.len() != file.n_states {
            return Err(invalid(format!(
                "n_states is {} but theta has {} rows",
                file.n_states,
                file.theta.len()
            )));
        }
        if let Some((s, row)) = file
            .theta
            .iter()
            .enumerate()
            .find(|(_, row)| row.len() != file.n_actions)
        {
            return Err(invalid(format!(
                "n_actions is {} but row {s} of theta has {} entries",
                file.n_actions,
                row.len()
            )));
        }
        let theta = file.theta.concat();
        Self::new(file.n_states, file.n_actions, file.temperature, theta)
    }
}

impl From<SoftmaxTable> for SoftmaxTableFile {
    fn from(table: SoftmaxTable) -> Self {
        table.to_file()
    }
}

impl SoftmaxTable {
    /// A table with `n_states` × `n_actions` preferences `theta` (row-major, θ\[s·A + a\]) and
    /// temperature τ.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] if a size is zero, `theta.len() != n_states·n_actions`, a
    /// preference is not finite, or τ is not a finite positive number.
    pub fn new(
        n_states: usize,
        n_actions: usize,
        temperature: f64,
        theta: Vec<f64>,
    ) -> Result<Self> {
        if n_states == 0 || n_actions == 0 {
            return Err(invalid(format!(
                "needs at least one state and one action, got {n_states} states and \
                 {n_actions} actions"
            )));
        }
        if !(temperature.is_finite() && temperature > 0.0) {
            return Err(invalid(format!(
                "temperature must be finite and positive, got {temperature}"
            )));
        }
        let len = n_states
            .checked_mul(n_actions)
            .ok_or_else(|| invalid(format!("{n_states} × {n_actions} entries overflow usize")))?;
        if theta.len() != len {
            return Err(invalid(format!(
                "theta has {} entries, expected {n_states} × {n_actions} = {len}",
                theta.len()
            )));
        }
        if let Some(i) = theta.iter().position(|t| !t.is_finite()) {
            return Err(invalid(format!(
                "theta[state {}][action {}] is not finite ({})",
                i / n_actions,
                i % n_actions,
                theta[i]
            )));
        }
        let mut table = Self {
            n_states,
            n_actions,
            temperature,
            theta,
            probabilities: vec![0.0; len],
            log_probabilities: vec![0.0; len],
            cumulative: vec![0.0; len],
        };
        table.refresh_cache();
        Ok(table)
    }

    /// The uniform policy, θ = 0 (the start of REINFORCE on the gridworlds), with τ = 1.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] if a size is zero.
    pub fn uniform(n_states: usize, n_actions: usize) -> Result<Self> {
        let Some(len) = n_states.checked_mul(n_actions) else {
            return Err(invalid(format!(
                "{n_states} × {n_actions} entries overflow usize"
            )));
        };
        Self::new(n_states, n_actions, 1.0, vec![0.0; len])
    }

    /// Recomputes π, log π and the cumulative probabilities from θ, state by state, with the
    /// log-sum-exp shift by the row maximum so that any finite θ gives finite log π for the
    /// row's best action and no overflow. exp and ln come from the pure-Rust `libm` crate, not
    /// the platform's libm: glibc picks FMA or SSE2 code for them at run time and the two
    /// differ in the last bit for about 1 argument in 1,500, which would make trained tables
    /// differ between machines.
    fn refresh_cache(&mut self) {
        let a_count = self.n_actions;
        for s in 0..self.n_states {
            let range = s * a_count..(s + 1) * a_count;
            let theta = &self.theta[range.clone()];
            let max = theta.iter().fold(f64::NEG_INFINITY, |m, &t| m.max(t));
            let log_probs = &mut self.log_probabilities[range.clone()];
            let probs = &mut self.probabilities[range.clone()];
            let mut sum = 0.0;
            for ((lp, p), &t) in log_probs.iter_mut().zip(probs.iter_mut()).zip(theta) {
                *lp = (t - max) / self.temperature;
                *p = libm::exp(*lp);
                sum += *p;
            }
            // sum ≥ 1 (the maximum contributes exp(0)), so its log is finite. π = e^z / Σ e^z
            // by division, so equal preferences give exactly 1/A.
            let log_sum = libm::log(sum);
            for (p, lp) in probs.iter_mut().zip(log_probs.iter_mut()) {
                *lp -= log_sum;
                *p /= sum;
            }
            let cumulative = &mut self.cumulative[range];
            let mut running = 0.0;
            for (c, &p) in cumulative.iter_mut().zip(probs.iter()) {
                running += p;
                *c = running;
            }
            // Normalise so the last entry is exactly 1 (x / x == 1 in IEEE arithmetic): a
            // uniform draw in [0, 1) then always lands on an action of positive probability.
            for c in cumulative.iter_mut() {
                *c /= running;
            }
        }
    }

    /// S, the number of states.
    pub fn n_states(&self) -> usize {
        self.n_states
    }

    /// A, the number of actions.
    pub fn n_actions(&self) -> usize {
        self.n_actions
    }

    /// τ, the temperature.
    pub fn temperature(&self) -> f64 {
        self.temperature
    }

    /// Checks that the table has the shape an environment expects, for example after loading
    /// it from a file.
    ///
    /// # Errors
    /// [`Error::InvalidPolicy`] naming both shapes.
    pub fn check_shape(&self, n_states: usize, n_actions: usize) -> Result<()> {
        if (self.n_states, self.n_actions) != (n_states, n_actions) {
            return Err(invalid(format!(
                "expected {n_states} states × {n_actions} actions, the table has {} × {}",
                self.n_states, self.n_actions
            )));
        }
        Ok(())
    }

    /// θ as a flat row-major slice (θ\[s·A + a\]).
    pub fn theta(&self) -> &[f64] {
        &self.theta
    }

    #[inline]
    fn check_state(&self, state: usize) {
        if state >= self.n_states {
            self.state_out_of_range(state);
        }
    }

    #[cold]
    #[inline(never)]
    fn state_out_of_range(&self, state: usize) -> ! {
        panic!(
            "state {state} is out of range for a softmax table of {} states",
            self.n_states
        )
    }

    #[cold]
    #[inline(never)]
    fn action_out_of_range(&self, action: usize) -> ! {
        panic!(
            "action {action} is out of range for a softmax table of {} actions",
            self.n_actions
        )
    }

    /// π(·|s), the A action probabilities of state `s`.
    ///
    /// # Panics
    /// If `state >= n_states`.
    pub fn probabilities(&self, state: usize) -> &[f64] {
        self.check_state(state);
        &self.probabilities[state * self.n_actions..(state + 1) * self.n_actions]
    }

    /// log π(·|s), the A log-probabilities of state `s`.
    ///
    /// # Panics
    /// If `state >= n_states`.
    pub fn log_probabilities(&self, state: usize) -> &[f64] {
        self.check_state(state);
        &self.log_probabilities[state * self.n_actions..(state + 1) * self.n_actions]
    }

    /// The whole S×A matrix of probabilities, row-major (π(a|s) at index s·A + a): what a
    /// dynamic program over a tabular MDP needs.
    pub fn probability_matrix(&self) -> &[f64] {
        &self.probabilities
    }

    /// The SPEC §4 file form of this table.
    pub fn to_file(&self) -> SoftmaxTableFile {
        SoftmaxTableFile {
            kind: SOFTMAX_TABLE_KIND.to_owned(),
            n_states: self.n_states,
            n_actions: self.n_actions,
            temperature: self.temperature,
            theta: self
                .theta
                .chunks_exact(self.n_actions)
                .map(<[f64]>::to_vec)
                .collect(),
        }
    }

    /// The table as pretty-printed JSON in the SPEC §4 format. Floats are written so that
    /// reading them back gives the same bits.
    ///
    /// ```
    /// use ope_policies::SoftmaxTable;
    /// let table = SoftmaxTable::new(1, 2, 1.0, vec![0.5, -0.25])?;
    /// let json = table.to_json();
    /// assert!(json.contains("\"kind\": \"softmax-table\""));
    /// assert_eq!(SoftmaxTable::from_json(&json)?, table);
    /// # Ok::<(), ope_policies::Error>(())
    /// ```
    pub fn to_json(&self) -> String {
        // A struct of numbers and strings always serialises.
        serde_json::to_string_pretty(&self.to_file()).expect("a table serialises to JSON")
    }

    /// Reads a table from JSON in the SPEC §4 format, validating it.
    ///
    /// # Errors
    /// [`Error::Json`] for malformed JSON or missing fields, [`Error::WrongKind`] for another
    /// `kind`, [`Error::InvalidPolicy`] for a shape that does not match `n_states`/`n_actions`,
    /// a value that is not finite or a temperature that is not positive.
    pub fn from_json(json: &str) -> Result<Self> {
        let file: SoftmaxTableFile = serde_json::from_str(json)?;
        Self::try_from(file)
    }

    /// Writes [`SoftmaxTable::to_json`] to `path`.
    ///
    /// # Errors
    /// [`Error::Io`] if the file cannot be written.
    pub fn save_json(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let mut json = self.to_json();
        json.push('\n');
        std::fs::write(path, json).map_err(|source| Error::Io {
            action: "write",
            path: path.to_owned(),
            source,
        })
    }

    /// Reads a table from a JSON file; see [`SoftmaxTable::from_json`].
    ///
    /// # Errors
    /// [`Error::Io`] if the file cannot be read, and the errors of [`SoftmaxTable::from_json`].
    pub fn load_json(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let json = std::fs::read_to_string(path).map_err(|source| Error::Io {
            action: "read",
            path: path.to_owned(),
            source,
        })?;
        Self::from_json(&json)
    }
}

impl Policy<usize, usize> for SoftmaxTable {
    type Workspace = ();

    fn workspace(&self) -> Self::Workspace {}

    fn observation_space(&self) -> Option<Space> {
        Some(Space::Discrete(self.n_states))
    }

    fn action_space(&self) -> Option<Space> {
        Some(Space::Discrete(self.n_actions))
    }

    /// log π(a|s) from the cached table; `-inf` for an action or state out of range.
    #[inline]
    fn log_prob(&self, observation: &usize, action: &usize, _workspace: &mut ()) -> f64 {
        let (s, a) = (*observation, *action);
        if s < self.n_states && a < self.n_actions {
            self.log_probabilities[s * self.n_actions + a]
        } else {
            f64::NEG_INFINITY
        }
    }

    /// One uniform draw u ∈ [0, 1) and a scan for the first action whose cumulative
    /// probability exceeds u.
    ///
    /// # Panics
    /// If the state is out of range.
    #[inline]
    fn sample<R: Rng + ?Sized>(
        &self,
        observation: &usize,
        rng: &mut R,
        _workspace: &mut (),
    ) -> (usize, f64) {
        let s = *observation;
        self.check_state(s);
        let start = s * self.n_actions;
        let cumulative = &self.cumulative[start..start + self.n_actions];
        let u: f64 = rng.random();
        // The last entry is exactly 1 > u, so the scan always finds an action.
        let action = cumulative
            .iter()
            .position(|&c| u < c)
            .unwrap_or(self.n_actions - 1);
        (action, self.log_probabilities[start + action])
    }

    /// KL(π(·|s) ‖ π'(·|s)) = Σ_a π(a|s) (log π(a|s) − log π'(a|s)), with 0 · log 0 = 0; it is
    /// `+inf` if π' gives probability 0 to an action π takes.
    ///
    /// # Panics
    /// If the tables differ in shape or the state is out of range.
    fn kl_divergence(&self, other: &Self, observation: &usize, _workspace: &mut ()) -> Option<f64> {
        assert!(
            self.n_states == other.n_states && self.n_actions == other.n_actions,
            "KL between softmax tables of different shapes ({}×{} and {}×{})",
            self.n_states,
            self.n_actions,
            other.n_states,
            other.n_actions
        );
        let s = *observation;
        let (p, log_p, log_q) = (
            self.probabilities(s),
            self.log_probabilities(s),
            other.log_probabilities(s),
        );
        let kl = p
            .iter()
            .zip(log_p)
            .zip(log_q)
            .filter(|((p, _), _)| **p > 0.0)
            .map(|((p, lp), lq)| p * (lp - lq))
            .sum::<f64>();
        // Rounding can make a KL of (near-)identical rows a tiny negative number.
        Some(kl.max(0.0))
    }

    /// The same shape, temperature and θ.
    /// Over the whole table; `None` when the two tables have different shapes.
    fn max_log_ratio(&self, other: &Self) -> Option<f64> {
        if self.n_states != other.n_states || self.n_actions != other.n_actions {
            return None;
        }
        let mut max = f64::NEG_INFINITY;
        for (&mine, &theirs) in self.log_probabilities.iter().zip(&other.log_probabilities) {
            if mine > f64::NEG_INFINITY {
                let log_ratio = mine - theirs;
                if log_ratio.is_nan() {
                    return Some(f64::INFINITY);
                }
                max = max.max(log_ratio);
            }
        }
        Some(max)
    }

    fn same_distribution(&self, other: &Self) -> bool {
        self.n_states == other.n_states
            && self.n_actions == other.n_actions
            && self.temperature == other.temperature
            && self.theta == other.theta
    }
}

impl DifferentiablePolicy<usize, usize> for SoftmaxTable {
    fn parameters(&self) -> &[f64] {
        &self.theta
    }

    fn set_parameters(&mut self, parameters: &[f64]) -> ope_core::Result<()> {
        if parameters.len() != self.theta.len() {
            return Err(ope_core::Error::LengthMismatch {
                what: "softmax-table parameters",
                expected: self.theta.len(),
                found: parameters.len(),
            });
        }
        if let Some(i) = parameters.iter().position(|t| !t.is_finite()) {
            return Err(ope_core::Error::InvalidParameter {
                name: "softmax-table parameters",
                reason: format!(
                    "theta[state {}][action {}] is not finite ({})",
                    i / self.n_actions,
                    i % self.n_actions,
                    parameters[i]
                ),
            });
        }
        self.theta.copy_from_slice(parameters);
        self.refresh_cache();
        Ok(())
    }

    fn n_parameters(&self) -> usize {
        self.theta.len()
    }

    /// grad\[s·A + b\] += weight · (1{b = a} − π(b|s)) / τ for every action b.
    ///
    /// # Panics
    /// If the state or action is out of range, or `grad.len() != S·A`.
    #[inline]
    fn add_grad_log_prob(
        &self,
        observation: &usize,
        action: &usize,
        weight: f64,
        grad: &mut [f64],
        _workspace: &mut (),
    ) {
        assert_eq!(grad.len(), self.theta.len(), "gradient buffer length");
        self.add_score(*observation, *action, weight, grad);
    }

    /// The same sum as one [`DifferentiablePolicy::add_grad_log_prob`] per row, in order, with
    /// the lengths checked once.
    ///
    /// # Panics
    /// If the slices differ in length, a state or action is out of range, or
    /// `grad.len() != S·A`.
    fn add_weighted_grad_log_probs(
        &self,
        observations: &[usize],
        actions: &[usize],
        weights: &[f64],
        grad: &mut [f64],
        _workspace: &mut (),
    ) {
        assert_eq!(
            observations.len(),
            actions.len(),
            "one action per observation"
        );
        assert_eq!(
            observations.len(),
            weights.len(),
            "one weight per observation"
        );
        assert_eq!(grad.len(), self.theta.len(), "gradient buffer length");
        for ((&s, &a), &weight) in observations.iter().zip(actions).zip(weights) {
            self.add_score(s, a, weight, grad);
        }
    }

    /// The Fisher information of row s is (diag(π_s) − π_s π_sᵀ) / τ², so
    /// (F v)\[s·A + a\] = (1/n) Σ_{i: o_i = s} π(a|s) (v_{s,a} − Σ_b π(b|s) v_{s,b}) / τ²:
    /// states that no observation visits get 0.
    ///
    /// # Panics
    /// If a state is out of range, or `vector` or `out` is not of length S·A.
    fn fisher_vector_product(
        &self,
        observations: &[usize],
        vector: &[f64],
        out: &mut [f64],
        _workspace: &mut (),
    ) -> Option<()> {
        assert_eq!(vector.len(), self.theta.len(), "vector length");
        assert_eq!(out.len(), self.theta.len(), "output length");
        out.fill(0.0);
        if observations.is_empty() {
            return Some(());
        }
        let scale = 1.0 / (observations.len() as f64 * self.temperature * self.temperature);
        let n_actions = self.n_actions;
        for &s in observations {
            self.check_state(s);
            let start = s * n_actions;
            let probs = &self.probabilities[start..start + n_actions];
            let v = &vector[start..start + n_actions];
            let mean: f64 = probs.iter().zip(v).map(|(p, x)| p * x).sum();
            for ((o, &p), &x) in out[start..start + n_actions].iter_mut().zip(probs).zip(v) {
                *o += scale * p * (x - mean);
            }
        }
        Some(())
    }
}

impl SoftmaxTable {
    /// grad\[s·A + b\] += weight · (1{b = a} − π(b|s)) / τ; `grad` has length S·A.
    #[inline]
    fn add_score(&self, s: usize, a: usize, weight: f64, grad: &mut [f64]) {
        self.check_state(s);
        if a >= self.n_actions {
            self.action_out_of_range(a);
        }
        let start = s * self.n_actions;
        let scale = weight / self.temperature;
        let probs = &self.probabilities[start..start + self.n_actions];
        for (g, &p) in grad[start..start + self.n_actions].iter_mut().zip(probs) {
            *g -= scale * p;
        }
        grad[start + a] += scale;
    }
}
