//! Encoding: a typed [`Command`] -> the one MAVLink message that carries it. Pure: the header
//! (our system/component id, sequence) and the socket belong to [`super::link`].
//!
//! `target` is the addressee (`target_system`/`target_component` fields): the autopilot for
//! setpoints, commands and gimbal-manager messages; ignored by broadcast messages (HEARTBEAT,
//! STATUSTEXT, NAMED_VALUE_FLOAT, RADIOVIS_ESTIMATE). Values follow `docs/mavlink.md` and common.xml.

use nalgebra::UnitQuaternion;
use num_traits::FromPrimitive;

use super::dialect::{apm, radiovis, Msg};
use super::types::{AutopilotKind, Command, EstimateReport, Source};

/// SET_POSITION_TARGET_LOCAL_NED type_mask for a position-only setpoint: ignore velocity,
/// acceleration, yaw and yaw rate (bits 3..8, 10, 11).
pub const POSITION_ONLY_TYPE_MASK: u16 = 3576;

/// DO_GIMBAL_MANAGER_CONFIGURE value for "remove control if currently in control"
/// (common.xml: -1 leave unchanged, -2 set itself, -3 remove control).
pub const GIMBAL_CONFIGURE_RELEASE: f32 = -3.0;

/// DO_GIMBAL_MANAGER_CONFIGURE value for "leave unchanged" (secondary control).
pub const GIMBAL_CONFIGURE_UNCHANGED: f32 = -1.0;

/// HEARTBEAT.mavlink_version (MAVLink 2 protocol minor version, always 3).
pub const MAVLINK_VERSION: u8 = 3;

