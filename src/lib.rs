//! # radiovis
//!
//! Radio-visual active search and tracking of a radio-emitting ground target from a UAV, after
//! *Probabilistic Radio-Visual Active Sensing for Search and Tracking* (Varotto, Cenedese,
//! Cavallaro). Beacon RSSI and camera detections are fused in a particle filter; a gradient
//! controller steers the UAV's planar position and the gimbal's pan/tilt under an energy budget.
//!
//! ## Layout
//! - [`models`] (pure): NED frames, pinhole camera on a pan-tilt gimbal, the optical axis'
//!   ground point and its gradient, log-distance path loss, detection probability, Gaussian
//!   motion, energy.
//! - [`estimator`] (pure): SIR particle filter in the log domain with RF and visual
//!   likelihoods, systematic resampling, MAP/mean/covariance/`N_eff`, degeneracy recovery.
//! - [`controller`] (pure): the gradient controller on `(c_x, c_y, pan, tilt)` with pan/tilt
//!   and diagonal limits, speed limits and an exact per-frame energy constraint.
//! - [`planner`] (pure): the search planner, which chooses the pose of largest detection
//!   probability over the whole belief (receding horizon, the same limits), and [`planner::Steering`],
//!   which runs whichever of the two `[controller] kind` selects.
//!
//! ## Data flow
//! ```text
//! RSSI samples ─┐
//!               ├─> likelihoods ─> ParticleFilter::step ─> belief ─> Steering::step ─> Pose
//! camera frame ─┘        ^ (CameraView at exposure)       (particles,    (planner or     (setpoints)
//!                                                          estimate)      gradient)
//! ```
//! The pure modules take time as frame indices and randomness as `&mut impl Rng`; they are
//! shared by the service, the simulator (`radiovis-sim`) and the Monte Carlo runner, so each
//! equation has one implementation. The MAVLink service and its IO arrive in later modules.

pub mod config;
pub mod controller;
pub mod estimator;
pub mod mavlink;
pub mod models;
pub mod planner;
pub mod service;
