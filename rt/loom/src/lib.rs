//! Nothing but the loom model tests in `tests/` (see Cargo.toml).
