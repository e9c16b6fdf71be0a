//! The command line's names for domains and policies, in one place: `gridworld`,
//! `stochastic-gridworld`, `cartpole-swingup`, `acrobot`; `uniform`, `pi1`, `pi2`, `pie` or a
//! policy file. Every subcommand that takes `DOMAIN --policy POLICY` (here and in xtask)
//! resolves them here, and evaluates a resolved policy (exactly, or by Monte Carlo) through
//! [`exact_value`] and [`monte_carlo`].

use crate::progress::Progress;
use std::path::Path;

use anyhow::{Context, Result, bail};
use ope_envs::{Acrobot, CartPoleSwingUp, Gridworld, MonteCarloValue};
use ope_policies::checkpoint::{self, PolicyKind};
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};

pub use crate::shipped::ShippedPolicies;

/// The seed of Monte Carlo ground truth when none is given (`ground-truth --seed`), and the one
/// the shipped continuous policies' values were computed with.
pub const GROUND_TRUTH_SEED: u64 = 20_170_806;

/// One of the paper's four domains; serialised and parsed by its command-line name.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
pub enum Domain {
    /// The deterministic 4x4 gridworld.
    #[serde(rename = "gridworld")]
    #[value(name = "gridworld")]
    Gridworld,
    /// The 10x10 gridworld with slips.
    #[serde(rename = "stochastic-gridworld")]
    #[value(name = "stochastic-gridworld")]
    StochasticGridworld,
    /// Cart-pole swing-up.
    #[serde(rename = "cartpole-swingup")]
    #[value(name = "cartpole-swingup")]
    CartPoleSwingUp,
    /// Acrobot swing-up.
    #[serde(rename = "acrobot")]
    #[value(name = "acrobot")]
    Acrobot,
}

impl Domain {
    /// Every domain, in the order of the paper.
    pub const ALL: [Self; 4] = [
        Self::Gridworld,
        Self::StochasticGridworld,
        Self::CartPoleSwingUp,
        Self::Acrobot,
    ];

    /// The command-line name, also the prefix of the domain's shipped policy files.
    pub fn name(self) -> &'static str {
        match self {
            Self::Gridworld => "gridworld",
            Self::StochasticGridworld => "stochastic-gridworld",
            Self::CartPoleSwingUp => "cartpole-swingup",
            Self::Acrobot => "acrobot",
        }
    }

    /// The domain called `name`.
    pub fn from_name(name: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|d| d.name() == name)
            .ok_or_else(|| {
                let names: Vec<_> = Self::ALL.iter().map(|d| d.name()).collect();
                anyhow::anyhow!(
                    "unknown domain {name:?}; expected one of {}",
                    names.join(", ")
                )
            })
    }

    /// Whether the domain is a gridworld (softmax-table policies, exact evaluation).
    pub fn is_tabular(self) -> bool {
        matches!(self, Self::Gridworld | Self::StochasticGridworld)
    }

    /// The gridworld of a tabular domain.
    pub fn gridworld(self) -> Option<Gridworld> {
        match self {
            Self::Gridworld => Some(Gridworld::deterministic()),
            Self::StochasticGridworld => Some(Gridworld::stochastic()),
            _ => None,
        }
    }

    /// The number of states of a tabular domain.
    pub fn n_states(self) -> Option<usize> {
        self.gridworld().map(|g| g.n_states())
    }

    /// The observation length of a continuous domain.
    pub fn observation_dim(self) -> Option<usize> {
        match self {
            Self::CartPoleSwingUp => Some(4),
            Self::Acrobot => Some(6),
            _ => None,
        }
    }

    /// The names of the shipped policies of this domain.
    pub fn shipped_names(self) -> &'static [&'static str] {
        if self.is_tabular() {
            &["pi1", "pi2"]
        } else {
            &["pie"]
        }
    }

    /// The file name of a shipped policy (`name` one of [`Self::shipped_names`]).
    pub fn shipped_file(self, name: &str) -> String {
        let extension = if self.is_tabular() { "json" } else { "bin" };
        format!("{}-{name}.{extension}", self.name())
    }
}

