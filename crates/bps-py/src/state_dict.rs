//! The dense layers of a PyTorch `state_dict()`, for the networks' `from_state_dict`.
//!
//! PyTorch names a stack of `nn.Linear` layers by the module path: `"layers.0.weight"` for
//! `layers = nn.ModuleList([...])`, `"0.weight"`, `"2.weight"`, ... for an `nn.Sequential` of
//! linear layers and activations (the activations have no parameters, so their indices are
//! skipped), `"net.0.weight"` for a Sequential attribute `net`. Every form is read here: the
//! layers are the keys `{prefix}{i}.weight` and `{prefix}{i}.bias` of one prefix, in increasing
//! i.

use std::collections::BTreeMap;

use pyo3::exceptions::{PyKeyError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;

use crate::envs::float_vector;

/// A key of the form `{prefix}{index}.weight` or `{prefix}{index}.bias`, split; `prefix` is
/// empty or ends with a dot.
fn layer_key(name: &str) -> Option<(&str, usize, bool)> {
    let (rest, is_weight) = if let Some(rest) = name.strip_suffix(".weight") {
        (rest, true)
    } else {
        (name.strip_suffix(".bias")?, false)
    };
    let digits_start = rest.rfind('.').map_or(0, |dot| dot + 1);
    let digits = &rest[digits_start..];
    if digits.is_empty() || !digits.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    Some((&rest[..digits_start], digits.parse().ok()?, is_weight))
}

/// "layers.0.weight and layers.0.bias", "layers.0 to layers.2 (weight and bias)" or
/// "0, 2, 4 (weight and bias)": the keys the layers were read from, for messages.
fn describe(prefix: &str, indices: &[usize]) -> String {
    match indices {
        [] => format!("{prefix}{{l}}.weight and {prefix}{{l}}.bias"),
        [only] => format!("{prefix}{only}.weight and {prefix}{only}.bias"),
        [first, .., last] if last - first + 1 == indices.len() => {
            format!("{prefix}{first} to {prefix}{last} (weight and bias)")
        }
        _ => {
            let names: Vec<String> = indices.iter().map(|i| format!("{prefix}{i}")).collect();
            format!("{} (weight and bias)", names.join(", "))
        }
    }
}

/// The dense layers of a PyTorch state dict, as the layer widths (observation first) and θ's
/// weights and biases in our input-major layout: weight `{prefix}{i}.weight` of shape
/// (out, in) and bias `{prefix}{i}.bias` of shape (out,) for increasing i, all of one prefix
/// (module docs). `extra` are the other keys the class reads (`"log_std"`); any other key, a
/// second prefix, a weight or a bias without its partner and shapes that do not chain are
/// errors naming them.
pub(crate) fn linear_layers(
    state_dict: &Bound<'_, PyDict>,
    extra: &[&str],
) -> PyResult<(Vec<usize>, Vec<f64>)> {
    // prefix -> index -> (has weight, has bias)
    let mut layers: BTreeMap<String, BTreeMap<usize, (bool, bool)>> = BTreeMap::new();
    let mut unknown = Vec::new();
    for key in state_dict.keys() {
        let name: String = key.str()?.extract()?;
        if extra.contains(&name.as_str()) {
            continue;
        }
        match layer_key(&name) {
            Some((prefix, index, is_weight)) => {
                let entry = layers
                    .entry(prefix.to_owned())
                    .or_default()
                    .entry(index)
                    .or_default();
                if is_weight {
                    entry.0 = true;
                } else {
                    entry.1 = true;
                }
            }
            None => unknown.push(format!("{name:?}")),
        }
    }
    let and_extra: String = match extra {
        [] => String::new(),
        [.., last] => {
            let init = &extra[..extra.len() - 1];
            let mut text: String = init.iter().map(|k| format!(", {k}")).collect();
            text.push_str(&format!(" and {last}"));
            text
        }
    };
    if layers.len() > 1 {
        let prefixes: Vec<String> = layers.keys().map(|p| format!("{p:?}")).collect();
        return Err(PyKeyError::new_err(format!(
            "state_dict has layers under {} prefixes, {}: from_state_dict reads one stack of \
             nn.Linear layers",
            prefixes.len(),
            prefixes.join(" and ")
        )));
    }
    let (prefix, indices) = layers.into_iter().next().unwrap_or_default();
    // A bias without its weight: most often a misspelt weight, which is then among `unknown`.
    if let Some((&i, _)) = indices.iter().find(|&(_, &(weight, _))| !weight) {
        let mut message =
            format!("state_dict has \"{prefix}{i}.bias\" but no \"{prefix}{i}.weight\"");
        if !unknown.is_empty() {
            message.push_str(&format!(" (unknown: {})", unknown.join(", ")));
        }
        return Err(PyKeyError::new_err(message));
    }
    let indices: Vec<usize> = indices.into_keys().collect();
    if !unknown.is_empty() {
        let expected = if indices.is_empty() {
            let tail: String = extra.iter().map(|k| format!(", {k}")).collect();
            format!("layers.0.weight, layers.0.bias, ... (or 0.weight, 0.bias, ...){tail}")
        } else if extra.is_empty() {
            describe(&prefix, &indices)
        } else if indices.len() == 1 {
            let i = indices[0];
            format!("{prefix}{i}.weight, {prefix}{i}.bias{and_extra}")
        } else {
            format!("{}{and_extra}", describe(&prefix, &indices))
        };
        return Err(PyKeyError::new_err(format!(
            "state_dict has unknown key{} {}: expected {expected}",
            if unknown.len() == 1 { "" } else { "s" },
            unknown.join(", ")
        )));
    }
    if indices.is_empty() {
        return Err(PyKeyError::new_err(format!(
            "state_dict has no \"layers.0.weight\" (or \"0.weight\"): expected \
             layers.{{l}}.weight, layers.{{l}}.bias{and_extra}, the nn.Linear layers from the \
             observation side"
        )));
    }
    let get = |key: &str| -> PyResult<Bound<'_, PyAny>> {
        state_dict
            .get_item(key)?
            .ok_or_else(|| PyKeyError::new_err(format!("state_dict has no {key:?}")))
    };
    let mut sizes: Vec<usize> = Vec::new();
    let mut parameters = Vec::new();
    let mut previous_key = String::new();
    for (l, i) in indices.iter().enumerate() {
        let key = format!("{prefix}{i}.weight");
        let not_linear = || {
            PyValueError::new_err(format!(
                "{key} must be a non-empty 2-D array of shape (out, in) (only nn.Linear layers \
                 are read)"
            ))
        };
        // A 1-D weight (a LayerNorm's) has rows that are not arrays: the same error.
        let weight: Vec<Vec<f64>> = get(&key)?
            .try_iter()
            .map_err(|_| not_linear())?
            .enumerate()
            .map(|(j, row)| {
                float_vector(&row?, &format!("{key}[{j}]")).map_err(|error| {
                    if error.is_instance_of::<PyTypeError>(state_dict.py()) {
                        not_linear()
                    } else {
                        error
                    }
                })
            })
            .collect::<PyResult<_>>()?;
        let d_out = weight.len();
        let d_in = weight.first().map_or(0, Vec::len);
        if weight.iter().any(|row| row.len() != d_in) || d_out == 0 || d_in == 0 {
            return Err(not_linear());
        }
        match sizes.last() {
            None => sizes.push(d_in),
            Some(&previous) if previous != d_in => {
                return Err(PyValueError::new_err(format!(
                    "{key} has {d_in} inputs, but layer {} has {previous} outputs \
                     ({previous_key})",
                    l - 1
                )));
            }
            Some(_) => {}
        }
        sizes.push(d_out);
        // Our layout is input-major: W[i·out + j] is PyTorch's weight[j][i].
        for input in 0..d_in {
            parameters.extend(weight.iter().map(|row| row[input]));
        }
        let bias_key = format!("{prefix}{i}.bias");
        let bias = float_vector(&get(&bias_key)?, &bias_key)?;
        if bias.len() != d_out {
            return Err(PyValueError::new_err(format!(
                "{bias_key} has {} values, but {key} has {d_out} outputs",
                bias.len()
            )));
        }
        parameters.extend(bias);
        previous_key = key;
    }
    Ok((sizes, parameters))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_split_into_prefix_index_and_kind() {
        assert_eq!(layer_key("layers.12.weight"), Some(("layers.", 12, true)));
        assert_eq!(layer_key("0.bias"), Some(("", 0, false)));
        assert_eq!(
            layer_key("policy.net.4.weight"),
            Some(("policy.net.", 4, true))
        );
        assert_eq!(layer_key("layers.1.weigth"), None);
        assert_eq!(layer_key("log_std"), None);
        assert_eq!(layer_key("layers.x.weight"), None);
        assert_eq!(layer_key(".weight"), None);
    }

    #[test]
    fn the_layers_are_described_as_read() {
        assert_eq!(
            describe("layers.", &[0]),
            "layers.0.weight and layers.0.bias"
        );
        assert_eq!(
            describe("layers.", &[0, 1]),
            "layers.0 to layers.1 (weight and bias)"
        );
        assert_eq!(describe("", &[0, 2, 4]), "0, 2, 4 (weight and bias)");
    }
}
