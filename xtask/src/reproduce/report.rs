//! Writing an experiment's results: `results.json`, CSV tables, and its section of
//! `REPORT.md`.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;

use ope_core::intervals::IntervalMethod;

use super::aggregate::{MethodResults, Results};
use super::config::{MethodKind, Purpose};
use super::store::write_atomically;

/// How the report measures MSE, for its header.
pub(crate) const MEASURES: &str = "Two measures of MSE, both against ρ(πe) and both compared with on-policy Monte Carlo \
on paired trials (the same seeds, so every method starts from the same first batch), with 95% \
intervals from the delta method on the log-ratio:\n\n\
- **Per-trajectory MSE** (primary): the mean over trials, and over every trajectory a trial \
counted, of (OPE − ρ)², computed from each batch's mean and uncentered variance. Each batch's \
behavior policy depends only on earlier batches, so for an unbiased method the final estimate's \
MSE after N trajectories is exactly (1/N²) Σ_j E[Σ_{h in batch j} (OPE_h − ρ)²]: this measures \
the same ratio to MC with intervals about a hundred times narrower. It is refused (struck \
through) for a method whose behavior policy collapsed in some trial, where the samples miss \
the weight that carries E[OPE²].\n\
- **Final MSE**: the mean over trials of (final estimate − ρ)², as in the paper; a trial that \
stopped early keeps its last estimate. Over tens of trials it cannot resolve a gain under \
about 30%.\n\n\
A method beat MC significantly when the interval of its ratio lies below 1. \"collapsed\" counts \
the trials whose diagnostics flag a collapsed behavior policy (effective sample size far \
below the batch, one trajectory carrying most of the weight, the uncentered variance far \
below the on-policy squared mean or, in a tenth of the batches, significantly below ρ² — the \
collapse onto πe's main path, whose weights look healthy — a step of large KL, or a mean \
importance weight significantly below 1).\n\n\
Where ρ is exact (the gridworlds), each section ends with the **coverage** of every interval \
method: the share of trials whose final 95% interval contains ρ, which should be 0.95.\n\n";

/// Writes `results.json` and `mse.csv` into `dir`.
pub(crate) fn write_tables(dir: &Path, results: &Results) -> Result<()> {
    write_atomically(
        &dir.join("results.json"),
        serde_json::to_string_pretty(results)?.as_bytes(),
    )?;
    let mut csv = String::from(
        "method,iteration,n_trajectories,mean_estimate,mse,mse_ci95_low,mse_ci95_high,relative_mse,relative_mse_ci95_low,relative_mse_ci95_high,mean_uncentered_variance,relative_batch_mse,mean_kl_divergence\n",
    );
    let optional = |x: Option<f64>| x.map_or(String::new(), |x| format!("{x}"));
    for key in &results.method_order {
        let m = &results.methods[key];
        for i in 0..m.mse.len() {
            let [rlo, rhi] = m.relative_mse_ci95[i]
                .map_or([String::new(), String::new()], |[lo, hi]| {
                    [format!("{lo}"), format!("{hi}")]
                });
            writeln!(
                csv,
                "{key},{i},{},{},{},{},{},{},{rlo},{rhi},{},{},{}",
                m.n_trajectories[i],
                m.mean_estimate[i],
                m.mse[i],
                m.mse_ci95[i][0],
                m.mse_ci95[i][1],
                optional(m.relative_mse[i]),
                m.mean_uncentered_variance[i],
                optional(m.relative_batch_mse[i]),
                optional(m.mean_kl_divergence[i]),
            )?;
        }
    }
    write_atomically(&dir.join("mse.csv"), csv.as_bytes())
}

/// A number with four significant digits, in scientific notation when large or small.
pub(crate) fn sig(x: f64) -> String {
    if x == 0.0 {
        return "0".into();
    }
    let magnitude = x.abs().log10().floor();
    if (-3.0..5.0).contains(&magnitude) {
        let decimals = (3.0 - magnitude).max(0.0) as usize;
        format!("{x:.decimals$}")
    } else {
        format!("{x:.3e}")
    }
}

fn interval(ci: [f64; 2]) -> String {
    format!("[{}, {}]", sig(ci[0]), sig(ci[1]))
}

