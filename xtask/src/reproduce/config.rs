//! The experiments of SPEC §7 as configurations: one documented struct per experiment, the two
//! profiles, and seeding in one place ([`trial_seed`]).

use bps::UpdateConfig;
pub(crate) use bps_cli::search::{
    MethodKind, ValueModelKind, batch_size, default_initial_state_draws, default_natural,
    default_step_size, default_update, default_value_model,
};
use serde::{Deserialize, Serialize};

use crate::domains::Domain;

/// The shipped evaluation policy a domain's sweep and unbiasedness check use (SPEC §6: the
/// stochastic gridworld's experiments use its π1).
fn default_policy(domain: Domain) -> &'static str {
    if domain.is_tabular() { "pi1" } else { "pie" }
}

/// A method of an experiment: its key in the results and how it runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Method {
    /// The key in `results.json` (as `bps bpg --method`, plus `dr`; `bpg@1e-3` in the
    /// step-size sweep).
    pub(crate) key: String,
    /// How it runs.
    pub(crate) kind: MethodKind,
}

impl Method {
    fn new(key: impl Into<String>, kind: MethodKind) -> Self {
        Self {
            key: key.into(),
            kind,
        }
    }
}

/// What an experiment is for, which decides its report section.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum Purpose {
    /// MSE against trajectories for several methods (SPEC §7.1–7.3).
    Comparison,
    /// BPG's final MSE against its step size (SPEC §7.4).
    StepSize,
    /// The mean estimate at every iteration against the truth (SPEC §7.5).
    Unbiasedness,
}

/// One experiment: a domain, an evaluation policy, the methods compared and the budget.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub(crate) struct Experiment {
    /// Its name (`gridworld-pi1`, `step-size-acrobot`, ...), also its output folder.
    pub(crate) name: String,
    /// What it shows.
    pub(crate) purpose: Purpose,
    /// The domain.
    pub(crate) domain: Domain,
    /// The shipped evaluation policy (`pi1`, `pi2` or `pie`).
    pub(crate) policy: String,
    /// The methods, in report order; the first is the reference for relative MSE where it is
    /// MC.
    pub(crate) methods: Vec<Method>,
    /// Independent trials per method. Trial t of every method uses the same seed, so methods
    /// are compared on paired trials (all start on-policy, from the same first batch).
    pub(crate) trials: usize,
    /// Iterations per trial.
    pub(crate) iterations: usize,
    /// k, trajectories per iteration.
    pub(crate) batch_size: usize,
    /// The run seed every trial seed derives from.
    pub(crate) seed: u64,
    /// Continuous comparisons: (N initial states, n returns from each) of the nested Monte
    /// Carlo that measures the initial state's share of Var(g) (SPEC §3.12).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub(crate) initial_state_share: Option<[usize; 2]>,
}

/// The budget of a profile for one kind of experiment: (trials, iterations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub(crate) enum Profile {
    /// A few minutes on 2 cores: enough trials for the curves to mean something.
    Quick,
    /// Paper scale: at least 100 trials on the gridworlds.
    Full,
}

impl Profile {
    /// (trials, iterations) of the comparison experiments on `domain`.
    fn comparison_budget(self, domain: Domain) -> (usize, usize) {
        match (self, domain.is_tabular()) {
            (Profile::Quick, true) => (20, 100),
            (Profile::Quick, false) => (6, 30),
            (Profile::Full, true) => (200, 300),
            (Profile::Full, false) => (50, 150),
        }
    }

    /// (N, n) of the nested Monte Carlo of the initial state's share on a continuous domain:
    /// N initial states, n returns from each (quick: 2,400 roll-outs, under a second).
    fn initial_state_budget(self) -> [usize; 2] {
        match self {
            Profile::Quick => [400, 6],
            Profile::Full => [2000, 8],
        }
    }

    /// (trials, iterations) of each step size in the sweep on `domain`.
    fn step_size_budget(self, domain: Domain) -> (usize, usize) {
        match (self, domain.is_tabular()) {
            (Profile::Quick, true) => (20, 50),
            (Profile::Quick, false) => (4, 15),
            (Profile::Full, true) => (100, 200),
            (Profile::Full, false) => (10, 100),
        }
    }

    /// (trials, iterations) of the unbiasedness check on `domain`.
    fn unbiasedness_budget(self, domain: Domain) -> (usize, usize) {
        match (self, domain.is_tabular()) {
            (Profile::Quick, true) => (200, 10),
            (Profile::Quick, false) => (20, 5),
            (Profile::Full, true) => (1000, 20),
            (Profile::Full, false) => (100, 10),
        }
    }
}

/// The step sizes of the sweep on a domain: the paper's range {1e-2, ..., 1e-6}, extended
/// down to 1e-10 on the continuous domains, where every step size of the paper's range makes
/// the behavior policy collapse (SPEC §3: when the best sits at an end of the range, extend
/// the sweep past it).
pub(crate) fn step_sizes(domain: Domain) -> &'static [f64] {
    if domain.is_tabular() {
        &[1e-2, 1e-3, 1e-4, 1e-5, 1e-6]
    } else {
        &[1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8, 1e-9, 1e-10]
    }
}

