//! Fit the radio model (`[radio]`: `kappa_dbm`, `exponent`, `sigma_db`) to a calibration walk
//! (`docs/field.md`, "Calibrating the radio model from a walk").
//!
//! The measurement model is the filter's own, [`PathLoss`] plus Gaussian noise:
//! `z = kappa - 10 n log10(d / d0) + v`, `v ~ N(0, sigma^2)`. It is linear in `(kappa, n)` with
//! the regressor `x = -10 log10(d / d0)`, so the maximum-likelihood fit is ordinary least
//! squares of `z` on `x`, and `sigma^2 = RSS / m` (`m` samples used). Both the regressor and the
//! fitted prediction are evaluated by [`PathLoss::rssi_dbm`]: the equation has one
//! implementation.
//!
//! Confidence intervals at a stated level (default 95 %): Student-t intervals with `m - 2`
//! degrees of freedom from the OLS covariance for `kappa` and `n`, and the chi-square interval
//! `[sqrt(RSS / chi2_hi), sqrt(RSS / chi2_lo)]` (`m - 2` degrees of freedom, i.e. built on the
//! unbiased `s^2 = RSS / (m - 2)`) for `sigma`. The t and chi-square quantiles are computed
//! here ([`student_t_quantile`], [`chi_square_quantile`]) by inverting the regularised
//! incomplete beta and gamma functions.
//!
//! Samples with a non-finite value, a distance below [`MIN_DISTANCE_M`] (the model's own floor,
//! so also `<= 0`), an RSSI at or below the receiver's noise floor or at or above its
//! saturation level are kept in the output with a [`SampleFlag`] and left out of the fit.
//!
//! Pure: no IO, clock or random generator. The CSV and tlog readers, the report and the plot
//! live in `radiovis-sim calibrate`.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::models::radio::MIN_DISTANCE_M;
use crate::models::{PathLoss, RadioModel};

/// Fewest usable samples the fit accepts: two parameters of the mean plus one degree of
/// freedom for the noise.
pub const MIN_SAMPLES: usize = 3;

/// One calibration measurement: the receiver-beacon distance and the RSSI measured there.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CalibrationSample {
    /// 3D distance between the receiver antenna and the beacon, metres (> 0).
    pub distance_m: f64,
    /// Measured RSSI, dBm.
    pub rssi_dbm: f64,
}

/// What the fit is given besides the samples.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FitOptions {
    /// Reference distance `d0` of the model, metres (finite, > 0). Default 1.
    pub d0_m: f64,
    /// The receiver's noise floor, dBm: samples at or below it are flagged
    /// [`SampleFlag::NoiseFloor`]. `None` (default): no floor.
    pub noise_floor_dbm: Option<f64>,
    /// The receiver's saturation level, dBm: samples at or above it are flagged
    /// [`SampleFlag::Saturated`]. `None` (default): no saturation.
    pub saturation_dbm: Option<f64>,
    /// Confidence level of the intervals, in (0, 1). Default 0.95.
    pub level: f64,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            d0_m: 1.0,
            noise_floor_dbm: None,
            saturation_dbm: None,
            level: 0.95,
        }
    }
}

/// Whether a sample was used by the fit, and if not, why.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SampleFlag {
    /// Used by the fit.
    Used,
    /// The distance or the RSSI is NaN or infinite.
    NotFinite,
    /// The distance is below [`MIN_DISTANCE_M`] (zero or negative included).
    BadDistance,
    /// The RSSI is at or below the noise floor.
    NoiseFloor,
    /// The RSSI is at or above the saturation level.
    Saturated,
}

impl SampleFlag {
    /// Every flag, `Used` first.
    pub const ALL: [SampleFlag; 5] = [
        SampleFlag::Used,
        SampleFlag::NotFinite,
        SampleFlag::BadDistance,
        SampleFlag::NoiseFloor,
        SampleFlag::Saturated,
    ];

