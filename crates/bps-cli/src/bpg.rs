//! `bps bpg --domain D --policy P --method M [--iterations N] [--batch K]
//! [--update sgd|natural] [--step-size A] [--kl-radius D] [--kappa K] [--initial-state-draws M]
//! [--model state|action] [--epsilon E] [--ci METHOD] [--lower-bound LEVEL] [--seed S]
//! [--threads T] [--json]`: one behavior-policy-search run, with its final estimate and
//! interval (by `--ci`, see [`crate::intervals`]), how the uncentered variance moved, and
//! whether the run can be trusted.

use anyhow::{Result, bail};
use bps::{NaturalConfig, SgdConfig, TrustRadius, UpdateConfig};

use crate::args::{parse_count, parse_seed};
use crate::domains::{self, Domain, Loaded, ShippedPolicies};
use crate::intervals::{self, IntervalFlags, Intervals, LowerBound};
use crate::output::six;
use crate::progress::with_progress;
use crate::search::{
    MethodKind, RunSpec, ValueModelKind, batch_size, default_initial_state_draws,
    default_step_size, default_update, default_value_model, run_search,
};

/// A behavior-search method, as on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// On-policy Monte Carlo.
    Mc,
    /// On-policy doubly robust estimates with a model of earlier batches.
    Dr,
    /// BPG with importance sampling.
    Bpg,
    /// BPG with per-decision importance sampling.
    PdisBpg,
    /// BPG with doubly robust estimates and a model of earlier batches.
    DrBpg,
    /// The cross-entropy method scored by uncounted trajectories.
    OracleCem,
    /// The closed-form variance-optimal behavior of PDIS on the model of earlier batches
    /// (tabular domains).
    Design,
    /// The same for DR with the model's v̂, q̂.
    DrDesign,
    /// The design of the true MDP: an oracle, for reference (built-in tabular domains).
    DesignExact,
}

impl Method {
    /// The name on the command line and in the JSON output.
    pub fn name(self) -> &'static str {
        match self {
            Method::Mc => "mc",
            Method::Dr => "dr",
            Method::Bpg => "bpg",
            Method::PdisBpg => "pdis-bpg",
            Method::DrBpg => "dr-bpg",
            Method::OracleCem => "oracle-cem",
            Method::Design => "design",
            Method::DrDesign => "dr-design",
            Method::DesignExact => "design-exact",
        }
    }

    /// Whether the method is one of the design methods (which take `--epsilon`).
    pub fn is_design(self) -> bool {
        matches!(
            self,
            Method::Design | Method::DrDesign | Method::DesignExact
        )
    }

    /// Whether the method takes an update rule (the BPG methods).
    pub fn has_update_rule(self) -> bool {
        matches!(self, Method::Bpg | Method::PdisBpg | Method::DrBpg)
    }

    /// Whether its gradient coefficients are per-decision (PDIS-BPG and DR-BPG), whose default
    /// sgd step ([`crate::search::default_step_size`]) is set apart from IS-BPG's.
    pub fn is_per_decision(self) -> bool {
        matches!(self, Method::PdisBpg | Method::DrBpg)
    }
}

/// An update rule, as on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Rule {
    /// θ − αĝ.
    Sgd,
    /// A natural-gradient trust-region step.
    Natural,
}

/// The update-rule flags of `bps bpg` (keyword arguments of the Python module's `search`).
#[derive(clap::Args, Debug, Clone, Copy, Default)]
pub struct UpdateFlags {
    /// The update rule: sgd (θ − αĝ) or natural (a natural-gradient trust-region step).
    /// Default: natural with the automatic radius κ = 0.005, which needs no step size tuned
    /// to the rewards (its Fisher matrix uses every step of the batch on the gridworlds, 2,500
    /// of them on the continuous domains); --step-size alone means sgd, and --kl-radius or
    /// --kappa alone mean natural.
    #[arg(long, value_enum)]
    pub update: Option<Rule>,
    /// sgd's α (default: the step size the reproduce experiments use for this domain, policy
    /// and method).
    #[arg(long, allow_hyphen_values = true)]
    pub step_size: Option<f64>,
    /// natural's fixed trust-region radius δ (a mean per-state KL).
    #[arg(long, allow_hyphen_values = true)]
    pub kl_radius: Option<f64>,
    /// natural's automatic radius δ = κ·Var̂(OPE)/(2·mean(OPE²)·T̄): the share κ of the
    /// batch's variance one step may cost (default 0.005).
    #[arg(long, allow_hyphen_values = true)]
    pub kappa: Option<f64>,
}

