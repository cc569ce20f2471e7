//! The sensor library's error: a configuration value out of its range, named by its key.

/// A configuration value the models cannot run with.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("key {key} = {value}: expected {allowed}")]
pub struct ConfigError {
    /// The key, dotted from the table the model reads (`imu.gyro_noise_density_rad_s_sqrt_hz`).
    pub key: String,
    /// The value found.
    pub value: String,
    /// What is allowed.
    pub allowed: String,
}

/// The library's result.
pub type Result<T> = std::result::Result<T, ConfigError>;

/// `Ok` when `v` is finite and in `[lo, hi]` (`(lo, hi]` with `lo_open`), else the error
/// naming `key`.
pub fn check(key: &str, v: f64, lo: f64, hi: f64, lo_open: bool) -> Result<()> {
    let lo_ok = if lo_open { v > lo } else { v >= lo };
    if v.is_finite() && lo_ok && v <= hi {
        Ok(())
    } else {
        Err(ConfigError {
            key: key.to_owned(),
            value: v.to_string(),
            allowed: format!("{}{lo}, {hi}]", if lo_open { "(" } else { "[" }),
        })
    }
}
