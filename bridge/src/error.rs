//! The bridge library's error type.

/// A configuration value outside what is allowed: the rig's one configuration error, its key
/// the whole dotted path (`bridge.sim.imu_rate_hz`).
pub use rig::ConfigError;

/// Errors of the bridge library.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// The `[bridge]` table does not match the schema.
    #[error("[bridge]: {0}")]
    ConfigParse(String),
    /// A value is out of range.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// A socket or device operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was attempted.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The peer did not answer within the timeout.
    #[error("no answer from {peer} within {timeout_ms} ms ({what})")]
    Timeout {
        /// Who should have answered.
        peer: String,
        /// What was awaited.
        what: String,
        /// The timeout.
        timeout_ms: u64,
    },
    /// The peer is not (or no longer) connected.
    #[error("{0}: not connected")]
    NotConnected(String),
}

/// Result alias of the bridge library.
pub type Result<T> = std::result::Result<T, BridgeError>;

/// Wraps an I/O error with what was attempted.
pub(crate) fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> BridgeError {
    let what = what.into();
    move |source| BridgeError::Io { what, source }
}
