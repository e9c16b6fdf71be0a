//! Batched policy calls: a NumPy array (or nested list) of observations, states or actions
//! in, a NumPy array out, each input converted once with `numpy.ascontiguousarray`.

use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray1, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyList, PyTuple};

use crate::envs::type_name;

/// The number of axes of an array-like: `ndim` of a NumPy array, else the nesting of a list or
/// tuple along its first elements (0 for anything else, a scalar).
fn depth(value: &Bound<'_, PyAny>) -> usize {
    if let Ok(ndim) = value
        .getattr(pyo3::intern!(value.py(), "ndim"))
        .and_then(|n| n.extract::<usize>())
    {
        return ndim;
    }
    if value.is_instance_of::<PyList>() || value.is_instance_of::<PyTuple>() {
        return 1 + value.get_item(0).map_or(0, |first| depth(&first));
    }
    0
}

/// Whether `value` is a batch: an array-like with `axes` axes.
pub(crate) fn is_batch(value: &Bound<'_, PyAny>, axes: usize) -> bool {
    depth(value) == axes
}

/// A 2-D batch of float rows of width `width`, finite, as one row-major vector.
pub(crate) fn float_rows(
    value: &Bound<'_, PyAny>,
    width: usize,
    what: &str,
) -> PyResult<(Vec<f64>, usize)> {
    let numpy = value.py().import("numpy")?;
    let array = numpy
        .call_method1("ascontiguousarray", (value, "float64"))
        .map_err(|e| {
            PyTypeError::new_err(format!(
                "{what} must be a 2-D array of floats (one row per {what}), got {} ({e})",
                type_name(value)
            ))
        })?;
    let array: PyReadonlyArray2<'_, f64> = array
        .extract()
        .map_err(|_| PyTypeError::new_err(format!("{what} must be a 2-D array of floats")))?;
    let shape = array.shape();
    let (n, found) = (shape[0], shape[1]);
    if found != width {
        return Err(PyValueError::new_err(format!(
            "{what} has rows of {found} components, but the policy expects {width}"
        )));
    }
    let values = array.as_array().iter().copied().collect::<Vec<f64>>();
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(PyValueError::new_err(format!(
            "{what}[{}] is not finite: {}",
            i / width.max(1),
            values[i]
        )));
    }
    Ok((values, n))
}

/// A 1-D batch of indices in `0..size`.
pub(crate) fn index_batch(
    value: &Bound<'_, PyAny>,
    size: usize,
    what: &str,
) -> PyResult<Vec<usize>> {
    let numpy = value.py().import("numpy")?;
    let array = numpy.call_method1("asarray", (value,))?;
    let kind: String = array.getattr("dtype")?.getattr("kind")?.extract()?;
    let empty = array.getattr("size")?.extract::<usize>()? == 0;
    if !(matches!(kind.as_str(), "i" | "u") || empty) {
        return Err(PyTypeError::new_err(format!(
            "{what} must be an array of integers, got dtype {}",
            array.getattr("dtype")?.str()?
        )));
    }
    let array = numpy.call_method1("ascontiguousarray", (&array, "int64"))?;
    let array: PyReadonlyArray1<'_, i64> = array.extract()?;
    array
        .as_array()
        .iter()
        .enumerate()
        .map(|(i, &index)| {
            usize::try_from(index)
                .ok()
                .filter(|&index| index < size)
                .ok_or_else(|| {
                    PyValueError::new_err(format!("{what}[{i}] = {index} is outside 0..{size}"))
                })
        })
        .collect()
}

/// Two batches of one length, or an error naming both.
pub(crate) fn same_length(n: usize, m: usize, first: &str, second: &str) -> PyResult<()> {
    if n == m {
        Ok(())
    } else {
        Err(PyValueError::new_err(format!(
            "{first} has {n} rows but {second} has {m}: give one {second} per {first}"
        )))
    }
}

/// A 1-D float64 array, or a 2-D one of `columns` columns.
pub(crate) fn array_out<'py>(
    py: Python<'py>,
    values: Vec<f64>,
    columns: Option<usize>,
) -> PyResult<Bound<'py, PyAny>> {
    let n = values.len();
    let array = PyArray1::from_vec(py, values);
    match columns {
        None => Ok(array.into_any()),
        Some(c) => Ok(array.reshape([n / c.max(1), c])?.into_any()),
    }
}
