//! Does nothing: it exists so that the build-dependency `syn` (see Cargo.toml) takes part in
//! feature resolution, giving the release builds of `bps` and of the Python module the same
//! host artifacts.

fn main() {}
