//! Validation shared by every configuration file (the service's, the experiments', the
//! SITL's): a [`Problems`] collector that records every problem with its field path, and the
//! [`Validate`] trait every section implements (pure: the core's own configuration types
//! implement it beside their code).

use std::fmt;
use std::ops::RangeInclusive;

use nalgebra::Vector2;

use crate::models::Gaussian2;

/// A configuration section that can check itself. `p` is positioned at the section's path
/// (see [`Problems::at`]), so an implementation names its fields relative to it.
pub trait Validate {
    /// Record every problem of `self` in `p`.
    fn validate(&self, p: &mut Problems);
}

/// Every problem found in a configuration, each with its field path (`filter.particles`).
///
/// Checks name a field relative to the current section; [`Problems::at`] enters a section.
/// Nothing stops at the first problem: a file is reported whole.
#[derive(Debug, Default)]
pub struct Problems {
    path: Vec<String>,
    found: Vec<String>,
}

impl Problems {
    /// An empty collector at the top level.
    pub fn new() -> Self {
        Self::default()
    }

    /// Run `f` inside the section (or array element) `key`.
    pub fn at(&mut self, key: impl fmt::Display, f: impl FnOnce(&mut Self)) {
        self.path.push(key.to_string());
        f(self);
        self.path.pop();
    }

    /// Validate `section` at `key`.
    pub fn section(&mut self, key: &str, section: &impl Validate) {
        self.at(key, |p| section.validate(p));
    }

    /// The full path of `field` in the current section (`a.b.field`, `a[2].field`).
    fn path_of(&self, field: &str) -> String {
        let mut s = String::new();
        for key in self.path.iter().map(String::as_str).chain([field]) {
            if key.is_empty() {
                continue;
            }
            if !s.is_empty() && !key.starts_with('[') {
                s.push('.');
            }
            s.push_str(key);
        }
        s
    }

    /// Record `message` about `field` (relative to the current section).
    pub fn push(&mut self, field: &str, message: impl fmt::Display) {
        let line = format!("{}: {message}", self.path_of(field));
        self.found.push(line);
    }

    /// Record `field = value: rule` unless `ok`.
    pub fn require(&mut self, ok: bool, field: &str, value: impl fmt::Debug, rule: &str) {
        if !ok {
            let line = format!("{} = {value:?}: {rule}", self.path_of(field));
            self.found.push(line);
        }
    }

    /// `x` is finite and `> 0`.
    pub fn positive(&mut self, field: &str, x: f64) {
        self.require(x.is_finite() && x > 0.0, field, x, "must be > 0");
    }

    /// `x` is finite and `>= 0`.
    pub fn non_negative(&mut self, field: &str, x: f64) {
        self.require(x.is_finite() && x >= 0.0, field, x, "must be >= 0");
    }

    /// `x` is finite.
    pub fn finite(&mut self, field: &str, x: f64) {
        self.require(x.is_finite(), field, x, "must be finite");
    }

    /// `x` lies in `range` (finite when a float).
    pub fn in_range<T: PartialOrd + fmt::Debug>(
        &mut self,
        field: &str,
        x: T,
        range: RangeInclusive<T>,
    ) {
        if !range.contains(&x) {
            let rule = format!("must be in [{:?}, {:?}]", range.start(), range.end());
            self.require(false, field, x, &rule);
        }
    }

    /// `x >= lo`.
    pub fn at_least<T: PartialOrd + fmt::Debug>(&mut self, field: &str, x: T, lo: T) {
        // NaN is below nothing and above nothing: it fails too.
        if x.partial_cmp(&lo)
            .is_none_or(|o| o == std::cmp::Ordering::Less)
        {
            let rule = format!("must be >= {lo:?}");
            self.require(false, field, x, &rule);
        }
    }

    /// An optional value, checked with `check` when present.
    pub fn optional<T: Copy>(&mut self, field: &str, x: Option<T>, check: fn(&mut Self, &str, T)) {
        if let Some(x) = x {
            check(self, field, x);
        }
    }

    /// `[lo, hi]` finite with `lo < hi` (`strict`) or `lo <= hi`.
    pub fn interval(&mut self, field: &str, r: [f64; 2], strict: bool) {
        let ordered = if strict { r[0] < r[1] } else { r[0] <= r[1] };
        let rule = if strict {
            "needs finite lo < hi"
        } else {
            "needs finite lo <= hi"
        };
        self.require(r.iter().all(|x| x.is_finite()) && ordered, field, r, rule);
    }

    /// Every component finite.
    pub fn finite_vector(&mut self, field: &str, v: [f64; 2]) {
        self.require(v.iter().all(|x| x.is_finite()), field, v, "must be finite");
    }

    /// A Gaussian's mean and covariance (finite, covariance symmetric positive definite),
    /// reported at `field` (the covariance's name: the mean is rarely the problem, and the
    /// message says which).
    pub fn gaussian(&mut self, field: &str, mean: [f64; 2], cov_m2: [[f64; 2]; 2]) {
        if let Err(e) = Gaussian2::from_rows(Vector2::from(mean), cov_m2) {
            self.push(field, e);
        }
    }

    /// `Ok` if nothing was found, else every problem, from `origin`.
    pub fn into_result(self, origin: &str) -> Result<(), ConfigError> {
        if self.found.is_empty() {
            Ok(())
        } else {
            Err(ConfigError {
                origin: origin.to_string(),
                problems: self.found,
            })
        }
    }
}

/// Every problem found in a configuration, each with its field path.
#[derive(Debug, Clone, PartialEq)]
pub struct ConfigError {
    /// Where the configuration came from (a file path, or a label for text in memory).
    pub origin: String,
    /// One entry per problem, each starting with its field path (or, for a TOML error, its
    /// line and column).
    pub problems: Vec<String>,
}

impl ConfigError {
    /// A single problem from `origin`.
    pub fn one(origin: &str, problem: String) -> Self {
        Self {
            origin: origin.to_string(),
            problems: vec![problem],
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "invalid configuration {}:", self.origin)?;
        for p in &self.problems {
            let mut lines = p.lines();
            write!(f, "\n  - {}", lines.next().unwrap_or_default())?;
            for l in lines {
                write!(f, "\n    {l}")?;
            }
        }
        Ok(())
    }
}

impl std::error::Error for ConfigError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn problems_carry_their_section_path() {
        let mut p = Problems::new();
        p.positive("top", -1.0);
        p.at("filter", |p| {
            p.in_range("resample_threshold", 1.5, 0.0..=1.0);
            p.at("search", |p| p.at_least("horizon", 0u32, 1));
        });
        p.at("scenario", |p| {
            p.at("[2]", |p| p.non_negative("energy_m", f64::NAN))
        });
        let err = p.into_result("test.toml").unwrap_err();
        assert_eq!(
            err.problems,
            [
                "top = -1.0: must be > 0",
                "filter.resample_threshold = 1.5: must be in [0.0, 1.0]",
                "filter.search.horizon = 0: must be >= 1",
                "scenario[2].energy_m = NaN: must be >= 0",
            ]
        );
    }
}
