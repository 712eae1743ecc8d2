//! Pure world and sensor models (`docs/models.md`): frames, camera geometry, gimbal attitudes, RF
//! path loss, detection probability, motion and energy.
//!
//! Frames: local NED (x north, y east, z down), metres; the ground is the plane z = 0 and the UAV
//! flies at z = -h. Nothing in here does IO, reads a clock or owns a random generator: randomness
//! comes in as `&mut impl Rng`. The estimator, the controller, the simulator and the Monte Carlo
//! runner all call these functions, so each equation of the paper has one implementation.

pub mod camera;
pub mod detection;
pub mod energy;
pub mod geodesy;
pub mod gimbal;
pub mod motion;
pub mod radio;

pub use camera::{
    aim_at, axis_ground_point, axis_ground_point_formula, axis_ground_point_jacobian, Camera,
    CameraView, Mount, Pose,
};
pub use detection::{DetectionModel, Upsilon};
pub use energy::EnergyBudget;
pub use motion::{Gaussian2, ModelError};
pub use radio::{PathLoss, RadioModel};
