//! # radiovis-sim
//!
//! The world beside the radiovis service: ground-truth models, the Monte Carlo experiment
//! runner that reproduces the paper's Table I and Fig. 3, and the SITL that flies the same
//! worlds through the real service over MAVLink/UDP.
//!
//! ## Layout
//! - [`experiment`]: the TOML experiment file (world, models, controller, scenarios x strategies)
//!   and its validation.
//! - [`world`]: paired worlds — every random draw that does not depend on the strategy, from
//!   streams seeded by `(seed, test, stream)`.
//! - [`episode`]: the frame loop of one episode (truth -> sensors -> filter -> controller ->
//!   energy), using the pure core of `radiovis`.
//! - [`mc`]: runs every row over the same worlds in parallel (rayon) and summarises.
//! - [`report`]: `summary.json`, `tests.csv`, SVG plots and the printed table.
//! - [`sitl`]: the simulated autopilot, gimbal, radio, camera and target over MAVLink/UDP.
//! - [`e2e`]: one world flown end to end (SITL + service in process), and what the Monte
//!   Carlo predicts for it; [`batch`]: a row of worlds end to end against the Monte Carlo;
//!   [`demo`]: the demo's progress lines, summary and map; [`lockstep`]: the service's core
//!   flown in lockstep with a Monte Carlo world (no SITL, no sockets); [`replay`]: a recorded
//!   flight fed through the service's core offline.

pub mod batch;
pub mod demo;
pub mod e2e;
pub mod episode;
pub mod experiment;
pub mod lockstep;
pub mod mc;
pub mod replay;
pub mod report;
pub mod sitl;
pub mod world;
