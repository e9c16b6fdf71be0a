//! The feature rows a regression model computes for a run of steps. Evaluation
//! ([`ope_core::ValueModel::step_values`]) keeps them in [`StepValues::scratch`], and
//! [`LearnedModel::add_evaluated_batch`](crate::LearnedModel::add_evaluated_batch) fits from
//! them instead of computing them again when it learns from the same trajectories.
//!
//! Rows are stored time step by time step (all trajectories' step 0, then step 1, …), the order
//! in which the fit adds them: the rows of one number of steps left are then one contiguous
//! block, which the statistics take without copying.

use std::any::Any;

use ope_core::{StepValues, Trajectory};
use ope_policies::{GaussianMlp, MlpWorkspace};

use super::features::ObservationFeatures;

/// Rows are computed and evaluated in blocks of at most this many when they are not kept.
pub(crate) const ROW_BLOCK: usize = 1024;

/// Rows are kept for reuse only while they take at most this many numbers (32 MiB): more would
/// cost more memory than recomputing them costs time.
const KEEP_LIMIT: usize = 1 << 22;

/// ψ of every step of a run of trajectories and, for the action-value model, the actions
/// standardised under πe, in time-step order.
#[derive(Debug, Default)]
pub(crate) struct FeatureRows {
    /// What the rows were computed with (the features, and πe for the action-value model); 0
    /// when there are no valid rows.
    fingerprint: u64,
    /// A hash of the bits of every observation and (for the action-value model) action, in
    /// trajectory order ([`StepHash`]): rows are reused only for the steps they were computed
    /// for.
    steps_hash: u64,
    /// The number of steps of each trajectory.
    lengths: Vec<usize>,
    /// Rows `time_starts[t]..time_starts[t + 1]` are step t of every trajectory that has one,
    /// in trajectory order.
    time_starts: Vec<usize>,
    /// w, the length of a row of ψ.
    width: usize,
    /// ψ, one row of w per step, in time-step order.
    psi: Vec<f64>,
    /// d, the action's components (0 for the state-value model).
    action_dim: usize,
    /// c = (a − μe(o)) / σe, one row of d per step, in time-step order.
    standardised: Vec<f64>,
    /// πe's forward pass.
    workspace: MlpWorkspace,
    /// The steps in time-step order, as (trajectory, t, index in trajectory order).
    order: Vec<(usize, usize, usize)>,
}

/// The components of an action of type `A`.
pub(crate) type ActionComponents<'a, A> = &'a dyn Fn(&A) -> &[f64];

/// What the rows are computed with.
pub(crate) struct RowSource<'a, A> {
    /// ψ, with its standardisation known.
    pub(crate) features: &'a ObservationFeatures,
    /// Identifies the features (and πe).
    pub(crate) fingerprint: u64,
    /// πe, for the standardised actions of the action-value model; `None` for the state-value
    /// model.
    pub(crate) policy: Option<&'a GaussianMlp>,
    /// An action's components.
    pub(crate) action: ActionComponents<'a, A>,
}

impl FeatureRows {
    /// Computes the rows of every step of `trajectories` and calls `visit(index, t, ψ, c)` for
    /// each, with `index` the step's position in trajectory order (trajectory by trajectory)
    /// and t its time step; the rows are kept for [`reuse`] when they fit in memory, otherwise
    /// computed and visited in blocks and not kept.
    pub(crate) fn fill_and_visit<O, A>(
        &mut self,
        source: &RowSource<'_, A>,
        trajectories: &[Trajectory<O, A>],
        mut visit: impl FnMut(usize, usize, &[f64], &[f64]),
    ) where
        O: AsRef<[f64]>,
    {
        let w = source.features.width();
        let d = source.policy.map_or(0, GaussianMlp::action_dim);
        let n: usize = trajectories.iter().map(Trajectory::len).sum();
        let max_len = trajectories.iter().map(Trajectory::len).max().unwrap_or(0);
        let keep = n * (w + d) <= KEEP_LIMIT;
        self.width = w;
        self.action_dim = d;
        self.lengths.clear();
        self.lengths
            .extend(trajectories.iter().map(Trajectory::len));
        let mut hash = StepHash::default();
        for step in trajectories.iter().flat_map(|h| h.steps.iter()) {
            hash.add(step.observation.as_ref());
            if d > 0 {
                hash.add((source.action)(&step.action));
            }
        }
        self.steps_hash = hash.0;
        self.fingerprint = if keep { source.fingerprint } else { 0 };
        let mut starts = Vec::with_capacity(trajectories.len());
        let mut start = 0;
        for h in trajectories {
            starts.push(start);
            start += h.len();
        }
        self.time_starts.clear();
        let mut order = std::mem::take(&mut self.order);
        order.clear();
        for t in 0..max_len {
            self.time_starts.push(order.len());
            for (j, h) in trajectories.iter().enumerate() {
                if t < h.len() {
                    order.push((j, t, starts[j] + t));
                }
            }
        }
        self.time_starts.push(order.len());
        let block = if keep { n.max(1) } else { ROW_BLOCK };
        for rows in order.chunks(block) {
            self.psi.resize(rows.len() * w, 0.0);
            source.features.write_rows(
                rows.iter()
                    .map(|&(j, t, _)| trajectories[j].steps[t].observation.as_ref()),
                w,
                &mut self.psi,
            );
            self.standardised.resize(rows.len() * d, 0.0);
            if let Some(policy) = source.policy {
                let observations: Vec<&[f64]> = rows
                    .iter()
                    .map(|&(j, t, _)| trajectories[j].steps[t].observation.as_ref())
                    .collect();
                policy.mean_batch(&observations, &mut self.standardised, &mut self.workspace);
                for (c, &(j, t, _)) in self.standardised.chunks_exact_mut(d).zip(rows) {
                    let a = (source.action)(&trajectories[j].steps[t].action);
                    for ((c, a), s) in c.iter_mut().zip(a).zip(policy.std()) {
                        *c = (a - *c) / s;
                    }
                }
            }
            let (psi, standardised) = (&self.psi, &self.standardised);
            super::kernels::with_simd(
                #[inline(always)]
                || {
                    for (r, &(_, t, index)) in rows.iter().enumerate() {
                        visit(
                            index,
                            t,
                            &psi[r * w..(r + 1) * w],
                            &standardised[r * d..(r + 1) * d],
                        );
                    }
                },
            );
        }
        self.order = order;
        if !keep {
            self.psi = Vec::new();
            self.standardised = Vec::new();
        }
    }

