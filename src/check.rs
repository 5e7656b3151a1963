//! Range checks of settings, shared by every component that owns settings
//! (each environment's, the trainer's): a value out of range is reported
//! with its key, the value and what is allowed.

use thiserror::Error;

/// A setting outside its allowed range.
#[derive(Debug, Error, Clone, PartialEq)]
#[error("config key `{key}` = {value} is out of range: allowed {allowed}")]
pub struct RangeError {
    pub key: &'static str,
    pub value: String,
    pub allowed: &'static str,
}

/// The error for `key` = `value`, allowed `allowed`.
pub fn range_err(
    key: &'static str,
    value: impl std::fmt::Display,
    allowed: &'static str,
) -> RangeError {
    RangeError {
        key,
        value: value.to_string(),
        allowed,
    }
}

/// A finite number > 0.
pub fn positive(key: &'static str, x: f64) -> Result<(), RangeError> {
    if x.is_finite() && x > 0.0 {
        Ok(())
    } else {
        Err(range_err(key, x, "a finite number > 0"))
    }
}

/// A finite number.
pub fn finite(key: &'static str, x: f64) -> Result<(), RangeError> {
    if x.is_finite() {
        Ok(())
    } else {
        Err(range_err(key, x, "a finite number"))
    }
}

/// A finite number >= 0.
pub fn non_negative(key: &'static str, x: f64) -> Result<(), RangeError> {
    if x.is_finite() && x >= 0.0 {
        Ok(())
    } else {
        Err(range_err(key, x, "a finite number >= 0"))
    }
}

/// A number in [0, 1].
pub fn unit_interval(key: &'static str, x: f64) -> Result<(), RangeError> {
    if (0.0..=1.0).contains(&x) {
        Ok(())
    } else {
        Err(range_err(key, x, "a number in [0, 1]"))
    }
}

/// An integer >= 1.
pub fn at_least_one(key: &'static str, n: u64) -> Result<(), RangeError> {
    if n >= 1 {
        Ok(())
    } else {
        Err(range_err(key, n, "an integer >= 1"))
    }
}
