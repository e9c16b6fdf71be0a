//! Stopping rules: plug-ins the executor consults after every iteration, so a user can change
//! when a search stops (or stops moving) without writing a method.
//!
//! A rule that *ends* a run makes the number of trajectories depend on the data, which can bias
//! the running estimate slightly (the mean of unbiased terms at a data-dependent stopping time
//! need not be unbiased). A rule that *freezes* the behavior policy keeps collecting to the
//! iteration limit: the decision only changes which policy collects later batches, as BPG's own
//! updates do, so the estimate stays unbiased. Prefer freezing when unbiasedness matters.

use crate::executor::{IterationRecord, Termination};

/// What a rule decides after an iteration.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    /// Carry on.
    Continue,
    /// Stop changing the behavior policy, and collect with these parameters from now on.
    Freeze(Vec<f64>),
    /// End the run.
    Stop(Termination),
}

/// A stopping rule.
pub trait StoppingRule: Send {
    /// Decides after each iteration, given its record and the parameters of the behavior policy
    /// that collected its batch.
    fn check(&mut self, record: &IterationRecord, behavior_parameters: &[f64]) -> Decision;
}

/// Ends the run once at least `max_trajectories` counted trajectories have been collected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrajectoryBudget {
    /// The budget.
    pub max_trajectories: usize,
}

impl StoppingRule for TrajectoryBudget {
    fn check(&mut self, record: &IterationRecord, _: &[f64]) -> Decision {
        if record.n_trajectories >= self.max_trajectories {
            Decision::Stop(Termination::TrajectoryBudget)
        } else {
            Decision::Continue
        }
    }
}

/// Ends the run after the iteration during which `flag` was set, so that another thread (a
/// Python interpreter's main thread that received Ctrl-C) can stop it between batches.
#[derive(Debug, Clone, Copy)]
pub struct Interrupt<'a> {
    /// Set to stop the run.
    pub flag: &'a std::sync::atomic::AtomicBool,
}

impl StoppingRule for Interrupt<'_> {
    fn check(&mut self, _: &IterationRecord, _: &[f64]) -> Decision {
        if self.flag.load(std::sync::atomic::Ordering::Relaxed) {
            Decision::Stop(Termination::Interrupted)
        } else {
            Decision::Continue
        }
    }
}

/// What [`VarianceStalled`] does when it fires.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StallAction {
    /// Keep collecting with the best behavior policy found (unbiased).
    Freeze,
    /// End the run.
    Stop,
}

/// SPEC §3's early-stopping criterion: the uncentered variance (1/k) Σ OPE², smoothed by a
/// moving average over `window` iterations, has not reached a new minimum for `patience`
/// iterations. The best policy is the one that collected the last batch of the best window.
#[derive(Debug, Clone, PartialEq)]
pub struct VarianceStalled {
    window: usize,
    patience: usize,
    action: StallAction,
    recent: std::collections::VecDeque<f64>,
    best: f64,
    best_parameters: Vec<f64>,
    since_best: usize,
    fired: bool,
}

impl VarianceStalled {
    /// A rule with a moving-average `window` (at least 1) and `patience` (at least 1).
    pub fn new(window: usize, patience: usize, action: StallAction) -> Self {
        Self {
            window: window.max(1),
            patience: patience.max(1),
            action,
            recent: std::collections::VecDeque::new(),
            best: f64::INFINITY,
            best_parameters: Vec::new(),
            since_best: 0,
            fired: false,
        }
    }

    /// The smallest smoothed uncentered variance seen so far.
    pub fn best(&self) -> f64 {
        self.best
    }
}

impl StoppingRule for VarianceStalled {
    fn check(&mut self, record: &IterationRecord, behavior_parameters: &[f64]) -> Decision {
        if self.fired {
            return Decision::Continue;
        }
        self.recent.push_back(record.uncentered_variance);
        if self.recent.len() > self.window {
            self.recent.pop_front();
        }
        if self.recent.len() < self.window {
            return Decision::Continue;
        }
        let smoothed = self.recent.iter().sum::<f64>() / self.window as f64;
        if smoothed < self.best {
            self.best = smoothed;
            self.best_parameters.clear();
            self.best_parameters.extend_from_slice(behavior_parameters);
            self.since_best = 0;
            return Decision::Continue;
        }
        self.since_best += 1;
        if self.since_best < self.patience {
            return Decision::Continue;
        }
        self.fired = true;
        match self.action {
            StallAction::Freeze => Decision::Freeze(self.best_parameters.clone()),
            StallAction::Stop => Decision::Stop(Termination::VarianceStalled),
        }
    }
}
