//! The crate's single error type and its `Result` alias.

use crate::config::ConfigError;

/// Errors for invalid input at construction time. Numerical outcomes of a step (a QP that
/// is not `Solved`, non-finite measurements) are reported as [`crate::OuterStatus`], never
/// as an error.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A configuration value is out of its allowed range or a required table is missing.
    #[error("invalid outer-loop config: {0}")]
    Config(#[from] ConfigError),
    /// The vehicle model is unusable (non-positive mass, inverted thrust limits, ...).
    #[error("invalid vehicle model: {0}")]
    Model(ConfigError),
    /// The nominal sample period given to the constructor is not finite and positive.
    #[error("invalid outer-loop period dt_s = {0} (allowed: finite, 1e-4 ..= 1.0 s)")]
    InvalidDt(f64),
}

/// `Result` with the crate's [`Error`].
pub type Result<T> = std::result::Result<T, Error>;
