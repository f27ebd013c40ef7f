//! Problems found in a site file or a stage's parameters, each naming its field: collected
//! whole, so that one run reports every one of them.
//!
//! Comparisons are written `!(x <= limit)` on purpose: NaN fails them and is reported.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::Problem;

/// What is wrong with a set of parameters: each problem names its field.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{} bad parameter(s): {}", problems.len(), problems.iter().map(|p| p.to_string()).collect::<Vec<_>>().join("; "))]
pub struct ParamsError {
    pub problems: Vec<Problem>,
}

/// The problems found so far, each naming its field.
#[derive(Debug, Default)]
pub struct Problems(pub(crate) Vec<Problem>);

impl Problems {
    pub(crate) fn into_result(self) -> Result<(), ParamsError> {
        if self.0.is_empty() {
            Ok(())
        } else {
            Err(ParamsError { problems: self.0 })
        }
    }

    pub(crate) fn add(&mut self, field: impl Into<String>, problem: impl Into<String>) {
        self.0.push(Problem {
            field: field.into(),
            problem: problem.into(),
        });
    }

    /// `value` must be a finite number > 0 (NaN fails too).
    pub(crate) fn positive(&mut self, field: &str, value: f64) {
        if !(value.is_finite() && value > 0.0) {
            self.add(field, format!("must be a positive number, found {value}"));
        }
    }

    pub(crate) fn in_range(&mut self, field: &str, value: f64, lo: f64, hi: f64) {
        if !(value >= lo && value <= hi) {
            self.add(field, format!("must lie in [{lo}, {hi}], found {value}"));
        }
    }
}