    /// The flag's name in outputs (`used`, `not-finite`, `bad-distance`, `noise-floor`,
    /// `saturated`).
    pub fn label(self) -> &'static str {
        match self {
            SampleFlag::Used => "used",
            SampleFlag::NotFinite => "not-finite",
            SampleFlag::BadDistance => "bad-distance",
            SampleFlag::NoiseFloor => "noise-floor",
            SampleFlag::Saturated => "saturated",
        }
    }

    /// The flag a sample gets under `opts` (the noise floor and saturation levels).
    pub fn of(sample: &CalibrationSample, opts: &FitOptions) -> SampleFlag {
        let CalibrationSample {
            distance_m,
            rssi_dbm,
        } = *sample;
        if !distance_m.is_finite() || !rssi_dbm.is_finite() {
            SampleFlag::NotFinite
        } else if distance_m < MIN_DISTANCE_M {
            SampleFlag::BadDistance
        } else if opts.noise_floor_dbm.is_some_and(|f| rssi_dbm <= f) {
            SampleFlag::NoiseFloor
        } else if opts.saturation_dbm.is_some_and(|s| rssi_dbm >= s) {
            SampleFlag::Saturated
        } else {
            SampleFlag::Used
        }
    }
}

impl std::fmt::Display for SampleFlag {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.label())
    }
}

/// One input sample with its flag and, where defined, the fitted model's prediction.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FittedSample {
    /// The sample as given.
    pub sample: CalibrationSample,
    /// Used, or why not.
    pub flag: SampleFlag,
    /// Log-distance regressor `x = -10 log10(d / d0)`, dB; `None` if the distance is not
    /// finite or below [`MIN_DISTANCE_M`].
    pub log_distance_db: Option<f64>,
    /// The fitted path loss at the sample's distance, dBm; `None` where `log_distance_db` is.
    pub predicted_dbm: Option<f64>,
    /// `rssi_dbm - predicted_dbm`, dB; `None` if either is missing or not finite.
    pub residual_db: Option<f64>,
}

/// A two-sided confidence interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Interval {
    /// Lower end.
    pub lo: f64,
    /// Upper end.
    pub hi: f64,
}

impl Interval {
    /// Half the width, `(hi - lo) / 2`.
    pub fn half_width(&self) -> f64 {
        0.5 * (self.hi - self.lo)
    }

    /// True if `lo <= value <= hi`.
    pub fn contains(&self, value: f64) -> bool {
        self.lo <= value && value <= self.hi
    }
}

/// The fitted radio model with its uncertainty and every sample's fate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RadioFit {
    /// Maximum-likelihood `kappa` (dBm at `d0`) and `n`, with the given `d0`.
    pub path_loss: PathLoss,
    /// Maximum-likelihood noise standard deviation `sqrt(RSS / m)`, dB.
    pub sigma_db: f64,
    /// Unbiased noise standard deviation `s = sqrt(RSS / (m - 2))`, dB.
    pub sigma_unbiased_db: f64,
    /// Standard error of `kappa`, dB: `s sqrt(1 / m + x_mean^2 / Sxx)`.
    pub kappa_se_db: f64,
    /// Standard error of `n`: `s / sqrt(Sxx)`.
    pub exponent_se: f64,
    /// Confidence interval of `kappa`, dBm.
    pub kappa_ci_dbm: Interval,
    /// Confidence interval of `n`.
    pub exponent_ci: Interval,
    /// Confidence interval of `sigma`, dB.
    pub sigma_ci_db: Interval,
    /// Confidence level of the intervals, in (0, 1).
    pub level: f64,
    /// Samples used by the fit (`m`).
    pub used: usize,
    /// Samples left out (flagged).
    pub flagged: usize,
    /// Shortest and longest distance used, metres.
    pub distance_range_m: (f64, f64),
    /// Every input sample in input order, with its flag, prediction and residual.
    pub samples: Vec<FittedSample>,
}

impl RadioFit {
    /// The fitted observation model (path loss and the maximum-likelihood `sigma`).
    pub fn radio_model(&self) -> RadioModel {
        RadioModel {
            path_loss: self.path_loss,
            sigma_db: self.sigma_db,
        }
    }

    /// How many samples carry `flag`.
    pub fn count(&self, flag: SampleFlag) -> usize {
        self.samples.iter().filter(|s| s.flag == flag).count()
    }
}

