//! The evaluation policies of `data/policies/` and their metadata, embedded in the binary so
//! that `--policy pi1` works from any folder, after `cargo install`, without the checkout.
//! `cargo xtask train-policies` rewrites the files; cargo rebuilds this crate when they change.

use std::borrow::Cow;
use std::path::Path;

use anyhow::{Context, Result};

/// Every file of `data/policies/`, by name.
const FILES: [(&str, &[u8]); 12] = [
    (
        "gridworld-pi1.json",
        include_bytes!("../../../data/policies/gridworld-pi1.json"),
    ),
    (
        "gridworld-pi1.meta.json",
        include_bytes!("../../../data/policies/gridworld-pi1.meta.json"),
    ),
    (
        "gridworld-pi2.json",
        include_bytes!("../../../data/policies/gridworld-pi2.json"),
    ),
    (
        "gridworld-pi2.meta.json",
        include_bytes!("../../../data/policies/gridworld-pi2.meta.json"),
    ),
    (
        "stochastic-gridworld-pi1.json",
        include_bytes!("../../../data/policies/stochastic-gridworld-pi1.json"),
    ),
    (
        "stochastic-gridworld-pi1.meta.json",
        include_bytes!("../../../data/policies/stochastic-gridworld-pi1.meta.json"),
    ),
    (
        "stochastic-gridworld-pi2.json",
        include_bytes!("../../../data/policies/stochastic-gridworld-pi2.json"),
    ),
    (
        "stochastic-gridworld-pi2.meta.json",
        include_bytes!("../../../data/policies/stochastic-gridworld-pi2.meta.json"),
    ),
    (
        "cartpole-swingup-pie.bin",
        include_bytes!("../../../data/policies/cartpole-swingup-pie.bin"),
    ),
    (
        "cartpole-swingup-pie.meta.json",
        include_bytes!("../../../data/policies/cartpole-swingup-pie.meta.json"),
    ),
    (
        "acrobot-pie.bin",
        include_bytes!("../../../data/policies/acrobot-pie.bin"),
    ),
    (
        "acrobot-pie.meta.json",
        include_bytes!("../../../data/policies/acrobot-pie.meta.json"),
    ),
];

/// Where the shipped policies are read from.
#[derive(Debug, Clone, Copy)]
pub enum ShippedPolicies<'a> {
    /// The copies embedded in this build (the `bps` command).
    Embedded,
    /// A folder laid out as `data/policies/` (xtask's experiments, and a freshly trained set).
    Dir(&'a Path),
}

impl ShippedPolicies<'_> {
    /// The bytes of the shipped file `name` (`gridworld-pi1.json`, ...).
    pub fn read(&self, name: &str) -> Result<Cow<'static, [u8]>> {
        match self {
            Self::Embedded => FILES
                .iter()
                .find(|(file, _)| *file == name)
                .map(|(_, bytes)| Cow::Borrowed(*bytes))
                .with_context(|| format!("no shipped file {name} is embedded in this build")),
            Self::Dir(dir) => {
                let path = dir.join(name);
                std::fs::read(&path)
                    .map(Cow::Owned)
                    .with_context(|| format!("cannot read {}", path.display()))
            }
        }
    }

    /// How to name a shipped file in messages.
    pub fn describe(&self, name: &str) -> String {
        match self {
            Self::Embedded => format!("the shipped {name}"),
            Self::Dir(dir) => dir.join(name).display().to_string(),
        }
    }
}

/// The names of every embedded file.
pub fn embedded_names() -> impl Iterator<Item = &'static str> {
    FILES.iter().map(|(name, _)| *name)
}
