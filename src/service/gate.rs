//! Input gate: which sender may say what on which link, whether a value is physically
//! plausible, and whether a timestamp is new, duplicated, reordered or from the far future.
//! Pure: time comes in as microseconds of the service clock.
//!
//! The rules (docs/architecture.md, "Trust model"):
//! - each kind of message is accepted from one configured source only, and only on the link
//!   whose role carries it (autopilot telemetry on the autopilot link; RSSI and detections on
//!   the sensors link, which is the autopilot link when no sensors link is configured);
//! - positions outside the geofence plus a margin, speeds above a physical maximum, position
//!   jumps larger than the vehicle could fly since the last sample, and attitudes outside
//!   their range are dropped as implausible;
//! - RSSI is accepted for one beacon (the configured `beacon_id`, or the first one heard);
//! - a clock restart (stamps going back by more than a second, or jumping ahead) and a
//!   position reset (a jump the vehicle cannot fly) are believed only after
//!   [`RESTART_STRIKES`] consecutive, mutually consistent samples: no single packet can
//!   restart a stream or move the vehicle's position.

use std::collections::HashMap;

use nalgebra::Vector3;

use super::links::LinkRole;
use crate::config::CameraSource;
use crate::mavlink::types::{DropReason, Event, Source};

/// Who is allowed to send which kind of input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sources {
    /// The autopilot (telemetry, acks, gimbal manager).
    pub autopilot: Source,
    /// The gimbal device (attitude status).
    pub gimbal: Source,
    /// The radio receiver (RSSI).
    pub radio: Source,
    /// The camera detector (detections).
    pub camera: Source,
}

/// Physical limits on what the vehicle reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plausibility {
    /// Geofence, north then east, `[min, max]` metres in the local NED frame.
    pub fence_north_m: [f64; 2],
    /// See `fence_north_m`.
    pub fence_east_m: [f64; 2],
    /// Positions up to this far outside the geofence are still plausible, metres.
    pub fence_margin_m: f64,
    /// The fastest the vehicle can fly, m/s: faster reported velocities, and jumps between
    /// positions that would need more, are implausible.
    pub max_speed_mps: f64,
    /// Largest height above or depth below the local origin, metres.
    pub max_height_m: f64,
    /// A jump between two position samples may exceed `max_speed_mps x dt` by this much
    /// (sensor noise, transport jitter), metres.
    pub jump_margin_m: f64,
}

impl Plausibility {
    /// Whether a local position and velocity can be real.
    fn position_ok(&self, p: &Vector3<f64>, v: &Vector3<f64>) -> bool {
        let m = self.fence_margin_m;
        let within = |x: f64, [lo, hi]: [f64; 2]| x >= lo - m && x <= hi + m;
        within(p.x, self.fence_north_m)
            && within(p.y, self.fence_east_m)
            && p.z.abs() <= self.max_height_m
            && v.norm() <= self.max_speed_mps
    }

    /// Whether the vehicle can fly from `from` to `to` in `dt_us`.
    fn reachable(&self, from: &Vector3<f64>, to: &Vector3<f64>, dt_us: u64) -> bool {
        (to - from).norm() <= self.max_speed_mps * dt_us as f64 * 1e-6 + self.jump_margin_m
    }
}

/// Everything the gate is configured with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GateConfig {
    /// The accepted sources.
    pub sources: Sources,
    /// A separate sensors link exists (otherwise RSSI and detections come on the autopilot
    /// link).
    pub sensors_link: bool,
    /// Timestamps more than this far ahead of the sender's clock, as extrapolated from its last
    /// accepted sample, are dropped, us.
    pub max_future_us: u64,
    /// Physical limits.
    pub plausibility: Plausibility,
    /// The target's beacon; `None`: the first beacon heard.
    pub beacon_id: Option<u32>,
    /// Which camera message is the detection source; the other is `unused`.
    pub camera_source: CameraSource,
}