/// A domain's environment with an evaluation policy of its class, ready to run.
pub enum Loaded {
    /// A gridworld and a softmax table.
    Tabular {
        /// The 4x4 or the 10x10 gridworld.
        gridworld: Gridworld,
        /// The evaluation policy.
        policy: SoftmaxTable,
    },
    /// Cart-pole swing-up and a Gaussian MLP.
    CartPole {
        /// The environment.
        environment: CartPoleSwingUp,
        /// The evaluation policy.
        policy: GaussianMlp,
    },
    /// Acrobot and a Gaussian MLP.
    Acrobot {
        /// The environment.
        environment: Acrobot,
        /// The evaluation policy.
        policy: GaussianMlp,
    },
}

impl Loaded {
    /// Pairs `domain` with `policy`, which must be of the domain's class.
    pub fn new(domain: Domain, policy: DomainPolicy) -> Result<Self> {
        Ok(match (domain, policy) {
            (Domain::Gridworld | Domain::StochasticGridworld, DomainPolicy::Table(policy)) => {
                Loaded::Tabular {
                    gridworld: domain.gridworld().expect("a tabular domain"),
                    policy,
                }
            }
            (Domain::CartPoleSwingUp, DomainPolicy::Gaussian(policy)) => Loaded::CartPole {
                environment: CartPoleSwingUp::default(),
                policy,
            },
            (Domain::Acrobot, DomainPolicy::Gaussian(policy)) => Loaded::Acrobot {
                environment: Acrobot::default(),
                policy,
            },
            _ => bail!("the policy does not fit {}", domain.name()),
        })
    }

    /// The domain's horizon L: the most steps an episode can take.
    pub fn horizon(&self) -> usize {
        use ope_core::Environment;
        match self {
            Loaded::Tabular { gridworld, .. } => gridworld.horizon(),
            Loaded::CartPole { environment, .. } => environment.horizon(),
            Loaded::Acrobot { environment, .. } => environment.horizon(),
        }
    }
}

/// The ground truth stored beside a shipped policy, `<domain>-<name>.meta.json`: its value and
/// standard error (0 when exact).
pub fn shipped_truth(
    domain: Domain,
    name: &str,
    shipped: ShippedPolicies<'_>,
) -> Result<(f64, f64)> {
    let file = format!("{}-{name}.meta.json", domain.name());
    let shown = shipped.describe(&file);
    let bytes = shipped
        .read(&file)
        .with_context(|| format!("cannot read the ground truth in {shown}"))?;
    let meta: serde_json::Value =
        serde_json::from_slice(&bytes).with_context(|| format!("{shown} is not valid JSON"))?;
    match (meta["value"].as_f64(), meta["std_error"].as_f64()) {
        (Some(value), Some(std_error)) if value.is_finite() && std_error.is_finite() => {
            Ok((value, std_error))
        }
        _ => bail!("{shown} has no finite \"value\" and \"std_error\""),
    }
}

/// A policy for a domain: a softmax table (gridworlds) or a Gaussian MLP (continuous).
#[derive(Debug, Clone)]
pub enum DomainPolicy {
    /// π(a|s) = softmax(θ_s).
    Table(SoftmaxTable),
    /// A Gaussian with an MLP mean.
    Gaussian(GaussianMlp),
}

/// The uniform policy of a domain: θ = 0 for a gridworld; for a continuous domain a Gaussian
/// with mean 0 and standard deviation 1 in every state (an MLP without hidden layers whose
/// weights, bias and log σ are all 0).
pub fn uniform_policy(domain: Domain) -> DomainPolicy {
    match (domain.n_states(), domain.observation_dim()) {
        (Some(n_states), _) => DomainPolicy::Table(
            SoftmaxTable::uniform(n_states, Gridworld::N_ACTIONS).expect("a valid shape"),
        ),
        (_, Some(observation_dim)) => {
            let config = MlpConfig::new(observation_dim, 1).with_hidden_sizes(Vec::new());
            let zeros = vec![0.0; config.n_parameters()];
            DomainPolicy::Gaussian(
                GaussianMlp::from_parameters(config, zeros).expect("a valid linear policy"),
            )
        }
        _ => unreachable!("every domain is tabular or continuous"),
    }
}

