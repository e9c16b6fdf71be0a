//! The command line's names for domains and policies, in one place: `gridworld`,
//! `stochastic-gridworld`, `cartpole-swingup`, `acrobot`; `uniform`, `pi1`, `pi2`, `pie` or a
//! policy file. Every subcommand that takes `DOMAIN --policy POLICY` resolves them here, and
//! evaluates a resolved policy (exactly, or by Monte Carlo) through [`exact_value`] and
//! [`monte_carlo`].

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicU64;

use anyhow::{Context, Result, bail};
use ope_envs::{Acrobot, CartPoleSwingUp, Gridworld, MonteCarloValue};
use ope_policies::checkpoint::{self, PolicyKind};
use ope_policies::{GaussianMlp, MlpConfig, SoftmaxTable};

/// The seed of Monte Carlo ground truth when none is given (`ground-truth --seed`), and the one
/// the shipped continuous policies' values were computed with.
pub(crate) const GROUND_TRUTH_SEED: u64 = 20_170_806;

/// One of the paper's four domains; serialised by its command-line name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub(crate) enum Domain {
    /// The deterministic 4x4 gridworld.
    #[serde(rename = "gridworld")]
    Gridworld,
    /// The 10x10 gridworld with slips.
    #[serde(rename = "stochastic-gridworld")]
    StochasticGridworld,
    /// Cart-pole swing-up.
    #[serde(rename = "cartpole-swingup")]
    CartPoleSwingUp,
    /// Acrobot swing-up.
    #[serde(rename = "acrobot")]
    Acrobot,
}

impl Domain {
    /// Every domain, in the order of the paper.
    pub(crate) const ALL: [Self; 4] = [
        Self::Gridworld,
        Self::StochasticGridworld,
        Self::CartPoleSwingUp,
        Self::Acrobot,
    ];

    /// The command-line name, also the prefix of the domain's shipped policy files.
    pub(crate) fn name(self) -> &'static str {
        match self {
            Self::Gridworld => "gridworld",
            Self::StochasticGridworld => "stochastic-gridworld",
            Self::CartPoleSwingUp => "cartpole-swingup",
            Self::Acrobot => "acrobot",
        }
    }

    /// The domain called `name`.
    pub(crate) fn from_name(name: &str) -> Result<Self> {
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
    pub(crate) fn is_tabular(self) -> bool {
        matches!(self, Self::Gridworld | Self::StochasticGridworld)
    }

    /// The gridworld of a tabular domain.
    pub(crate) fn gridworld(self) -> Option<Gridworld> {
        match self {
            Self::Gridworld => Some(Gridworld::deterministic()),
            Self::StochasticGridworld => Some(Gridworld::stochastic()),
            _ => None,
        }
    }

    /// The number of states of a tabular domain.
    pub(crate) fn n_states(self) -> Option<usize> {
        self.gridworld().map(|g| g.n_states())
    }

    /// The observation length of a continuous domain.
    pub(crate) fn observation_dim(self) -> Option<usize> {
        match self {
            Self::CartPoleSwingUp => Some(4),
            Self::Acrobot => Some(6),
            _ => None,
        }
    }

    /// The names of the shipped policies of this domain.
    pub(crate) fn shipped_names(self) -> &'static [&'static str] {
        if self.is_tabular() {
            &["pi1", "pi2"]
        } else {
            &["pie"]
        }
    }

    /// The file name of a shipped policy (`name` one of [`Self::shipped_names`]).
    pub(crate) fn shipped_file(self, name: &str) -> String {
        let extension = if self.is_tabular() { "json" } else { "bin" };
        format!("{}-{name}.{extension}", self.name())
    }
}

/// A domain's environment with an evaluation policy of its class, ready to run.
pub(crate) enum Loaded {
    /// A gridworld and a softmax table.
    Tabular {
        gridworld: Gridworld,
        policy: SoftmaxTable,
    },
    /// Cart-pole swing-up and a Gaussian MLP.
    CartPole {
        environment: CartPoleSwingUp,
        policy: GaussianMlp,
    },
    /// Acrobot and a Gaussian MLP.
    Acrobot {
        environment: Acrobot,
        policy: GaussianMlp,
    },
}