/// What the gate decided for an accepted event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Use it.
    Accept,
    /// Use it, and the autopilot rebooted (its boot clock went back by more than a second, or
    /// jumped ahead, for [`RESTART_STRIKES`] samples): reset what is known about the vehicle.
    AutopilotRebooted,
    /// Use it, and this sensor's clock restarted (went back by more than a second, or jumped
    /// ahead, for [`RESTART_STRIKES`] samples): re-anchor its clock.
    SourceRestarted(Source),
    /// Use it, and the vehicle's position was reset (a jump it cannot fly, reported
    /// consistently for [`RESTART_STRIKES`] samples, as after an EKF reset): do not count the
    /// jump as flown.
    PositionReset,
    /// Use it: the first RSSI of this beacon, which from now on is the only one fused.
    BeaconLocked(u32),
}

/// Consecutive consistent samples after which a sender's clock counts as restarted (backwards
/// or forwards), or a vehicle's position as reset.
pub const RESTART_STRIKES: u32 = 3;

/// How long a run of restart evidence must last while the old stream's period is unknown
/// (only one sample of it accepted), us.
const UNKNOWN_PERIOD_SPAN_US: u64 = 1_000_000;

/// MAV_TYPE_GCS.
const MAV_TYPE_GCS: u8 = 6;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
enum Stream {
    Detection,
    Rssi(u8),
    Gimbal,
    Position,
    Attitude,
    Global,
}

/// A run of samples that disagree with the accepted stream but agree with each other.
#[derive(Debug, Clone, Copy, Default)]
struct Strikes {
    count: u32,
    first_local_us: u64,
    last_remote_us: u64,
    last_position: Option<Vector3<f64>>,
}

impl Strikes {
    /// Count a sample at `remote_us` (at `position`, for positions) that arrived at `local_us`;
    /// returns whether the run is now evidence: [`RESTART_STRIKES`] samples, each later than
    /// the one before (and, for positions, reachable from it), spanning at least `span_us` of
    /// our time. Any accepted sample of the old stream ends the run (the caller replaces the
    /// stream's state), so a forger must keep the old sender silent for `span_us`, which is
    /// twice the old stream's period: impossible while the real sender is alive.
    fn strike(
        &mut self,
        remote_us: u64,
        local_us: u64,
        position: Option<Vector3<f64>>,
        limits: &Plausibility,
        span_us: u64,
    ) -> bool {
        let consistent = self.count > 0
            && remote_us > self.last_remote_us
            && match (self.last_position, position) {
                (Some(a), Some(b)) => limits.reachable(&a, &b, remote_us - self.last_remote_us),
                _ => true,
            };
        if consistent {
            self.count += 1;
        } else {
            self.count = 1;
            self.first_local_us = local_us;
        }
        self.last_remote_us = remote_us;
        self.last_position = position;
        self.count >= RESTART_STRIKES && local_us.saturating_sub(self.first_local_us) >= span_us
    }
}

#[derive(Debug, Clone, Copy)]
struct Last {
    remote_us: u64,
    local_us: u64,
    seq: Option<u32>,
    position: Option<Vector3<f64>>,
    /// Our time between the last two accepted samples, us (0 before the second).
    period_us: u64,
    /// Samples more than a second behind the stream (a restart?).
    behind: Strikes,
    /// Samples far ahead of the stream's clock (a clock set forward?).
    ahead: Strikes,
    /// Positions the vehicle cannot have flown to (a position reset?).
    jumped: Strikes,
}

/// Stateful checks on incoming events.
#[derive(Debug, Clone)]
pub struct InputGate {
    cfg: GateConfig,
    beacon: Option<u32>,
    last: HashMap<(Source, Stream), Last>,
}

impl InputGate {
    /// A gate configured by `cfg`.
    pub fn new(cfg: GateConfig) -> Self {
        Self {
            beacon: cfg.beacon_id,
            cfg,
            last: HashMap::new(),
        }
    }

    /// Forget the autopilot's clock (after a reboot or a lost link).
    pub fn reset_autopilot(&mut self) {
        let ap = self.cfg.sources.autopilot;
        self.last.retain(|(s, _), _| *s != ap);
    }

    /// The beacon whose RSSI is fused (configured, or the first heard).
    pub fn beacon(&self) -> Option<u32> {
        self.beacon
    }

