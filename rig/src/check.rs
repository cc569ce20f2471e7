//! The one set of range checks every configuration of the rig uses (the scenario's shared
//! sections here, `[outer]`, `[inner]` and `[bridge]` in their libraries): each failure is a
//! [`ConfigError`] naming the key, the value as written and what is allowed.

use crate::error::ConfigError;

/// The error for `key`, its value shown as written by `Display` (a number as `7`, a string
/// already quoted by the caller), and what is allowed.
pub fn bad(key: &str, value: impl std::fmt::Display, allowed: &str) -> ConfigError {
    ConfigError {
        key: key.to_owned(),
        value: value.to_string(),
        allowed: allowed.to_owned(),
    }
}

/// The error for a required key or table that is absent, `when` saying when it is required
/// (e.g. `when controller = "lqr"`).
pub fn missing(key: &str, when: &str) -> ConfigError {
    bad(key, "<missing>", &format!("required {when}"))
}

/// `v` is finite and in `[lo, hi]` (`(lo, hi]` with `lo_open`).
pub fn in_range(key: &str, v: f64, lo: f64, hi: f64, lo_open: bool) -> Result<(), ConfigError> {
    if within(v, lo, hi, lo_open) {
        Ok(())
    } else {
        Err(ConfigError::new(key, v, &interval(lo, hi, lo_open)))
    }
}

/// Every entry of `v` is finite and in `[lo, hi]` (`(lo, hi]` with `lo_open`); the error shows
/// the whole array.
pub fn all_in_range(
    key: &str,
    v: &[f64],
    lo: f64,
    hi: f64,
    lo_open: bool,
) -> Result<(), ConfigError> {
    if v.iter().all(|&x| within(x, lo, hi, lo_open)) {
        Ok(())
    } else {
        let allowed = format!("every entry in {}", interval(lo, hi, lo_open));
        Err(ConfigError::new(key, v, &allowed))
    }
}

/// `v` is finite and in `[lo, hi]`, `allowed` saying so in the key's own terms.
pub fn finite_in(key: &str, v: f64, lo: f64, hi: f64, allowed: &str) -> Result<(), ConfigError> {
    if within(v, lo, hi, false) {
        Ok(())
    } else {
        Err(bad(key, v, allowed))
    }
}

/// `v` is finite and above zero.
pub fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(bad(key, v, "a finite value > 0"))
    }
}

fn within(v: f64, lo: f64, hi: f64, lo_open: bool) -> bool {
    // NaN fails every comparison, so a NaN is never within
    v.is_finite() && if lo_open { v > lo } else { v >= lo } && v <= hi
}

fn interval(lo: f64, hi: f64, lo_open: bool) -> String {
    format!("{}{lo}, {hi}]", if lo_open { "(" } else { "[" })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_name_the_key_the_value_and_the_interval() {
        assert!(in_range("a", 1.0, 0.0, 1.0, true).is_ok());
        let e = in_range("a", 0.0, 0.0, 1.0, true).unwrap_err();
        assert_eq!((e.key.as_str(), e.value.as_str()), ("a", "0.0"));
        assert_eq!(e.allowed, "(0, 1]");
        assert!(in_range("a", 0.0, 0.0, 1.0, false).is_ok());
        assert!(in_range("a", f64::NAN, f64::NEG_INFINITY, f64::INFINITY, false).is_err());
        let e = all_in_range("b", &[1.0, f64::NAN], 0.0, 2.0, false).unwrap_err();
        assert_eq!(
            (e.value.as_str(), e.allowed.as_str()),
            ("[1.0, NaN]", "every entry in [0, 2]")
        );
        assert_eq!(missing("pd", "when controller = \"pd\"").value, "<missing>");
        assert_eq!(
            e.under("outer").to_string(),
            "key `outer.b` = [1.0, NaN]: allowed is every entry in [0, 2]"
        );
    }
}
