//! Flag values shared by the commands: counts that may be written `1e6`, seeds, and the
//! estimators as clap value enums.

use ope_core::Estimator;

/// A count such as `--rollouts`: a whole number, written `1000000`, `1_000_000` or `1e6`.
pub fn parse_count(text: &str) -> Result<usize, String> {
    let plain = text.replace('_', "");
    if let Ok(n) = plain.parse::<usize>() {
        return Ok(n);
    }
    let not_a_count = || format!("expected a whole number such as 1000000 or 1e6, got {text:?}");
    let x: f64 = plain.parse().map_err(|_| not_a_count())?;
    // Every integer up to 2^53 is exact in f64: `1e6` is exactly 1000000.
    const EXACT: f64 = 9_007_199_254_740_992.0;
    if !(x.is_finite() && x >= 0.0 && x.fract() == 0.0 && x <= EXACT) {
        return Err(not_a_count());
    }
    Ok(x as usize)
}

/// The worker threads of `--threads`: `requested` (at least 1), at most one per CPU: more never
/// runs faster, the results are the same for any number, and a count such as `1e9` would spawn
/// threads without end. A larger count is clamped with a note on standard error.
pub fn thread_pool(requested: Option<usize>) -> anyhow::Result<rayon::ThreadPool> {
    use anyhow::Context;
    let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut pool = rayon::ThreadPoolBuilder::new();
    match requested {
        Some(0) => anyhow::bail!("--threads must be at least 1 (leave it out to use every CPU)"),
        Some(threads) => {
            if threads > cpus {
                eprintln!(
                    "note: --threads {threads} is more than the {cpus} CPU{} of this machine; \
                     using {cpus} (the results are the same for any number)",
                    if cpus == 1 { "" } else { "s" }
                );
            }
            pool = pool.num_threads(threads.min(cpus));
        }
        None => {}
    }
    pool.build().context("cannot start the worker threads")
}

/// The machine's physical memory in bytes (Linux: `MemTotal` of /proc/meminfo); `None` where
/// it cannot be read.
pub fn physical_memory() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024.0)
}

/// Refuses work whose memory is out of reach before anything is allocated: `bytes` (a lower
/// bound of what `what` needs) above the machine's physical memory, or above 2⁶⁴ bytes where
/// that cannot be read. The message names the size, so an absurd `--batch 1e9` is an error, not
/// an abort on allocation.
pub fn check_memory(what: &str, bytes: f64) -> anyhow::Result<()> {
    let available = physical_memory().unwrap_or(2f64.powi(64));
    if bytes > available {
        anyhow::bail!(
            "{what} needs at least {} of memory, more than this machine's {}",
            format_bytes(bytes),
            format_bytes(available)
        );
    }
    Ok(())
}

/// `3.2 GB`, `6.4 TB`.
fn format_bytes(bytes: f64) -> String {
    let units = ["bytes", "kB", "MB", "GB", "TB", "PB", "EB"];
    let mut value = bytes;
    let mut unit = 0;
    while value >= 1000.0 && unit + 1 < units.len() {
        value /= 1000.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{value:.0} bytes")
    } else {
        format!("{value:.1} {}", units[unit])
    }
}

/// A seed: a whole number from 0 to 2^64 − 1.
pub fn parse_seed(text: &str) -> Result<u64, String> {
    text.replace('_', "").parse::<u64>().map_err(|_| {
        format!("expected a whole number from 0 to 18446744073709551615, got {text:?}")
    })
}

/// An estimator of `bps estimate`, by its library name ([`Estimator::name`]): every one of
/// [`Estimator::ALL`], so a new estimator is a new flag value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EstimatorArg(pub Estimator);

/// [`Estimator::ALL`] as flag values.
const ESTIMATOR_ARGS: [EstimatorArg; Estimator::ALL.len()] = {
    let mut args = [EstimatorArg(Estimator::Mc); Estimator::ALL.len()];
    let mut i = 0;
    while i < args.len() {
        args[i] = EstimatorArg(Estimator::ALL[i]);
        i += 1;
    }
    args
};