/// Flags of `bps bpg`.
#[derive(clap::Args)]
#[command(allow_negative_numbers = true)]
pub struct Args {
    /// The domain.
    #[arg(long, value_enum)]
    domain: Domain,
    /// uniform, pi1 or pi2 (gridworlds), pie (continuous domains), or a policy file.
    #[arg(long)]
    policy: String,
    /// The method.
    #[arg(long, value_enum, default_value_t = Method::Bpg)]
    method: Method,
    /// Iterations (default 100 on the gridworlds, 50 on the continuous domains).
    #[arg(long, value_parser = parse_count)]
    iterations: Option<usize>,
    /// k, trajectories per iteration (default SPEC §4's: 100 on the gridworlds, 500 otherwise).
    #[arg(long, value_parser = parse_count)]
    batch: Option<usize>,
    /// The update rule and its settings.
    #[command(flatten)]
    update: UpdateFlags,
    /// dr and dr-bpg: M, initial states drawn per trajectory from the domain's reset (no
    /// policy runs, no environment step) for the start-state control variate
    /// DR − v̂(S₀) + (1/M) Σ_m v̂(S₀^m); 0 turns it off. It assumes the initial-state
    /// distribution can be sampled on its own, as a simulator's reset can. Default: 32 on the
    /// continuous domains, 0 on the gridworlds (one start cell: it would change nothing).
    #[arg(long)]
    initial_state_draws: Option<usize>,
    /// design, dr-design, design-exact: ε ∈ (0, 1], the share of πe in the behavior
    /// (1 − ε)·μ* + ε·πe, which bounds every importance ratio by 1/ε (default 0.05).
    #[arg(long, allow_hyphen_values = true)]
    epsilon: Option<f64>,
    /// dr and dr-bpg on the continuous domains: the value model, fitted on earlier batches:
    /// state (v̂ only, q̂ := v̂: removes the variance the importance weights add) or action
    /// (q̂ with terms in the action standardised under πe, v̂ = E_πe q̂: also removes the
    /// variance of πe's own action noise). Default: action. The gridworlds always use the
    /// maximum-likelihood MDP model.
    #[arg(long, value_enum)]
    model: Option<ValueModelKind>,
    /// The run's seed.
    #[arg(long, default_value_t = 0, value_parser = parse_seed)]
    seed: u64,
    /// Worker threads (default: all cores). The output does not depend on it.
    #[arg(long, value_parser = parse_count)]
    threads: Option<usize>,
    /// How the final interval is computed, and a lower bound.
    #[command(flatten)]
    intervals: IntervalFlags,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    json: bool,
}

/// One iteration in the `--json` output.
#[derive(serde::Serialize)]
struct JsonIteration {
    iteration: usize,
    n_trajectories: usize,
    estimate: f64,
    batch_mean: f64,
    uncentered_variance: f64,
    kl_step: Option<f64>,
    trust_radius: Option<f64>,
    effective_sample_size: f64,
    mean_weight: f64,
    update: bps::method::Update,
    model_r_squared: Option<f64>,
}