/// Resolves `--policy POLICY` for `domain`: `uniform`, `pi1`/`pi2` (a gridworld's shipped
/// policies), `pie` (a continuous domain's), or a path to a policy file (a softmax-table JSON
/// for a gridworld, a Gaussian-MLP checkpoint or JSON for a continuous domain). Shipped policies
/// are read from `shipped`. The policy is checked to fit the domain.
pub fn resolve_policy(
    domain: Domain,
    policy: &str,
    shipped: ShippedPolicies<'_>,
) -> Result<DomainPolicy> {
    match policy {
        "uniform" => Ok(uniform_policy(domain)),
        "pi1" | "pi2" | "pie" => {
            if !domain.shipped_names().contains(&policy) {
                bail!(
                    "policy {policy:?} does not exist for {}: its shipped policies are {}",
                    domain.name(),
                    domain.shipped_names().join(", ")
                );
            }
            let file = domain.shipped_file(policy);
            let shown = shipped.describe(&file);
            let bytes = shipped.read(&file)?;
            parse_policy(domain, &bytes, &shown, &file).with_context(|| {
                format!(
                    "cannot load the shipped policy {policy} (regenerate it with \
                     `cargo xtask train-policies`)"
                )
            })
        }
        _ if looks_like_a_path(policy) => load_policy_file(domain, Path::new(policy)),
        _ => bail!(
            "unknown policy {policy:?}: expected uniform, {} or the path of a policy file",
            domain.shipped_names().join(", ")
        ),
    }
}

/// A name with a path separator or an extension, or an existing file, is taken as a path.
fn looks_like_a_path(policy: &str) -> bool {
    policy.contains('/')
        || policy.contains('\\')
        || policy.contains('.')
        || Path::new(policy).exists()
}

/// Reads a policy file (at most [`checkpoint::MAX_FILE_BYTES`]) and checks it fits `domain`.
pub fn load_policy_file(domain: Domain, path: &Path) -> Result<DomainPolicy> {
    let policy = read_policy_file(path)?;
    check_fits(domain, &policy)
        .with_context(|| format!("{} does not fit {}", path.display(), domain.name()))?;
    Ok(policy)
}

/// Reads a policy file (at most [`checkpoint::MAX_FILE_BYTES`]) of any domain: a softmax
/// table or a Gaussian MLP, as JSON or checkpoint.
pub fn read_policy_file(path: &Path) -> Result<DomainPolicy> {
    let shown = path.display().to_string();
    if path.is_dir() {
        bail!("cannot read policy file {shown}: it is a directory");
    }
    let bytes = checkpoint::read_bounded(path, checkpoint::MAX_FILE_BYTES)
        .with_context(|| format!("cannot read policy file {shown}"))?;
    let name = path
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());
    parse_any_policy(&bytes, &shown, &name)
}

/// A policy from a file's bytes, checked to fit `domain`.
fn parse_policy(domain: Domain, bytes: &[u8], shown: &str, name: &str) -> Result<DomainPolicy> {
    let policy = parse_any_policy(bytes, shown, name)?;
    check_fits(domain, &policy)
        .with_context(|| format!("{shown} does not fit {}", domain.name()))?;
    Ok(policy)
}

/// A policy from a file's bytes: a checkpoint when it starts like one or is named `*.bin`,
/// JSON otherwise; `shown` names it in messages.
fn parse_any_policy(bytes: &[u8], shown: &str, name: &str) -> Result<DomainPolicy> {
    if bytes.is_empty() {
        bail!(
            "{shown} is empty: a policy file is a softmax-table or gaussian-mlp JSON file, or a \
             checkpoint"
        );
    }
    let checkpoint_like = bytes.starts_with(checkpoint::MAGIC)
        || checkpoint::MAGIC.starts_with(bytes)
        || name.ends_with(".bin");
    let policy = if checkpoint_like {
        let kind = checkpoint::peek_kind(bytes).with_context(|| shown.to_owned())?;
        match kind {
            PolicyKind::SoftmaxTable => DomainPolicy::Table(
                checkpoint::from_bytes(bytes).with_context(|| shown.to_owned())?,
            ),
            PolicyKind::GaussianMlp => DomainPolicy::Gaussian(
                checkpoint::from_bytes(bytes).with_context(|| shown.to_owned())?,
            ),
            other => bail!(
                "{shown}: a {} checkpoint is not supported here",
                other.name()
            ),
        }
    } else {
        let text = std::str::from_utf8(bytes).map_err(|_| {
            anyhow::anyhow!(
                "{shown} is neither a policy checkpoint (it does not start with the magic bytes \
                 BPSPOLCY) nor a JSON policy file (it is not UTF-8 text)"
            )
        })?;
        // A byte-order mark is not JSON, but editors write one.
        let text = text.strip_prefix('\u{feff}').unwrap_or(text);
        parse_json_policy(text).with_context(|| shown.to_owned())?
    };
    Ok(policy)
}

