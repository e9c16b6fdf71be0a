//! The tabular problems of `exact-mse`, `best-behavior` and `design`: a built-in gridworld
//! (`--domain`) or a user's MDP file (`--mdp`, SPEC §8.7), and the softmax-table or
//! time-dependent-table policies that fit it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use ope_envs::TabularMdp;
use ope_policies::checkpoint::{self, PolicyKind};
use ope_policies::{SoftmaxTable, TIME_DEPENDENT_TABLE_KIND, TimeDependentTable};

use crate::domains::{self, Domain, DomainPolicy, ShippedPolicies};

/// `--domain D` or `--mdp FILE`: exactly one is required.
#[derive(clap::Args, Debug, Clone)]
#[group(required = true, multiple = false)]
pub struct Source {
    /// A built-in tabular domain: gridworld or stochastic-gridworld.
    #[arg(long, value_enum)]
    pub domain: Option<Domain>,
    /// A tabular MDP file (JSON, SPEC §8.7), instead of --domain.
    #[arg(long, value_name = "FILE")]
    pub mdp: Option<PathBuf>,
}

/// A tabular MDP the exact oracle and the design work on.
#[derive(Debug, Clone)]
pub struct TabularProblem {
    /// The built-in domain it is, if any (its shipped policies can then be named).
    pub domain: Option<Domain>,
    /// What messages call it: the domain's name, or the MDP file's path.
    pub name: String,
    /// The MDP.
    pub mdp: TabularMdp,
}

/// A behavior policy of a tabular problem: stationary, or one table per time step.
#[derive(Debug, Clone)]
pub enum Behavior {
    /// A softmax table, the same at every step.
    Stationary(SoftmaxTable),
    /// μ_t for t < n_steps, then the last table (`time-dependent-table`, as `bps design`
    /// writes it).
    TimeDependent(TimeDependentTable),
}

impl TabularProblem {
    /// The MDP of a built-in tabular domain.
    ///
    /// # Errors
    /// For a continuous domain, which has no exact oracle.
    pub fn domain(domain: Domain) -> Result<Self> {
        let Some(gridworld) = domain.gridworld() else {
            bail!(
                "the exact oracle needs a tabular domain (gridworld or stochastic-gridworld) or \
                 an MDP file (--mdp), not {}",
                domain.name()
            );
        };
        Ok(Self {
            domain: Some(domain),
            name: domain.name().to_owned(),
            mdp: gridworld.mdp().clone(),
        })
    }

    /// A user's MDP, called `name` in messages.
    pub fn user(mdp: TabularMdp, name: impl Into<String>) -> Self {
        Self {
            domain: None,
            name: name.into(),
            mdp,
        }
    }

    /// The MDP of an MDP file (SPEC §8.7).
    ///
    /// # Errors
    /// The reader's, naming the file and the field.
    pub fn load(path: &Path) -> Result<Self> {
        let mdp = TabularMdp::load_json(path)?;
        Ok(Self::user(mdp, path.display().to_string()))
    }

    /// `--domain D` or `--mdp FILE`.
    ///
    /// # Errors
    /// As [`TabularProblem::domain`] and [`TabularProblem::load`].
    pub fn from_source(source: &Source) -> Result<Self> {
        match (source.domain, &source.mdp) {
            (Some(domain), None) => Self::domain(domain),
            (None, Some(path)) => Self::load(path),
            _ => bail!("give exactly one of --domain and --mdp"),
        }
    }

    /// S and A.
    pub fn shape(&self) -> (usize, usize) {
        (self.mdp.n_states(), self.mdp.n_actions())
    }

    /// Checks that a softmax table (the `role` policy: "evaluation" or "behavior") fits.
    ///
    /// # Errors
    /// Naming both shapes.
    pub fn check_table(&self, table: &SoftmaxTable, role: &str) -> Result<()> {
        self.fits(table, &format!("the {role} policy"))
    }

    /// Checks that `table`, called `described` in the message, fits.
    fn fits(&self, table: &SoftmaxTable, described: &str) -> Result<()> {
        let (n_states, n_actions) = self.shape();
        table
            .check_shape(n_states, n_actions)
            .with_context(|| format!("{described} does not fit {}", self.name))
    }

    /// The evaluation policy `name`: `uniform`, a shipped policy of a built-in domain (pi1,
    /// pi2), or a softmax-table file (JSON or checkpoint) of the MDP's shape.
    ///
    /// # Errors
    /// An unknown name, a file that cannot be read, of another kind (a time-dependent table
    /// included: the evaluation policy is stationary) or of another shape.
    pub fn evaluation_policy(&self, name: &str) -> Result<SoftmaxTable> {
        match self.policy(name, "evaluation")? {
            Behavior::Stationary(table) => Ok(table),
            Behavior::TimeDependent(_) => bail!(
                "{name} holds a {TIME_DEPENDENT_TABLE_KIND} policy, but the evaluation policy \
                 must be a stationary softmax-table"
            ),
        }
    }

