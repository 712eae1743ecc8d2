//! Stopping: the hold setpoint and the autopilot's hold mode on shutdown, and releasing the
//! gimbal.

use super::*;

/// A stop in progress: the hold setpoint streamed until the autopilot reports `mode`.
pub(super) struct Stopping {
    pub(super) hold_ned_m: Vector3<f64>,
    pub(super) mode: Option<u32>,
    pub(super) last_request_us: u64,
    pub(super) done: bool,
}

impl Core {
    /// Start a stop: when the service commands the vehicle (searching or climbing in the guided
    /// mode), send a hold setpoint where it is and, with `on_stop = hold-mode`, ask for the
    /// autopilot's hold mode. Returns whether the caller should wait for it ([`Self::stop_done`]).
    pub fn begin_stop(&mut self, now_us: u64) -> bool {
        self.set_now(now_us);
        let commanding = self.supervisor.tracking() || self.supervisor.climbing();
        let Some(p) = self.tracker.position().filter(|_| commanding) else {
            return false;
        };
        let hold = self.fenced(p.xy(), p.z.min(0.0));
        let now = self.now_us();
        self.command_autopilot(Command::PositionTarget {
            time_ms: (now / 1000) as u32,
            position_ned_m: hold,
        });
        let mode = match self.cfg.autopilot.on_stop {
            crate::config::StopAction::HoldMode => self.supervisor.hold_mode(),
            crate::config::StopAction::Setpoint => None,
        };
        self.stopping = Some(Stopping {
            hold_ned_m: hold,
            mode,
            last_request_us: now,
            done: mode.is_none(),
        });
        if let (Some(mode), Some(kind)) = (mode, self.supervisor.autopilot()) {
            info!(
                custom_mode = mode,
                "stopping: switching the vehicle to its hold mode"
            );
            self.notice(severity::NOTICE, "radiovis: stopping, vehicle to hold mode");
            self.command_autopilot(Command::SetMode {
                autopilot: kind,
                custom_mode: mode,
            });
        }
        true
    }

    /// Whether the stop has nothing more to wait for.
    pub fn stop_done(&self) -> bool {
        self.stopping.as_ref().is_none_or(|s| s.done)
    }

    pub fn stop_timed_out(&mut self) {
        warn!(
            timeout_s = self.cfg.autopilot.stop_timeout_s,
            "the autopilot did not report its hold mode in time: leaving a hold setpoint"
        );
    }

    /// A tick while stopping: HEARTBEAT, the hold setpoint stream and the mode request.
    pub(super) fn on_stop_tick(&mut self, now: u64) {
        self.heartbeat_if_due(now);
        let sp_period = self.periods.setpoint_us;
        let retry_us = self.periods.command_timeout_us;
        let Some(stop) = &mut self.stopping else {
            return;
        };
        let hold = stop.hold_ned_m;
        let resend = match stop.mode {
            Some(mode) if !stop.done && now.saturating_sub(stop.last_request_us) >= retry_us => {
                stop.last_request_us = now;
                Some(mode)
            }
            _ => None,
        };
        if due(&mut self.next_setpoint_us, now, sp_period) {
            self.command_autopilot(Command::PositionTarget {
                time_ms: (now / 1000) as u32,
                position_ned_m: hold,
            });
        }
        if let (Some(mode), Some(kind)) = (resend, self.supervisor.autopilot()) {
            self.command_autopilot(Command::SetMode {
                autopilot: kind,
                custom_mode: mode,
            });
        }
    }

    /// The end of a stop ([`Self::begin_stop`] sent the hold): release the gimbal, say so.
    pub fn on_shutdown(&mut self, now_us: u64) {
        self.set_now(now_us);
        if matches!(
            self.gimbal.state,
            GimbalControl::InControl | GimbalControl::Requesting
        ) {
            self.command_autopilot(Command::GimbalConfigure {
                take: false,
                own: self.own,
                gimbal_device_id: 0,
            });
        }
        self.notice(severity::NOTICE, "radiovis: shutting down, holding");
    }
}
