//! Pure particle-filter estimator of the target's planar position (`docs/models.md`; the paper's
//! eq. posterior_PF, PF, likelihood_RF, likelihood_V, bimodal_likelihood_radioVisual).
//!
//! Seams: a [`Likelihood`] per modality ([`RfLikelihood`], [`VisualLikelihood`]); several are
//! combined with tuples, slices and `Option` (a missing observation is `None`: predict only).
//! The [`ParticleFilter`] owns the particles (structure of arrays), log-domain weights, the
//! prior it re-initialises from and the process model. No IO, clock or global RNG.

pub mod calibration;
mod filter;
mod likelihood;
mod resample;

pub use filter::{
    Estimate, EstimateKind, FilterConfig, FilterError, FilterStats, ParticleFilter, UpdateOutcome,
};
pub use likelihood::{
    Likelihood, RfLikelihood, VisualLikelihood, VisualLikelihoodKind, VisualMode, VisualObservation,
};
pub use resample::systematic_resample;