impl Loaded {
    /// Pairs `domain` with `policy`, which must be of the domain's class.
    pub(crate) fn new(domain: Domain, policy: DomainPolicy) -> Result<Self> {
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
}

/// The ground truth stored beside a shipped policy, `<domain>-<name>.meta.json`: its value and
/// standard error (0 when exact).
pub(crate) fn shipped_truth(domain: Domain, name: &str) -> Result<(f64, f64)> {
    let path = shipped_policies_dir().join(format!("{}-{name}.meta.json", domain.name()));
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read the ground truth in {}", path.display()))?;
    let meta: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{} is not valid JSON", path.display()))?;
    match (meta["value"].as_f64(), meta["std_error"].as_f64()) {
        (Some(value), Some(std_error)) if value.is_finite() && std_error.is_finite() => {
            Ok((value, std_error))
        }
        _ => bail!(
            "{} has no finite \"value\" and \"std_error\"",
            path.display()
        ),
    }
}

/// A policy for a domain: a softmax table (gridworlds) or a Gaussian MLP (continuous).
#[derive(Debug, Clone)]
pub(crate) enum DomainPolicy {
    /// π(a|s) = softmax(θ_s).
    Table(SoftmaxTable),
    /// A Gaussian with an MLP mean.
    Gaussian(GaussianMlp),
}

/// The repository's root (xtask lives one folder below it).
pub(crate) fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("xtask lives inside the workspace")
        .to_path_buf()
}

/// `data/policies/` of the repository: where the shipped evaluation policies live.
pub(crate) fn shipped_policies_dir() -> PathBuf {
    workspace_root().join("data").join("policies")
}

/// The uniform policy of a domain: θ = 0 for a gridworld; for a continuous domain a Gaussian
/// with mean 0 and standard deviation 1 in every state (an MLP without hidden layers whose
/// weights, bias and log σ are all 0).
pub(crate) fn uniform_policy(domain: Domain) -> DomainPolicy {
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
/// are read from `policies_dir`. The file is checked to fit the domain.
pub(crate) fn resolve_policy(
    domain: Domain,
    policy: &str,
    policies_dir: &Path,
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
            let path = policies_dir.join(domain.shipped_file(policy));
            load_policy_file(domain, &path).with_context(|| {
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

/// Reads a policy file and checks it fits `domain`.
pub(crate) fn load_policy_file(domain: Domain, path: &Path) -> Result<DomainPolicy> {
    let shown = path.display();
    let bytes = std::fs::read(path).with_context(|| format!("cannot read policy file {shown}"))?;
    let policy = if bytes.starts_with(checkpoint::MAGIC) {
        let kind = checkpoint::peek_kind(&bytes).with_context(|| format!("{shown}"))?;
        match kind {
            PolicyKind::SoftmaxTable => DomainPolicy::Table(
                checkpoint::from_bytes(&bytes).with_context(|| format!("{shown}"))?,
            ),
            PolicyKind::GaussianMlp => DomainPolicy::Gaussian(
                checkpoint::from_bytes(&bytes).with_context(|| format!("{shown}"))?,
            ),
            other => bail!(
                "{shown}: a {} checkpoint is not supported here",
                other.name()
            ),
        }
    } else {
        let text = std::str::from_utf8(&bytes).map_err(|_| {
            anyhow::anyhow!(
                "{shown} is neither a policy checkpoint nor a JSON policy file (not UTF-8 text)"
            )
        })?;
        parse_json_policy(text).with_context(|| format!("{shown}"))?
    };
    check_fits(domain, &policy)
        .with_context(|| format!("{shown} does not fit {}", domain.name()))?;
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
fn check_fits(domain: Domain, policy: &DomainPolicy) -> Result<()> {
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
pub(crate) fn exact_value(domain: Domain, table: &SoftmaxTable) -> Result<f64> {
    let gridworld = domain
        .gridworld()
        .ok_or_else(|| anyhow::anyhow!("{} has no exact evaluation", domain.name()))?;
    Ok(gridworld
        .mdp()
        .evaluate_table(table.probability_matrix())?
        .value())
}

/// The Monte Carlo value of `policy` on `domain` from `n_rollouts` roll-outs seeded by `seed`,
/// adding finished roll-outs to `progress`.
pub(crate) fn monte_carlo(
    domain: Domain,
    policy: &DomainPolicy,
    n_rollouts: usize,
    seed: u64,
    progress: &AtomicU64,
) -> Result<MonteCarloValue> {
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