/// The message that carries `cmd`, addressed to `target` where the message has a target.
pub fn encode(cmd: &Command, target: Source) -> Msg {
    use apm::MavMessage as M;
    match cmd {
        Command::Heartbeat { system_status } => M::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: apm::MavModeFlag::empty(),
            system_status: apm::MavState::from_u8(*system_status)
                .unwrap_or(apm::MavState::MAV_STATE_UNINIT),
            mavlink_version: MAVLINK_VERSION,
        })
        .into(),
        Command::PositionTarget {
            time_ms,
            position_ned_m,
        } => M::SET_POSITION_TARGET_LOCAL_NED(apm::SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: *time_ms,
            x: position_ned_m.x as f32,
            y: position_ned_m.y as f32,
            z: position_ned_m.z as f32,
            type_mask: apm::PositionTargetTypemask::from_bits_retain(POSITION_ONLY_TYPE_MASK),
            target_system: target.system,
            target_component: target.component,
            coordinate_frame: apm::MavFrame::MAV_FRAME_LOCAL_NED,
            // Velocity, acceleration, yaw and yaw rate zero: the type mask ignores them.
            ..apm::SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT
        })
        .into(),
        Command::GimbalAttitude {
            q,
            gimbal_device_id,
        } => M::GIMBAL_MANAGER_SET_ATTITUDE(apm::GIMBAL_MANAGER_SET_ATTITUDE_DATA {
            // YAW_LOCK: the quaternion's yaw is relative to north (earth frame).
            flags: apm::GimbalManagerFlags::GIMBAL_MANAGER_FLAGS_YAW_LOCK,
            q: quaternion_wxyz(q),
            // NaN = ignore; zeros would make ArduPilot ignore the angle (`docs/mavlink.md`, known traps).
            angular_velocity_x: f32::NAN,
            angular_velocity_y: f32::NAN,
            angular_velocity_z: f32::NAN,
            target_system: target.system,
            target_component: target.component,
            gimbal_device_id: *gimbal_device_id,
        })
        .into(),
        Command::GimbalConfigure {
            take,
            own,
            gimbal_device_id,
        } => {
            let (sysid, compid) = if *take {
                (f32::from(own.system), f32::from(own.component))
            } else {
                (GIMBAL_CONFIGURE_RELEASE, GIMBAL_CONFIGURE_RELEASE)
            };
            command_long(
                target,
                apm::MavCmd::MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
                [
                    sysid,
                    compid,
                    GIMBAL_CONFIGURE_UNCHANGED,
                    GIMBAL_CONFIGURE_UNCHANGED,
                    0.0,
                    0.0,
                    f32::from(*gimbal_device_id),
                ],
            )
        }
        Command::SetMode {
            autopilot,
            custom_mode,
        } => {
            let base = f32::from(apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.bits());
            let (p2, p3) = match autopilot {
                // PX4 packs main mode in bits 16..24 and sub mode in bits 24..32.
                AutopilotKind::Px4 => (
                    ((custom_mode >> 16) & 0xff) as f32,
                    ((custom_mode >> 24) & 0xff) as f32,
                ),
                AutopilotKind::ArduPilot => (*custom_mode as f32, 0.0),
            };
            command_long(
                target,
                apm::MavCmd::MAV_CMD_DO_SET_MODE,
                [base, p2, p3, 0.0, 0.0, 0.0, 0.0],
            )
        }
        Command::Arm { arm } => command_long(
            target,
            apm::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            [f32::from(u8::from(*arm)), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        ),
        // param4..6 (yaw, latitude, longitude) NaN = "current" (PX4 would fly to 0, 0
        // otherwise; ArduPilot Copter reads only param7).
        Command::Takeoff { altitude_m } => command_long(
            target,
            apm::MavCmd::MAV_CMD_NAV_TAKEOFF,
            [
                0.0,
                0.0,
                0.0,
                f32::NAN,
                f32::NAN,
                f32::NAN,
                *altitude_m as f32,
            ],
        ),
        Command::ReturnToLaunch => {
            command_long(target, apm::MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH, [0.0; 7])
        }
        Command::SetMessageInterval {
            message_id,
            interval_us,
        } => command_long(
            target,
            apm::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            // param7 = 0: the flight stack's default response target.
            [
                *message_id as f32,
                *interval_us as f32,
                0.0,
                0.0,
                0.0,
                0.0,
                0.0,
            ],
        ),
        Command::StatusText { severity, text } => M::STATUSTEXT(apm::STATUSTEXT_DATA {
            severity: apm::MavSeverity::from_u8(*severity)
                .unwrap_or(apm::MavSeverity::MAV_SEVERITY_INFO),
            text: padded::<50>(text).into(),
            id: 0,
            chunk_seq: 0,
        })
        .into(),
        Command::NamedValue {
            time_ms,
            name,
            value,
        } => M::NAMED_VALUE_FLOAT(apm::NAMED_VALUE_FLOAT_DATA {
            time_boot_ms: *time_ms,
            value: *value,
            name: padded::<10>(name).into(),
        })
        .into(),
        Command::Estimate(report) => estimate(report),
        Command::ParamRequestRead { name } => M::PARAM_REQUEST_READ(apm::PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: target.system,
            target_component: target.component,
            param_id: padded::<16>(name).into(),
        })
        .into(),
        Command::TargetMarker {
            icao,
            lat_deg,
            lon_deg,
            alt_amsl_m,
            callsign,
        } => {
            use apm::AdsbFlags as F;
            M::ADSB_VEHICLE(apm::ADSB_VEHICLE_DATA {
                ICAO_address: *icao,
                lat: (lat_deg * 1e7).round() as i32,
                lon: (lon_deg * 1e7).round() as i32,
                altitude: (alt_amsl_m * 1e3).round() as i32,
                heading: 0,
                hor_velocity: 0,
                ver_velocity: 0,
                flags: F::ADSB_FLAGS_VALID_COORDS
                    | F::ADSB_FLAGS_VALID_ALTITUDE
                    | F::ADSB_FLAGS_VALID_CALLSIGN
                    | F::ADSB_FLAGS_SIMULATED,
                squawk: 0,
                altitude_type: apm::AdsbAltitudeType::ADSB_ALTITUDE_TYPE_GEOMETRIC,
                callsign: padded::<9>(callsign).into(),
                emitter_type: apm::AdsbEmitterType::ADSB_EMITTER_TYPE_POINT_OBSTACLE,
                tslc: 0,
            })
            .into()
        }
    }
}

