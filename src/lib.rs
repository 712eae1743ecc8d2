//! # radiovis
//!
//! Radio-visual active search and tracking of a radio-emitting ground target from a UAV, after
//! *Probabilistic Radio-Visual Active Sensing for Search and Tracking* (Varotto, Cenedese,
//! Cavallaro). Beacon RSSI and camera detections are fused in a particle filter; the search
//! planner or the paper's gradient controller steers the UAV's planar position and the gimbal's
//! pan/tilt under an energy budget, and the service flies it over MAVLink.
//!
//! ## Layout
//! - [`models`] (pure): NED frames, pinhole camera on a pan-tilt gimbal ([`models::camera`]: the
//!   optical axis' ground point and its gradient), pan/tilt <-> gimbal attitude quaternions
//!   ([`models::gimbal`]), log-distance path loss ([`models::radio`]), detection probability
//!   ([`models::detection`]), Gaussian motion, energy, flat-earth NED <-> latitude/longitude
//!   ([`models::geodesy`]).
//! - [`estimator`] (pure): SIR particle filter in the log domain with RF and visual
//!   likelihoods, systematic resampling, MAP/mean/covariance/`N_eff`, degeneracy recovery;
//!   [`estimator::calibration`] fits the radio model to a calibration walk.
//! - [`controller`] (pure): the gradient controller on `(c_x, c_y, pan, tilt)` with pan/tilt
//!   and diagonal limits, speed limits and an exact per-frame energy constraint.
//! - [`planner`] (pure): the search planner, which chooses the pose of largest detection
//!   probability over the whole belief (receding horizon, the same limits), and
//!   [`planner::Steering`], which runs whichever of the two `[controller] kind` selects.
//! - [`config`]: the service's typed TOML configuration ([`config::Config`]), with defaults and
//!   a validation pass that lists every problem by field path before any socket opens;
//!   [`config::sections`] the pure core's sections the experiment and SITL files share with it
//!   (`[filter]`, `[controller]`, the camera, detection and radio checks), and
//!   [`config::problems`] the [`Problems`](config::Problems) collector every file validates
//!   with and TOML errors at their line and column.
//! - [`mavlink`]: the wire. [`mavlink::dialect`] (`ardupilotmega` + the radiovis messages),
//!   [`mavlink::types`] ([`Event`](mavlink::Event) in, [`Command`](mavlink::Command) out,
//!   [`DropReason`](mavlink::DropReason)), [`mavlink::consts`], pure [`mavlink::decode()`] and
//!   [`mavlink::encode()`], [`mavlink::gimbal`] (which flag bits put a gimbal's yaw in the earth
//!   frame); IO in [`mavlink::link`] (UDP, TCP and serial endpoints, own framing so every
//!   dropped byte run is counted, signing, link trust) and [`mavlink::tlog`] (the tlog of every
//!   frame, and the core log for exact replays).
//! - [`service`]: the companion service. Its run loop ([`service::run`]) owns the one clock
//!   (service time, microseconds since start), a 20 ms tick and the shutdown; one link task per
//!   endpoint decodes frames to events; the [`service::Core`] is a pure state machine around
//!   [`service::gate`] (which sender may say what on which link, plausibility, timestamps),
//!   [`service::supervisor`] (arming, modes, take-off, acks, failsafes) and
//!   [`service::tracker`] (per camera frame: the camera view at exposure, one filter step, one
//!   steering step), plus the setpoint and gimbal streams, the gimbal-manager handshake, the
//!   stop and the reports; [`service::counters`] counts every drop.
//!
//! ## Data flow
//! ```text
//! socket bytes ─> Link (frames, signature, trust) ─> decode ─> Event ─> mpsc<Inbound>
//!      \─> dropped, counted          \─> DropReason, counted                │
//!                                                                            v
//! Core::on_event(now_us) ─> InputGate::check ─> Verdict ──┬─> Supervisor ─> mode, arm, takeoff
//!                           \─> DropReason, counted       └─> Tracker: position, gimbal
//!                                                              attitude and RSSI histories
//! camera frame ─> CameraView at exposure ─┐ (or an RF-only step while the camera is silent)
//! RSSI since the last frame ──────────────┴─> likelihoods ─> ParticleFilter::step ─> belief
//! belief (particles, estimate) ─> Steering::step (planner or gradient) ─> Pose
//! Pose ─> position setpoint (inside the geofence, at the search altitude)  ─┐ while engaged
//! Pose ─> pan/tilt ─> models::gimbal ─> gimbal attitude (rate-limited ramp) ─┘ (armed, guided,
//!                                                                              at altitude)
//! Core's Outbox ─> encode ─> Msg ─> Link::send ─> socket bytes
//! tlog: every accepted frame in and every frame out; core log: every call into the Core
//! ```
//! The pure modules take time as frame indices or service microseconds and randomness as
//! `&mut impl Rng`; they are shared by the service, the simulator (`radiovis-sim`: Monte Carlo,
//! SITL, lockstep, replay) and the benchmarks, so each equation has one implementation. IO is
//! confined to `mavlink::link`, `mavlink::tlog`, the configuration loader, and the service's
//! run loop and link tasks.

pub mod config;
pub mod controller;
pub mod estimator;
pub mod mavlink;
pub mod models;
pub mod planner;
pub mod service;