    /// Whether `event`'s kind and source may come in on a link of `role`.
    fn sender_allowed(&self, role: LinkRole, event: &Event) -> Result<(), DropReason> {
        let src = event.source();
        let s = &self.cfg.sources;
        let sensors_role = if self.cfg.sensors_link {
            LinkRole::Sensors
        } else {
            LinkRole::Autopilot
        };
        // (source accepted, link accepted)
        let (source_ok, link_ok) = match event {
            // A ground station's HEARTBEAT, routed to us by the autopilot as ArduPilot does:
            // ordinary traffic the service has no use for, not a stranger.
            Event::Heartbeat { mav_type, .. }
                if *mav_type == MAV_TYPE_GCS && src.system != s.autopilot.system =>
            {
                return Err(DropReason::Unused);
            }
            Event::Heartbeat { .. } if src.system == s.autopilot.system => {
                // The autopilot's own HEARTBEAT only on its link; a sensor component that
                // shares the autopilot's system id may send its own on the sensors link.
                let sensor = [s.gimbal, s.radio, s.camera].contains(&src);
                let link = role == LinkRole::Autopilot || (sensor && role == sensors_role);
                (true, link)
            }
            Event::Heartbeat { .. } => (
                [s.gimbal, s.radio, s.camera].contains(&src),
                role != LinkRole::Gcs,
            ),
            Event::LocalPosition { .. }
            | Event::GlobalPosition { .. }
            | Event::Attitude { .. }
            | Event::CommandAck { .. }
            | Event::SysStatus { .. }
            | Event::ExtendedState { .. }
            | Event::EkfStatus { .. }
            | Event::ParamValue { .. }
            | Event::GimbalManagerStatus { .. }
            | Event::Battery { .. }
            | Event::GimbalLimits { .. } => (src == s.autopilot, role == LinkRole::Autopilot),
            // The gimbal device reports on the autopilot's bus (routed by it) or beside the
            // sensors.
            Event::GimbalAttitude { .. } => (src == s.gimbal, role != LinkRole::Gcs),
            Event::Rssi { .. } => (src == s.radio, role == sensors_role),
            // One detection source at a time: the other camera message is of no use.
            Event::Detection { .. } if self.cfg.camera_source != CameraSource::Radiovis => {
                return Err(DropReason::Unused);
            }
            Event::TrackingImage { .. }
                if self.cfg.camera_source != CameraSource::TrackingStatus =>
            {
                return Err(DropReason::Unused);
            }
            Event::Detection { .. } => (src == s.camera, role == sensors_role),
            // A gimbal camera with onboard tracking is usually wired to the autopilot, which
            // routes its messages to us; or it talks to the companion directly.
            Event::TrackingImage { .. } => (src == s.camera, role != LinkRole::Gcs),
        };
        if !source_ok {
            Err(DropReason::UnknownSource)
        } else if !link_ok {
            Err(DropReason::WrongLink)
        } else {
            Ok(())
        }
    }