    /// The behavior policy `name`: as [`TabularProblem::evaluation_policy`], or a
    /// time-dependent-table file (JSON or checkpoint) of the MDP's states and actions.
    ///
    /// # Errors
    /// As [`TabularProblem::evaluation_policy`].
    pub fn behavior_policy(&self, name: &str) -> Result<Behavior> {
        self.policy(name, "behavior")
    }

    fn policy(&self, name: &str, role: &str) -> Result<Behavior> {
        let (n_states, n_actions) = self.shape();
        if let Some(domain) = self.domain {
            if let Some(table) = read_time_dependent(name)? {
                self.check_time_dependent(&table, name, role)?;
                return Ok(Behavior::TimeDependent(table));
            }
            return match domains::resolve_policy(domain, name, ShippedPolicies::Embedded)? {
                DomainPolicy::Table(table) => Ok(Behavior::Stationary(table)),
                DomainPolicy::Gaussian(_) => bail!("{name} is not a softmax table"),
            };
        }
        match name {
            "uniform" => Ok(Behavior::Stationary(SoftmaxTable::uniform(
                n_states, n_actions,
            )?)),
            "pi1" | "pi2" | "pie" => bail!(
                "{name} is a shipped policy of the built-in domains; with --mdp the {role} \
                 policy is uniform or a {} file",
                if role == "behavior" {
                    "softmax-table or time-dependent-table"
                } else {
                    "softmax-table"
                }
            ),
            _ => {
                if let Some(table) = read_time_dependent(name)? {
                    self.check_time_dependent(&table, name, role)?;
                    return Ok(Behavior::TimeDependent(table));
                }
                match domains::read_policy_file(Path::new(name))? {
                    DomainPolicy::Table(table) => {
                        self.fits(&table, &format!("the {role} policy {name}"))?;
                        Ok(Behavior::Stationary(table))
                    }
                    DomainPolicy::Gaussian(_) => bail!(
                        "{name} holds a {} policy, but a tabular MDP needs a {} policy",
                        ope_policies::GAUSSIAN_MLP_KIND,
                        ope_policies::SOFTMAX_TABLE_KIND
                    ),
                }
            }
        }
    }

    fn check_time_dependent(
        &self,
        table: &TimeDependentTable,
        name: &str,
        role: &str,
    ) -> Result<()> {
        let (n_states, n_actions) = self.shape();
        if (table.n_states(), table.n_actions()) != (n_states, n_actions) {
            bail!(
                "the {role} policy {name} does not fit {}: it has {} states × {} actions, the MDP \
                 {n_states} × {n_actions}",
                self.name,
                table.n_states(),
                table.n_actions()
            );
        }
        Ok(())
    }
}

impl Behavior {
    /// The probabilities the exact oracle takes: one S×A table, or one per step.
    pub fn probabilities(&self) -> &[f64] {
        match self {
            Self::Stationary(table) => table.probability_matrix(),
            Self::TimeDependent(table) => table.probability_layers(),
        }
    }
}

/// A time-dependent-table file (JSON or checkpoint) at `name`, or `None` when `name` is not a
/// file or holds another kind of policy.
fn read_time_dependent(name: &str) -> Result<Option<TimeDependentTable>> {
    let path = Path::new(name);
    if !path.is_file() {
        return Ok(None);
    }
    let bytes = checkpoint::read_bounded(path, checkpoint::MAX_FILE_BYTES)
        .with_context(|| format!("cannot read policy file {name}"))?;
    if bytes.starts_with(checkpoint::MAGIC) {
        if checkpoint::peek_kind(&bytes).ok() != Some(PolicyKind::TimeDependentTable) {
            return Ok(None);
        }
        let table = checkpoint::from_bytes(&bytes).with_context(|| name.to_owned())?;
        return Ok(Some(table));
    }
    let Ok(text) = std::str::from_utf8(&bytes) else {
        return Ok(None);
    };
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let kind = serde_json::from_str::<serde_json::Value>(text)
        .ok()
        .and_then(|v| v.get("kind").and_then(|k| k.as_str()).map(str::to_owned));
    if kind.as_deref() != Some(TIME_DEPENDENT_TABLE_KIND) {
        return Ok(None);
    }
    let table = TimeDependentTable::from_json(text).with_context(|| name.to_owned())?;
    Ok(Some(table))
}
