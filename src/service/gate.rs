//! Input gate: which sender may say what, and whether a timestamp is new, duplicated,
//! reordered or from the far future. Pure: time comes in as microseconds of the service clock.

use std::collections::HashMap;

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

/// What the gate decided for an accepted event.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Use it.
    Accept,
    /// Use it, and the autopilot rebooted (its boot clock went back by more than a second):
    /// reset what is known about the vehicle.
    AutopilotRebooted,
    /// Use it, and this sensor's clock restarted (went back by more than a second, or jumped
    /// ahead and stayed there for [`RESTART_STRIKES`] samples): re-anchor its clock.
    SourceRestarted(Source),
}

/// Consecutive consistent far-future samples after which a sender's clock counts as reset.
pub const RESTART_STRIKES: u32 = 3;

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

#[derive(Debug, Clone, Copy)]
struct Last {
    remote_us: u64,
    local_us: u64,
    seq: Option<u32>,
    /// Consecutive far-future samples, each later than the one before.
    future_strikes: u32,
    future_last_us: u64,
}

/// Stateful checks on incoming events.
#[derive(Debug, Clone)]
pub struct InputGate {
    sources: Sources,
    max_future_us: u64,
    last: HashMap<(Source, Stream), Last>,
}

impl InputGate {
    /// A gate for `sources` that drops timestamps more than `max_future_us` ahead of the
    /// sender's clock as extrapolated from its last accepted sample.
    pub fn new(sources: Sources, max_future_us: u64) -> Self {
        Self {
            sources,
            max_future_us,
            last: HashMap::new(),
        }
    }

    /// Forget the autopilot's clock (after a reboot or a lost link).
    pub fn reset_autopilot(&mut self) {
        let ap = self.sources.autopilot;
        self.last.retain(|(s, _), _| *s != ap);
    }