    /// Decide on `event` arriving on a link of `role` at service time `now_us`.
    pub fn check(
        &mut self,
        role: LinkRole,
        event: &Event,
        now_us: u64,
    ) -> Result<Verdict, DropReason> {
        self.sender_allowed(role, event)?;
        let limits = self.cfg.plausibility;
        let src = event.source();
        let mut position = None;
        let (stream, remote_us, seq) = match event {
            Event::Detection {
                time_usec,
                frame_seq,
                ..
            } => (Stream::Detection, *time_usec, Some(*frame_seq)),
            Event::Rssi {
                time_usec,
                receiver_id,
                beacon_id,
                ..
            } => {
                if self.beacon.is_some_and(|b| b != *beacon_id) {
                    return Err(DropReason::OtherBeacon);
                }
                (Stream::Rssi(*receiver_id), *time_usec, None)
            }
            Event::GimbalAttitude { time_boot_ms, .. } => {
                (Stream::Gimbal, *time_boot_ms as u64 * 1000, None)
            }
            Event::LocalPosition {
                time_boot_ms,
                position_ned_m,
                velocity_ned_mps,
                ..
            } => {
                if !limits.position_ok(position_ned_m, velocity_ned_mps) {
                    return Err(DropReason::Implausible);
                }
                position = Some(*position_ned_m);
                (Stream::Position, *time_boot_ms as u64 * 1000, None)
            }
            Event::Attitude {
                time_boot_ms,
                rpy_rad,
                ..
            } => {
                if !attitude_ok(rpy_rad) {
                    return Err(DropReason::Implausible);
                }
                (Stream::Attitude, *time_boot_ms as u64 * 1000, None)
            }
            Event::GlobalPosition { time_boot_ms, .. } => {
                (Stream::Global, *time_boot_ms as u64 * 1000, None)
            }
            _ => return Ok(Verdict::Accept),
        };
        let autopilot_clock =
            matches!(stream, Stream::Position | Stream::Attitude | Stream::Global);
        let restarted = if autopilot_clock {
            Verdict::AutopilotRebooted
        } else {
            Verdict::SourceRestarted(src)
        };
        let key = (src, stream);
        let mut verdict = Verdict::Accept;
        let mut period_us = 0;
        if let Some(last) = self.last.get_mut(&key) {
            period_us = now_us.saturating_sub(last.local_us);
            // Evidence for a restart or reset must outlast two of the old stream's periods (a
            // second while its period is not known yet).
            let span_us = if last.period_us > 0 {
                2 * last.period_us
            } else {
                UNKNOWN_PERIOD_SPAN_US
            };
            if remote_us + 1_000_000 < last.remote_us {
                // More than a second behind: a restart, once several samples agree (its
                // sequence numbers restart too). Until then the old stream stands.
                if !last
                    .behind
                    .strike(remote_us, now_us, position, &limits, span_us)
                {
                    return Err(DropReason::Reordered);
                }
                verdict = restarted;
            } else if remote_us == last.remote_us || (seq.is_some() && seq == last.seq) {
                return Err(DropReason::Duplicate);
            } else if remote_us < last.remote_us {
                return Err(DropReason::Reordered);
            } else {
                let remote_step = remote_us - last.remote_us;
                let local_step = now_us.saturating_sub(last.local_us);
                if remote_step > local_step + self.cfg.max_future_us {
                    // A far-future stamp is dropped; a run of them that keeps advancing is a
                    // clock that was set forward (e.g. synced): re-anchor on it.
                    if !last
                        .ahead
                        .strike(remote_us, now_us, position, &limits, span_us)
                    {
                        return Err(DropReason::FutureTimestamp);
                    }
                    verdict = restarted;
                } else if let (Some(from), Some(to)) = (last.position, position) {
                    if !limits.reachable(&from, &to, remote_step) {
                        if !last
                            .jumped
                            .strike(remote_us, now_us, position, &limits, span_us)
                        {
                            return Err(DropReason::Implausible);
                        }
                        verdict = Verdict::PositionReset;
                    }
                }
            }
        }
        match verdict {
            Verdict::AutopilotRebooted => self.reset_autopilot(),
            Verdict::SourceRestarted(s) => self.last.retain(|(k, _), _| *k != s),
            _ => {}
        }
        self.last.insert(
            key,
            Last {
                remote_us,
                local_us: now_us,
                seq,
                position,
                period_us,
                behind: Strikes::default(),
                ahead: Strikes::default(),
                jumped: Strikes::default(),
            },
        );
        if let (Event::Rssi { beacon_id, .. }, None) = (event, self.beacon) {
            self.beacon = Some(*beacon_id);
            if verdict == Verdict::Accept {
                verdict = Verdict::BeaconLocked(*beacon_id);
            }
        }
        Ok(verdict)
    }
}

