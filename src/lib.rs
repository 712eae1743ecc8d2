pub mod controller;
pub mod estimator;
pub mod models;
