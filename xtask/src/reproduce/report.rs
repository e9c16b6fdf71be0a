//! Writing an experiment's results: `results.json`, CSV tables, and its section of
//! `REPORT.md`.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;

use super::aggregate::{MethodResults, Results};
use super::config::Purpose;
use super::store::write_atomically;

/// Writes `results.json` and `mse.csv` into `dir`.
pub(crate) fn write_tables(dir: &Path, results: &Results) -> Result<()> {
    write_atomically(
        &dir.join("results.json"),
        serde_json::to_string_pretty(results)?.as_bytes(),
    )?;
    let mut csv = String::from(
        "method,iteration,n_trajectories,mean_estimate,mse,mse_ci95_low,mse_ci95_high,relative_mse,relative_mse_ci95_low,relative_mse_ci95_high,mean_uncentered_variance\n",
    );
    for key in &results.method_order {
        let m = &results.methods[key];
        for i in 0..m.mse.len() {
            let (r, [rlo, rhi]) = (
                m.relative_mse[i].map_or(String::new(), |x| format!("{x}")),
                m.relative_mse_ci95[i].map_or([String::new(), String::new()], |[lo, hi]| {
                    [format!("{lo}"), format!("{hi}")]
                }),
            );
            writeln!(
                csv,
                "{key},{i},{},{},{},{},{},{r},{rlo},{rhi},{}",
                m.n_trajectories[i],
                m.mean_estimate[i],
                m.mse[i],
                m.mse_ci95[i][0],
                m.mse_ci95[i][1],
                m.mean_uncentered_variance[i]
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

fn terminations(m: &MethodResults) -> String {
    m.terminations
        .iter()
        .map(|(reason, count)| format!("{reason} ×{count}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// Whether a method beat MC: the 95% interval of its final MSE ratio lies below 1 (better),
/// above 1 (worse), or contains 1.
fn verdict(m: &MethodResults) -> Option<(f64, [f64; 2], &'static str)> {
    let last = m.mse.len() - 1;
    let ratio = m.relative_mse[last]?;
    let ci = m.relative_mse_ci95[last]?;
    let word = if ci[1] < 1.0 {
        "significantly lower than"
    } else if ci[0] > 1.0 {
        "significantly higher than"
    } else {
        "not significantly different from"
    };
    Some((ratio, ci, word))
}

/// The table of final results, one row per method.
pub(crate) fn final_table(results: &Results) -> String {
    let mut table = String::from(
        "| method | trials | trajectories | final MSE [95% CI] | MSE / MC [95% CI] | ended |\n|---|---|---|---|---|---|\n",
    );
    for key in &results.method_order {
        let m = &results.methods[key];
        let last = m.mse.len() - 1;
        let ratio = match (m.relative_mse[last], m.relative_mse_ci95[last]) {
            (Some(r), Some(ci)) => format!("{} {}", sig(r), interval(ci)),
            (Some(r), None) => sig(r),
            _ => "—".into(),
        };
        let _ = writeln!(
            table,
            "| {key} | {} | {} | {} {} | {ratio} | {} |",
            m.n_trials,
            m.n_trajectories[last],
            sig(m.mse[last]),
            interval(m.mse_ci95[last]),
            terminations(m)
        );
    }
    table
}

/// The section of `REPORT.md` for one experiment; figures are linked relative to the report.
pub(crate) fn section(results: &Results) -> String {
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
    match config.purpose {
        Purpose::Comparison => {
            let _ = writeln!(
                text,
                "![MSE against trajectories]({0}/mse.png)\n",
                results.experiment
            );
            text.push_str(&final_table(results));
            text.push('\n');
            for key in results.method_order.iter().filter(|k| *k != "mc") {
                if let Some((ratio, ci, word)) = verdict(&results.methods[key]) {
                    let beat = if ci[1] < 1.0 { "beat" } else { "did not beat" };
                    let _ = writeln!(
                        text,
                        "- **{key} {beat} MC**: its final MSE is {} MC's, ratio {} {} (95%).",
                        word,
                        sig(ratio),
                        interval(ci)
                    );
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
            }
            if results.truth.std_error > 0.0 {
                if let Some(mc) = results.methods.get("mc") {
                    let se2 = results.truth.std_error * results.truth.std_error;
                    let _ = writeln!(
                        text,
                        "- The truth is itself a Monte Carlo estimate: every MSE above includes its variance, se² = {} ({:.1}% of MC's final MSE).",
                        sig(se2),
                        100.0 * se2 / mc.mse.last().unwrap()
                    );
                }
            }
            if let Some(exact) = &results.exact {
                text.push('\n');
                text.push_str(&exact_paragraph(results, exact));
            }
        }
        Purpose::StepSize => {
            let _ = writeln!(
                text,
                "![Final MSE against step size]({0}/step_size.png)\n",
                results.experiment
            );
            text.push_str(&final_table(results));
            text.push('\n');
            let best = results
                .method_order
                .iter()
                .filter(|k| k.starts_with("bpg@"))
                .min_by(|a, b| {
                    let last = |k: &String| *results.methods[k].mse.last().unwrap();
                    last(a).total_cmp(&last(b))
                });
            if !config.domain.is_tabular() {
                let _ = writeln!(
                    text,
                    "- The sweep extends below the paper's range (1e-2 … 1e-6) down to 1e-10: on this domain every step size of the paper's range collapses the behavior policy."
                );
            }
            if let Some(best) = best {
                let _ = writeln!(text, "- The lowest final MSE is at **{best}**.");
                let order = &results.method_order;
                let bpg: Vec<&String> = order.iter().filter(|k| k.starts_with("bpg@")).collect();
                if bpg.first() == Some(&best) || bpg.last() == Some(&best) {
                    let _ = writeln!(
                        text,
                        "- The best step size sits at an end of the swept range; the optimum may lie beyond it."
                    );
                }
            }
            for key in results
                .method_order
                .iter()
                .filter(|k| k.starts_with("bpg@"))
            {
                let m = &results.methods[key];
                let ended: usize = m
                    .terminations
                    .iter()
                    .filter(|(reason, _)| reason.as_str() != "max_iterations")
                    .map(|(_, n)| n)
                    .sum();
                if ended > 0 {
                    let _ = writeln!(
                        text,
                        "- {key}: {ended} of {} trials stopped early ({}): the step size diverges.",
                        m.n_trials,
                        terminations(m)
                    );
                }
            }
        }
        Purpose::Unbiasedness => {
            if let Some(check) = &results.unbiasedness {
                text.push_str("| iteration | trajectories | mean estimate | standard error | t | d.f. | p |\n|---|---|---|---|---|---|---|\n");
                let n = check.iterations.len();
                let shown: Vec<usize> = if n <= 6 {
                    (0..n).collect()
                } else {
                    vec![0, 1, n / 2, n - 2, n - 1]
                };
                for i in shown {
                    let t = &check.iterations[i];
                    let _ = writeln!(
                        text,
                        "| {} | {} | {} | {} | {:.2} | {:.0} | {:.3} |",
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
            }
        }
    }
    text.push('\n');
    text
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
    text.push_str(".\n");
    for key in &results.method_order {
        let m = &results.methods[key];
        let (Some([mean, se]), true) = (m.final_behavior_exact_mse, key != "mc") else {
            continue;
        };
        let best = if key == "pdis-bpg" {
            exact.best_pdis
        } else {
            exact.best_is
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
            "- {key}: the behavior policies it ended with have exact per-trajectory MSE {} ± {} on average: **{:.0}% of the achievable reduction** from MC to the best softmax behavior policy{}.",
            sig(mean),
            sig(se),
            100.0 * reduction,
            if reduction < 0.0 {
                " (negative: worse than πe itself)"
            } else {
                ""
            }
        );
    }
    text
}