/// The other rule, run beside the default (natural) in the comparisons: plain descent at the
/// step size the sweep chose for the domain and policy (the gridworlds' default until the
/// natural rule replaced it, SPEC §3.4).
fn other_update(domain: Domain, policy: &str) -> (&'static str, UpdateConfig) {
    (
        "bpg-sgd",
        UpdateConfig::sgd(default_step_size(domain, policy, false)),
    )
}

/// The experiment groups `--only` accepts; each expands to one or more experiments.
pub(crate) const GROUPS: [&str; 7] = [
    "gridworld-pi1",
    "gridworld-pi2",
    "stochastic-gridworld",
    "cartpole-swingup",
    "acrobot",
    "step-size",
    "unbiasedness",
];

/// The fixed trust-region radii δ of the natural rule's sweep on a domain.
pub(crate) fn kl_radii(domain: Domain) -> &'static [f64] {
    if domain.is_tabular() {
        &[1e-2, 1e-3, 1e-4, 1e-5]
    } else {
        &[1e-3, 1e-4, 1e-5, 1e-6, 1e-7]
    }
}

/// The κ of the natural rule's automatic radius swept on every domain.
pub(crate) const KAPPAS: [f64; 5] = [0.001, 0.003, 0.01, 0.03, 0.1];

/// The methods of a step-size experiment: MC, then sgd at every α of [`step_sizes`], the
/// natural rule at every δ of [`kl_radii`] and at every κ of [`KAPPAS`].
fn sweep_methods(domain: Domain) -> Vec<Method> {
    let bpg = |key: String, update| Method::new(key, MethodKind::Bpg { update });
    let mut methods = vec![Method::new("mc", MethodKind::Mc)];
    methods.extend(
        step_sizes(domain)
            .iter()
            .map(|&alpha| bpg(format!("sgd@{alpha:e}"), UpdateConfig::sgd(alpha))),
    );
    // The domain's natural rule with another radius (its Fisher states stay the domain's).
    let natural = |radius| {
        UpdateConfig::Natural(bps::NaturalConfig {
            radius,
            ..default_natural(domain)
        })
    };
    methods.extend(kl_radii(domain).iter().map(|&kl| {
        bpg(
            format!("natural-delta@{kl:e}"),
            natural(bps::TrustRadius::Fixed { kl }),
        )
    }));
    methods.extend(KAPPAS.iter().map(|&kappa| {
        bpg(
            format!("natural-kappa@{kappa}"),
            natural(bps::TrustRadius::Automatic { kappa }),
        )
    }));
    methods
}

/// DR-BPG with the domain's default rule, `initial_state_draws` initial states per trajectory
/// for the start-state control variate (0 = off) and the value model `model` (`None` on the
/// gridworlds).
fn dr_bpg(domain: Domain, initial_state_draws: usize, model: Option<ValueModelKind>) -> MethodKind {
    MethodKind::DrBpg {
        update: default_update(domain),
        initial_state_draws,
        model,
    }
}

/// The closed-form design methods of the tabular experiments (SPEC §3.13), at the default ε:
/// `design` (PDIS) and `dr-design` (DR) on the model of earlier batches, and `design-exact`,
/// the design of the true MDP, as the oracle reference row.
fn design_methods() -> [Method; 3] {
    let epsilon = bps::DEFAULT_ADAPTIVE_EPSILON;
    [
        Method::new("design", MethodKind::Design { epsilon }),
        Method::new("dr-design", MethodKind::DrDesign { epsilon }),
        Method::new("design-exact", MethodKind::DesignExact { epsilon }),
    ]
}

/// The methods of a comparison experiment on `domain` with `policy`: MC, BPG with the default
/// rule, BPG with the other rule ([`other_update`]), and the domain's other methods
/// (Oracle-CEM on the 4x4 gridworld; on-policy DR, DR-BPG and PDIS-BPG on the stochastic
/// gridworld; on the continuous domains, with the default (action-value) model, on-policy DR
/// and DR-BPG with the start-state control variate (SPEC §3.12) and DR-BPG without it,
/// `dr-bpg-plain`, whose MSE cannot go below the initial state's share; and with the state-value
/// model, on-policy DR and DR-BPG with the control variate, `dr-state` and `dr-bpg-state`, to
/// show what the action terms add: on-policy state-only DR without it is Monte Carlo to rounding
/// and is not run).
fn comparison_methods(domain: Domain, policy: &str) -> Vec<Method> {
    let mut methods = vec![
        Method::new("mc", MethodKind::Mc),
        Method::new(
            "bpg",
            MethodKind::Bpg {
                update: default_update(domain),
            },
        ),
    ];
    let (key, update) = other_update(domain, policy);
    methods.push(Method::new(key, MethodKind::Bpg { update }));
    if domain.is_tabular() {
        methods.extend(design_methods());
    }
    match domain {
        Domain::Gridworld => methods.push(Method::new("oracle-cem", MethodKind::OracleCem)),
        Domain::StochasticGridworld => {
            let update = default_update(domain);
            methods.extend([
                Method::new(
                    "dr",
                    MethodKind::Dr {
                        initial_state_draws: 0,
                        model: None,
                    },
                ),
                Method::new("dr-bpg", dr_bpg(domain, 0, None)),
                Method::new("pdis-bpg", MethodKind::PdisBpg { update }),
            ]);
        }
        Domain::CartPoleSwingUp | Domain::Acrobot => {
            let draws = default_initial_state_draws(domain);
            let (model, state) = (default_value_model(domain), Some(ValueModelKind::State));
            methods.extend([
                Method::new(
                    "dr",
                    MethodKind::Dr {
                        initial_state_draws: draws,
                        model,
                    },
                ),
                Method::new("dr-bpg", dr_bpg(domain, draws, model)),
                Method::new("dr-bpg-plain", dr_bpg(domain, 0, model)),
                Method::new(
                    "dr-state",
                    MethodKind::Dr {
                        initial_state_draws: draws,
                        model: state,
                    },
                ),
                Method::new("dr-bpg-state", dr_bpg(domain, draws, state)),
            ]);
        }
    }
    methods
}

