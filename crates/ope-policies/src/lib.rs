//! # ope-policies
//!
//! Policy classes implementing [`ope_core::DifferentiablePolicy`]: softmax tables and a Gaussian
//! multilayer perceptron with hand-written backpropagation. (Filled by the ope-policies issue.)