/// Why a calibration cannot be fitted.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CalibrationError {
    /// The reference distance is not finite and positive.
    #[error("d0_m = {0}: the reference distance must be finite and > 0")]
    ReferenceDistance(f64),
    /// The confidence level is not in (0, 1).
    #[error("level = {0}: the confidence level must be in (0, 1)")]
    Level(f64),
    /// A noise floor or saturation level that is not finite.
    #[error("{name} = {value} dBm: must be finite")]
    Limit {
        /// `noise_floor_dbm` or `saturation_dbm`.
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// The noise floor is not below the saturation level.
    #[error(
        "noise floor {noise_floor_dbm} dBm is not below the saturation level {saturation_dbm} dBm"
    )]
    LimitsCrossed {
        /// The noise floor given, dBm.
        noise_floor_dbm: f64,
        /// The saturation level given, dBm.
        saturation_dbm: f64,
    },
    /// Fewer than [`MIN_SAMPLES`] samples are usable.
    #[error(
        "{usable} usable samples ({flagged} flagged): at least {MIN_SAMPLES} are needed to fit \
         kappa, n and sigma"
    )]
    TooFewSamples {
        /// Samples not flagged.
        usable: usize,
        /// Samples flagged.
        flagged: usize,
    },
    /// Every usable sample is at the same distance: the exponent is not identifiable.
    #[error(
        "all {usable} usable samples are at the same distance ({distance_m} m): the exponent \
         cannot be fitted; walk over a range of distances"
    )]
    EqualDistances {
        /// Samples not flagged.
        usable: usize,
        /// Their common distance, metres.
        distance_m: f64,
    },
}

/// The log-distance regressor `x = -10 log10(d / d0)`, dB, as the model evaluates it: the
/// path loss [`PathLoss::rssi_dbm`] with `kappa = 0`, `n = 1` (so `d` is clamped the same way).
pub fn log_distance_db(distance_m: f64, d0_m: f64) -> f64 {
    PathLoss {
        kappa_dbm: 0.0,
        exponent: 1.0,
        d0_m,
    }
    .rssi_dbm(distance_m)
}

/// Maximum-likelihood fit of `kappa`, `n` and `sigma` to `samples` (see the module doc), with
/// confidence intervals at `opts.level`. Flagged samples are returned but not fitted.
pub fn fit(samples: &[CalibrationSample], opts: &FitOptions) -> Result<RadioFit, CalibrationError> {
    validate(opts)?;
    let flags: Vec<SampleFlag> = samples.iter().map(|s| SampleFlag::of(s, opts)).collect();
    // (x, z) of the used samples.
    let used: Vec<(f64, f64)> = samples
        .iter()
        .zip(&flags)
        .filter(|(_, f)| **f == SampleFlag::Used)
        .map(|(s, _)| (log_distance_db(s.distance_m, opts.d0_m), s.rssi_dbm))
        .collect();
    let m = used.len();
    let flagged = samples.len() - m;
    if m < MIN_SAMPLES {
        return Err(CalibrationError::TooFewSamples { usable: m, flagged });
    }
    let mf = m as f64;
    let x_mean = used.iter().map(|p| p.0).sum::<f64>() / mf;
    let z_mean = used.iter().map(|p| p.1).sum::<f64>() / mf;
    let sxx: f64 = used.iter().map(|p| (p.0 - x_mean).powi(2)).sum();
    let sxz: f64 = used.iter().map(|p| (p.0 - x_mean) * (p.1 - z_mean)).sum();
    // Equal distances give sxx = 0 up to rounding of the logarithms.
    if sxx <= 1e-20 * mf * (1.0 + x_mean * x_mean) {
        let distance_m = samples
            .iter()
            .zip(&flags)
            .find(|(_, f)| **f == SampleFlag::Used)
            .map_or(f64::NAN, |(s, _)| s.distance_m);
        return Err(CalibrationError::EqualDistances {
            usable: m,
            distance_m,
        });
    }
    let exponent = sxz / sxx;
    let kappa_dbm = z_mean - exponent * x_mean;
    let path_loss = PathLoss {
        kappa_dbm,
        exponent,
        d0_m: opts.d0_m,
    };

    let mut out = Vec::with_capacity(samples.len());
    let mut rss = 0.0;
    let (mut d_min, mut d_max) = (f64::INFINITY, f64::NEG_INFINITY);
    for (s, &flag) in samples.iter().zip(&flags) {
        let defined = s.distance_m.is_finite() && s.distance_m >= MIN_DISTANCE_M;
        let predicted_dbm = defined.then(|| path_loss.rssi_dbm(s.distance_m));
        let residual_db = predicted_dbm
            .map(|p| s.rssi_dbm - p)
            .filter(|r| r.is_finite());
        if flag == SampleFlag::Used {
            let r = residual_db.unwrap_or(0.0);
            rss += r * r;
            d_min = d_min.min(s.distance_m);
            d_max = d_max.max(s.distance_m);
        }
        out.push(FittedSample {
            sample: *s,
            flag,
            log_distance_db: defined.then(|| log_distance_db(s.distance_m, opts.d0_m)),
            predicted_dbm,
            residual_db,
        });
    }

    let dof = mf - 2.0;
    let s2 = rss / dof;
    let s = s2.sqrt();
    let kappa_se_db = (s2 * (1.0 / mf + x_mean * x_mean / sxx)).sqrt();
    let exponent_se = (s2 / sxx).sqrt();
    let upper = 0.5 * (1.0 + opts.level);
    let t = student_t_quantile(upper, dof);
    let around = |est: f64, se: f64| Interval {
        lo: est - t * se,
        hi: est + t * se,
    };
    let sigma_ci_db = Interval {
        lo: (rss / chi_square_quantile(upper, dof)).sqrt(),
        hi: (rss / chi_square_quantile(1.0 - upper, dof)).sqrt(),
    };
    Ok(RadioFit {
        path_loss,
        sigma_db: (rss / mf).sqrt(),
        sigma_unbiased_db: s,
        kappa_se_db,
        exponent_se,
        kappa_ci_dbm: around(kappa_dbm, kappa_se_db),
        exponent_ci: around(exponent, exponent_se),
        sigma_ci_db,
        level: opts.level,
        used: m,
        flagged,
        distance_range_m: (d_min, d_max),
        samples: out,
    })
}