/// The `--json` output, fields in the documented order.
#[derive(serde::Serialize)]
struct JsonOutput<'a> {
    method: &'a str,
    domain: &'a str,
    policy: &'a str,
    update: Option<UpdateConfig>,
    initial_state_draws: Option<usize>,
    epsilon: Option<f64>,
    model: Option<&'a str>,
    seed: u64,
    batch_size: usize,
    estimate: f64,
    std_error: f64,
    ci95: [f64; 2],
    ci_method: &'a str,
    lower_bound: Option<LowerBound>,
    n_trajectories: usize,
    n_steps: usize,
    termination: &'a str,
    diagnostics: &'a bps::Diagnostics,
    iterations: Vec<JsonIteration>,
}

/// The update rule the flags ask for, for a BPG method; `None` for a method without one (the
/// flags are then refused). `default` is the rule when no flag is given, `default_sgd` sgd's
/// step size when only `--update sgd` is.
pub fn update_rule(
    args: &UpdateFlags,
    method: Method,
    default: UpdateConfig,
    default_sgd: f64,
) -> Result<Option<UpdateConfig>> {
    let given = |flag: &str, value: Option<f64>| value.map(|v| (flag.to_string(), v));
    let flags: Vec<(String, f64)> = [
        given("--step-size", args.step_size),
        given("--kl-radius", args.kl_radius),
        given("--kappa", args.kappa),
    ]
    .into_iter()
    .flatten()
    .collect();
    if !method.has_update_rule() {
        if args.update.is_some() {
            bail!("--update has no effect on --method {}", method.name());
        }
        if let Some((flag, _)) = flags.first() {
            bail!("{flag} has no effect on --method {}", method.name());
        }
        return Ok(None);
    }
    for (flag, value) in &flags {
        if !(value.is_finite() && *value > 0.0) {
            bail!("{flag} must be finite and positive, got {value}");
        }
    }
    // --kl-radius and --kappa change only the radius of the domain's natural rule (which
    // states define the Fisher matrix stays the domain's).
    let natural = match default {
        UpdateConfig::Natural(config) => config,
        UpdateConfig::Sgd(_) => NaturalConfig::default(),
    };
    let rule = match (args.update, args.step_size, args.kl_radius, args.kappa) {
        (None, Some(_), kl, kappa) if kl.is_some() || kappa.is_some() => {
            let other = if kl.is_some() {
                "--kl-radius"
            } else {
                "--kappa"
            };
            bail!(
                "--step-size is sgd's and {other} is natural's: give one rule's settings, \
                 --step-size for sgd or one of --kl-radius and --kappa for natural"
            )
        }
        (_, _, Some(_), Some(_)) => {
            bail!("--kl-radius (a fixed radius) and --kappa (an automatic one) exclude each other")
        }
        (Some(Rule::Natural), Some(_), _, _) => {
            bail!("--step-size is sgd's; natural takes --kl-radius or --kappa")
        }
        (Some(Rule::Sgd), _, kl, kappa) if kl.is_some() || kappa.is_some() => {
            bail!("--kl-radius and --kappa are natural's; sgd takes --step-size")
        }
        (None, Some(alpha), None, None) | (Some(_), Some(alpha), None, None) => {
            UpdateConfig::Sgd(SgdConfig {
                step_size: alpha,
                ..SgdConfig::default()
            })
        }
        (_, None, Some(kl), None) => UpdateConfig::Natural(NaturalConfig {
            radius: TrustRadius::Fixed { kl },
            ..natural
        }),
        (_, None, None, Some(kappa)) => UpdateConfig::Natural(NaturalConfig {
            radius: TrustRadius::Automatic { kappa },
            ..natural
        }),
        (None, None, None, None) => default,
        (Some(rule), None, None, None) => match (rule, default) {
            (Rule::Sgd, default @ UpdateConfig::Sgd(_))
            | (Rule::Natural, default @ UpdateConfig::Natural(_)) => default,
            // sgd's default is the step size the sweep found best (the largest without collapse
            // on the continuous domains).
            (Rule::Sgd, _) => UpdateConfig::sgd(default_sgd),
            (Rule::Natural, _) => UpdateConfig::Natural(natural),
        },
        _ => bail!(
            "these update flags do not go together: give --step-size for sgd or one of \
             --kl-radius and --kappa for natural"
        ),
    };
    Ok(Some(rule))
}