    /// Marks the rows as not valid (the model had nothing to compute them with).
    pub(crate) fn invalidate(&mut self) {
        self.fingerprint = 0;
        self.lengths.clear();
    }

    /// ψ and c of the kept rows of step t (every trajectory that has one, in order).
    fn time_step(&self, t: usize) -> (&[f64], &[f64]) {
        let (w, d) = (self.width, self.action_dim);
        match (self.time_starts.get(t), self.time_starts.get(t + 1)) {
            (Some(&first), Some(&end)) => (
                &self.psi[first * w..end * w],
                &self.standardised[first * d..end * d],
            ),
            _ => (&[], &[]),
        }
    }

    /// The rows kept in a [`StepValues::scratch`], reused if there are some; fresh ones put
    /// there otherwise.
    pub(crate) fn in_scratch(scratch: &mut Option<Box<dyn Any + Send>>) -> &mut FeatureRows {
        if !scratch
            .as_ref()
            .is_some_and(|scratch| scratch.is::<FeatureRows>())
        {
            *scratch = Some(Box::new(FeatureRows::default()));
        }
        scratch
            .as_mut()
            .and_then(|scratch| scratch.downcast_mut::<FeatureRows>())
            .expect("the scratch was just made a FeatureRows")
    }
}

/// The trajectories of `trajectories` that have a step t, in order.
pub(crate) fn with_step<O, A>(trajectories: &[Trajectory<O, A>], t: usize) -> Vec<usize> {
    (0..trajectories.len())
        .filter(|&j| t < trajectories[j].len())
        .collect()
}

/// Kept rows that cover a batch: one [`FeatureRows`] per run of consecutive trajectories.
pub(crate) struct KeptRows<'a> {
    runs: Vec<&'a FeatureRows>,
}

impl<'a> KeptRows<'a> {
    /// The number of trajectories of each run, in order.
    pub(crate) fn run_lengths(&self) -> Vec<usize> {
        self.runs.iter().map(|run| run.lengths.len()).collect()
    }

    /// ψ and c of step t of run `run`'s trajectories that have one, in order.
    pub(crate) fn time_step(&self, run: usize, t: usize) -> (&'a [f64], &'a [f64]) {
        self.runs[run].time_step(t)
    }
}

/// The rows `evaluated` kept when they were evaluated, if they cover exactly `trajectories` in
/// order — the same numbers of steps, and observations and (when `action` is given) actions
/// of the same bits — and were computed with `fingerprint`; `None` otherwise (the caller then
/// computes the rows).
pub(crate) fn reuse<'a, O, A>(
    evaluated: &[&'a StepValues],
    trajectories: &[Trajectory<O, A>],
    fingerprint: u64,
    action: Option<ActionComponents<'_, A>>,
) -> Option<KeptRows<'a>>
where
    O: AsRef<[f64]>,
{
    if fingerprint == 0 || evaluated.is_empty() {
        return None;
    }
    let mut runs = Vec::with_capacity(evaluated.len());
    let mut next = trajectories.iter();
    for values in evaluated {
        let kept = values.scratch.as_ref()?.downcast_ref::<FeatureRows>()?;
        if kept.fingerprint != fingerprint {
            return None;
        }
        let mut hash = StepHash::default();
        for &len in &kept.lengths {
            let h = next.next()?;
            if h.len() != len {
                return None;
            }
            for step in &h.steps {
                hash.add(step.observation.as_ref());
                if let Some(action) = action {
                    hash.add(action(&step.action));
                }
            }
        }
        if hash.0 != kept.steps_hash {
            return None;
        }
        runs.push(kept);
    }
    next.next().is_none().then_some(KeptRows { runs })
}

