//! The streams to the autopilot: position setpoints within the geofence, HEARTBEAT, message
//! intervals, and the vehicle's speed limit parameter.

use super::*;

/// The autopilot's horizontal speed limit parameter for the per-frame step.
pub(super) struct SpeedParam {
    pub(super) name: &'static str,
    /// Parameter value -> m/s.
    pub(super) scale: f64,
    pub(super) attempts: u32,
    pub(super) last_sent_us: Option<u64>,
    pub(super) done: bool,
}

impl SpeedParam {
    pub(super) fn for_autopilot(kind: AutopilotKind) -> Self {
        let (name, scale) = match kind {
            AutopilotKind::ArduPilot => ("WPNAV_SPEED", 0.01), // cm/s
            AutopilotKind::Px4 => ("MPC_XY_VEL_MAX", 1.0),     // m/s
        };
        Self {
            name,
            scale,
            attempts: 0,
            last_sent_us: None,
            done: false,
        }
    }
}

/// PARAM_REQUEST_READ attempts for the speed limit.
pub(super) const SPEED_PARAM_ATTEMPTS: u32 = 5;

impl Core {
    /// PARAM_VALUE: the vehicle's speed limit caps the per-frame step.
    pub(super) fn on_param(&mut self, name: &str, value: f32) {
        let Some(p) = &mut self.speed_param else {
            return;
        };
        if p.name != name {
            return;
        }
        p.done = true;
        let vehicle_mps = f64::from(value) * p.scale;
        if !(vehicle_mps.is_finite() && vehicle_mps > 0.0) {
            warn!(
                param = name,
                value, "autopilot speed limit unusable: keeping the configured one"
            );
            return;
        }
        let name = p.name;
        self.speed_limit_mps = self.tracker.set_vehicle_speed_mps(vehicle_mps);
        info!(
            param = name,
            vehicle_mps,
            limit_mps = self.speed_limit_mps,
            step_m = self.speed_limit_mps * self.cfg.sensors.frame_period_s,
            "per-frame step limited by the vehicle's speed"
        );
    }

    pub(super) fn drive_speed_param(&mut self, now: u64) {
        let timeout = self.periods.command_timeout_us;
        let Some(p) = &mut self.speed_param else {
            return;
        };
        if p.done || p.attempts >= SPEED_PARAM_ATTEMPTS {
            return;
        }
        if p.last_sent_us
            .is_none_or(|t| now.saturating_sub(t) >= timeout)
        {
            p.last_sent_us = Some(now);
            p.attempts += 1;
            let name = p.name;
            if p.attempts == SPEED_PARAM_ATTEMPTS {
                info!(
                    param = name,
                    "no answer for the autopilot's speed limit: using mission.max_speed_mps"
                );
            }
            self.command_autopilot(Command::ParamRequestRead { name });
        }
    }

    pub(super) fn request_intervals(&mut self) {
        self.intervals_requested = true;
        // LOCAL_POSITION_NED and ATTITUDE at 20 Hz, GLOBAL_POSITION_INT 5 Hz,
        // EXTENDED_SYS_STATE 2 Hz, SYS_STATUS, BATTERY_STATUS, GIMBAL_MANAGER_INFORMATION and
        // GIMBAL_MANAGER_STATUS 1 Hz, and ArduPilot's EKF_STATUS_REPORT 1 Hz. Not the autopilot's
        // copy of GIMBAL_DEVICE_ATTITUDE_STATUS: the service takes the device's own (routed to
        // it by the autopilot) and drops copies from other components.
        let mut streams = vec![
            (32, 50_000),
            (30, 50_000),
            (33, 200_000),
            (245, 500_000),
            (1, 1_000_000),
            (147, 1_000_000),
            (280, 1_000_000),
            (281, 1_000_000),
        ];
        if self.supervisor.autopilot() == Some(AutopilotKind::ArduPilot) {
            streams.push((193, 1_000_000));
        }
        for (id, us) in streams {
            self.command_autopilot(Command::SetMessageInterval {
                message_id: id,
                interval_us: us,
            });
        }
    }

    /// `ne_m` clamped to the geofence, at `down_m`.
    pub(super) fn fenced(&self, ne_m: Vector2<f64>, down_m: f64) -> Vector3<f64> {
        let m = &self.cfg.mission;
        Vector3::new(
            ne_m.x.clamp(m.geofence_north_m[0], m.geofence_north_m[1]),
            ne_m.y.clamp(m.geofence_east_m[0], m.geofence_east_m[1]),
            down_m,
        )
    }

    pub(super) fn setpoint_ned(&self) -> Option<Vector3<f64>> {
        let m = &self.cfg.mission;
        let fence = |p: Vector2<f64>, down_m: f64| self.fenced(p, down_m);
        if let (true, Some(hold)) = (self.supervisor.tracking(), self.data_hold_ned_m) {
            // Sensor failsafe: no new data to steer by.
            Some(fence(hold.xy(), -m.altitude_m))
        } else if self.supervisor.tracking() {
            // Until the first frame of this engagement the controller's last pose is stale
            // (from before a landing, a pilot's flight): hold where the vehicle is.
            let fresh = self.frames + self.rf_only_steps > self.steps_at_engage;
            let c = self
                .tracker
                .last()
                .filter(|_| fresh)
                .map(|o| o.pose.c_ne_m)
                .or_else(|| self.tracker.position().map(|p| p.xy()))?;
            Some(fence(c, -m.altitude_m))
        } else if self.supervisor.climbing() {
            // Straight up from where the climb began.
            self.climb_ne_m.map(|c| fence(c, -m.altitude_m))
        } else if self.supervisor.phase() == Phase::Exhausted {
            self.hold_ned_m.map(|h| fence(h.xy(), -m.altitude_m))
        } else {
            // PX4's readiness stream: where the vehicle is, at its own altitude.
            self.hold_ned_m.map(|h| fence(h.xy(), h.z))
        }
    }