/// Refuses a batch of fewer than 2 trajectories and a run of no iteration.
pub fn check_counts(batch: usize, iterations: usize) -> Result<()> {
    if batch < 2 {
        bail!(
            "--batch must be at least 2 (the baseline and the standard error need two), got {batch}"
        );
    }
    if iterations == 0 {
        bail!("--iterations must be at least 1");
    }
    Ok(())
}

/// Bytes one environment step of a batch takes at least: the step (observation, action,
/// reward, behavior log-probability) and what the estimators read of it (reward, log-ratio,
/// v̂, q̂), 32 bytes each for a gridworld.
const BYTES_PER_STEP: f64 = 64.0;

/// Bytes one iteration's record takes in the run's report.
const BYTES_PER_RECORD: f64 = std::mem::size_of::<bps::IterationRecord>() as f64;

/// Refuses a `batch` or a number of `iterations` whose memory is out of reach (one batch of
/// `horizon`-step trajectories is held at a time, and every iteration's record), naming it,
/// before anything is allocated.
pub fn check_memory(batch: usize, iterations: usize, horizon: usize) -> Result<()> {
    crate::args::check_memory(
        &format!("a batch of {batch} trajectories (--batch) of up to {horizon} steps"),
        batch as f64 * horizon as f64 * BYTES_PER_STEP,
    )?;
    crate::args::check_memory(
        &format!("a run of {iterations} iterations (--iterations), one record each,"),
        iterations as f64 * BYTES_PER_RECORD,
    )
}

/// M of the start-state control variate for a DR method (`flag`, or the domain's default);
/// `None` for the other methods, which refuse the flag.
pub fn initial_state_draws(
    method: Method,
    flag: Option<usize>,
    domain: Domain,
) -> Result<Option<usize>> {
    match (method, flag) {
        (Method::Dr | Method::DrBpg, draws) => Ok(Some(
            draws.unwrap_or_else(|| default_initial_state_draws(domain)),
        )),
        (_, Some(_)) => bail!(
            "--initial-state-draws has no effect on --method {}: it is a control variate of dr \
             and dr-bpg",
            method.name()
        ),
        (_, None) => Ok(None),
    }
}

/// ε of a design method (`flag`, or [`bps::DEFAULT_ADAPTIVE_EPSILON`]), checked to lie in
/// (0, 1]; `None` for the other methods, which refuse the flag.
pub fn design_epsilon(method: Method, flag: Option<f64>) -> Result<Option<f64>> {
    match (method.is_design(), flag) {
        (true, Some(epsilon)) if !(epsilon > 0.0 && epsilon <= 1.0) => {
            bail!("--epsilon must lie in (0, 1] (the share of πe in the behavior), got {epsilon}")
        }
        (true, flag) => Ok(Some(flag.unwrap_or(bps::DEFAULT_ADAPTIVE_EPSILON))),
        (false, Some(_)) => bail!(
            "--epsilon has no effect on --method {}: it is the floor of design, dr-design and \
             design-exact",
            method.name()
        ),
        (false, None) => Ok(None),
    }
}

/// The method as data for a design method with ε = `epsilon`; the other methods as
/// [`method_kind`] makes them.
pub fn method_kind_with_epsilon(
    method: Method,
    update: Option<UpdateConfig>,
    initial_state_draws: Option<usize>,
    model: Option<ValueModelKind>,
    epsilon: Option<f64>,
) -> MethodKind {
    let epsilon = epsilon.unwrap_or(bps::DEFAULT_ADAPTIVE_EPSILON);
    match method {
        Method::Design => MethodKind::Design { epsilon },
        Method::DrDesign => MethodKind::DrDesign { epsilon },
        Method::DesignExact => MethodKind::DesignExact { epsilon },
        _ => method_kind(method, update, initial_state_draws, model),
    }
}

