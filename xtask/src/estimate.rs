//! `cargo xtask estimate`: off-policy estimates from logged trajectories in JSON Lines.
//!
//! One trajectory per line:
//! `{"steps": [{"state": s, "action": a, "reward": r, "behavior_prob": p, "target_prob": q}, ...]}`
//! where `state` and `action` are an integer or an array of numbers, and
//! `behavior_log_prob` / `target_log_prob` may replace the probabilities (for densities).
//! DR and WDR also read `v_hat` (of the step's state) and `q_hat` (of the taken action).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use ope_core::{Estimator, OffPolicyData, OffPolicyStep};
use serde_json::{Map, Value};

/// Flags of `cargo xtask estimate`.
#[derive(clap::Args)]
pub(crate) struct Args {
    /// Logged trajectories, one JSON object per line.
    #[arg(long)]
    data: PathBuf,
    /// mc, is, pdis, wis, wpdis, dr or wdr.
    #[arg(long, value_parser = parse_estimator)]
    estimator: Estimator,
    /// Discount γ in [0, 1].
    #[arg(long, default_value_t = 1.0)]
    gamma: f64,
    /// Print one JSON object instead of a summary.
    #[arg(long)]
    json: bool,
}

/// The `--json` output, fields in the documented order.
#[derive(serde::Serialize)]
struct JsonOutput {
    estimator: &'static str,
    estimate: f64,
    std_error: Option<f64>,
    ci95: Option<[f64; 2]>,
    n_trajectories: usize,
}

fn parse_estimator(name: &str) -> Result<Estimator, String> {
    Estimator::from_name(name).ok_or_else(|| {
        let names: Vec<_> = Estimator::ALL.iter().map(|e| e.name()).collect();
        format!(
            "unknown estimator {name:?}; expected one of {}",
            names.join(", ")
        )
    })
}

pub(crate) fn run(args: &Args) -> Result<()> {
    let text = std::fs::read_to_string(&args.data)
        .with_context(|| format!("cannot read {}", args.data.display()))?;
    let data = parse(&text, args.estimator.uses_model(), args.gamma)?;
    let estimate = args.estimator.estimate(&data)?;
    if args.json {
        let output = JsonOutput {
            estimator: args.estimator.name(),
            estimate: estimate.value,
            std_error: estimate.std_error,
            ci95: estimate.ci95,
            n_trajectories: estimate.n_trajectories,
        };
        println!("{}", serde_json::to_string(&output)?);
    } else {
        println!(
            "{} estimate over {} trajectories: {:.6}",
            args.estimator.name().to_uppercase(),
            estimate.n_trajectories,
            estimate.value
        );
        match (estimate.std_error, estimate.ci95) {
            (Some(se), Some([lo, hi])) => {
                println!("standard error {se:.6}, 95% interval [{lo:.6}, {hi:.6}]")
            }
            _ if !args.estimator.is_unbiased() => {
                println!("(self-normalised: biased, so no standard error is given)")
            }
            _ => println!("(one trajectory: no standard error)"),
        }
    }
    Ok(())
}

/// Parses JSON Lines into estimator input; every error names the line (1-based) and the field.
fn parse(text: &str, needs_model: bool, gamma: f64) -> Result<OffPolicyData> {
    let mut data = OffPolicyData::new(gamma)?;
    let mut steps = Vec::new();
    for (index, line) in text.lines().enumerate() {
        let line_no = index + 1;
        if line.trim().is_empty() {
            continue;
        }
        let value: Value = serde_json::from_str(line).map_err(|e| json_error(line, line_no, &e))?;
        let object = value
            .as_object()
            .ok_or_else(|| anyhow::anyhow!("line {line_no}: expected a JSON object"))?;
        let raw_steps = object
            .get("steps")
            .ok_or_else(|| anyhow::anyhow!("line {line_no}: missing field \"steps\""))?
            .as_array()
            .ok_or_else(|| anyhow::anyhow!("line {line_no}: field \"steps\" must be an array"))?;
        if raw_steps.is_empty() {
            bail!("line {line_no}: field \"steps\" is empty");
        }
        steps.clear();
        for (t, raw) in raw_steps.iter().enumerate() {
            let at = format!("line {line_no}, step {t}");
            let step = raw
                .as_object()
                .ok_or_else(|| anyhow::anyhow!("{at}: expected a JSON object"))?;
            steps.push(parse_step(step, needs_model, &at)?);
        }
        data.push(steps.iter().copied())
            .map_err(|e| anyhow::anyhow!("line {line_no}: {e}"))?;
    }
    if data.is_empty() {
        bail!("no trajectories: the file holds no JSON lines");
    }
    Ok(data)
}

