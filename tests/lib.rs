//! Cross-crate integration tests and repository rules of the bps workspace. The tests live in
//! the files beside this one; this library holds nothing.
