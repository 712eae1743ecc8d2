//! Sample radiovis messages and one of every `Command`, the same values on both sides of the
//! wire checks: `tests/mavlink_wire.rs` and `examples/wire_xcheck.rs` (whose frames
//! `tests/pymavlink/test_dialect.py` compares with pymavlink's) include this file by `#[path]`.

use nalgebra::{UnitQuaternion, Vector3};
use radiovis::mavlink::{radiovis as rv, AutopilotKind, Command, EstimateReport, Msg, Source};

/// RADIOVIS_RSSI from receiver 2 (`noise_dbm` NaN: not reported).
pub fn rssi(noise_dbm: f32) -> Msg {
    Msg::Rv(rv::MavMessage::RADIOVIS_RSSI(rv::RADIOVIS_RSSI_DATA {
        time_usec: 1_700_000_000_123_456,
        rssi_dbm: -71.5,
        noise_dbm,
        beacon_id: 0xBEAC_0001,
        receiver_id: 2,
    }))
}

/// RADIOVIS_DETECTION of frame 4242 with a hit, or of frame 4243 without one.
pub fn detection(hit: bool) -> Msg {
    Msg::Rv(rv::MavMessage::RADIOVIS_DETECTION(
        rv::RADIOVIS_DETECTION_DATA {
            time_usec: if hit {
                1_700_000_000_200_000
            } else {
                1_700_000_000_233_333
            },
            frame_seq: if hit { 4242 } else { 4243 },
            detected: u8::from(hit),
            u: if hit { 0.625 } else { f32::NAN },
            v: if hit { 0.375 } else { f32::NAN },
            confidence: if hit { 0.875 } else { 0.0 },
            class_id: 7,
        },
    ))
}

/// The estimate the service reports in RADIOVIS_ESTIMATE.
pub fn report() -> EstimateReport {
    EstimateReport {
        time_usec: 1_700_000_001_000_000,
        mean_ne_m: [12.5, -3.25],
        map_ne_m: [13.0, -3.0],
        cov_m2: [4.0, 0.5, 2.25],
        n_eff: 812.5,
        energy_used_m: 345.75,
        particles: 2000,
        first_detection_seq: 4242,
        detected: true,
    }
}

/// Every `Command` variant, in the order test_dialect.py expects; the gimbal attitude is
/// `gimbal_q`.
pub fn commands(gimbal_q: UnitQuaternion<f64>) -> Vec<Command> {
    let own = Source {
        system: 1,
        component: 191,
    };
    vec![
        Command::Estimate(report()),
        Command::Heartbeat { system_status: 4 },
        Command::PositionTarget {
            time_ms: 1234,
            position_ned_m: Vector3::new(10.5, -3.25, -10.0),
        },
        Command::GimbalAttitude {
            q: gimbal_q,
            gimbal_device_id: 0,
        },
        Command::GimbalConfigure {
            take: true,
            own,
            gimbal_device_id: 0,
        },
        Command::GimbalConfigure {
            take: false,
            own,
            gimbal_device_id: 0,
        },
        Command::SetMode {
            autopilot: AutopilotKind::ArduPilot,
            custom_mode: 4,
        },
        Command::SetMode {
            autopilot: AutopilotKind::Px4,
            custom_mode: 6 << 16,
        },
        Command::Arm { arm: true },
        Command::Takeoff { altitude_m: 10.0 },
        Command::ReturnToLaunch,
        Command::SetMessageInterval {
            message_id: 285,
            interval_us: 100_000,
        },
        Command::StatusText {
            severity: 6,
            text: "radiovis: target detected".into(),
        },
        Command::NamedValue {
            time_ms: 99,
            name: "n_eff",
            value: 812.5,
        },
    ]
}
