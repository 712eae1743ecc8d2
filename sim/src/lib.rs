//! # radiovis-sim
//!
//! The world beside the radiovis service: ground-truth models and the Monte Carlo experiment
//! runner that reproduces the paper's Table I and Fig. 3 (the SITL over UDP joins later).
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

pub mod batch;
pub mod demo;
pub mod e2e;
pub mod episode;
pub mod experiment;
pub mod mc;
pub mod report;
pub mod sitl;
pub mod world;
