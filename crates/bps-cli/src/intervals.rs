//! The interval flags of `bps estimate` and `bps bpg` (`--ci METHOD`, `--lower-bound LEVEL`)
//! and what they print: the 95% interval of the chosen method (`ci95`, with `ci_method`) and,
//! when asked for, a one-sided lower bound (`lower_bound`), as `ope_core::intervals` computes
//! them (SPEC §1.7).

use anyhow::{Result, bail};
use ope_core::intervals::{ConfidenceBounds, IntervalMethod};

use crate::domains::Loaded;
use crate::search::MethodKind;

/// An interval method as a flag value, by its library name ([`IntervalMethod::name`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CiArg(pub IntervalMethod);

/// [`IntervalMethod::ALL`] as flag values.
const CI_ARGS: [CiArg; IntervalMethod::ALL.len()] = {
    let mut args = [CiArg(IntervalMethod::Normal); IntervalMethod::ALL.len()];
    let mut i = 0;
    while i < args.len() {
        args[i] = CiArg(IntervalMethod::ALL[i]);
        i += 1;
    }
    args
};

impl clap::ValueEnum for CiArg {
    fn value_variants<'a>() -> &'a [Self] {
        &CI_ARGS
    }

    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        let help = match self.0 {
            IntervalMethod::Normal => "estimate ± 1.96 standard errors",
            IntervalMethod::T => "Student's t with N − 1 degrees of freedom",
            IntervalMethod::Bootstrap => {
                "studentized bootstrap, resampling within each batch (the default)"
            }
            IntervalMethod::Bernstein => {
                "empirical Bernstein; needs bounds on the values (mc: the return range)"
            }
            IntervalMethod::Betting => "betting (Waudby-Smith & Ramdas); needs bounds",
            IntervalMethod::BettingCs => {
                "betting, valid at every number of trajectories at once; needs bounds"
            }
        };
        Some(clap::builder::PossibleValue::new(self.0.name()).help(help))
    }
}

/// The interval flags.
#[derive(clap::Args, Debug, Clone, Copy, Default)]
pub struct IntervalFlags {
    /// How ci95 is computed: normal, t, bootstrap (the default), or, for values with known
    /// bounds (mc's returns; --value-range in `bps estimate`), bernstein, betting or
    /// betting-cs.
    #[arg(long, value_enum)]
    pub ci: Option<CiArg>,
    /// Also print a one-sided lower bound at this level (for example 0.95): the value is at
    /// least the bound with this probability, by the --ci method.
    #[arg(long)]
    pub lower_bound: Option<f64>,
}

impl IntervalFlags {
    /// The method asked for, or the default.
    pub fn method(&self) -> IntervalMethod {
        self.ci.map_or(IntervalMethod::DEFAULT, |c| c.0)
    }

    /// Refuses a lower-bound level outside (0, 1).
    pub fn check(&self) -> Result<()> {
        if let Some(level) = self.lower_bound {
            if !(level > 0.0 && level < 1.0) {
                bail!("--lower-bound must lie strictly between 0 and 1, got {level}");
            }
        }
        Ok(())
    }
}

/// A one-sided lower bound as printed: `{"level", "value"}`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LowerBound {
    /// The confidence level.
    pub level: f64,
    /// The bound.
    pub value: f64,
}

/// What the interval flags print.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Intervals {
    /// The method.
    pub method: IntervalMethod,
    /// The two-sided 95% interval.
    pub ci95: [f64; 2],
    /// The lower bound asked for.
    pub lower_bound: Option<LowerBound>,
    /// Whether the default bootstrap could not bound the values and the t interval took its
    /// place.
    pub fell_back: bool,
}

impl Intervals {
    /// The 95% interval and, at `lower_level`, the lower bound, from `bounds`.
    pub fn of(bounds: &ConfidenceBounds<'_>, lower_level: Option<f64>) -> Result<Self> {
        Ok(Self {
            method: bounds.method(),
            ci95: bounds.interval(0.95)?,
            lower_bound: lower_level
                .map(|level| -> Result<LowerBound> {
                    Ok(LowerBound {
                        level,
                        value: bounds.lower_bound(level)?,
                    })
                })
                .transpose()?,
            fell_back: false,
        })
    }

    /// Whether every end is finite.
    fn is_finite(&self) -> bool {
        self.ci95.iter().all(|x| x.is_finite())
            && self.lower_bound.is_none_or(|b| b.value.is_finite())
    }

    /// The intervals by the method of `flags`, computed by `compute`. The bootstrap has
    /// infinite ends when the values have too few distinct ones (two trajectories, or nearly
    /// all equal): asked for by name that is an error; as the default, the t interval takes
    /// its place and says so (`ci_method` "t").
    pub fn by_flags(
        flags: &IntervalFlags,
        compute: impl Fn(IntervalMethod) -> Result<Self>,
    ) -> Result<Self> {
        let method = flags.method();
        let intervals = compute(method)?;
        if intervals.is_finite() {
            return Ok(intervals);
        }
        if flags.ci.is_some() {
            bail!(
                "--ci {method} cannot bound the interval: the values have too few distinct ones \
                 (more than 2.5% of the bootstrap's resamples have no spread); use --ci t"
            );
        }
        Ok(Self {
            fell_back: true,
            ..compute(IntervalMethod::T)?
        })
    }
}

/// The bounds on every per-trajectory value of a run of `kind` on `loaded`, known before the
/// run: the range of the returns for Monte Carlo (by dynamic programming on a gridworld, from
/// the reward bounds on the continuous domains); `None` for every other method, whose values
/// carry importance weights or model values without a bound.
pub fn value_bounds(loaded: &Loaded, kind: &MethodKind) -> Option<[f64; 2]> {
    if !matches!(kind, MethodKind::Mc) {
        return None;
    }
    Some(match loaded {
        Loaded::Tabular { gridworld, .. } => gridworld.mdp().return_range(),
        Loaded::CartPole { environment, .. } => environment.return_range(),
        Loaded::Acrobot { environment, .. } => environment.return_range(),
    })
}

/// The run's intervals by the method of `flags`; a bounded method needs `bounds`, and its
/// refusal says which methods have them.
pub fn of_run(
    report: &bps::RunReport,
    flags: &IntervalFlags,
    bounds: Option<[f64; 2]>,
    method_name: &str,
) -> Result<Intervals> {
    check_bounds(flags, bounds, method_name)?;
    Intervals::by_flags(flags, |method| {
        Intervals::of(
            &report.confidence_bounds(method, bounds)?,
            flags.lower_bound,
        )
    })
}

/// Refuses a bounded method when the values have no bounds.
pub fn check_bounds(
    flags: &IntervalFlags,
    bounds: Option<[f64; 2]>,
    method_name: &str,
) -> Result<()> {
    let method = flags.method();
    if method.needs_bounds() && bounds.is_none() {
        bail!(
            "--ci {method} needs bounds on every per-trajectory value, known in advance, and \
             only mc on a built-in domain has them (the range of the returns); the values of \
             --method {method_name} have none (importance weights and model values are \
             unbounded): use normal, t or bootstrap"
        );
    }
    Ok(())
}
