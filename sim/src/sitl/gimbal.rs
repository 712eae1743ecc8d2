//! The gimbal device: a roll-stabilised two-axis (pitch, yaw) gimbal whose axes move towards
//! their targets at most at `max_rate_rps` each. Pitch is relative to the horizon; the motor
//! yaw is relative to the vehicle heading, and a target yaw may be locked to north (earth
//! frame) or follow the vehicle. Pure: time comes in as a step length.

use std::f64::consts::{PI, TAU};

use nalgebra::{UnitQuaternion, Vector3};
use radiovis::models::gimbal::NADIR_EPS;

use super::config::GimbalSection;

/// Limits of the device, radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GimbalLimits {
    /// Rate per axis, rad/s.
    pub max_rate_rps: f64,
    /// Pitch range (negative is down).
    pub pitch_min_rad: f64,
    /// Pitch range.
    pub pitch_max_rad: f64,
    /// Yaw range relative to the vehicle.
    pub yaw_min_rad: f64,
    /// Yaw range relative to the vehicle.
    pub yaw_max_rad: f64,
}

impl GimbalLimits {
    /// The limits of a configuration section.
    pub fn from_section(g: &GimbalSection) -> Self {
        Self {
            max_rate_rps: g.max_rate_rps,
            pitch_min_rad: g.pitch_min_deg.to_radians(),
            pitch_max_rad: g.pitch_max_deg.to_radians(),
            yaw_min_rad: g.yaw_min_deg.to_radians(),
            yaw_max_rad: g.yaw_max_deg.to_radians(),
        }
    }

    /// The yaw range is a full turn: yaw is continuous and moves the short way round.
    pub fn continuous_yaw(&self) -> bool {
        self.yaw_max_rad - self.yaw_min_rad >= TAU - 1e-6
    }
}

/// A yaw target.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum YawTarget {
    /// Relative to the vehicle heading (follow), radians.
    Vehicle(f64),
    /// Relative to north (lock), radians.
    Earth(f64),
}

/// The device state.
#[derive(Debug, Clone, PartialEq)]
pub struct Gimbal {
    limits: GimbalLimits,
    pitch_rad: f64,
    yaw_rel_rad: f64,
    target_pitch_rad: f64,
    target_yaw: YawTarget,
    pitch_rate_rps: f64,
    yaw_rate_rps: f64,
}