/// A ratio with its interval, or "—".
fn ratio_cell(ratio: Option<f64>, ci: Option<[f64; 2]>) -> String {
    match (ratio, ci) {
        (Some(r), Some(ci)) => format!("{} {}", sig(r), interval(ci)),
        (Some(r), None) => sig(r),
        _ => "—".into(),
    }
}

fn terminations(m: &MethodResults) -> String {
    m.terminations
        .iter()
        .map(|(reason, count)| format!("{reason} ×{count}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// The update rule of a method, as in `bps bpg` (`sgd(α=1e-4)`, `natural(κ=0.01)`), or
/// "—" for a method without one.
fn rule(kind: &MethodKind) -> String {
    let control = |draws: usize, model: Option<super::config::ValueModelKind>| {
        let mut text = model
            .map(|m| format!(", {} model", m.name()))
            .unwrap_or_default();
        if draws > 0 {
            text.push_str(&format!(", start-state CV M={draws}"));
        }
        text
    };
    match *kind {
        MethodKind::Bpg { update } | MethodKind::PdisBpg { update } => update.to_string(),
        MethodKind::DrBpg {
            update,
            initial_state_draws,
            model,
        } => format!("{update}{}", control(initial_state_draws, model)),
        MethodKind::Dr {
            initial_state_draws,
            model,
        } if initial_state_draws > 0 || model.is_some() => {
            format!("—{}", control(initial_state_draws, model))
        }
        MethodKind::Design { epsilon }
        | MethodKind::DrDesign { epsilon }
        | MethodKind::DesignExact { epsilon } => format!("(1−ε)μ* + επe, ε = {epsilon}"),
        _ => "—".into(),
    }
}

/// Whether a method's per-trajectory MSE was measured on healthy runs only: the measure is
/// refused for a method some of whose trials collapsed (their samples miss the weight that
/// carries E\[OPE²\]).
fn measured(m: &MethodResults) -> bool {
    m.unreliable_trials == 0
}

/// How an interval of a ratio to MC sits against 1.
fn comparison_word(ci: [f64; 2]) -> &'static str {
    if ci[1] < 1.0 {
        "significantly lower than"
    } else if ci[0] > 1.0 {
        "significantly higher than"
    } else {
        "not significantly different from"
    }
}

/// The sentence saying whether a method beat MC: by the per-trajectory measure where it is
/// valid, with the final estimate's squared error beside it.
fn verdict(key: &str, m: &MethodResults) -> Option<String> {
    let last = m.mse.len() - 1;
    let final_ratio = m.relative_mse[last].zip(m.relative_mse_ci95[last]);
    if !measured(m) {
        return Some(format!(
            "- **{key}: no valid MSE**: its behavior policy collapsed in {} of {} trials (the \
             run's diagnostics flag it), so neither measure can be believed{}.",
            m.unreliable_trials,
            m.n_trials,
            final_ratio.map_or(String::new(), |(r, ci)| format!(
                " (the final estimates' squared error reads {} {} of MC's)",
                sig(r),
                interval(ci)
            ))
        ));
    }
    let (ratio, ci) = m
        .relative_per_trajectory_mse
        .zip(m.relative_per_trajectory_mse_ci95)?;
    let beat = if ci[1] < 1.0 { "beat" } else { "did not beat" };
    let mut sentence = format!(
        "- **{key} {beat} MC**: its per-trajectory MSE is {} MC's, ratio {} {} (95%)",
        comparison_word(ci),
        sig(ratio),
        interval(ci)
    );
    if let Some((r, ci)) = final_ratio {
        let _ = write!(
            sentence,
            "; the final estimates' squared error gives {} {}",
            sig(r),
            interval(ci)
        );
    }
    sentence.push('.');
    Some(sentence)
}

/// The table of final results, one row per method.
pub(crate) fn final_table(results: &Results) -> String {
    let mut table = String::from(
        "| method | update rule | trials | trajectories | per-trajectory MSE / MC [95% CI] | final MSE [95% CI] | final MSE / MC [95% CI] | collapsed | ended |\n|---|---|---|---|---|---|---|---|---|\n",
    );
    for (key, kind) in results.config.methods.iter().map(|m| (&m.key, &m.kind)) {
        let m = &results.methods[key];
        let last = m.mse.len() - 1;
        let per_trajectory = ratio_cell(
            m.relative_per_trajectory_mse,
            m.relative_per_trajectory_mse_ci95,
        );
        let per_trajectory = if measured(m) {
            per_trajectory
        } else {
            format!("~~{per_trajectory}~~ (collapsed)")
        };
        let _ = writeln!(
            table,
            "| {key} | {} | {} | {} | {per_trajectory} | {} {} | {} | {}/{} | {} |",
            rule(kind),
            m.n_trials,
            m.n_trajectories[last],
            sig(m.mse[last]),
            interval(m.mse_ci95[last]),
            ratio_cell(m.relative_mse[last], m.relative_mse_ci95[last]),
            m.unreliable_trials,
            m.n_trials,
            terminations(m)
        );
    }
    table
}

/// The table of coverage of ρ by every interval method's final interval, per method, when
/// the truth is exact (SPEC §7.6); empty otherwise.
pub(crate) fn coverage_table(results: &Results) -> String {
    let methods: Vec<&String> = results
        .method_order
        .iter()
        .filter(|k| !results.methods[*k].coverage.is_empty())
        .collect();
    if methods.is_empty() {
        return String::new();
    }
    let default = IntervalMethod::DEFAULT.name();
    let mut text = format!(
        "**Coverage of ρ.** The share of trials whose final 95% interval contains the exact ρ, with its 95% Wilson interval, per interval method (SPEC §1.7; ↓ marks a coverage significantly below 0.95 by the exact one-sided binomial test at 2.5%); the one-sided 95% lower bound and the mean width of `{default}`, the default of `bps`, beside the normal interval's. The bounded methods need bounds on every value, which only MC has (the range of the returns).\n\n| method |"
    );
    for m in IntervalMethod::ALL {
        let _ = write!(text, " {m} |");
    }
    let _ = writeln!(
        text,
        " lower bound ≤ ρ ({default}) | mean width, normal | mean width, {default} |"
    );
    text.push('|');
    for _ in 0..IntervalMethod::ALL.len() + 4 {
        text.push_str("---|");
    }
    text.push('\n');
    let cell = |share: f64, ci: [f64; 2], below: bool| {
        format!(
            "{}{:.3} [{:.3}, {:.3}]{}",
            if below { "**" } else { "" },
            share,
            ci[0],
            ci[1],
            if below { "** ↓" } else { "" }
        )
    };
    for key in methods {
        let coverage = &results.methods[key].coverage;
        let _ = write!(text, "| {key} |");
        for m in IntervalMethod::ALL {
            let c = coverage.get(m.name()).map_or("—".into(), |c| {
                cell(c.coverage, c.coverage_ci95, c.below_level)
            });
            let _ = write!(text, " {c} |");
        }
        let width = |name: &str| coverage.get(name).map_or("—".into(), |c| sig(c.mean_width));
        let lower = coverage.get(default).map_or("—".into(), |c| {
            cell(
                c.lower_bound_coverage,
                c.lower_bound_ci95,
                c.lower_bound_below_level,
            )
        });
        let _ = writeln!(
            text,
            " {lower} | {} | {} |",
            width("normal"),
            width(default)
        );
    }
    text
}

/// The section of `REPORT.md` for one experiment; figures are linked relative to the report.
pub(crate) fn section(results: &Results) -> String {
    let mut text = section_header(results);
    match results.config.purpose {
        Purpose::Comparison => comparison_section(results, &mut text),
        Purpose::StepSize => step_size_section(results, &mut text),
        Purpose::Unbiasedness => unbiasedness_section(results, &mut text),
    }
    let coverage = coverage_table(results);
    if !coverage.is_empty() {
        text.push('\n');
        text.push_str(&coverage);
    }
    text.push('\n');
    text
}

/// The title, the truth and the budget.
fn section_header(results: &Results) -> String {
    let config = &results.config;
    let mut text = format!("## {}\n\n", results.experiment);
    let truth = if results.truth.std_error == 0.0 {
        format!(
            "ρ(πe) = {} (exact, dynamic programming)",
            sig(results.truth.value)
        )
    } else {
        format!(
            "ρ(πe) = {} ± {} (Monte Carlo, standard error)",
            sig(results.truth.value),
            sig(results.truth.std_error)
        )
    };
    let _ = writeln!(
        text,
        "Domain `{}`, evaluation policy `{}`; {}. {} trials × {} iterations × {} trajectories.\n",
        config.domain.name(),
        config.policy,
        truth,
        config.trials,
        config.iterations,
        config.batch_size
    );
    text
}

fn comparison_section(results: &Results, text: &mut String) {
    let _ = writeln!(
        text,
        "![MSE against trajectories]({0}/mse.png)\n\n![Per-batch MSE relative to MC]({0}/batch_mse.png)\n",
        results.experiment
    );
    text.push_str(&final_table(results));
    text.push('\n');
    for key in results.method_order.iter().filter(|k| *k != "mc") {
        if let Some(sentence) = verdict(key, &results.methods[key]) {
            text.push_str(&sentence);
            text.push('\n');
        }
    }
    for key in &results.method_order {
        let m = &results.methods[key];
        if m.mean_extra_trajectories > 0.0 {
            let counted = *m.n_trajectories.last().unwrap() as f64;
            let _ = writeln!(
                text,
                "- {key} also ran {} uncounted scoring trajectories per trial on average ({}× its counted budget): the \"oracle\".",
                sig(m.mean_extra_trajectories),
                sig(m.mean_extra_trajectories / counted)
            );
        }
        if m.refused_steps > 0 {
            let _ = writeln!(
                text,
                "- {key}: {} updates were refused over its trials (the behavior policy was kept and collection went on).",
                m.refused_steps
            );
        }
    }
    truth_error_note(results, text);
    if let Some(share) = &results.initial_state {
        text.push('\n');
        text.push_str(&initial_state_paragraph(results, share));
    }
    if let Some(fits) = model_fit_paragraph(results) {
        text.push('\n');
        text.push_str(&fits);
    }
    if let Some(exact) = &results.exact {
        text.push('\n');
        text.push_str(&exact_paragraph(results, exact));
    }
}

/// How the truth's own Monte Carlo error enters the measures (continuous domains).
fn truth_error_note(results: &Results, text: &mut String) {
    if results.truth.std_error == 0.0 {
        return;
    }
    let Some(mc) = results.methods.get("mc") else {
        return;
    };
    let se2 = results.truth.std_error * results.truth.std_error;
    let _ = writeln!(
        text,
        "- The truth is itself a Monte Carlo estimate, with variance se² = {}: every squared error against it is larger by se² in expectation, and both measures above subtract it. It is {} of MC's per-trajectory MSE and {:.1}% of MC's final MSE.",
        sig(se2),
        sig(se2 / mc.per_trajectory_mse),
        100.0 * se2 / mc.mse.last().unwrap()
    );
}

/// The step-size experiments: one row per rule and setting.
fn step_size_section(results: &Results, text: &mut String) {
    let config = &results.config;
    for (stem, what) in [
        ("step_size", "sgd's per-trajectory MSE against α"),
        (
            "kl_radius",
            "natural's per-trajectory MSE against a fixed radius δ",
        ),
        ("kappa", "natural's per-trajectory MSE against κ"),
    ] {
        let _ = writeln!(text, "![{what}]({}/{stem}.png)\n", results.experiment);
    }
    text.push_str(&final_table(results));
    text.push('\n');
    if !config.domain.is_tabular() {
        let _ = writeln!(
            text,
            "- sgd's sweep extends below the paper's range (1e-2 … 1e-6) down to 1e-10: on this domain every step size of the paper's range collapses the behavior policy."
        );
    }
    let best = results
        .method_order
        .iter()
        .filter(|k| *k != "mc" && measured(&results.methods[*k]))
        .filter_map(|k| Some((k, results.methods[k].relative_per_trajectory_mse?)))
        .min_by(|a, b| a.1.total_cmp(&b.1));
    if let Some((best, ratio)) = best {
        let _ = writeln!(
            text,
            "- The lowest per-trajectory MSE among runs that did not collapse is **{best}**, {} of MC's.",
            sig(ratio)
        );
    }
    for family in ["sgd@", "natural-delta@", "natural-kappa@"] {
        let keys: Vec<&String> = results
            .method_order
            .iter()
            .filter(|k| k.starts_with(family))
            .collect();
        let family_best = keys
            .iter()
            .filter(|k| measured(&results.methods[**k]))
            .filter_map(|k| Some((*k, results.methods[*k].relative_per_trajectory_mse?)))
            .min_by(|a, b| a.1.total_cmp(&b.1));
        let at_an_end = |k: &&String| keys.first() == Some(k) || keys.last() == Some(k);
        if let Some((k, _)) = family_best.filter(|(k, _)| at_an_end(k)) {
            let _ = writeln!(
                text,
                "- {k} is the best of its rule and sits at an end of the swept range; the optimum may lie beyond it."
            );
        }
    }
    for key in results.method_order.iter().filter(|k| *k != "mc") {
        let m = &results.methods[key];
        if m.unreliable_trials > 0 {
            let _ = writeln!(
                text,
                "- {key}: the behavior policy collapsed in {} of {} trials ({}).",
                m.unreliable_trials,
                m.n_trials,
                terminations(m)
            );
        }
    }
}

fn unbiasedness_section(results: &Results, text: &mut String) {
    let Some(check) = &results.unbiasedness else {
        return;
    };
    let _ = writeln!(
        text,
        "![Mean estimate against the truth]({}/unbiasedness.png)\n",
        results.experiment
    );
    for (i, method) in results.config.methods.iter().enumerate() {
        let check = if i == 0 {
            Some(check)
        } else {
            results.other_unbiasedness.get(&method.key)
        };
        if let Some(check) = check {
            method_unbiasedness(results, method, check, text);
        }
    }
}

/// The unbiasedness test of one method: a table of iterations and the verdict.
fn method_unbiasedness(
    results: &Results,
    method: &super::config::Method,
    check: &bps::UnbiasednessCheck,
    text: &mut String,
) {
    let m = &results.methods[&method.key];
    let _ = writeln!(
        text,
        "Method `{}` with update rule {}, as in the comparison experiments.\n",
        method.key,
        rule(&method.kind)
    );
    text.push_str("| iteration | trajectories | mean estimate | standard error | t | d.f. | p | mean KL(πe ‖ πb) |\n|---|---|---|---|---|---|---|---|\n");
    let n = check.iterations.len();
    let shown: Vec<usize> = if n <= 6 {
        (0..n).collect()
    } else {
        vec![0, 1, n / 2, n - 2, n - 1]
    };
    for i in shown {
        let t = &check.iterations[i];
        let kl = m
            .mean_kl_divergence
            .get(t.iteration)
            .copied()
            .flatten()
            .map_or("—".into(), sig);
        let _ = writeln!(
            text,
            "| {} | {} | {} | {} | {:.2} | {:.0} | {:.3} | {kl} |",
            t.iteration,
            t.n_trajectories,
            sig(t.mean_estimate),
            sig(t.std_error),
            t.statistic,
            t.degrees_of_freedom,
            t.p_value
        );
    }
    let _ = writeln!(
        text,
        "\n- {}: the smallest p-value over {} iterations is {:.3}; the test at family-wise level {} (Bonferroni) {}.",
        if check.passed {
            "**Unbiased**"
        } else {
            "**Bias detected**"
        },
        n,
        check.min_p_value,
        check.confidence_level,
        if check.passed { "passes" } else { "fails" }
    );
    if let Some(kl) = m.mean_kl_divergence.last().copied().flatten() {
        let _ = writeln!(
            text,
            "- The data is off-policy: the behavior policies reached a mean KL(πe ‖ πb) of {} per visited state by the last iteration.",
            sig(kl)
        );
    }
    if m.unreliable_trials > 0 {
        let _ = writeln!(
            text,
            "- {} of {} trials were flagged as collapsed.",
            m.unreliable_trials, m.n_trials
        );
    }
}

/// The initial state's share of Var(g), the floor it sets, and how much of MC's variance each
/// method removed (SPEC §3.12).
fn initial_state_paragraph(results: &Results, share: &ope_envs::InitialStateShare) -> String {
    let mut text = format!(
        "**The initial state's share of the variance.** Var(E[g | S₀]) / Var(g) = {} ± {} (standard error) under πe, by nested Monte Carlo ({} initial states × {} returns each; between-start variance {} less the within-start variance {} / {}). Every estimator with E[· | S₀] = v(S₀) — IS, PDIS, and DR with any fixed model, under any behavior policy — has a per-trajectory MSE of at least this share of MC's; only the start-state control variate (`start-state CV`, which draws M further initial states from the simulator's reset per trajectory, SPEC §3.12) can go below it.\n\nShare of MC's per-trajectory MSE each method removed (1 − ratio, 95% interval):",
        sig(share.share),
        sig(share.share_std_error),
        share.n_starts,
        share.n_returns,
        sig(share.between_variance + share.within_variance / share.n_returns as f64),
        sig(share.within_variance),
        share.n_returns,
    );
    for key in results.method_order.iter().filter(|k| *k != "mc") {
        let m = &results.methods[key];
        if let (Some(r), Some([lo, hi])) = (
            m.relative_per_trajectory_mse,
            m.relative_per_trajectory_mse_ci95,
        ) {
            let _ = write!(
                text,
                " {key} {} [{}, {}]{};",
                sig(1.0 - r),
                sig(1.0 - hi),
                sig(1.0 - lo),
                if measured(m) { "" } else { " (collapsed)" }
            );
        }
    }
    text.pop();
    text.push_str(".\n");
    text
}

/// How well each DR method's model, fitted on earlier batches, predicted the next batch's
/// returns-to-go (the held-out R², mean over trials), after the first refit and at the end.
fn model_fit_paragraph(results: &Results) -> Option<String> {
    let mut text = String::from(
        "**The value models' fit.** Held-out R² of the model each batch was estimated with (fitted on earlier batches only) on that batch's returns-to-go, mean over trials, after the first refit → at the last iteration:",
    );
    let mut any = false;
    for key in &results.method_order {
        let fits = &results.methods[key].mean_model_r_squared;
        let mut known = fits.iter().flatten();
        if let (Some(first), Some(last)) = (known.next(), fits.iter().flatten().last()) {
            any = true;
            let _ = write!(text, " {key} {} → {};", sig(*first), sig(*last));
        }
    }
    text.pop();
    text.push_str(".\n");
    any.then_some(text)
}

fn exact_paragraph(results: &Results, exact: &super::run::ExactBaselines) -> String {
    let mut text = format!(
        "Exact per-trajectory MSE (exact oracle): on-policy MC {}; best softmax behavior policy {} with IS ({} of MC) and {} with PDIS",
        sig(exact.mc),
        sig(exact.best_is),
        sig(exact.best_is / exact.mc),
        sig(exact.best_pdis)
    );
    match exact.is_floor {
        // Rounding leaves a tiny positive number when every return has one sign.
        Some(floor) if floor <= 1e-9 * exact.mc => text.push_str(
            "; every return has the same sign, so a (non-Markov) behavior distribution over \
             trajectories could reach 0 with IS",
        ),
        Some(floor) => {
            let _ = write!(
                text,
                "; no behavior distribution at all goes below {} with IS",
                sig(floor)
            );
        }
        None => {}
    }
    if let Some(design) = exact.design_pdis {
        let _ = write!(
            text,
            ". The variance-optimal time-dependent behavior (closed form, over all Markov \
             behaviors) reaches {} with PDIS ({} of MC; {} of the best stationary softmax's)",
            sig(design),
            sig(design / exact.mc),
            sig(design / exact.best_pdis)
        );
    }
    text.push_str(".\n");
    for key in &results.method_order {
        let m = &results.methods[key];
        let (Some([mean, se]), true) = (m.final_behavior_exact_mse, key != "mc") else {
            continue;
        };
        let design = matches!(key.as_str(), "design" | "design-exact");
        let best = match (key.as_str(), exact.design_pdis) {
            ("design" | "design-exact", Some(optimum)) => optimum,
            ("pdis-bpg" | "design" | "design-exact", _) => exact.best_pdis,
            _ => exact.best_is,
        };
        let overflows = m.final_behavior_exact_mse_overflows;
        if overflows > 0 {
            let _ = writeln!(
                text,
                "- {key}: in {overflows} of {} trials the behavior policy it ended with has an exact MSE beyond the range of f64; over the others it averages {} ± {}.",
                m.n_trials,
                sig(mean),
                sig(se)
            );
            continue;
        }
        let reduction = (exact.mc - mean) / (exact.mc - best);
        let _ = writeln!(
            text,
            "- {key}: the behavior policies it ended with have exact per-trajectory MSE {} ± {} on average: **{:.0}% of the achievable reduction** from MC to {}{}.",
            sig(mean),
            sig(se),
            100.0 * reduction,
            if design {
                "the time-dependent optimum"
            } else {
                "the best softmax behavior policy"
            },
            if reduction < 0.0 {
                " (negative: worse than πe itself)"
            } else {
                ""
            }
        );
    }
    text
}