impl clap::ValueEnum for EstimatorArg {
    fn value_variants<'a>() -> &'a [Self] {
        &ESTIMATOR_ARGS
    }

    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        let estimator = self.0;
        let help = match (estimator, estimator.is_unbiased(), estimator.uses_model()) {
            (Estimator::Mc, _, _) => "the mean return (on-policy data); reads only rewards",
            (_, true, false) => "unbiased; reads both probabilities",
            (_, true, true) => "unbiased; reads both probabilities, v_hat and q_hat",
            (_, false, false) => "self-normalised: biased, consistent; reads both probabilities",
            (_, false, true) => "self-normalised: biased, consistent; also reads v_hat and q_hat",
        };
        Some(clap::builder::PossibleValue::new(estimator.name()).help(help))
    }
}

impl From<EstimatorArg> for Estimator {
    fn from(arg: EstimatorArg) -> Self {
        arg.0
    }
}

/// The unbiased estimators the exact MSE oracle knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ExactEstimatorArg {
    /// Importance sampling.
    Is,
    /// Per-decision importance sampling.
    Pdis,
    /// Doubly robust, with the model of `--model`.
    Dr,
}

impl From<ExactEstimatorArg> for Estimator {
    fn from(arg: ExactEstimatorArg) -> Self {
        match arg {
            ExactEstimatorArg::Is => Estimator::Is,
            ExactEstimatorArg::Pdis => Estimator::Pdis,
            ExactEstimatorArg::Dr => Estimator::Dr,
        }
    }
}

#[cfg(test)]
mod tests {
    use clap::ValueEnum;

    use super::*;

    #[test]
    fn counts_accept_scientific_notation_only_for_whole_numbers() {
        assert_eq!(parse_count("1e6"), Ok(1_000_000));
        assert_eq!(parse_count("1_000_000"), Ok(1_000_000));
        assert_eq!(parse_count("2.5e1"), Ok(25));
        assert_eq!(parse_count("20000"), Ok(20_000));
        for bad in ["1.5", "-1", "1e300", "abc", "", "NaN", "inf"] {
            let error = parse_count(bad).unwrap_err();
            assert!(
                error.contains("expected a whole number such as 1000000 or 1e6"),
                "{bad}: {error}"
            );
        }
    }

    #[test]
    fn sizes_out_of_reach_are_refused_naming_them() {
        assert_eq!(format_bytes(6.4e12), "6.4 TB");
        assert_eq!(format_bytes(512.0), "512 bytes");
        assert!(check_memory("a batch", 1e6).is_ok());
        let error = check_memory("--batch 1000000000", 6.4e21)
            .unwrap_err()
            .to_string();
        assert!(
            error.starts_with("--batch 1000000000 needs at least 6.4 ZB")
                || error.starts_with("--batch 1000000000 needs at least 6400.0 EB"),
            "{error}"
        );
    }

    #[test]
    fn seeds_are_whole_numbers() {
        assert_eq!(parse_seed("18446744073709551615"), Ok(u64::MAX));
        assert!(parse_seed("-1").unwrap_err().contains("from 0 to"));
        assert!(parse_seed("18446744073709551616").is_err());
    }

    #[test]
    fn every_estimator_is_a_flag_value_by_its_library_name() {
        let variants = EstimatorArg::value_variants();
        assert_eq!(variants.len(), Estimator::ALL.len());
        for (arg, estimator) in variants.iter().zip(Estimator::ALL) {
            assert_eq!(arg.0, estimator);
            let value = arg.to_possible_value().unwrap();
            assert_eq!(value.get_name(), estimator.name());
            assert_eq!(EstimatorArg::from_str(estimator.name(), false), Ok(*arg));
        }
        for arg in ExactEstimatorArg::value_variants() {
            let value = arg.to_possible_value().unwrap();
            assert_eq!(value.get_name(), Estimator::from(*arg).name());
        }
    }
}
