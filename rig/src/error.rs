//! The rig library's error type.

use std::path::PathBuf;

/// A configuration value outside what is allowed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("key `{key}` = {value}: allowed is {allowed}")]
pub struct ConfigError {
    /// Dotted key path, e.g. `rates.inner_hz`.
    pub key: String,
    /// The offending value as written.
    pub value: String,
    /// What would be accepted.
    pub allowed: String,
}

impl ConfigError {
    /// The error for `key`, its value shown by `Debug` (arrays as `[1.0, 2.0]`), and what is
    /// allowed.
    pub fn new(key: &str, value: impl std::fmt::Debug, allowed: &str) -> Self {
        Self {
            key: key.to_owned(),
            value: format!("{value:?}"),
            allowed: allowed.to_owned(),
        }
    }

    /// The same error with its key inside `table` (`mpc.r_z` under `outer`: `outer.mpc.r_z`).
    #[must_use]
    pub fn under(mut self, table: &str) -> Self {
        self.key = format!("{table}.{}", self.key);
        self
    }
}

/// The sensor library's range errors are configuration errors of the scenario (its
/// `[estimator]` and `[bridge.sensors]` tables hold the sensors' numbers).
impl From<sensors::ConfigError> for ConfigError {
    fn from(e: sensors::ConfigError) -> Self {
        Self {
            key: e.key,
            value: e.value,
            allowed: e.allowed,
        }
    }
}

/// Errors of the rig library.
#[derive(Debug, thiserror::Error)]
pub enum RigError {
    /// The TOML does not parse or does not match the schema (missing or unknown key, wrong type).
    #[error("{}: {message}", file.display())]
    ConfigParse {
        /// The file.
        file: PathBuf,
        /// The parser's message, naming the key and line.
        message: String,
    },
    /// A value is out of range or inconsistent.
    #[error("{}: {error}", file.display())]
    ConfigInvalid {
        /// The file.
        file: PathBuf,
        /// What is wrong.
        error: ConfigError,
    },
    /// An iceoryx2 call failed.
    #[error("iceoryx2: {what}: {detail}")]
    Ipc {
        /// What was attempted.
        what: String,
        /// iceoryx2's error.
        detail: String,
    },
    /// A file operation failed.
    #[error("{what}: {source}")]
    Io {
        /// What was attempted.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// A lockstep peer did not answer in time.
    #[error("no answer from {peer} within {timeout_ms} ms (waiting for {what})")]
    Timeout {
        /// Who should have answered.
        peer: String,
        /// What was awaited.
        what: String,
        /// The configured timeout.
        timeout_ms: u64,
    },
    /// The supervisor asked to stop while waiting.
    #[error("stopped by the supervisor")]
    Stopped,
    /// A system call for realtime setup failed.
    #[error("{what}: {detail}")]
    System {
        /// What was attempted.
        what: String,
        /// Why it failed.
        detail: String,
    },
}

/// Result alias of the rig library.
pub type Result<T> = std::result::Result<T, RigError>;

/// Maps any displayable iceoryx2 error into [`RigError::Ipc`].
pub(crate) fn ipc<E: std::fmt::Debug>(what: impl Into<String>) -> impl FnOnce(E) -> RigError {
    let what = what.into();
    move |e| RigError::Ipc {
        what,
        detail: format!("{e:?}"),
    }
}

/// As [`ipc`], with `what` built only when there is an error: for the calls made every cycle
/// (loan, send, receive, notify, wait), where an eager `format!` allocated on every call.
pub(crate) fn ipc_lazy<E: std::fmt::Debug>(
    what: impl FnOnce() -> String,
) -> impl FnOnce(E) -> RigError {
    move |e| RigError::Ipc {
        what: what(),
        detail: format!("{e:?}"),
    }
}