    /// Decide on `event` arriving at service time `now_us`.
    pub fn check(&mut self, event: &Event, now_us: u64) -> Result<Verdict, DropReason> {
        let src = event.source();
        let s = &self.sources;
        let allowed = match event {
            // A ground station's HEARTBEAT, routed to us by the autopilot as ArduPilot does:
            // ordinary traffic the service has no use for, not a stranger.
            Event::Heartbeat { mav_type, .. }
                if *mav_type == MAV_TYPE_GCS && src.system != s.autopilot.system =>
            {
                return Err(DropReason::Unused);
            }
            Event::Heartbeat { .. } => {
                src.system == s.autopilot.system || [s.gimbal, s.radio, s.camera].contains(&src)
            }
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
            | Event::GimbalLimits { .. } => src == s.autopilot,
            Event::GimbalAttitude { .. } => src == s.gimbal,
            Event::Rssi { .. } => src == s.radio,
            Event::Detection { .. } => src == s.camera,
        };
        if !allowed {
            return Err(DropReason::UnknownSource);
        }
        let (stream, remote_us, seq) = match event {
            Event::Detection {
                time_usec,
                frame_seq,
                ..
            } => (Stream::Detection, *time_usec, Some(*frame_seq)),
            Event::Rssi {
                time_usec,
                receiver_id,
                ..
            } => (Stream::Rssi(*receiver_id), *time_usec, None),
            Event::GimbalAttitude { time_boot_ms, .. } => {
                (Stream::Gimbal, *time_boot_ms as u64 * 1000, None)
            }
            Event::LocalPosition { time_boot_ms, .. } => {
                (Stream::Position, *time_boot_ms as u64 * 1000, None)
            }
            Event::Attitude { time_boot_ms, .. } => {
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
        if let Some(last) = self.last.get_mut(&key) {
            // A clock more than a second behind is a restart (its sequence numbers restart too).
            if remote_us + 1_000_000 < last.remote_us {
                verdict = restarted;
            } else if remote_us == last.remote_us || (seq.is_some() && seq == last.seq) {
                return Err(DropReason::Duplicate);
            } else if remote_us < last.remote_us {
                return Err(DropReason::Reordered);
            } else {
                let remote_step = remote_us - last.remote_us;
                let local_step = now_us.saturating_sub(last.local_us);
                if remote_step > local_step + self.max_future_us {
                    // A lone far-future stamp is dropped; a run of them that keeps advancing
                    // is a clock that was reset forward (e.g. synced): re-anchor on it.
                    let consistent = last.future_strikes == 0 || remote_us > last.future_last_us;
                    last.future_strikes = if consistent {
                        last.future_strikes + 1
                    } else {
                        1
                    };
                    last.future_last_us = remote_us;
                    if last.future_strikes < RESTART_STRIKES {
                        return Err(DropReason::FutureTimestamp);
                    }
                    verdict = restarted;
                }
            }
        }
        match verdict {
            Verdict::AutopilotRebooted => self.reset_autopilot(),
            Verdict::SourceRestarted(s) => self.last.retain(|(k, _), _| *k != s),
            Verdict::Accept => {}
        }
        self.last.insert(
            key,
            Last {
                remote_us,
                local_us: now_us,
                seq,
                future_strikes: 0,
                future_last_us: 0,
            },
        );
        Ok(verdict)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    const AP: Source = Source {
        system: 1,
        component: 1,
    };
    const CAM: Source = Source {
        system: 1,
        component: 100,
    };

    fn gate() -> InputGate {
        InputGate::new(
            Sources {
                autopilot: AP,
                gimbal: Source {
                    system: 1,
                    component: 154,
                },
                radio: Source {
                    system: 1,
                    component: 25,
                },
                camera: CAM,
            },
            5_000_000,
        )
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

    fn pos(t_ms: u32) -> Event {
        Event::LocalPosition {
            src: AP,
            time_boot_ms: t_ms,
            position_ned_m: Vector3::zeros(),
            velocity_ned_mps: Vector3::zeros(),
        }
    }

    #[test]
    fn sources_are_checked_per_kind() {
        let mut g = gate();
        let stranger = Source {
            system: 7,
            component: 100,
        };
        assert_eq!(
            g.check(&det(stranger, 1, 1), 0),
            Err(DropReason::UnknownSource)
        );
        // The autopilot re-broadcasts gimbal attitude from 1/1: not the gimbal device.
        let rebroadcast = Event::GimbalAttitude {
            src: AP,
            time_boot_ms: 5,
            q: nalgebra::UnitQuaternion::identity(),
            earth_frame: true,
        };
        assert_eq!(g.check(&rebroadcast, 0), Err(DropReason::UnknownSource));
        assert_eq!(g.check(&det(CAM, 1, 1), 0), Ok(Verdict::Accept));
        // A ground station's HEARTBEAT routed by the autopilot is unused traffic; any other
        // system's HEARTBEAT is a stranger's.
        let hb = |src: Source, mav_type: u8| Event::Heartbeat {
            src,
            autopilot: crate::mavlink::types::AutopilotKind::Other,
            mav_type,
            custom_mode: 0,
            armed: false,
            system_status: 4,
        };
        let gcs = Source {
            system: 255,
            component: 190,
        };
        assert_eq!(g.check(&hb(gcs, 6), 0), Err(DropReason::Unused));
        assert_eq!(g.check(&hb(stranger, 2), 0), Err(DropReason::UnknownSource));
    }

    #[test]
    fn duplicates_reorders_and_far_future_are_dropped() {
        let mut g = gate();
        assert_eq!(g.check(&det(CAM, 1_000_000, 1), 0), Ok(Verdict::Accept));
        assert_eq!(
            g.check(&det(CAM, 1_000_000, 2), 10),
            Err(DropReason::Duplicate)
        );
        assert_eq!(
            g.check(&det(CAM, 1_100_000, 1), 10),
            Err(DropReason::Duplicate)
        );
        assert_eq!(
            g.check(&det(CAM, 900_000, 0), 10),
            Err(DropReason::Reordered)
        );
        // 1 s of our time later the camera claims 100 s passed: far future.
        assert_eq!(
            g.check(&det(CAM, 101_000_000, 9), 1_000_000),
            Err(DropReason::FutureTimestamp)
        );
        // A plausible next frame is still accepted after the drops.
        assert_eq!(
            g.check(&det(CAM, 1_500_000, 2), 500_000),
            Ok(Verdict::Accept)
        );
    }

    #[test]
    fn a_sensor_clock_that_restarts_is_reanchored() {
        let mut g = gate();
        assert_eq!(g.check(&det(CAM, 90_000_000, 1), 0), Ok(Verdict::Accept));
        // Back by more than a second: the camera restarted.
        assert_eq!(
            g.check(&det(CAM, 10_000, 1), 100),
            Ok(Verdict::SourceRestarted(CAM))
        );
        assert_eq!(g.check(&det(CAM, 110_000, 2), 100_100), Ok(Verdict::Accept));
        // Forward by an hour, consistently: dropped twice, then re-anchored.
        let hour = 3_600_000_000;
        assert_eq!(
            g.check(&det(CAM, hour, 3), 200_000),
            Err(DropReason::FutureTimestamp)
        );
        assert_eq!(
            g.check(&det(CAM, hour + 100_000, 4), 300_000),
            Err(DropReason::FutureTimestamp)
        );
        assert_eq!(
            g.check(&det(CAM, hour + 200_000, 5), 400_000),
            Ok(Verdict::SourceRestarted(CAM))
        );
        assert_eq!(
            g.check(&det(CAM, hour + 300_000, 6), 500_000),
            Ok(Verdict::Accept)
        );
    }

    #[test]
    fn autopilot_clock_going_back_is_a_reboot() {
        let mut g = gate();
        assert_eq!(g.check(&pos(60_000), 0), Ok(Verdict::Accept));
        assert_eq!(g.check(&pos(59_900), 1), Err(DropReason::Reordered));
        assert_eq!(g.check(&pos(1_000), 2), Ok(Verdict::AutopilotRebooted));
        assert_eq!(g.check(&pos(1_100), 100_000), Ok(Verdict::Accept));
    }
}