/// The value model of a DR method on `domain` (`flag`, or the domain's default); `None` for
/// the other methods and on the gridworlds, which refuse the flag.
pub fn value_model(
    method: Method,
    flag: Option<ValueModelKind>,
    domain: Domain,
) -> Result<Option<ValueModelKind>> {
    let dr = matches!(method, Method::Dr | Method::DrBpg);
    match (dr, flag) {
        (false, Some(_)) => bail!(
            "--model has no effect on --method {}: it chooses the value model of dr and dr-bpg",
            method.name()
        ),
        (false, None) => Ok(None),
        (true, Some(kind)) if domain.is_tabular() => bail!(
            "--model is for the continuous domains (got {}): on {} dr and dr-bpg use the \
             maximum-likelihood model of the MDP, which already has a value for every action",
            kind.name(),
            domain.name()
        ),
        (true, flag) => Ok(flag.or(default_value_model(domain))),
    }
}

/// What the `--json` output's `"model"` says for a method on a domain: the continuous value
/// model's name, `"maximum-likelihood"` for DR on a gridworld, `None` without a model.
pub fn model_label(method: Method, model: Option<ValueModelKind>) -> Option<&'static str> {
    match (method, model) {
        (Method::Dr | Method::DrBpg, Some(kind)) => Some(kind.name()),
        (Method::Dr | Method::DrBpg, None) => Some("maximum-likelihood"),
        _ => None,
    }
}

/// The method as data, with its update rule (which a BPG method must have) and, for DR
/// methods, the initial-state draws of the control variate (`None`: 0, off) and the value
/// model on a continuous domain. A design method gets the default ε
/// ([`method_kind_with_epsilon`] takes another).
pub fn method_kind(
    method: Method,
    update: Option<UpdateConfig>,
    initial_state_draws: Option<usize>,
    model: Option<ValueModelKind>,
) -> MethodKind {
    let rule = || update.expect("BPG methods have an update rule");
    let initial_state_draws = initial_state_draws.unwrap_or(0);
    match method {
        Method::Mc => MethodKind::Mc,
        Method::Dr => MethodKind::Dr {
            initial_state_draws,
            model,
        },
        Method::Bpg => MethodKind::Bpg { update: rule() },
        Method::PdisBpg => MethodKind::PdisBpg { update: rule() },
        Method::DrBpg => MethodKind::DrBpg {
            update: rule(),
            initial_state_draws,
            model,
        },
        Method::OracleCem => MethodKind::OracleCem,
        Method::Design => MethodKind::Design {
            epsilon: bps::DEFAULT_ADAPTIVE_EPSILON,
        },
        Method::DrDesign => MethodKind::DrDesign {
            epsilon: bps::DEFAULT_ADAPTIVE_EPSILON,
        },
        Method::DesignExact => MethodKind::DesignExact {
            epsilon: bps::DEFAULT_ADAPTIVE_EPSILON,
        },
    }
}