fn wrap_pi(a: f64) -> f64 {
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

fn towards(from: f64, to: f64, max_step: f64) -> f64 {
    from + (to - from).clamp(-max_step, max_step)
}

impl Gimbal {
    /// A gimbal at `initial_pitch_rad`, yaw straight ahead, holding that attitude.
    pub fn new(limits: GimbalLimits, initial_pitch_rad: f64) -> Self {
        Self {
            limits,
            pitch_rad: initial_pitch_rad,
            yaw_rel_rad: 0.0,
            target_pitch_rad: initial_pitch_rad,
            target_yaw: YawTarget::Vehicle(0.0),
            pitch_rate_rps: 0.0,
            yaw_rate_rps: 0.0,
        }
    }

    /// The limits.
    pub fn limits(&self) -> &GimbalLimits {
        &self.limits
    }

    /// Current pitch relative to the horizon, radians.
    pub fn pitch_rad(&self) -> f64 {
        self.pitch_rad
    }

    /// Current motor yaw relative to the vehicle heading, radians.
    pub fn yaw_rel_rad(&self) -> f64 {
        self.yaw_rel_rad
    }

    /// Current yaw relative to north for a vehicle heading `vehicle_yaw_rad`, radians.
    pub fn yaw_earth_rad(&self, vehicle_yaw_rad: f64) -> f64 {
        wrap_pi(vehicle_yaw_rad + self.yaw_rel_rad)
    }

    /// The yaw target is locked to north.
    pub fn yaw_locked(&self) -> bool {
        matches!(self.target_yaw, YawTarget::Earth(_))
    }

    /// Angular rates of the last step: (pitch, yaw), rad/s.
    pub fn rates_rps(&self) -> (f64, f64) {
        (self.pitch_rate_rps, self.yaw_rate_rps)
    }

    /// Command a pitch (clamped to the limits) and a yaw.
    pub fn command(&mut self, pitch_rad: f64, yaw: YawTarget) {
        self.target_pitch_rad =
            pitch_rad.clamp(self.limits.pitch_min_rad, self.limits.pitch_max_rad);
        self.target_yaw = yaw;
    }

    /// Command the attitude `q` of the gimbal body (x = optical axis): its yaw relative to
    /// north when `earth_frame`, else relative to the vehicle. Roll is ignored; within
    /// [`NADIR_EPS`] of the vertical (yaw undefined) the current yaw target is kept.
    pub fn command_q(&mut self, q: &UnitQuaternion<f64>, earth_frame: bool) {
        let axis = q * Vector3::x();
        let pitch = (-axis.z).clamp(-1.0, 1.0).asin();
        let y = if axis.x.hypot(axis.y) < NADIR_EPS {
            match self.target_yaw {
                YawTarget::Vehicle(y) | YawTarget::Earth(y) => y,
            }
        } else {
            axis.y.atan2(axis.x)
        };
        let yaw = if earth_frame {
            YawTarget::Earth(y)
        } else {
            YawTarget::Vehicle(y)
        };
        self.command(pitch, yaw);
    }

    /// Advance by `dt_s` with the vehicle heading `vehicle_yaw_rad`.
    pub fn step(&mut self, dt_s: f64, vehicle_yaw_rad: f64) {
        let max_step = self.limits.max_rate_rps * dt_s;
        let pitch = towards(self.pitch_rad, self.target_pitch_rad, max_step);
        let target_rel = match self.target_yaw {
            YawTarget::Vehicle(y) => y,
            YawTarget::Earth(y) => y - vehicle_yaw_rad,
        };
        let yaw = if self.limits.continuous_yaw() {
            let err = wrap_pi(target_rel - self.yaw_rel_rad);
            wrap_pi(self.yaw_rel_rad + err.clamp(-max_step, max_step))
        } else {
            let target =
                wrap_pi(target_rel).clamp(self.limits.yaw_min_rad, self.limits.yaw_max_rad);
            towards(self.yaw_rel_rad, target, max_step)
        };
        if dt_s > 0.0 {
            self.pitch_rate_rps = (pitch - self.pitch_rad) / dt_s;
            self.yaw_rate_rps = wrap_pi(yaw - self.yaw_rel_rad) / dt_s;
        }
        self.pitch_rad = pitch;
        self.yaw_rel_rad = yaw;
    }

    /// Attitude relative to NED (yaw relative to north) for the vehicle heading.
    pub fn q_earth(&self, vehicle_yaw_rad: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(0.0, self.pitch_rad, self.yaw_earth_rad(vehicle_yaw_rad))
    }

    /// Attitude with roll/pitch relative to the horizon and yaw relative to the vehicle.
    pub fn q_vehicle(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_euler_angles(0.0, self.pitch_rad, self.yaw_rel_rad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use std::f64::consts::FRAC_PI_2;

    fn limits() -> GimbalLimits {
        GimbalLimits::from_section(&GimbalSection::default())
    }

    #[test]
    fn moves_at_the_rate_limit_and_clamps_pitch() {
        let mut g = Gimbal::new(limits(), -FRAC_PI_2);
        g.command(-FRAC_PI_2 + 0.5, YawTarget::Vehicle(0.0));
        for _ in 0..10 {
            g.step(0.02, 0.0); // 1 rad/s x 0.2 s
        }
        assert_relative_eq!(g.pitch_rad(), -FRAC_PI_2 + 0.2, epsilon = 1e-12);
        assert_relative_eq!(g.rates_rps().0, 1.0, epsilon = 1e-9);
        for _ in 0..100 {
            g.step(0.02, 0.0);
        }
        assert_relative_eq!(g.pitch_rad(), -FRAC_PI_2 + 0.5, epsilon = 1e-12);
        g.command(1.5, YawTarget::Vehicle(0.0));
        for _ in 0..500 {
            g.step(0.02, 0.0);
        }
        assert_relative_eq!(g.pitch_rad(), 30f64.to_radians(), epsilon = 1e-12);
    }

    #[test]
    fn yaw_goes_the_short_way_and_earth_lock_follows_the_vehicle() {
        let mut g = Gimbal::new(limits(), -0.5);
        g.command(-0.5, YawTarget::Vehicle(3.0));
        for _ in 0..50 {
            g.step(0.02, 0.0);
        }
        assert_relative_eq!(g.yaw_rel_rad(), 1.0, epsilon = 1e-9);
        // From 1.0 to -3.0: the short way is +2.28 rad through pi.
        g.command(-0.5, YawTarget::Vehicle(-3.0));
        for _ in 0..200 {
            g.step(0.02, 0.0);
        }
        assert_relative_eq!(g.yaw_rel_rad(), -3.0, epsilon = 1e-9);
        // Earth lock: the vehicle turns, the gimbal's earth yaw stays.
        g.command(-0.5, YawTarget::Earth(0.2));
        for _ in 0..400 {
            g.step(0.02, 1.0);
        }
        assert_relative_eq!(g.yaw_earth_rad(1.0), 0.2, epsilon = 1e-9);
        let axis = g.q_earth(1.0) * Vector3::x();
        assert_relative_eq!(axis.y.atan2(axis.x), 0.2, epsilon = 1e-9);
    }

    #[test]
    fn quaternion_commands_round_trip() {
        let mut g = Gimbal::new(limits(), -FRAC_PI_2);
        let q = UnitQuaternion::from_euler_angles(0.0, -0.7, 0.4);
        g.command_q(&q, true);
        for _ in 0..500 {
            g.step(0.02, 0.0);
        }
        assert_relative_eq!(
            g.q_earth(0.0) * Vector3::x(),
            q * Vector3::x(),
            epsilon = 1e-9
        );
        // At nadir the yaw target stays where it was.
        let nadir = UnitQuaternion::from_euler_angles(0.0, -FRAC_PI_2, 2.0);
        g.command_q(&nadir, true);
        for _ in 0..500 {
            g.step(0.02, 0.0);
        }
        assert_relative_eq!(g.pitch_rad(), -FRAC_PI_2, epsilon = 1e-9);
    }
}