/// ATTITUDE angles: roll and yaw in [-pi, pi], pitch in [-pi/2, pi/2] (with a little slack for
/// rounding).
fn attitude_ok(rpy: &Vector3<f64>) -> bool {
    use std::f64::consts::{FRAC_PI_2, PI};
    const SLACK: f64 = 1e-3;
    rpy.x.abs() <= PI + SLACK && rpy.y.abs() <= FRAC_PI_2 + SLACK && rpy.z.abs() <= PI + SLACK
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use LinkRole::{Autopilot as AP_LINK, Gcs as GCS_LINK, Sensors as SENSORS_LINK};

    const AP: Source = Source::new(1, 1);
    const CAM: Source = Source::new(1, 100);
    const RADIO: Source = Source::new(1, 25);

    fn config() -> GateConfig {
        GateConfig {
            sources: Sources {
                autopilot: AP,
                gimbal: Source {
                    system: 1,
                    component: 154,
                },
                radio: RADIO,
                camera: CAM,
            },
            sensors_link: true,
            max_future_us: 5_000_000,
            plausibility: Plausibility {
                fence_north_m: [-500.0, 500.0],
                fence_east_m: [-500.0, 500.0],
                fence_margin_m: 50.0,
                max_speed_mps: 30.0,
                max_height_m: 1000.0,
                jump_margin_m: 5.0,
            },
            beacon_id: None,
            camera_source: CameraSource::Radiovis,
        }
    }

    fn gate() -> InputGate {
        InputGate::new(config())
    }

    fn det(src: Source, t: u64, seq: u32) -> Event {
        Event::Detection {
            src,
            time_usec: t,
            frame_seq: seq,
            detection: None,
            confidence: 0.0,
            class_id: 0,
        }
    }

    fn rssi(t: u64, beacon_id: u32) -> Event {
        Event::Rssi {
            src: RADIO,
            time_usec: t,
            rssi_dbm: -60.0,
            noise_dbm: None,
            beacon_id,
            receiver_id: 0,
        }
    }

    fn pos_at(t_ms: u32, n: f64, e: f64) -> Event {
        Event::LocalPosition {
            src: AP,
            time_boot_ms: t_ms,
            position_ned_m: Vector3::new(n, e, -10.0),
            velocity_ned_mps: Vector3::zeros(),
        }
    }

    fn pos(t_ms: u32) -> Event {
        pos_at(t_ms, 0.0, 0.0)
    }

    #[test]
    fn sources_are_checked_per_kind() {
        let mut g = gate();
        let stranger = Source {
            system: 7,
            component: 100,
        };
        assert_eq!(
            g.check(SENSORS_LINK, &det(stranger, 1, 1), 0),
            Err(DropReason::UnknownSource)
        );
        // The autopilot re-broadcasts gimbal attitude from 1/1: not the gimbal device.
        let rebroadcast = Event::GimbalAttitude {
            src: AP,
            time_boot_ms: 5,
            q: nalgebra::UnitQuaternion::identity(),
            earth_frame: true,
        };
        assert_eq!(
            g.check(AP_LINK, &rebroadcast, 0),
            Err(DropReason::UnknownSource)
        );
        assert_eq!(
            g.check(SENSORS_LINK, &det(CAM, 1, 1), 0),
            Ok(Verdict::Accept)
        );
        // A ground station's HEARTBEAT routed by the autopilot is unused traffic; any other
        // system's HEARTBEAT is a stranger's.
        let hb = |src: Source, mav_type: u8| Event::Heartbeat {
            src,
            autopilot: None,
            mav_type,
            custom_mode: 0,
            armed: false,
            system_status: 4,
        };
        let gcs = Source {
            system: 255,
            component: 190,
        };
        assert_eq!(g.check(AP_LINK, &hb(gcs, 6), 0), Err(DropReason::Unused));
        assert_eq!(
            g.check(AP_LINK, &hb(stranger, 2), 0),
            Err(DropReason::UnknownSource)
        );
    }

    #[test]
    fn each_link_carries_only_its_own_messages() {
        let mut g = gate();
        // Autopilot telemetry from the right ids, on the sensors or GCS link: dropped.
        assert_eq!(
            g.check(SENSORS_LINK, &pos(1_000), 0),
            Err(DropReason::WrongLink)
        );
        assert_eq!(
            g.check(GCS_LINK, &pos(1_000), 0),
            Err(DropReason::WrongLink)
        );
        assert_eq!(g.check(AP_LINK, &pos(1_000), 0), Ok(Verdict::Accept));
        // Sensor data on the autopilot or GCS link, while a sensors link exists: dropped.
        assert_eq!(
            g.check(AP_LINK, &det(CAM, 1, 1), 0),
            Err(DropReason::WrongLink)
        );
        assert_eq!(
            g.check(GCS_LINK, &rssi(1, 7), 0),
            Err(DropReason::WrongLink)
        );
        let ack = Event::CommandAck {
            src: AP,
            command: 400,
            result: 0,
        };
        assert_eq!(g.check(SENSORS_LINK, &ack, 0), Err(DropReason::WrongLink));
        // Without a sensors link, the sensors share the autopilot's.
        let mut shared = InputGate::new(GateConfig {
            sensors_link: false,
            ..config()
        });
        assert_eq!(
            shared.check(AP_LINK, &det(CAM, 1, 1), 0),
            Ok(Verdict::Accept)
        );
        assert_eq!(
            shared.check(GCS_LINK, &det(CAM, 2, 2), 0),
            Err(DropReason::WrongLink)
        );
    }

    #[test]
    fn implausible_positions_speeds_jumps_and_attitudes_are_dropped() {
        let mut g = gate();
        let far = pos_at(1_000, 551.0, 0.0); // the fence is 500 m, its margin 50 m
        assert_eq!(g.check(AP_LINK, &far, 0), Err(DropReason::Implausible));
        let huge = pos_at(1_000, 1e20, 0.0);
        assert_eq!(g.check(AP_LINK, &huge, 0), Err(DropReason::Implausible));
        let fast = Event::LocalPosition {
            src: AP,
            time_boot_ms: 1_000,
            position_ned_m: Vector3::zeros(),
            velocity_ned_mps: Vector3::new(0.0, 31.0, 0.0),
        };
        assert_eq!(g.check(AP_LINK, &fast, 0), Err(DropReason::Implausible));
        assert_eq!(
            g.check(AP_LINK, &pos_at(1_000, 0.0, 0.0), 0),
            Ok(Verdict::Accept)
        );
        // 100 ms later: 30 m/s x 0.1 s + 5 m = 8 m is reachable, 9 m is not.
        assert_eq!(
            g.check(AP_LINK, &pos_at(1_100, 9.0, 0.0), 100_000),
            Err(DropReason::Implausible)
        );
        assert_eq!(
            g.check(AP_LINK, &pos_at(1_100, 7.9, 0.0), 100_000),
            Ok(Verdict::Accept)
        );
        let att = |rpy: Vector3<f64>| Event::Attitude {
            src: AP,
            time_boot_ms: 2_000,
            rpy_rad: rpy,
        };
        assert_eq!(
            g.check(AP_LINK, &att(Vector3::new(0.0, 2.0, 0.0)), 0),
            Err(DropReason::Implausible)
        );
        assert_eq!(
            g.check(AP_LINK, &att(Vector3::new(0.0, 0.0, 4.0)), 0),
            Err(DropReason::Implausible)
        );
        assert_eq!(
            g.check(AP_LINK, &att(Vector3::new(0.1, -0.2, 3.1)), 0),
            Ok(Verdict::Accept)
        );
    }

    #[test]
    fn a_position_reset_needs_several_consistent_samples() {
        let mut g = gate();
        assert_eq!(
            g.check(AP_LINK, &pos_at(1_000, 0.0, 0.0), 0),
            Ok(Verdict::Accept)
        );
        // One spoofed sample 300 m away: dropped, and the real stream goes on.
        assert_eq!(
            g.check(AP_LINK, &pos_at(1_050, 300.0, 0.0), 50_000),
            Err(DropReason::Implausible)
        );
        assert_eq!(
            g.check(AP_LINK, &pos_at(1_100, 0.5, 0.0), 100_000),
            Ok(Verdict::Accept)
        );
        // Interleaved with the real stream, spoofed samples never add up.
        for k in 0..10u32 {
            let t = 1_150 + 100 * k;
            assert_eq!(
                g.check(AP_LINK, &pos_at(t, 300.0, 0.0), t as u64 * 1000 - 1_000_000),
                Err(DropReason::Implausible)
            );
            assert_eq!(
                g.check(
                    AP_LINK,
                    &pos_at(t + 50, 0.5, 0.0),
                    t as u64 * 1000 - 950_000
                ),
                Ok(Verdict::Accept)
            );
        }
        // A forger faster than the real stream (period 100 ms): three consistent jumped
        // samples within 50 ms are not enough, and the next real sample ends the run.
        for (i, dt) in [0u64, 20_000, 40_000].into_iter().enumerate() {
            let t = 2_110 + 20 * i as u32;
            assert_eq!(
                g.check(
                    AP_LINK,
                    &pos_at(t, 300.0 + i as f64 * 0.1, 0.0),
                    1_110_000 + dt
                ),
                Err(DropReason::Implausible)
            );
        }
        assert_eq!(
            g.check(AP_LINK, &pos_at(2_200, 0.5, 0.0), 1_200_000),
            Ok(Verdict::Accept)
        );
        // A real reset (the EKF jumps 300 m and stays): believed once three samples span two
        // of the old stream's periods (2 x 100 ms), here at the fifth, 200 ms after the first.
        let t0 = 3_000u32;
        let at = |k: u32| ((t0 + 50 * k) as u64) * 1000 - 1_000_000;
        for k in 0..4 {
            assert_eq!(
                g.check(
                    AP_LINK,
                    &pos_at(t0 + 50 * k, 300.0 + 0.1 * k as f64, 0.0),
                    at(k)
                ),
                Err(DropReason::Implausible),
                "sample {k}"
            );
        }
        assert_eq!(
            g.check(AP_LINK, &pos_at(t0 + 200, 300.4, 0.0), at(4)),
            Ok(Verdict::PositionReset)
        );
        assert_eq!(
            g.check(AP_LINK, &pos_at(t0 + 250, 300.5, 0.0), at(5)),
            Ok(Verdict::Accept)
        );
    }

    #[test]
    fn only_one_beacon_is_fused() {
        let mut g = gate();
        assert_eq!(
            g.check(SENSORS_LINK, &rssi(1_000, 7), 0),
            Ok(Verdict::BeaconLocked(7))
        );
        assert_eq!(
            g.check(SENSORS_LINK, &rssi(2_000, 8), 1_000),
            Err(DropReason::OtherBeacon)
        );
        assert_eq!(
            g.check(SENSORS_LINK, &rssi(3_000, 7), 2_000),
            Ok(Verdict::Accept)
        );
        // A configured beacon is the only one, from the first sample on.
        let mut g = InputGate::new(GateConfig {
            beacon_id: Some(8),
            ..config()
        });
        assert_eq!(
            g.check(SENSORS_LINK, &rssi(1_000, 7), 0),
            Err(DropReason::OtherBeacon)
        );
        assert_eq!(
            g.check(SENSORS_LINK, &rssi(2_000, 8), 0),
            Ok(Verdict::Accept)
        );
        assert_eq!(g.beacon(), Some(8));
    }

    /// One camera frame at a time: `(the frame's time_usec, its frame_seq, our time, the
    /// gate's answer)`, each checked in order on the sensors link.
    type CameraStep = (u64, u32, u64, Result<Verdict, DropReason>);

    fn check_camera_steps(g: &mut InputGate, steps: &[CameraStep]) {
        for (i, &(t, seq, now, expected)) in steps.iter().enumerate() {
            assert_eq!(
                g.check(SENSORS_LINK, &det(CAM, t, seq), now),
                expected,
                "step {i}: frame {seq} at {t} us, our time {now} us"
            );
        }
    }

    #[test]
    fn duplicates_reorders_and_far_future_are_dropped() {
        check_camera_steps(
            &mut gate(),
            &[
                (1_000_000, 1, 0, Ok(Verdict::Accept)),
                (1_000_000, 2, 10, Err(DropReason::Duplicate)),
                (1_100_000, 1, 10, Err(DropReason::Duplicate)),
                (900_000, 0, 10, Err(DropReason::Reordered)),
                // 1 s of our time later the camera claims 100 s passed: far future.
                (101_000_000, 9, 1_000_000, Err(DropReason::FutureTimestamp)),
                // A plausible next frame is still accepted after the drops.
                (1_500_000, 2, 500_000, Ok(Verdict::Accept)),
            ],
        );
    }

    #[test]
    fn a_sensor_clock_that_restarts_is_reanchored_only_on_evidence() {
        let hour = 3_600_000_000;
        check_camera_steps(
            &mut gate(),
            &[
                (90_000_000, 1, 0, Ok(Verdict::Accept)),
                // Back by more than a second, once: a stale or forged frame, dropped.
                (10_000, 1, 100, Err(DropReason::Reordered)),
                // The old stream goes on and wipes out the evidence.
                (90_100_000, 2, 100_000, Ok(Verdict::Accept)),
                (20_000, 2, 100_100, Err(DropReason::Reordered)),
                (90_200_000, 3, 200_000, Ok(Verdict::Accept)),
                // The camera really restarted: three advancing frames, and it is re-anchored.
                (10_000, 0, 300_000, Err(DropReason::Reordered)),
                (110_000, 1, 400_000, Err(DropReason::Reordered)),
                (210_000, 2, 500_000, Ok(Verdict::SourceRestarted(CAM))),
                (310_000, 3, 600_000, Ok(Verdict::Accept)),
                // Forward by an hour, consistently: dropped twice, then re-anchored.
                (hour, 4, 700_000, Err(DropReason::FutureTimestamp)),
                (hour + 100_000, 5, 800_000, Err(DropReason::FutureTimestamp)),
                (
                    hour + 200_000,
                    6,
                    900_000,
                    Ok(Verdict::SourceRestarted(CAM)),
                ),
                (hour + 300_000, 7, 1_000_000, Ok(Verdict::Accept)),
            ],
        );
    }

    /// A forger with the camera's ids, faster than the camera (10 Hz), sends consistent
    /// far-future frames between the real ones: it never re-anchors the camera's clock (the
    /// run must outlast two of the real stream's periods without a real frame), so the real
    /// frames keep being accepted.
    #[test]
    fn a_fast_forger_cannot_reanchor_a_live_stream() {
        let mut g = gate();
        let mut check = |e: &Event, now: u64| g.check(SENSORS_LINK, e, now);
        let hour = 3_600_000_000;
        let mut forged = 0;
        for k in 0..50u64 {
            let now = 1_000_000 + k * 100_000;
            assert_eq!(
                check(&det(CAM, now + 5_000_000, k as u32), now),
                Ok(Verdict::Accept),
                "real frame {k}"
            );
            for j in 1..=10u64 {
                forged += 1;
                assert_eq!(
                    check(
                        &det(CAM, hour + forged * 1_000, 10_000 + forged as u32),
                        now + j * 9_000
                    ),
                    Err(DropReason::FutureTimestamp)
                );
            }
        }
    }

    #[test]
    fn autopilot_clock_going_back_is_a_reboot_after_three_samples() {
        let mut g = gate();
        let mut check = |e: &Event, now: u64| g.check(AP_LINK, e, now);
        // Positions at 20 Hz: the stream's period is 50 ms.
        assert_eq!(check(&pos(59_950), 0), Ok(Verdict::Accept));
        assert_eq!(check(&pos(60_000), 50_000), Ok(Verdict::Accept));
        assert_eq!(check(&pos(59_900), 50_001), Err(DropReason::Reordered));
        // The reboot: three samples of the new clock spanning two periods (100 ms).
        assert_eq!(check(&pos(1_000), 100_000), Err(DropReason::Reordered));
        assert_eq!(check(&pos(1_050), 150_000), Err(DropReason::Reordered));
        assert_eq!(check(&pos(1_100), 200_000), Ok(Verdict::AutopilotRebooted));
        assert_eq!(check(&pos(1_150), 250_000), Ok(Verdict::Accept));
    }
}