/// Runs `bps bpg`.
pub fn run(args: &Args) -> Result<()> {
    let domain = args.domain;
    let per_decision = args.method.is_per_decision();
    let update = update_rule(
        &args.update,
        args.method,
        default_update(domain),
        default_step_size(domain, &args.policy, per_decision),
    )?;
    let draws = initial_state_draws(args.method, args.initial_state_draws, domain)?;
    let epsilon = design_epsilon(args.method, args.epsilon)?;
    if args.method.is_design() && !domain.is_tabular() {
        bail!(
            "--method {} needs a tabular domain (gridworld, stochastic-gridworld): the design is \
             computed on a model of the MDP",
            args.method.name()
        );
    }
    let model = value_model(args.method, args.model, domain)?;
    let kind = method_kind_with_epsilon(args.method, update, draws, model, epsilon);
    args.intervals.check()?;
    let batch = args.batch.unwrap_or_else(|| batch_size(domain));
    let iterations = args
        .iterations
        .unwrap_or(if domain.is_tabular() { 100 } else { 50 });
    check_counts(batch, iterations)?;
    let pool = crate::args::thread_pool(args.threads)?;
    let policy = domains::resolve_policy(domain, &args.policy, ShippedPolicies::Embedded)?;
    let loaded = Loaded::new(domain, policy)?;
    check_memory(batch, iterations, loaded.horizon())?;
    let value_bounds = intervals::value_bounds(&loaded, &kind);
    // Refused before the run, not after it.
    intervals::check_bounds(&args.intervals, value_bounds, args.method.name())?;
    let spec = RunSpec {
        kind,
        iterations,
        batch_size: batch,
        seed: args.seed,
    };
    let label = format!(
        "{} {} {} iterations",
        args.method.name(),
        domain.name(),
        args.policy
    );
    let report = pool.install(|| {
        with_progress(&label, iterations as u64, 2, |progress| {
            run_search(&loaded, &spec, &mut |_| {
                progress.advance(1);
            })
        })
    })?;
    let labels = RunLabels {
        method: args.method.name(),
        domain: domain.name(),
        policy: &args.policy,
        update,
        initial_state_draws: draws,
        epsilon,
        model: model_label(args.method, model),
        seed: args.seed,
        batch_size: batch,
        intervals: args.intervals,
        value_bounds,
    };
    // The final interval's bootstrap runs on the same threads as the search: --threads bounds
    // the whole command.
    pool.install(|| {
        if args.json {
            crate::outln!("{}", to_json(&labels, &report)?)?;
            return Ok(());
        }
        let intervals = intervals::of_run(&report, &args.intervals, value_bounds, labels.method)?;
        print_summary(&labels, &report, &intervals)
    })
}

/// What a run was, as the `--json` output names it.
#[derive(Debug, Clone, Copy)]
pub struct RunLabels<'a> {
    /// The method's name ([`Method::name`]).
    pub method: &'a str,
    /// The domain's name (or, from Python, the environment's class).
    pub domain: &'a str,
    /// The evaluation policy as given.
    pub policy: &'a str,
    /// The update rule of a BPG method.
    pub update: Option<UpdateConfig>,
    /// M of a DR method's start-state control variate (0: off); `None` for other methods.
    pub initial_state_draws: Option<usize>,
    /// ε of a design method; `None` for other methods.
    pub epsilon: Option<f64>,
    /// A DR method's value model ([`model_label`]); `None` for other methods.
    pub model: Option<&'a str>,
    /// The run's seed.
    pub seed: u64,
    /// k, trajectories per iteration.
    pub batch_size: usize,
    /// How the final interval is computed, and the lower bound asked for.
    pub intervals: IntervalFlags,
    /// Bounds on every per-trajectory value, for the bounded interval methods
    /// ([`intervals::value_bounds`]).
    pub value_bounds: Option<[f64; 2]>,
}

/// One iteration's record as in the `--json` output's `iterations`.
pub fn iteration_json(record: &bps::IterationRecord) -> Result<String> {
    Ok(serde_json::to_string(&JsonIteration::from(record))?)
}

impl From<&bps::IterationRecord> for JsonIteration {
    fn from(r: &bps::IterationRecord) -> Self {
        JsonIteration {
            iteration: r.iteration,
            n_trajectories: r.n_trajectories,
            estimate: r.estimate,
            batch_mean: r.batch_mean,
            uncentered_variance: r.uncentered_variance,
            kl_step: r.kl_step,
            trust_radius: r.trust_radius,
            effective_sample_size: r.effective_sample_size,
            mean_weight: r.mean_weight,
            update: r.update,
            model_r_squared: r.model_r_squared,
        }
    }
}