    pub(super) fn send_setpoint(&mut self, now: u64) {
        if self.stopping.is_some() {
            return; // the stop streams its own hold setpoint
        }
        if let Some(p) = self.setpoint_ned() {
            // The stream's next periodic setpoint is one period after this one.
            self.next_setpoint_us = now + self.periods.setpoint_us;
            self.command_autopilot(Command::PositionTarget {
                time_ms: (now / 1000) as u32,
                position_ned_m: p,
            });
        }
    }

    /// HEARTBEAT at 1 Hz on every link.
    pub(super) fn heartbeat_if_due(&mut self, now: u64) {
        if self.last_heartbeat_us.is_none_or(|t| now - t >= 1_000_000) {
            self.last_heartbeat_us = Some(now);
            let hb = Command::Heartbeat {
                system_status: self.supervisor.phase().mav_state(),
            };
            self.send_all(hb);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A core with the periods these tests compute with, and a sensors link (no GCS link).
    fn core() -> Core {
        let mut cfg = Config::default();
        cfg.autopilot.command_timeout_s = 0.25;
        cfg.mission.max_speed_mps = 5.0;
        cfg.mission.geofence_north_m = [-20.0, 30.0];
        cfg.mission.geofence_east_m = [-10.0, 10.0];
        cfg.sensors.frame_period_s = 0.5;
        cfg.links.sensors = Some("udpin:127.0.0.1:14560".parse().unwrap());
        cfg.links.gcs = None;
        Core::new(&cfg, Counters::default()).unwrap()
    }

    fn heartbeats(core: &mut Core) -> Vec<LinkRole> {
        core.drain()
            .into_iter()
            .filter(|o| matches!(o.command, Command::Heartbeat { .. }))
            .map(|o| o.role)
            .collect()
    }

    #[test]
    fn heartbeats_go_to_every_link_one_second_after_the_last() {
        let mut c = core();
        c.heartbeat_if_due(0);
        assert_eq!(heartbeats(&mut c), [LinkRole::Autopilot, LinkRole::Sensors]);
        c.heartbeat_if_due(999_999);
        assert!(heartbeats(&mut c).is_empty());
        c.heartbeat_if_due(1_000_000);
        assert_eq!(heartbeats(&mut c).len(), 2);
        // Counted from the last one sent (2.5 s), not from a 1 s grid: none at 3 s.
        c.heartbeat_if_due(2_500_000);
        c.heartbeat_if_due(3_000_000);
        assert_eq!(heartbeats(&mut c).len(), 2);
        c.heartbeat_if_due(3_500_000);
        assert_eq!(heartbeats(&mut c).len(), 2);
    }

    fn param_requests(core: &mut Core) -> usize {
        core.drain()
            .into_iter()
            .filter(|o| {
                o.role == LinkRole::Autopilot
                    && o.command
                        == Command::ParamRequestRead {
                            name: "WPNAV_SPEED",
                        }
            })
            .count()
    }

    #[test]
    fn the_speed_parameter_is_asked_every_command_timeout_at_most_five_times() {
        let mut c = core();
        c.speed_param = Some(SpeedParam::for_autopilot(AutopilotKind::ArduPilot));
        let mut asked_at = Vec::new();
        for now in (0..3_000_000).step_by(50_000) {
            c.drive_speed_param(now);
            if param_requests(&mut c) == 1 {
                asked_at.push(now);
            }
        }
        assert_eq!(
            asked_at,
            [0, 250_000, 500_000, 750_000, 1_000_000],
            "every 0.25 s, SPEED_PARAM_ATTEMPTS times"
        );
    }

    #[test]
    fn an_answer_stops_the_requests_and_caps_the_speed_in_the_parameters_unit() {
        let mut c = core();
        c.speed_param = Some(SpeedParam::for_autopilot(AutopilotKind::ArduPilot));
        c.drive_speed_param(0);
        assert_eq!(param_requests(&mut c), 1);
        // Another parameter's value is not the answer.
        c.on_param("WPNAV_ACCEL", 100.0);
        c.drive_speed_param(250_000);
        assert_eq!(param_requests(&mut c), 1);
        // WPNAV_SPEED is in cm/s: 250 -> 2.5 m/s, below the configured 5 m/s.
        c.on_param("WPNAV_SPEED", 250.0);
        assert_eq!(c.speed_limit_mps, 2.5);
        c.drive_speed_param(500_000);
        assert_eq!(param_requests(&mut c), 0);
    }

    #[test]
    fn an_unusable_speed_answer_keeps_the_configured_limit() {
        let mut c = core();
        c.speed_param = Some(SpeedParam::for_autopilot(AutopilotKind::Px4));
        c.on_param("MPC_XY_VEL_MAX", -1.0);
        assert_eq!(c.speed_limit_mps, 5.0);
        c.on_param("MPC_XY_VEL_MAX", 3.0);
        assert_eq!(c.speed_limit_mps, 3.0, "PX4's parameter is in m/s");
    }

    #[test]
    fn setpoints_are_clamped_into_the_geofence_per_axis() {
        let c = core();
        let p = c.fenced(Vector2::new(45.0, -3.0), -10.0);
        assert_eq!(p, Vector3::new(30.0, -3.0, -10.0));
        let p = c.fenced(Vector2::new(-25.0, 12.5), -7.0);
        assert_eq!(p, Vector3::new(-20.0, 10.0, -7.0));
    }
}