/// A JSON policy file: a softmax table (SPEC §4) or a Gaussian MLP's serde form.
fn parse_json_policy(text: &str) -> Result<DomainPolicy> {
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| {
        if e.to_string().starts_with("number out of range") {
            anyhow::anyhow!(
                "a number at line {}, column {} is not finite (too large for a 64-bit float)",
                e.line(),
                e.column()
            )
        } else {
            anyhow::anyhow!("not a valid JSON policy file ({e})")
        }
    })?;
    let kind = value.get("kind").and_then(serde_json::Value::as_str);
    match kind {
        Some(ope_policies::SOFTMAX_TABLE_KIND) => {
            Ok(DomainPolicy::Table(SoftmaxTable::from_json(text)?))
        }
        Some(ope_policies::GAUSSIAN_MLP_KIND) => Ok(DomainPolicy::Gaussian(
            serde_json::from_value(value).map_err(ope_policies::Error::from)?,
        )),
        Some(other) => bail!(
            "unknown policy kind {other:?}; expected {:?} or {:?}",
            ope_policies::SOFTMAX_TABLE_KIND,
            ope_policies::GAUSSIAN_MLP_KIND
        ),
        None => bail!("not a policy file: no string field \"kind\""),
    }
}

/// Checks that a policy is of the domain's kind and shape.
pub fn check_fits(domain: Domain, policy: &DomainPolicy) -> Result<()> {
    match (policy, domain.n_states(), domain.observation_dim()) {
        (DomainPolicy::Table(table), Some(n_states), _) => {
            table.check_shape(n_states, Gridworld::N_ACTIONS)?;
        }
        (DomainPolicy::Gaussian(mlp), _, Some(observation_dim)) => {
            mlp.check_dims(observation_dim, 1)?;
        }
        (DomainPolicy::Table(_), None, _) => bail!(
            "it holds a {} policy, but {} needs a {} policy",
            ope_policies::SOFTMAX_TABLE_KIND,
            domain.name(),
            ope_policies::GAUSSIAN_MLP_KIND
        ),
        (DomainPolicy::Gaussian(_), Some(_), _) => bail!(
            "it holds a {} policy, but {} needs a {} policy",
            ope_policies::GAUSSIAN_MLP_KIND,
            domain.name(),
            ope_policies::SOFTMAX_TABLE_KIND
        ),
        _ => unreachable!("every domain is tabular or continuous"),
    }
    Ok(())
}

/// The exact value ρ(π) of a softmax table on a gridworld, by dynamic programming on the
/// table's own probabilities (computed with the pure-Rust libm, so the bits are the same on
/// every machine).
pub fn exact_value(domain: Domain, table: &SoftmaxTable) -> Result<f64> {
    let gridworld = domain
        .gridworld()
        .ok_or_else(|| anyhow::anyhow!("{} has no exact evaluation", domain.name()))?;
    Ok(gridworld
        .mdp()
        .evaluate_table(table.probability_matrix())?
        .value())
}

/// The Monte Carlo value of `policy` on `domain` from `n_rollouts` roll-outs seeded by `seed`,
/// advancing `progress` by the roll-outs each worker finishes.
pub fn monte_carlo(
    domain: Domain,
    policy: &DomainPolicy,
    n_rollouts: usize,
    seed: u64,
    progress: &Progress,
) -> Result<MonteCarloValue> {
    let progress = &|n| progress.advance(n);
    use ope_envs::monte_carlo_value_with_progress as mc;
    // ope-envs' roll-out error already quotes its source: flatten it so that the message is
    // not repeated by the error chain.
    let flat = |e: ope_envs::Error| anyhow::anyhow!("{e}");
    let value = match (domain, policy) {
        (Domain::Gridworld | Domain::StochasticGridworld, DomainPolicy::Table(table)) => {
            let gridworld = domain.gridworld().expect("a gridworld");
            mc(&gridworld, table, n_rollouts, seed, progress).map_err(flat)?
        }
        (Domain::CartPoleSwingUp, DomainPolicy::Gaussian(mlp)) => {
            mc(&CartPoleSwingUp::default(), mlp, n_rollouts, seed, progress).map_err(flat)?
        }
        (Domain::Acrobot, DomainPolicy::Gaussian(mlp)) => {
            mc(&Acrobot::default(), mlp, n_rollouts, seed, progress).map_err(flat)?
        }
        _ => bail!("the policy does not fit {}", domain.name()),
    };
    Ok(value)
}
