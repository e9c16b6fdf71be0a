//! The serde form of a Gaussian MLP, [`GaussianMlpFile`]: its `kind` tag, configuration and
//! flat parameter vector. `GaussianMlp` serialises through it, so a file is validated exactly
//! as [`GaussianMlp::from_parameters`] validates its arguments.

use serde::{Deserialize, Serialize};

use super::{GaussianMlp, MlpConfig};
use crate::{Error, Result};

/// The `kind` tag of a Gaussian MLP in files.
pub const GAUSSIAN_MLP_KIND: &str = "gaussian-mlp";

/// The serde form of a [`GaussianMlp`]: its configuration and flat parameter vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GaussianMlpFile {
    /// Always `"gaussian-mlp"`.
    pub kind: String,
    /// The architecture.
    pub config: MlpConfig,
    /// θ, in the layout documented on [`GaussianMlp`].
    pub parameters: Vec<f64>,
}

impl TryFrom<GaussianMlpFile> for GaussianMlp {
    type Error = Error;

    fn try_from(file: GaussianMlpFile) -> Result<Self> {
        if file.kind != GAUSSIAN_MLP_KIND {
            return Err(Error::WrongKind {
                expected: GAUSSIAN_MLP_KIND,
                found: file.kind,
            });
        }
        Self::from_parameters(file.config, file.parameters)
    }
}

impl From<GaussianMlp> for GaussianMlpFile {
    fn from(policy: GaussianMlp) -> Self {
        Self {
            kind: GAUSSIAN_MLP_KIND.to_owned(),
            config: policy.config,
            parameters: policy.parameters,
        }
    }
}