/// A 64-bit hash of a sequence of numbers' bits (multiply–xorshift per number): equal hashes of
/// the steps a set of rows was computed for and of the steps offered for reuse mean, except
/// with probability about 2⁻⁶⁴, the same steps.
#[derive(Debug, Clone, Copy)]
struct StepHash(u64);

impl Default for StepHash {
    fn default() -> Self {
        Self(0x9e37_79b9_7f4a_7c15)
    }
}

impl StepHash {
    fn add(&mut self, values: &[f64]) {
        for x in values {
            let h = (self.0 ^ x.to_bits()).wrapping_mul(0xff51_afd7_ed55_8ccd);
            self.0 = h ^ (h >> 33);
        }
        // The length too, so that [a, b] then [] differs from [a] then [b].
        self.0 = (self.0 ^ values.len() as u64).wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    }
}

#[cfg(test)]
mod tests {
    use ope_core::Step;

    use super::*;
    use crate::{ObservationScaling, Standardisation, ValueRegressionConfig};

    fn batch(offset: f64) -> Vec<Trajectory<[f64; 2], [f64; 1]>> {
        (0..5)
            .map(|j| Trajectory {
                steps: (0..1 + j % 3)
                    .map(|t| Step {
                        observation: [offset + j as f64, t as f64],
                        action: [0.1 * t as f64],
                        reward: 1.0,
                        behavior_log_prob: 0.0,
                    })
                    .collect(),
                final_observation: None,
                terminated: true,
            })
            .collect()
    }

    /// Rows kept for a batch in two runs are found for exactly that batch, laid out time step
    /// by time step, and refused for other observations, other features or runs that do not
    /// cover the batch.
    #[test]
    fn kept_rows_are_reused_only_for_their_steps() {
        let scaling = ObservationScaling::Fixed(Standardisation {
            offset: vec![0.0, 0.0],
            scale: vec![1.0, 1.0],
        });
        let config = ValueRegressionConfig::new(2, 3, 1.0)
            .with_fourier_features(3, 1.0)
            .with_scaling(scaling);
        let features = ObservationFeatures::new(&config);
        fn action(a: &[f64; 1]) -> &[f64] {
            a
        }
        let source = RowSource {
            features: &features,
            fingerprint: features.fingerprint(),
            policy: None,
            action: &action,
        };
        let trajectories = batch(0.0);
        let mut runs = [StepValues::default(), StepValues::default()];
        let mut visited = Vec::new();
        for (values, part) in runs
            .iter_mut()
            .zip([&trajectories[..2], &trajectories[2..]])
        {
            let rows = FeatureRows::in_scratch(&mut values.scratch);
            rows.fill_and_visit(&source, part, |index, t, psi, _| {
                visited.push((index, t, psi[1]))
            });
        }
        // Run 2 holds trajectories 2, 3, 4 with 3, 1, 2 steps: step 0 of all three, then step
        // 1 of trajectories 2 and 4, then step 2 of trajectory 2.
        assert_eq!(
            &visited[3..],
            &[
                (0, 0, 2.0),
                (3, 0, 3.0),
                (4, 0, 4.0),
                (1, 1, 2.0),
                (5, 1, 4.0),
                (2, 2, 2.0)
            ]
        );
        let evaluated = [&runs[0], &runs[1]];
        let fingerprint = features.fingerprint();
        let kept = reuse(&evaluated, &trajectories, fingerprint, None).unwrap();
        assert_eq!(kept.run_lengths(), [2, 3]);
        let (psi, _) = kept.time_step(1, 1);
        let w = features.width();
        assert_eq!((psi.len() / w, psi[1], psi[w + 1]), (2, 2.0, 4.0));
        assert!(reuse(&evaluated, &trajectories, fingerprint ^ 2, None).is_none());
        assert!(reuse(&evaluated[..1], &trajectories, fingerprint, None).is_none());
        assert!(reuse(&evaluated, &batch(0.5), fingerprint, None).is_none());
        let mut one_changed = trajectories.clone();
        one_changed[4].steps[1].observation[1] += 1e-12;
        assert!(reuse(&evaluated, &one_changed, fingerprint, None).is_none());
    }
}