/// The message for a line serde_json rejects. A number too large for f64 (`1e999`, the only
/// way JSON can spell a non-finite number) is reported with the field it belongs to.
fn json_error(line: &str, line_no: usize, error: &serde_json::Error) -> anyhow::Error {
    if error.to_string().starts_with("number out of range") {
        let before = &line[..error.column().saturating_sub(1).min(line.len())];
        if let Some(field) = last_key(before) {
            return anyhow::anyhow!("line {line_no}: field \"{field}\" is not a finite number");
        }
    }
    anyhow::anyhow!("line {line_no}: not valid JSON ({error})")
}

/// The last `"key":` in a JSON prefix.
fn last_key(prefix: &str) -> Option<&str> {
    let colon = prefix.rfind(':')?;
    let head = prefix[..colon].trim_end().strip_suffix('"')?;
    let start = head.rfind('"')?;
    Some(&head[start + 1..])
}

fn parse_step(step: &Map<String, Value>, needs_model: bool, at: &str) -> Result<OffPolicyStep> {
    for field in ["state", "action"] {
        match step.get(field) {
            None => bail!("{at}: missing field \"{field}\""),
            Some(Value::Number(_)) => {}
            Some(Value::Array(items)) if items.iter().all(Value::is_number) => {}
            Some(_) => bail!("{at}: field \"{field}\" must be an integer or an array of numbers"),
        }
    }
    let reward = number(step, "reward", at)?;
    let behavior = log_prob(step, "behavior", at)?;
    let target = log_prob(step, "target", at)?;
    let (v_hat, q_hat) = if needs_model {
        (number(step, "v_hat", at)?, number(step, "q_hat", at)?)
    } else {
        (0.0, 0.0)
    };
    Ok(OffPolicyStep {
        reward,
        log_ratio: target - behavior,
        v_hat,
        q_hat,
    })
}

/// A required, finite number.
fn number(step: &Map<String, Value>, field: &str, at: &str) -> Result<f64> {
    let value = step
        .get(field)
        .ok_or_else(|| anyhow::anyhow!("{at}: missing field \"{field}\""))?;
    let x = value
        .as_f64()
        .ok_or_else(|| anyhow::anyhow!("{at}: field \"{field}\" must be a number, got {value}"))?;
    if !x.is_finite() {
        bail!("{at}: field \"{field}\" is not finite");
    }
    Ok(x)
}

/// The log-probability from `<who>_prob` (in [0, 1]; 0 only for the target policy) or
/// `<who>_log_prob` (finite).
fn log_prob(step: &Map<String, Value>, who: &str, at: &str) -> Result<f64> {
    let prob_field = format!("{who}_prob");
    let log_field = format!("{who}_log_prob");
    match (
        step.contains_key(&prob_field),
        step.contains_key(&log_field),
    ) {
        (true, true) => bail!("{at}: give \"{prob_field}\" or \"{log_field}\", not both"),
        (false, false) => bail!("{at}: missing field \"{prob_field}\" (or \"{log_field}\")"),
        (false, true) => number(step, &log_field, at),
        (true, false) => {
            let p = number(step, &prob_field, at)?;
            // The behavior policy took the action, so its probability cannot be 0; the target
            // policy may never take it (weight 0).
            let zero_allowed = who == "target";
            if !(0.0..=1.0).contains(&p) || (p == 0.0 && !zero_allowed) {
                let range = if zero_allowed { "[0, 1]" } else { "(0, 1]" };
                bail!("{at}: field \"{prob_field}\" must lie in {range}, got {p}");
            }
            Ok(p.ln())
        }
    }
}