fn validate(opts: &FitOptions) -> Result<(), CalibrationError> {
    if !(opts.d0_m.is_finite() && opts.d0_m > 0.0) {
        return Err(CalibrationError::ReferenceDistance(opts.d0_m));
    }
    if !(opts.level > 0.0 && opts.level < 1.0) {
        return Err(CalibrationError::Level(opts.level));
    }
    for (name, value) in [
        ("noise_floor_dbm", opts.noise_floor_dbm),
        ("saturation_dbm", opts.saturation_dbm),
    ] {
        if let Some(value) = value.filter(|v| !v.is_finite()) {
            return Err(CalibrationError::Limit { name, value });
        }
    }
    if let (Some(noise_floor_dbm), Some(saturation_dbm)) =
        (opts.noise_floor_dbm, opts.saturation_dbm)
    {
        if noise_floor_dbm >= saturation_dbm {
            return Err(CalibrationError::LimitsCrossed {
                noise_floor_dbm,
                saturation_dbm,
            });
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Quantiles of Student's t and chi-square
//
// Written here rather than taken from `statrs`: its 0.18 release (the last for Rust 1.85)
// returns NaN for the 2.5 % chi-square quantile at one degree of freedom and is off by 3.5e-6
// relative in the 97.5 % t quantile at large degrees of freedom; the tests below hold these to
// 1e-8 against published tables.

/// The `p`-quantile of Student's t distribution with `dof` degrees of freedom: the `t` with
/// `P(T <= t) = p`. NaN unless `0 < p < 1` and `dof > 0`. Inverts [`student_t_cdf`] by
/// bisection to about 1e-14 relative.
pub fn student_t_quantile(p: f64, dof: f64) -> f64 {
    if !(p > 0.0 && p < 1.0 && dof > 0.0) {
        return f64::NAN;
    }
    if p == 0.5 {
        return 0.0;
    }
    // Symmetric: solve the upper tail `P(T > t) = q` for t > 0.
    let q = p.min(1.0 - p);
    let t = invert_decreasing(|t| student_t_upper_tail(t, dof), q, 1.0);
    if p > 0.5 {
        t
    } else {
        -t
    }
}

/// `P(T <= t)` for Student's t with `dof` degrees of freedom (`dof > 0`).
pub fn student_t_cdf(t: f64, dof: f64) -> f64 {
    if t >= 0.0 {
        1.0 - student_t_upper_tail(t, dof)
    } else {
        student_t_upper_tail(-t, dof)
    }
}

/// `P(T > t)` for `t >= 0`: `I_x(dof / 2, 1 / 2) / 2` with `x = dof / (dof + t^2)`.
fn student_t_upper_tail(t: f64, dof: f64) -> f64 {
    0.5 * regularized_beta(0.5 * dof, 0.5, dof / (dof + t * t))
}

/// The `p`-quantile of the chi-square distribution with `dof` degrees of freedom. NaN unless
/// `0 < p < 1` and `dof > 0`. Inverts [`chi_square_cdf`] by bisection to about 1e-14 relative.
pub fn chi_square_quantile(p: f64, dof: f64) -> f64 {
    if !(p > 0.0 && p < 1.0 && dof > 0.0) {
        return f64::NAN;
    }
    // Solve the upper tail `1 - F(x) = 1 - p`, decreasing in x. Where the lower tail is the
    // smaller one, solve `F(x) = p` as `-F` decreasing: keeps the precision of small p.
    if p < 0.5 {
        invert_decreasing(|x| -chi_square_cdf(x, dof), -p, dof.max(1.0))
    } else {
        invert_decreasing(|x| 1.0 - chi_square_cdf(x, dof), 1.0 - p, dof.max(1.0))
    }
}

/// `P(X <= x)` for chi-square with `dof` degrees of freedom: `P(dof / 2, x / 2)`.
pub fn chi_square_cdf(x: f64, dof: f64) -> f64 {
    if x <= 0.0 {
        0.0
    } else {
        regularized_gamma_p(0.5 * dof, 0.5 * x)
    }
}

/// The `x >= 0` with `f(x) = target` for `f` decreasing on `[0, inf)`: bracket by doubling
/// from `start`, then bisect.
fn invert_decreasing(f: impl Fn(f64) -> f64, target: f64, start: f64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, start);
    let mut guard = 0;
    while f(hi) > target && guard < 2000 {
        lo = hi;
        hi *= 2.0;
        guard += 1;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if f(mid) > target {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// `ln Gamma(x)` for `x > 0` (Lanczos, g = 7, 9 terms; about 1e-15 relative).
fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection: Gamma(x) Gamma(1 - x) = pi / sin(pi x).
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + G + 0.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The regularised incomplete beta function `I_x(a, b)` (continued fraction, Lentz).
fn regularized_beta(a: f64, b: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let ln_front = ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln();
    // The continued fraction converges fast for x < (a + 1) / (a + b + 2); use the symmetry
    // I_x(a, b) = 1 - I_{1-x}(b, a) otherwise.
    if x < (a + 1.0) / (a + b + 2.0) {
        ln_front.exp() * beta_continued_fraction(a, b, x) / a
    } else {
        1.0 - ln_front.exp() * beta_continued_fraction(b, a, 1.0 - x) / b
    }
}

fn beta_continued_fraction(a: f64, b: f64, x: f64) -> f64 {
    const TINY: f64 = 1e-300;
    const EPS: f64 = 1e-16;
    let (qab, qap, qam) = (a + b, a + 1.0, a - 1.0);
    let mut c = 1.0;
    let mut d = 1.0 - qab * x / qap;
    if d.abs() < TINY {
        d = TINY;
    }
    d = 1.0 / d;
    let mut h = d;
    for m in 1..=500 {
        let m = f64::from(m);
        let m2 = 2.0 * m;
        h *= lentz_step(m * (b - m) * x / ((qam + m2) * (a + m2)), &mut c, &mut d);
        let del = lentz_step(
            -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2)),
            &mut c,
            &mut d,
        );
        h *= del;
        if (del - 1.0).abs() < EPS {
            break;
        }
    }
    h
}

/// One step of Lentz's method for a continued fraction `1 + aa / (1 + ...)`: updates `c` and
/// `d` (kept away from zero) and returns the factor `c d` of the convergent.
fn lentz_step(aa: f64, c: &mut f64, d: &mut f64) -> f64 {
    const TINY: f64 = 1e-300;
    *d = 1.0 + aa * *d;
    if d.abs() < TINY {
        *d = TINY;
    }
    *c = 1.0 + aa / *c;
    if c.abs() < TINY {
        *c = TINY;
    }
    *d = 1.0 / *d;
    *d * *c
}

/// The regularised lower incomplete gamma function `P(a, x)`: its series below `x = a + 1`,
/// the continued fraction of `Q = 1 - P` above.
fn regularized_gamma_p(a: f64, x: f64) -> f64 {
    const EPS: f64 = 1e-16;
    const TINY: f64 = 1e-300;
    if x <= 0.0 {
        return 0.0;
    }
    let ln_front = a * x.ln() - x - ln_gamma(a);
    if x < a + 1.0 {
        let (mut ap, mut sum) = (a, 1.0 / a);
        let mut del = sum;
        for _ in 0..1000 {
            ap += 1.0;
            del *= x / ap;
            sum += del;
            if del.abs() < sum.abs() * EPS {
                break;
            }
        }
        sum * ln_front.exp()
    } else {
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / TINY;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..1000 {
            let an = -f64::from(i) * (f64::from(i) - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < TINY {
                d = TINY;
            }
            c = b + an / c;
            if c.abs() < TINY {
                c = TINY;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < EPS {
                break;
            }
        }
        1.0 - ln_front.exp() * h
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;

    fn samples(pairs: &[(f64, f64)]) -> Vec<CalibrationSample> {
        pairs
            .iter()
            .map(|&(distance_m, rssi_dbm)| CalibrationSample {
                distance_m,
                rssi_dbm,
            })
            .collect()
    }

    #[test]
    fn noise_free_data_is_recovered_exactly() {
        let truth = PathLoss {
            kappa_dbm: -41.5,
            exponent: 2.7,
            d0_m: 2.0,
        };
        let data: Vec<CalibrationSample> = [1.5, 2.0, 3.7, 8.0, 15.0, 42.0, 99.0]
            .iter()
            .map(|&d| CalibrationSample {
                distance_m: d,
                rssi_dbm: truth.rssi_dbm(d),
            })
            .collect();
        let opts = FitOptions {
            d0_m: 2.0,
            ..FitOptions::default()
        };
        let fit = fit(&data, &opts).unwrap();
        assert_relative_eq!(fit.path_loss.kappa_dbm, -41.5, epsilon = 1e-10);
        assert_relative_eq!(fit.path_loss.exponent, 2.7, epsilon = 1e-10);
        assert_eq!(fit.path_loss.d0_m, 2.0);
        assert!(fit.sigma_db < 1e-9, "{}", fit.sigma_db);
        assert!(fit.exponent_ci.half_width() < 1e-9);
        assert!(fit.kappa_ci_dbm.half_width() < 1e-9);
        assert_eq!((fit.used, fit.flagged), (7, 0));
        assert_eq!(fit.distance_range_m, (1.5, 99.0));
        for s in &fit.samples {
            assert!(s.residual_db.unwrap().abs() < 1e-9);
            assert_eq!(s.flag, SampleFlag::Used);
        }
    }

    /// d = 1, 10, 100, 1000 m (d0 = 1): x = 0, -10, -20, -30 dB; z = -30, -52, -69, -93 dBm.
    #[test]
    fn four_points_by_hand() {
        let data = samples(&[(1.0, -30.0), (10.0, -52.0), (100.0, -69.0), (1000.0, -93.0)]);
        // x_mean = -15, z_mean = -61; deviations x: 15, 5, -5, -15; z: 31, 9, -8, -32.
        // Sxx = 500; Sxz = 465 + 45 + 40 + 480 = 1030; n = 1030 / 500 = 2.06;
        // kappa = z_mean - n x_mean = -61 + 30.9 = -30.1.
        // Residuals: -30 - (-30.1) = 0.1; -52 - (-30.1 - 20.6) = -1.3; -69 - (-71.3) = 2.3;
        // -93 - (-91.9) = -1.1. RSS = 0.01 + 1.69 + 5.29 + 1.21 = 8.2.
        // sigma_mle = sqrt(8.2 / 4) = 1.431782; s^2 = 8.2 / 2 = 4.1; s = 2.024846.
        // se(n) = s / sqrt(500) = 0.0905539; se(kappa) = s sqrt(1/4 + 225/500) = s sqrt(0.7)
        // = 1.694108. t_{0.975, 2} = 4.302653.
        let fit = fit(&data, &FitOptions::default()).unwrap();
        assert_relative_eq!(fit.path_loss.exponent, 2.06, epsilon = 1e-12);
        assert_relative_eq!(fit.path_loss.kappa_dbm, -30.1, epsilon = 1e-12);
        assert_relative_eq!(fit.sigma_db, (8.2f64 / 4.0).sqrt(), epsilon = 1e-12);
        assert_relative_eq!(fit.sigma_unbiased_db, 4.1f64.sqrt(), epsilon = 1e-12);
        assert_relative_eq!(
            fit.exponent_se,
            4.1f64.sqrt() / 500f64.sqrt(),
            epsilon = 1e-12
        );
        assert_relative_eq!(fit.kappa_se_db, (4.1f64 * 0.7).sqrt(), epsilon = 1e-12);
        let t = 4.302_652_729_911;
        assert_relative_eq!(fit.exponent_ci.hi, 2.06 + t * 0.090_553_851, epsilon = 1e-6);
        assert_relative_eq!(fit.exponent_ci.lo, 2.06 - t * 0.090_553_851, epsilon = 1e-6);
        assert_relative_eq!(
            fit.kappa_ci_dbm.lo,
            -30.1 - t * 1.694_107_435,
            epsilon = 1e-6
        );
        // chi2_{0.975, 2} = 7.377759, chi2_{0.025, 2} = 0.050636.
        assert_relative_eq!(
            fit.sigma_ci_db.lo,
            (8.2 / 7.377_758_908f64).sqrt(),
            epsilon = 1e-6
        );
        assert_relative_eq!(
            fit.sigma_ci_db.hi,
            (8.2 / 0.050_635_616f64).sqrt(),
            epsilon = 1e-5
        );
        let residuals: Vec<f64> = fit.samples.iter().map(|s| s.residual_db.unwrap()).collect();
        for (r, want) in residuals.iter().zip([0.1, -1.3, 2.3, -1.1]) {
            assert_relative_eq!(*r, want, epsilon = 1e-9);
        }
        assert_relative_eq!(fit.samples[2].predicted_dbm.unwrap(), -71.3, epsilon = 1e-9);
        assert_relative_eq!(
            fit.samples[3].log_distance_db.unwrap(),
            -30.0,
            epsilon = 1e-12
        );
    }

    #[test]
    fn flagged_samples_are_kept_but_not_fitted() {
        let truth = PathLoss::PAPER;
        let mut data: Vec<CalibrationSample> = [2.0, 5.0, 10.0, 30.0]
            .iter()
            .map(|&d| CalibrationSample {
                distance_m: d,
                rssi_dbm: truth.rssi_dbm(d),
            })
            .collect();
        data.extend(samples(&[
            (0.0, -40.0),      // distance 0
            (-3.0, -40.0),     // negative distance
            (f64::NAN, -50.0), // no distance
            (20.0, f64::INFINITY),
            (80.0, -95.0), // at the floor: exactly -95 counts as the floor
            (90.0, -99.0), // below the floor
            (1.2, -20.0),  // saturated: at the level
            (1.1, -10.0),  // above it
        ]));
        let opts = FitOptions {
            noise_floor_dbm: Some(-95.0),
            saturation_dbm: Some(-20.0),
            ..FitOptions::default()
        };
        let fit = fit(&data, &opts).unwrap();
        let flags: Vec<SampleFlag> = fit.samples.iter().map(|s| s.flag).collect();
        use SampleFlag::*;
        assert_eq!(
            flags,
            [
                Used,
                Used,
                Used,
                Used,
                BadDistance,
                BadDistance,
                NotFinite,
                NotFinite,
                NoiseFloor,
                NoiseFloor,
                Saturated,
                Saturated
            ]
        );
        assert_eq!((fit.used, fit.flagged), (4, 8));
        assert_eq!(fit.count(NoiseFloor), 2);
        assert_eq!(fit.count(Used), 4);
        // The flagged samples did not pull the fit.
        assert_relative_eq!(fit.path_loss.kappa_dbm, -35.0, epsilon = 1e-10);
        assert_relative_eq!(fit.path_loss.exponent, 2.0, epsilon = 1e-10);
        // Predictions exist where the distance does; residuals where the RSSI is finite too.
        assert!(fit.samples[4].predicted_dbm.is_none());
        assert!(fit.samples[6].residual_db.is_none());
        assert!(fit.samples[7].predicted_dbm.is_some());
        assert!(fit.samples[7].residual_db.is_none());
        assert_relative_eq!(
            fit.samples[9].residual_db.unwrap(),
            -99.0 - truth.rssi_dbm(90.0),
            epsilon = 1e-9
        );
        assert_eq!(SampleFlag::NoiseFloor.to_string(), "noise-floor");
    }

    #[test]
    fn errors_instead_of_panics() {
        let opts = FitOptions::default();
        assert_eq!(
            fit(&[], &opts).unwrap_err(),
            CalibrationError::TooFewSamples {
                usable: 0,
                flagged: 0
            }
        );
        let two_good = samples(&[(1.0, -35.0), (10.0, -55.0), (0.0, -30.0)]);
        assert_eq!(
            fit(&two_good, &opts).unwrap_err(),
            CalibrationError::TooFewSamples {
                usable: 2,
                flagged: 1
            }
        );
        let same = samples(&[(7.0, -50.0), (7.0, -52.0), (7.0, -49.0), (7.0, -51.0)]);
        let e = fit(&same, &opts).unwrap_err();
        assert_eq!(
            e,
            CalibrationError::EqualDistances {
                usable: 4,
                distance_m: 7.0
            }
        );
        assert!(e.to_string().contains("same distance (7 m)"), "{e}");
        let good = samples(&[(1.0, -35.0), (10.0, -55.0), (100.0, -76.0)]);
        let bad = |o: FitOptions| fit(&good, &o).unwrap_err();
        for d0_m in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                bad(FitOptions { d0_m, ..opts }),
                CalibrationError::ReferenceDistance(_)
            ));
        }
        for level in [0.0, 1.0, 1.5, f64::NAN] {
            assert!(matches!(
                bad(FitOptions { level, ..opts }),
                CalibrationError::Level(_)
            ));
        }
        assert!(matches!(
            bad(FitOptions {
                noise_floor_dbm: Some(f64::NAN),
                ..opts
            }),
            CalibrationError::Limit {
                name: "noise_floor_dbm",
                ..
            }
        ));
        assert!(matches!(
            bad(FitOptions {
                noise_floor_dbm: Some(-20.0),
                saturation_dbm: Some(-30.0),
                ..opts
            }),
            CalibrationError::LimitsCrossed { .. }
        ));
        // Three usable samples are enough (one degree of freedom).
        let fit3 = fit(&good, &opts).unwrap();
        assert!(fit3.exponent_ci.contains(fit3.path_loss.exponent));
        assert!(fit3.sigma_ci_db.lo <= fit3.sigma_unbiased_db);
    }

    /// Table values (Abramowitz & Stegun 26.7, 26.4; NIST/SEMATECH e-Handbook 1.3.6.7).
    #[test]
    fn t_quantiles_match_tables() {
        let cases = [
            (0.975, 1.0, 12.706_204_736),
            (0.975, 2.0, 4.302_652_730),
            (0.975, 5.0, 2.570_581_836),
            (0.975, 10.0, 2.228_138_852),
            (0.975, 30.0, 2.042_272_456),
            (0.975, 100.0, 1.983_971_519),
            (0.95, 10.0, 1.812_461_123),
            (0.995, 5.0, 4.032_142_984),
            (0.9995, 1.0, 636.619_248_9),
            (0.9, 3.0, 1.637_744_354),
            (0.975, 1e5, 1.959_987_708), // Cornish-Fisher: z + (z^3 + z) / (4 dof)
        ];
        for (p, dof, want) in cases {
            let got = student_t_quantile(p, dof);
            assert_relative_eq!(got, want, max_relative = 1e-8);
            assert_relative_eq!(student_t_quantile(1.0 - p, dof), -want, max_relative = 1e-8);
            assert_relative_eq!(student_t_cdf(got, dof), p, epsilon = 1e-12);
        }
        assert_eq!(student_t_quantile(0.5, 4.0), 0.0);
        assert!(student_t_quantile(1.0, 4.0).is_nan());
        assert!(student_t_quantile(0.9, 0.0).is_nan());
    }

    #[test]
    fn chi_square_quantiles_match_tables() {
        let cases = [
            (0.975, 1.0, 5.023_886_187),
            (0.025, 1.0, 0.000_982_069_117),
            (0.95, 2.0, 5.991_464_547),
            (0.975, 2.0, 7.377_758_908),
            (0.025, 2.0, 0.050_635_616_1),
            (0.5, 3.0, 2.365_973_884),
            (0.975, 10.0, 20.483_177_35),
            (0.025, 10.0, 3.246_972_780),
            (0.99, 20.0, 37.566_234_81),
            (0.975, 100.0, 129.561_197_0),
            (0.025, 100.0, 74.221_927_47),
        ];
        for (p, dof, want) in cases {
            let got = chi_square_quantile(p, dof);
            assert_relative_eq!(got, want, max_relative = 1e-8);
            assert_relative_eq!(chi_square_cdf(got, dof), p, epsilon = 1e-12);
        }
        assert!(chi_square_quantile(0.0, 3.0).is_nan());
        assert!(chi_square_quantile(0.5, -1.0).is_nan());
    }

    #[test]
    fn ln_gamma_by_hand() {
        assert_relative_eq!(ln_gamma(1.0), 0.0, epsilon = 1e-14);
        assert_relative_eq!(ln_gamma(5.0), 24f64.ln(), epsilon = 1e-13);
        assert_relative_eq!(
            ln_gamma(0.5),
            std::f64::consts::PI.sqrt().ln(),
            epsilon = 1e-14
        );
        assert_relative_eq!(ln_gamma(0.1), 2.252_712_651_734_206, epsilon = 1e-13);
        // ln(170!) = 706.573_062_245_787_4.
        assert_relative_eq!(ln_gamma(171.0), 706.573_062_245_787_4, max_relative = 1e-14);
    }
}
