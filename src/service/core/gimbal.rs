//! The gimbal: the gimbal-manager handshake (who holds primary control, taking it and yielding
//! it) and the gimbal attitude stream.

use super::*;

/// The gimbal-manager handshake: who controls the gimbal and our attempts to take it.
pub(super) struct GimbalHandshake {
    pub(super) state: GimbalControl,
    pub(super) last_sent_us: Option<u64>,
    pub(super) attempts: u32,
    /// Control was released to nobody while engaged: take it again at this time.
    pub(super) retake_at_us: Option<u64>,
}

/// After gimbal control is released to nobody, wait this long (longer than the autopilot's
/// 1 Hz HEARTBEAT, which may bring the mode change that explains the release) before taking
/// it again, us.
pub(super) const GIMBAL_RETAKE_GRACE_US: u64 = 1_500_000;

impl Core {
    pub(super) fn set_gimbal_control(&mut self, state: GimbalControl) {
        if self.gimbal.state == state {
            return;
        }
        self.gimbal.state = state;
        match state {
            GimbalControl::InControl => info!("gimbal control: ours"),
            GimbalControl::TakenBy(who) => {
                warn!(
                    system = who.system,
                    component = who.component,
                    "gimbal control taken by another component: no gimbal commands until it \
                     lets go"
                );
                self.notice(
                    severity::WARNING,
                    &format!("radiovis: gimbal taken by {}/{}", who.system, who.component),
                );
            }
            GimbalControl::Requesting => {
                self.gimbal.attempts = 0;
                self.gimbal.last_sent_us = None;
            }
            GimbalControl::Failed => {
                warn!("gimbal manager did not give us control (DO_GIMBAL_MANAGER_CONFIGURE)");
                self.notice(severity::WARNING, "radiovis: no gimbal control");
            }
            GimbalControl::Idle => {}
        }
        self.publish();
    }

    /// GIMBAL_MANAGER_STATUS: who holds primary control now.
    pub(super) fn on_gimbal_manager_status(&mut self, primary: Source) {
        let tracking = self.supervisor.tracking();
        match self.gimbal.state {
            _ if primary == self.own && tracking => {
                self.set_gimbal_control(GimbalControl::InControl);
            }
            _ if primary == self.own => {}
            // The autopilot itself took it (PX4 on LAND/RTL points it ahead) and let go: its
            // mode is not ours any more; control is taken again on the next engage.
            GimbalControl::TakenBy(holder) if primary.system == 0 && holder == self.autopilot => {
                self.gimbal.retake_at_us = None;
                self.set_gimbal_control(GimbalControl::Idle);
            }
            // Nobody holds it (a GCS released it, or PX4 let go after LAND before its HEARTBEAT
            // told us about the mode): take it again after a grace period longer than the
            // HEARTBEAT period, if still engaged then.
            GimbalControl::InControl | GimbalControl::TakenBy(_) if primary.system == 0 => {
                let now = self.now_us();
                self.gimbal.retake_at_us = tracking.then_some(now + GIMBAL_RETAKE_GRACE_US);
                self.set_gimbal_control(GimbalControl::Idle);
            }
            // Someone else took it from us: yield (a GCS operator's choice wins).
            GimbalControl::InControl if primary.system != 0 => {
                self.set_gimbal_control(GimbalControl::TakenBy(primary));
            }
            GimbalControl::TakenBy(holder) if primary.system != 0 && primary != holder => {
                self.set_gimbal_control(GimbalControl::TakenBy(primary));
            }
            // While requesting, a status naming someone else predates our request.
            _ => {}
        }
    }

    pub(super) fn drive_gimbal_control(&mut self, now: u64) {
        if self.gimbal.retake_at_us.is_some_and(|t| now >= t) {
            self.gimbal.retake_at_us = None;
            if self.gimbal.state == GimbalControl::Idle {
                warn!("gimbal control released to nobody while engaged: taking it again");
                self.notice(severity::NOTICE, "radiovis: retaking gimbal control");
                self.set_gimbal_control(GimbalControl::Requesting);
            }
        }
        if self.gimbal.state != GimbalControl::Requesting {
            return;
        }
        let timeout = self.periods.command_timeout_us;
        if self.gimbal.last_sent_us.is_none_or(|t| now - t >= timeout) {
            if self.gimbal.attempts >= self.cfg.autopilot.command_attempts {
                self.set_gimbal_control(GimbalControl::Failed);
                return;
            }
            self.gimbal.last_sent_us = Some(now);
            self.gimbal.attempts += 1;
            self.gimbal_cmd = None;
            self.command_autopilot(Command::GimbalConfigure {
                take: true,
                own: self.own,
                gimbal_device_id: 0,
            });
        }
    }

    pub(super) fn send_gimbal(&mut self, now: u64) {
        if self.gimbal.state != GimbalControl::InControl
            || self.stopping.is_some()
            || self.data_hold_ned_m.is_some()
        {
            return;
        }
        let Some(out) = self.tracker.last() else {
            return;
        };
        // Ramp from the last command (or the gimbal's reported attitude) to the controller's
        // pan/tilt at the gimbal rate limit, per axis of the pitch/yaw gimbal: no jumps it
        // cannot follow (near nadir a small pan/tilt change can be a large yaw change).
        let prev_yaw = self
            .gimbal_cmd
            .map_or(self.gimbal_yaw_rad, |(yaw, _, _)| yaw);
        let (target_yaw, target_pitch) = axis_yaw_pitch(
            &pan_tilt_axis_ned(out.pose.pan_rad, out.pose.tilt_rad),
            prev_yaw,
        );
        let rate = self.cfg.mission.max_gimbal_rate_rps;
        let (from_yaw, from_pitch, dt_s) = match self.gimbal_cmd {
            Some((yaw, pitch, at)) => (yaw, pitch, (now.saturating_sub(at) as f64 * 1e-6).min(1.0)),
            None => match self.tracker.gimbal_attitude() {
                Some(q) => {
                    let (yaw, pitch) = axis_yaw_pitch(&(q * Vector3::x()), prev_yaw);
                    (yaw, pitch, 1.0 / self.cfg.mission.gimbal_rate_hz)
                }
                None => (target_yaw, target_pitch, 0.0),
            },
        };
        let max_step = rate * dt_s;
        let d_yaw = (target_yaw - from_yaw + PI).rem_euclid(TAU) - PI;
        let yaw = from_yaw + d_yaw.clamp(-max_step, max_step);
        let pitch = from_pitch + (target_pitch - from_pitch).clamp(-max_step, max_step);
        self.gimbal_cmd = Some((yaw, pitch, now));
        self.gimbal_yaw_rad = yaw;
        let q = UnitQuaternion::from_euler_angles(0.0, pitch, yaw);
        let q = match self.gimbal_pitch_limits_rad {
            Some((lo, hi)) => {
                let (roll, pitch, yaw) = q.euler_angles();
                UnitQuaternion::from_euler_angles(roll, pitch.clamp(lo, hi), yaw)
            }
            None => q,
        };
        self.next_gimbal_us = now + self.periods.gimbal_us;
        self.command_autopilot(Command::GimbalAttitude {
            q,
            gimbal_device_id: 0,
        });
    }
}
