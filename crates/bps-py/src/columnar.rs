//! Columnar logged data for `bps.estimate`: a dict of NumPy arrays (or anything
//! `numpy.asarray` takes), one row per step, read in place when it is C-contiguous float64 /
//! int64 and converted once otherwise, then checked by `ope_data::LoggedData::from_columns`,
//! the validator of the JSON Lines reader.

use numpy::{PyReadonlyArrayDyn, PyUntypedArrayMethods};
use ope_core::Estimator;
use ope_data::{Columns, LoggedData, ValueColumn};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::{BpsError, envs, rust_error};

/// A column as NumPy holds it, borrowed for as long as this lives.
enum Held<'py> {
    Float(PyReadonlyArrayDyn<'py, f64>),
    Int(PyReadonlyArrayDyn<'py, i64>),
}

impl Held<'_> {
    fn floats(&self) -> PyResult<&[f64]> {
        match self {
            Held::Float(array) => array.as_slice().map_err(not_contiguous),
            Held::Int(_) => Err(BpsError::new_err("expected a float column")),
        }
    }

    fn ints(&self) -> PyResult<&[i64]> {
        match self {
            Held::Int(array) => array.as_slice().map_err(not_contiguous),
            Held::Float(_) => Err(BpsError::new_err("expected an integer column")),
        }
    }

    /// A state or action column: integers are discrete, floats (or a 2-D array of any numbers)
    /// continuous, of the second axis's dimension (1 for a 1-D float array).
    fn values(&self) -> PyResult<ValueColumn<'_>> {
        Ok(match self {
            Held::Int(_) => ValueColumn::Discrete(self.ints()?),
            Held::Float(array) => ValueColumn::Continuous {
                values: self.floats()?,
                dim: array.shape().get(1).copied().unwrap_or(1),
            },
        })
    }
}

/// `numpy.ascontiguousarray` returned an array that is not (it always is).
fn not_contiguous(error: numpy::AsSliceError) -> PyErr {
    BpsError::new_err(format!(
        "a column is not contiguous after conversion: {error}"
    ))
}

/// What a column must hold.
#[derive(Clone, Copy, PartialEq)]
enum Kind {
    /// Numbers, as float64.
    Float,
    /// Integers (episode ids), as int64.
    Int,
    /// A state or action: integers (discrete, 1-D) or numbers (continuous, 1-D or 2-D).
    Value,
}

fn column_error(column: &str, reason: impl std::fmt::Display) -> PyErr {
    BpsError::new_err(format!("column \"{column}\" {reason}"))
}

/// One column as a C-contiguous float64 or int64 array: the caller's own array when it
/// already is one, else one conversion.
fn hold<'py>(name: &str, value: &Bound<'py, PyAny>, kind: Kind) -> PyResult<Held<'py>> {
    let numpy = value.py().import("numpy")?;
    let array = numpy.call_method1("asarray", (value,)).map_err(|e| {
        column_error(
            name,
            format!("cannot be read as an array ({e}): give a 1-D NumPy array"),
        )
    })?;
    let dtype = array.getattr("dtype")?;
    let letter: String = dtype.getattr("kind")?.extract()?;
    let ndim: usize = array.getattr("ndim")?.extract()?;
    let size: usize = array.getattr("size")?.extract()?;
    let shape = array.getattr("shape")?.str()?;
    let max_ndim = if kind == Kind::Value { 2 } else { 1 };
    if ndim == 0 || ndim > max_ndim {
        let wanted = if kind == Kind::Value {
            "a 1-D array (one value per row) or a 2-D array (one row of coordinates per step)"
        } else {
            "a 1-D array, one value per row"
        };
        return Err(column_error(
            name,
            format!("is {ndim}-D (shape {shape}): it must be {wanted}"),
        ));
    }
    let numeric = matches!(letter.as_str(), "f" | "i" | "u");
    // An empty list is float64 to NumPy: let it be empty integers too.
    let integer = matches!(letter.as_str(), "i" | "u") || (size == 0 && numeric);
    let target = match kind {
        Kind::Float if numeric => "float64",
        Kind::Int if integer => "int64",
        Kind::Value if integer && ndim == 1 => "int64",
        Kind::Value if numeric => "float64",
        _ => {
            let wanted = match kind {
                Kind::Int => "integers (episode ids); convert with .astype(int)",
                _ => "numbers (an integer, unsigned or float dtype)",
            };
            return Err(column_error(
                name,
                format!(
                    "has dtype {}, which cannot be converted: it must hold {wanted}",
                    dtype.str()?
                ),
            ));
        }
    };
    let contiguous = numpy
        .call_method1("ascontiguousarray", (&array, target))
        .map_err(|e| column_error(name, format!("cannot be converted to {target}: {e}")))?;
    Ok(if target == "float64" {
        Held::Float(contiguous.extract()?)
    } else {
        Held::Int(contiguous.extract()?)
    })
}

/// The logged trajectories of a dict of columns, checked for `estimator`.
pub(crate) fn columnar_data(
    columns: &Bound<'_, PyDict>,
    estimator: Estimator,
) -> PyResult<LoggedData> {
    if columns.is_empty() {
        return Err(BpsError::new_err(
            "trajectories is an empty dict: columnar data needs at least the columns \
             \"episode\" and \"reward\" (one row per step)",
        ));
    }
    let mut held: Vec<(usize, Held<'_>)> = Vec::new();
    for (key, value) in columns.iter() {
        let Ok(name) = key.extract::<String>() else {
            return Err(BpsError::new_err(format!(
                "a column name must be a string, got {}",
                envs::type_name(&key)
            )));
        };
        let Some(index) = Columns::NAMES.iter().position(|&n| n == name) else {
            return Err(BpsError::new_err(format!(
                "unknown column {name:?} (columnar data holds only {})",
                Columns::NAMES
                    .iter()
                    .map(|n| format!("\"{n}\""))
                    .collect::<Vec<_>>()
                    .join(", ")
            )));
        };
        let kind = match Columns::NAMES[index] {
            "episode" => Kind::Int,
            "state" | "action" => Kind::Value,
            _ => Kind::Float,
        };
        held.push((index, hold(&name, &value, kind)?));
    }
    let find = |name: &str| {
        let index = Columns::NAMES.iter().position(|&n| n == name);
        held.iter()
            .find(|(i, _)| Some(*i) == index)
            .map(|(_, column)| column)
    };
    let floats = |name| find(name).map(Held::floats).transpose();
    let columns = Columns {
        episode: find("episode").map(Held::ints).transpose()?,
        reward: floats("reward")?,
        behavior_log_prob: floats("behavior_log_prob")?,
        target_log_prob: floats("target_log_prob")?,
        v_hat: floats("v_hat")?,
        q_hat: floats("q_hat")?,
        state: find("state").map(Held::values).transpose()?,
        action: find("action").map(Held::values).transpose()?,
    };
    let data = LoggedData::from_columns(&columns).map_err(rust_error)?;
    columns.check_needed(estimator).map_err(rust_error)?;
    Ok(data)
}