/// RADIOVIS_ESTIMATE from the service's report.
fn estimate(r: &EstimateReport) -> Msg {
    radiovis::MavMessage::RADIOVIS_ESTIMATE(radiovis::RADIOVIS_ESTIMATE_DATA {
        time_usec: r.time_usec,
        mean_n_m: r.mean_ne_m[0],
        mean_e_m: r.mean_ne_m[1],
        map_n_m: r.map_ne_m[0],
        map_e_m: r.map_ne_m[1],
        cov_nn: r.cov_m2[0],
        cov_ne: r.cov_m2[1],
        cov_ee: r.cov_m2[2],
        n_eff: r.n_eff,
        energy_used_m: r.energy_used_m,
        particles: r.particles,
        first_detection_seq: r.first_detection_seq,
        detected: u8::from(r.detected),
    })
    .into()
}

/// COMMAND_LONG of `command` with params `p` for `target` (confirmation 0).
pub fn command_long(target: Source, command: apm::MavCmd, p: [f32; 7]) -> Msg {
    apm::MavMessage::COMMAND_LONG(apm::COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command,
        target_system: target.system,
        target_component: target.component,
        confirmation: 0,
    })
    .into()
}

/// A quaternion as the wire's `[w, x, y, z]`.
pub fn quaternion_wxyz(q: &UnitQuaternion<f64>) -> [f32; 4] {
    [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
}

/// `text` as a NUL-padded char array of `N` bytes, cut at the last UTF-8 character boundary
/// that fits (a MAVLink char array need not be NUL-terminated when full).
fn padded<const N: usize>(text: &str) -> [u8; N] {
    let mut end = text.len().min(N);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    let mut out = [0u8; N];
    out[..end].copy_from_slice(&text.as_bytes()[..end]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    const AP: Source = Source::new(1, 1);
    const OWN: Source = Source::new(1, 191);

    fn command_long_of(msg: Msg) -> apm::COMMAND_LONG_DATA {
        match msg {
            Msg::Std(apm::MavMessage::COMMAND_LONG(d)) => d,
            other => panic!("not COMMAND_LONG: {other:?}"),
        }
    }

    /// Params with NaN mapped to a sentinel so fixtures compare with `==`.
    fn params(d: &apm::COMMAND_LONG_DATA) -> [f32; 7] {
        [
            d.param1, d.param2, d.param3, d.param4, d.param5, d.param6, d.param7,
        ]
        .map(|p| if p.is_nan() { 999.0 } else { p })
    }

    #[test]
    fn heartbeat() {
        let msg = encode(&Command::Heartbeat { system_status: 4 }, AP);
        assert_eq!(
            msg,
            Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: apm::MavModeFlag::empty(),
                system_status: apm::MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            }))
        );
        match encode(&Command::Heartbeat { system_status: 3 }, AP) {
            Msg::Std(apm::MavMessage::HEARTBEAT(d)) => {
                assert_eq!(d.mavtype as u8, 18);
                assert_eq!(d.autopilot as u8, 8);
                assert_eq!(d.system_status as u8, 3);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn position_target() {
        let msg = encode(
            &Command::PositionTarget {
                time_ms: 1234,
                position_ned_m: Vector3::new(10.5, -3.25, -10.0),
            },
            AP,
        );
        assert_eq!(
            msg,
            Msg::Std(apm::MavMessage::SET_POSITION_TARGET_LOCAL_NED(
                apm::SET_POSITION_TARGET_LOCAL_NED_DATA {
                    time_boot_ms: 1234,
                    x: 10.5,
                    y: -3.25,
                    z: -10.0,
                    vx: 0.0,
                    vy: 0.0,
                    vz: 0.0,
                    afx: 0.0,
                    afy: 0.0,
                    afz: 0.0,
                    yaw: 0.0,
                    yaw_rate: 0.0,
                    type_mask: apm::PositionTargetTypemask::from_bits_retain(3576),
                    target_system: 1,
                    target_component: 1,
                    coordinate_frame: apm::MavFrame::MAV_FRAME_LOCAL_NED,
                }
            ))
        );
        use apm::PositionTargetTypemask as T;
        let mask = T::POSITION_TARGET_TYPEMASK_VX_IGNORE
            | T::POSITION_TARGET_TYPEMASK_VY_IGNORE
            | T::POSITION_TARGET_TYPEMASK_VZ_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AX_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AY_IGNORE
            | T::POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | T::POSITION_TARGET_TYPEMASK_YAW_IGNORE
            | T::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE;
        assert_eq!(mask.bits(), POSITION_ONLY_TYPE_MASK);
        assert_eq!(apm::MavFrame::MAV_FRAME_LOCAL_NED as u8, 1);
    }

    #[test]
    fn gimbal_attitude() {
        let q = UnitQuaternion::from_euler_angles(0.0, -std::f64::consts::FRAC_PI_2, 0.0);
        match encode(
            &Command::GimbalAttitude {
                q,
                gimbal_device_id: 0,
            },
            AP,
        ) {
            Msg::Std(apm::MavMessage::GIMBAL_MANAGER_SET_ATTITUDE(d)) => {
                assert_eq!(d.flags.bits(), 16);
                let h = std::f32::consts::FRAC_1_SQRT_2;
                assert_eq!(d.q, [h, 0.0, -h, 0.0]);
                assert!(d.angular_velocity_x.is_nan());
                assert!(d.angular_velocity_y.is_nan());
                assert!(d.angular_velocity_z.is_nan());
                assert_eq!((d.target_system, d.target_component), (1, 1));
                assert_eq!(d.gimbal_device_id, 0);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn gimbal_configure_take_and_release() {
        let take = command_long_of(encode(
            &Command::GimbalConfigure {
                take: true,
                own: OWN,
                gimbal_device_id: 1,
            },
            AP,
        ));
        assert_eq!(take.command as u16, 1001);
        assert_eq!(params(&take), [1.0, 191.0, -1.0, -1.0, 0.0, 0.0, 1.0]);
        assert_eq!((take.target_system, take.target_component), (1, 1));
        assert_eq!(take.confirmation, 0);
        let release = command_long_of(encode(
            &Command::GimbalConfigure {
                take: false,
                own: OWN,
                gimbal_device_id: 0,
            },
            AP,
        ));
        assert_eq!(params(&release), [-3.0, -3.0, -1.0, -1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn set_mode() {
        let ap = command_long_of(encode(
            &Command::SetMode {
                autopilot: AutopilotKind::ArduPilot,
                custom_mode: 4,
            },
            AP,
        ));
        assert_eq!(ap.command as u16, 176);
        assert_eq!(params(&ap), [1.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let px4 = command_long_of(encode(
            &Command::SetMode {
                autopilot: AutopilotKind::Px4,
                custom_mode: 6 << 16,
            },
            AP,
        ));
        assert_eq!(params(&px4), [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        // PX4 AUTO.LOITER: main 4, sub 3.
        let loiter = command_long_of(encode(
            &Command::SetMode {
                autopilot: AutopilotKind::Px4,
                custom_mode: (3 << 24) | (4 << 16),
            },
            AP,
        ));
        assert_eq!(params(&loiter), [1.0, 4.0, 3.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn arm_takeoff_rtl_interval() {
        let arm = command_long_of(encode(&Command::Arm { arm: true }, AP));
        assert_eq!(arm.command as u16, 400);
        assert_eq!(params(&arm), [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let disarm = command_long_of(encode(&Command::Arm { arm: false }, AP));
        assert_eq!(params(&disarm), [0.0; 7]);
        let to = command_long_of(encode(&Command::Takeoff { altitude_m: 10.0 }, AP));
        assert_eq!(to.command as u16, 22);
        assert_eq!(params(&to), [0.0, 0.0, 0.0, 999.0, 999.0, 999.0, 10.0]);
        let rtl = command_long_of(encode(&Command::ReturnToLaunch, AP));
        assert_eq!(rtl.command as u16, 20);
        assert_eq!(params(&rtl), [0.0; 7]);
        let smi = command_long_of(encode(
            &Command::SetMessageInterval {
                message_id: 285,
                interval_us: 100_000,
            },
            Source {
                system: 1,
                component: 154,
            },
        ));
        assert_eq!(smi.command as u16, 511);
        assert_eq!(params(&smi), [285.0, 100_000.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!((smi.target_system, smi.target_component), (1, 154));
        let off = command_long_of(encode(
            &Command::SetMessageInterval {
                message_id: 32,
                interval_us: -1,
            },
            AP,
        ));
        assert_eq!(off.param2, -1.0);
    }

    #[test]
    fn statustext_truncated_to_50_bytes() {
        let long = "radiovis: ".to_string() + &"x".repeat(60);
        match encode(
            &Command::StatusText {
                severity: 6,
                text: long.clone(),
            },
            AP,
        ) {
            Msg::Std(apm::MavMessage::STATUSTEXT(d)) => {
                assert_eq!(d.severity, apm::MavSeverity::MAV_SEVERITY_INFO);
                assert_eq!(&d.text[..], &long.as_bytes()[..50]);
                assert_eq!(d.text.to_str().unwrap(), &long[..50]);
            }
            other => panic!("{other:?}"),
        }
        match encode(
            &Command::StatusText {
                severity: 2,
                text: "short".into(),
            },
            AP,
        ) {
            Msg::Std(apm::MavMessage::STATUSTEXT(d)) => {
                assert_eq!(d.severity, apm::MavSeverity::MAV_SEVERITY_CRITICAL);
                assert_eq!(d.text.to_str().unwrap(), "short");
                assert!(d.text[5..].iter().all(|&b| b == 0));
            }
            other => panic!("{other:?}"),
        }
        // A multi-byte character straddling byte 50 is left out whole.
        let utf8 = "a".repeat(49) + "é";
        match encode(
            &Command::StatusText {
                severity: 6,
                text: utf8,
            },
            AP,
        ) {
            Msg::Std(apm::MavMessage::STATUSTEXT(d)) => {
                assert_eq!(d.text.to_str().unwrap(), "a".repeat(49))
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn named_value_float_padded_to_10() {
        match encode(
            &Command::NamedValue {
                time_ms: 99,
                name: "n_eff",
                value: 812.5,
            },
            AP,
        ) {
            Msg::Std(apm::MavMessage::NAMED_VALUE_FLOAT(d)) => {
                assert_eq!(d.time_boot_ms, 99);
                assert_eq!(d.value, 812.5);
                assert_eq!(*d.name, *b"n_eff\0\0\0\0\0");
            }
            other => panic!("{other:?}"),
        }
        match encode(
            &Command::NamedValue {
                time_ms: 0,
                name: "energy_used_m",
                value: 1.0,
            },
            AP,
        ) {
            Msg::Std(apm::MavMessage::NAMED_VALUE_FLOAT(d)) => {
                assert_eq!(*d.name, *b"energy_use")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn estimate_report() {
        let r = EstimateReport {
            time_usec: 1_700_000_001_000_000,
            mean_ne_m: [12.5, -3.25],
            map_ne_m: [13.0, -3.0],
            cov_m2: [4.0, 0.5, 2.25],
            n_eff: 812.5,
            energy_used_m: 345.75,
            particles: 2000,
            first_detection_seq: u32::MAX,
            detected: false,
        };
        assert_eq!(
            encode(&Command::Estimate(r), AP),
            Msg::Rv(radiovis::MavMessage::RADIOVIS_ESTIMATE(
                radiovis::RADIOVIS_ESTIMATE_DATA {
                    time_usec: 1_700_000_001_000_000,
                    mean_n_m: 12.5,
                    mean_e_m: -3.25,
                    map_n_m: 13.0,
                    map_e_m: -3.0,
                    cov_nn: 4.0,
                    cov_ne: 0.5,
                    cov_ee: 2.25,
                    n_eff: 812.5,
                    energy_used_m: 345.75,
                    particles: 2000,
                    first_detection_seq: u32::MAX,
                    detected: 0,
                }
            ))
        );
    }
}