/// Every experiment of `profile`, in report order.
pub(crate) fn experiments(profile: Profile, seed: u64) -> Vec<Experiment> {
    let experiment =
        |name: String, purpose, domain: Domain, methods, budget: (usize, usize)| Experiment {
            name,
            purpose,
            domain,
            policy: default_policy(domain).into(),
            methods,
            trials: budget.0,
            iterations: budget.1,
            batch_size: batch_size(domain),
            seed,
            initial_state_share: None,
        };
    let comparison = |name: &str, domain: Domain, policy: &str| Experiment {
        policy: policy.into(),
        ..experiment(
            name.into(),
            Purpose::Comparison,
            domain,
            comparison_methods(domain, policy),
            profile.comparison_budget(domain),
        )
    };
    let mut list = vec![
        comparison("gridworld-pi1", Domain::Gridworld, "pi1"),
        comparison("gridworld-pi2", Domain::Gridworld, "pi2"),
        comparison(
            "stochastic-gridworld",
            Domain::StochasticGridworld,
            default_policy(Domain::StochasticGridworld),
        ),
    ];
    for domain in [Domain::CartPoleSwingUp, Domain::Acrobot] {
        list.push(Experiment {
            initial_state_share: Some(profile.initial_state_budget()),
            ..comparison(domain.name(), domain, default_policy(domain))
        });
    }
    for domain in Domain::ALL {
        list.push(experiment(
            format!("step-size-{}", domain.name()),
            Purpose::StepSize,
            domain,
            sweep_methods(domain),
            profile.step_size_budget(domain),
        ));
    }
    for domain in Domain::ALL {
        let update = default_update(domain);
        let mut methods = vec![Method::new("bpg", MethodKind::Bpg { update })];
        // The design methods' learned models must not bias them either (SPEC §3.13).
        if domain.is_tabular() {
            let epsilon = bps::DEFAULT_ADAPTIVE_EPSILON;
            methods.push(Method::new("design", MethodKind::Design { epsilon }));
            methods.push(Method::new("dr-design", MethodKind::DrDesign { epsilon }));
        }
        // DR-BPG's models and control variate must not bias it either (SPEC §3.12).
        if !domain.is_tabular() {
            let draws = default_initial_state_draws(domain);
            let model = default_value_model(domain);
            methods.push(Method::new("dr-bpg", dr_bpg(domain, draws, model)));
            methods.push(Method::new(
                "dr-bpg-state",
                dr_bpg(domain, draws, Some(ValueModelKind::State)),
            ));
        }
        list.push(experiment(
            format!("unbiasedness-{}", domain.name()),
            Purpose::Unbiasedness,
            domain,
            methods,
            profile.unbiasedness_budget(domain),
        ));
    }
    list
}

/// Whether `experiment` belongs to the group `group` of `--only`.
pub(crate) fn in_group(experiment: &Experiment, group: &str) -> bool {
    experiment.name == group
        || experiment.name.strip_prefix(group).is_some_and(|rest| {
            rest.starts_with('-') && matches!(group, "step-size" | "unbiasedness")
        })
}

/// 64-bit FNV-1a: a stable hash for names and configurations (the standard library's hasher
/// may change between releases).
pub(crate) fn fnv1a(bytes: &[u8]) -> u64 {
    let mut hash = 0xcbf2_9ce4_8422_2325u64;
    for &byte in bytes {
        hash ^= u64::from(byte);
        hash = hash.wrapping_mul(0x0100_0000_01b3);
    }
    hash
}

/// The seed of trial `trial` of `experiment`: the same for every method of the experiment
/// (paired comparisons), different across experiments and trials. All randomness of a trial
/// derives from it.
pub(crate) fn trial_seed(experiment: &Experiment, trial: usize) -> u64 {
    ope_core::seeding::derive_seed(
        experiment.seed,
        &[fnv1a(experiment.name.as_bytes()), trial as u64],
    )
}
