//! Logged states and actions: a discrete index or a vector of reals, and the conversion from
//! and to the observation and action types of `ope-core` ([`Loggable`]).

use std::fmt;

/// A state or an action as logged: a discrete index (`3` in the file) or a continuous vector
/// (`[0.5, -1.0]`).
#[derive(Debug, Clone, PartialEq)]
pub enum LoggedValue {
    /// A state or action of a finite space, by index.
    Discrete(usize),
    /// A point of ℝⁿ, n ≥ 1.
    Continuous(Vec<f64>),
}

impl LoggedValue {
    /// Its kind and dimension.
    pub fn shape(&self) -> Shape {
        match self {
            Self::Discrete(_) => Shape::Discrete,
            Self::Continuous(x) => Shape::Continuous(x.len()),
        }
    }
}

/// The kind of a logged state or action: every state of one data set has the same shape, and
/// so has every action.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Shape {
    /// An index.
    Discrete,
    /// A vector of this dimension.
    Continuous(usize),
}

/// `discrete` or `continuous of dimension 4`.
impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Discrete => write!(f, "discrete (an integer)"),
            Self::Continuous(n) => write!(f, "continuous of dimension {n}"),
        }
    }
}

/// An observation or action type of `ope-core` that has a logged form: `usize` (discrete),
/// `Vec<f64>` and `[f64; N]` (continuous).
///
/// ```
/// use ope_data::{Loggable, LoggedValue};
/// assert_eq!(3usize.to_logged(), LoggedValue::Discrete(3));
/// assert_eq!(<[f64; 2]>::from_logged(&LoggedValue::Continuous(vec![0.5, 1.0])), Some([0.5, 1.0]));
/// assert_eq!(<[f64; 2]>::from_logged(&LoggedValue::Discrete(3)), None);
/// ```
pub trait Loggable: Sized {
    /// The logged form.
    fn to_logged(&self) -> LoggedValue;
    /// The value of a logged form, or `None` if it has another kind or dimension.
    fn from_logged(value: &LoggedValue) -> Option<Self>;
}

impl Loggable for usize {
    fn to_logged(&self) -> LoggedValue {
        LoggedValue::Discrete(*self)
    }

    fn from_logged(value: &LoggedValue) -> Option<Self> {
        match value {
            LoggedValue::Discrete(index) => Some(*index),
            LoggedValue::Continuous(_) => None,
        }
    }
}

impl Loggable for Vec<f64> {
    fn to_logged(&self) -> LoggedValue {
        LoggedValue::Continuous(self.clone())
    }

    fn from_logged(value: &LoggedValue) -> Option<Self> {
        match value {
            LoggedValue::Continuous(x) => Some(x.clone()),
            LoggedValue::Discrete(_) => None,
        }
    }
}

impl<const N: usize> Loggable for [f64; N] {
    fn to_logged(&self) -> LoggedValue {
        LoggedValue::Continuous(self.to_vec())
    }

    fn from_logged(value: &LoggedValue) -> Option<Self> {
        match value {
            LoggedValue::Continuous(x) => x.as_slice().try_into().ok(),
            LoggedValue::Discrete(_) => None,
        }
    }
}