/// The `--json` output of a run: one JSON object, fields in the documented order.
pub fn to_json(labels: &RunLabels<'_>, report: &bps::RunReport) -> Result<String> {
    let last = report.last();
    let intervals = intervals::of_run(
        report,
        &labels.intervals,
        labels.value_bounds,
        labels.method,
    )?;
    let output = JsonOutput {
        method: labels.method,
        domain: labels.domain,
        policy: labels.policy,
        update: labels.update,
        initial_state_draws: labels.initial_state_draws,
        epsilon: labels.epsilon,
        model: labels.model,
        seed: labels.seed,
        batch_size: labels.batch_size,
        estimate: last.estimate,
        std_error: last.std_error,
        ci95: intervals.ci95,
        ci_method: intervals.method.name(),
        lower_bound: intervals.lower_bound,
        n_trajectories: last.n_trajectories,
        n_steps: last.n_steps,
        termination: report.termination.name(),
        diagnostics: &report.diagnostics,
        iterations: report.records.iter().map(JsonIteration::from).collect(),
    };
    Ok(serde_json::to_string(&output)?)
}

fn print_summary(
    labels: &RunLabels<'_>,
    report: &bps::RunReport,
    intervals: &Intervals,
) -> Result<()> {
    let [lo, hi] = intervals.ci95;
    let last = report.last();
    let mut rule = labels
        .update
        .map(|u| format!(", update {u}"))
        .unwrap_or_default();
    if let Some(model) = labels.model {
        rule.push_str(&format!(", {model} value model"));
    }
    match labels.initial_state_draws {
        Some(0) => rule.push_str(", no start-state control variate"),
        Some(m) => rule.push_str(&format!(
            ", start-state control variate over {m} initial states per trajectory"
        )),
        None => {}
    }
    if let Some(epsilon) = labels.epsilon {
        rule.push_str(&format!(", behavior (1 − {epsilon})·μ* + {epsilon}·πe"));
    }
    crate::outln!(
        "{} on {} with πe = {}{rule}: estimate {}, 95% interval [{}, {}] ({}{})",
        labels.method,
        labels.domain,
        labels.policy,
        six(last.estimate),
        six(lo),
        six(hi),
        intervals.method,
        crate::estimate::fallback_note(intervals)
    )?;
    if let Some(bound) = intervals.lower_bound {
        crate::outln!(
            "one-sided lower bound at {}: {} ({})",
            bound.level,
            six(bound.value),
            intervals.method
        )?;
    }
    crate::outln!(
        "{} trajectories, {} environment steps{}; {}",
        last.n_trajectories,
        last.n_steps,
        if last.n_extra_trajectories > 0 {
            format!(
                " (+{} uncounted scoring trajectories)",
                last.n_extra_trajectories
            )
        } else {
            String::new()
        },
        report.termination
    )?;
    // The uncentered variance (1/k) Σ OPE² is noisy batch to batch: compare the first and last
    // tenths of the run.
    let n = report.records.len();
    let tenth = (n / 10).max(1);
    let mean = |records: &[bps::IterationRecord]| {
        records.iter().map(|r| r.uncentered_variance).sum::<f64>() / records.len() as f64
    };
    crate::outln!(
        "uncentered variance (1/k)Σ OPE²: {} over the first {tenth} iteration(s), {} over the last {tenth}",
        six(mean(&report.records[..tenth])),
        six(mean(&report.records[n - tenth..]))
    )?;
    // How well the model of earlier batches predicted each batch's returns-to-go.
    let held_out: Vec<f64> = report
        .records
        .iter()
        .filter_map(|r| r.model_r_squared)
        .collect();
    if let (Some(first), Some(last)) = (held_out.first(), held_out.last()) {
        crate::outln!(
            "the value model's held-out R² on the next batch's returns-to-go: {first:.3} after \
             the first refit, {last:.3} at the last"
        )?;
    }
    let diagnostics = &report.diagnostics;
    if !diagnostics.reliable {
        crate::outln!(
            "WARNING: this run is not reliable; do not trust its estimate or its interval:"
        )?;
    } else if !diagnostics.warnings.is_empty() {
        crate::outln!("note:")?;
    }
    for warning in &diagnostics.warnings {
        crate::outln!("  - {warning}")?;
    }
    Ok(())
}
