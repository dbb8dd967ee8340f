//! Validation errors of the API adapter, each naming the offending field.

use std::fmt;

/// A rejected request field: its path from the request root (for example
/// `graph.edges[17].to_id`) and what is wrong with it.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{path}: {problem}")]
pub struct FieldError {
    /// Field path in proto field names, `a.b[3].c`.
    pub path: String,
    /// What is wrong, in a sentence fragment.
    pub problem: String,
}

impl FieldError {
    /// An error at `path`.
    pub fn new(path: impl Into<String>, problem: impl Into<String>) -> Self {
        Self { path: path.into(), problem: problem.into() }
    }

    /// The same error seen from the message containing this one: `prefix`
    /// is put in front of the path. Only called on the error path, so valid
    /// requests build no path strings.
    pub fn within(mut self, prefix: impl fmt::Display) -> Self {
        self.path = if self.path.is_empty() {
            prefix.to_string()
        } else if self.path.starts_with('[') {
            format!("{prefix}{}", self.path)
        } else {
            format!("{prefix}.{}", self.path)
        };
        self
    }
}

impl From<FieldError> for tonic::Status {
    fn from(e: FieldError) -> Self {
        use tonic_types::{ErrorDetails, StatusExt};
        let details = ErrorDetails::with_bad_request_violation(e.path.clone(), e.problem.clone());
        tonic::Status::with_error_details(tonic::Code::InvalidArgument, e.to_string(), details)
    }
}

/// A number as messages show it: plain when it reads well, in exponent
/// notation when it is huge or tiny (`1e300`, not 301 digits).
pub fn num(v: f64) -> String {
    let a = v.abs();
    if v.is_finite() && a != 0.0 && !(1e-4..1e9).contains(&a) { format!("{v:e}") } else { format!("{v}") }
}

/// Shorthand for validation results.
pub type Checked<T> = Result<T, FieldError>;

/// A finite number at `field`.
pub fn finite(field: &str, v: f64) -> Checked<f64> {
    if v.is_finite() { Ok(v) } else { Err(FieldError::new(field, format!("must be a finite number, got {}", num(v)))) }
}

/// An optional parameter: the default when unset, else a finite value for
/// which `ok` holds; `expect` says what is expected ("> 0", "in [0, 1]").
pub fn param(field: &str, v: Option<f64>, default: f64, expect: &str, ok: impl Fn(f64) -> bool) -> Checked<f64> {
    match v {
        None => Ok(default),
        Some(v) if v.is_finite() && ok(v) => Ok(v),
        Some(v) => Err(FieldError::new(field, format!("must be {expect}, got {}", num(v)))),
    }
}

/// The error of a validation stopped by its cancel token. Its caller knows
/// it cancelled and answers for that instead; no client sees this error.
pub(crate) fn stopped() -> FieldError {
    FieldError::new("", "validation stopped: the call was cancelled")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_compose_outwards() {
        let e = FieldError::new("x", "must be a finite number, got NaN").within("planar").within("graph.keyframes[3]");
        assert_eq!(e.to_string(), "graph.keyframes[3].planar.x: must be a finite number, got NaN");
        assert_eq!(FieldError::new("", "required").within("map").path, "map");
        assert_eq!((num(1e300), num(-0.05), num(2.0), num(f64::NAN)), ("1e300".into(), "-0.05".into(), "2".into(), "NaN".into()));
        assert_eq!(FieldError::new("[3]", "bad").within("information").path, "information[3]");
    }

    #[test]
    fn status_is_invalid_argument_with_bad_request_details() {
        use tonic_types::StatusExt;
        let status: tonic::Status = FieldError::new("map.resolution", "must be > 0, got 0").into();
        assert_eq!(status.code(), tonic::Code::InvalidArgument);
        assert_eq!(status.message(), "map.resolution: must be > 0, got 0");
        let details = status.get_error_details();
        let v = &details.bad_request().expect("bad request details").field_violations[0];
        assert_eq!((v.field.as_str(), v.description.as_str()), ("map.resolution", "must be > 0, got 0"));
    }
}
