//! Checks for configuration values: one error type for "this key has a value that cannot
//! work", shared by every configuration in the workspace.

/// A configuration value that cannot work, named by its full key (`controller.gains.m_d`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key} = {value}: {expected}")]
pub struct Invalid {
    pub key: String,
    pub value: String,
    pub expected: String,
}

impl Invalid {
    pub fn new(key: impl Into<String>, value: impl std::fmt::Display, expected: impl Into<String>) -> Self {
        Invalid {
            key: key.into(),
            value: value.to_string(),
            expected: expected.into(),
        }
    }
}

/// `Err(Invalid)` unless `ok`.
pub fn ensure(ok: bool, key: &str, value: impl std::fmt::Display, expected: &'static str) -> Result<(), Invalid> {
    if ok {
        Ok(())
    } else {
        Err(Invalid::new(key, value, expected))
    }
}

/// Every value finite and > 0.
pub fn positive(key: &str, values: &[f64]) -> Result<(), Invalid> {
    for &v in values {
        ensure(v.is_finite() && v > 0.0, key, v, "must be finite and > 0")?;
    }
    Ok(())
}

/// Every value finite and ≥ 0.
pub fn non_negative(key: &str, values: &[f64]) -> Result<(), Invalid> {
    for &v in values {
        ensure(v.is_finite() && v >= 0.0, key, v, "must be finite and ≥ 0")?;
    }
    Ok(())
}

/// Every value finite.
pub fn finite(key: &str, values: &[f64]) -> Result<(), Invalid> {
    for &v in values {
        ensure(v.is_finite(), key, v, "must be finite")?;
    }
    Ok(())
}

/// A joint-style range: [lo < 0, hi > 0], both finite.
pub fn symmetric_range(key: &str, [lo, hi]: [f64; 2]) -> Result<(), Invalid> {
    ensure(
        lo.is_finite() && hi.is_finite() && lo < 0.0 && hi > 0.0,
        key,
        format!("[{lo}, {hi}]"),
        "must be [lo < 0, hi > 0]",
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checks_name_the_key_and_the_value() {
        assert!(positive("a", &[1.0, 2.0]).is_ok());
        let e = positive("a.b", &[1.0, -2.0]).expect_err("negative");
        assert_eq!(e.to_string(), "a.b = -2: must be finite and > 0");
        assert!(non_negative("x", &[0.0]).is_ok());
        assert!(non_negative("x", &[f64::NAN]).is_err());
        assert!(finite("x", &[f64::INFINITY]).is_err());
        assert!(symmetric_range("j", [-1.0, 1.0]).is_ok());
        assert!(symmetric_range("j", [0.5, 1.0]).is_err());
    }
}
