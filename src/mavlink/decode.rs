//! Decoding: a parsed MAVLink message plus its header -> a validated [`Event`], or the
//! [`DropReason`] it was rejected for. Pure: no socket, no clock, no state (duplicate and
//! reordering checks need per-sender state and live in the service).
//!
//! Validation rules (each rejects the whole message):
//! - a sender system id above 255 (MAVLink 2 `SYSID32` extension) -> `UnknownSource`;
//! - a required float that is NaN or infinite -> `NotFinite`;
//! - RSSI or noise floor outside [-150, 0] dBm, normalised image coordinates outside [0, 1],
//!   `detected` other than 0/1, confidence outside [0, 1], a quaternion whose norm is outside
//!   0.9..1.1, latitude/longitude outside +-90/+-180 deg, battery percent outside -1..100, gimbal
//!   limits with min > max or beyond one turn -> `OutOfRange`;
//! - any message without an [`Event`] variant -> `Unused`.
//!
//! NaN or infinity in a field the service ignores does not reject a message (autopilots send
//! NaN for unknown values on purpose, e.g. ArduPilot's and PX4's gimbal angular velocities);
//! [`has_nonfinite_ignored`] reports it, and the service counts it.

use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::dialect::{apm, radiovis, Msg};
use super::types::{AutopilotKind, DropReason, Event, LandedState, Source};

/// RSSI and noise floor range accepted, dBm.
pub const RSSI_RANGE_DBM: (f64, f64) = (-150.0, 0.0);

/// Accepted quaternion norms: a wire quaternion is normalised when its norm lies in this range.
pub const QUATERNION_NORM_RANGE: (f64, f64) = (0.9, 1.1);

/// Decode and validate one message from the sender named in `header`.
pub fn decode(header: &mavlink::MavHeader, msg: &Msg) -> Result<Event, DropReason> {
    let src = Source {
        system: u8::try_from(header.system_id).map_err(|_| DropReason::UnknownSource)?,
        component: header.component_id,
    };
    match msg {
        Msg::Std(m) => decode_std(src, m),
        Msg::Rv(m) => decode_rv(src, m),
    }
}

fn decode_std(src: Source, msg: &apm::MavMessage) -> Result<Event, DropReason> {
    use apm::MavMessage as M;
    match msg {
        M::HEARTBEAT(d) => Ok(Event::Heartbeat {
            src,
            autopilot: AutopilotKind::from_mav(d.autopilot),
            mav_type: d.mavtype as u8,
            custom_mode: d.custom_mode,
            armed: d
                .base_mode
                .contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
            system_status: d.system_status as u8,
        }),
        M::LOCAL_POSITION_NED(d) => Ok(Event::LocalPosition {
            src,
            time_boot_ms: d.time_boot_ms,
            position_ned_m: finite3(d.x, d.y, d.z)?,
            velocity_ned_mps: finite3(d.vx, d.vy, d.vz)?,
        }),
        M::GLOBAL_POSITION_INT(d) => {
            let lat_deg = f64::from(d.lat) * 1e-7;
            let lon_deg = f64::from(d.lon) * 1e-7;
            if lat_deg.abs() > 90.0 || lon_deg.abs() > 180.0 {
                return Err(DropReason::OutOfRange);
            }
            Ok(Event::GlobalPosition {
                src,
                time_boot_ms: d.time_boot_ms,
                lat_deg,
                lon_deg,
                alt_amsl_m: f64::from(d.alt) * 1e-3,
                relative_alt_m: f64::from(d.relative_alt) * 1e-3,
            })
        }
        M::ATTITUDE(d) => Ok(Event::Attitude {
            src,
            time_boot_ms: d.time_boot_ms,
            rpy_rad: finite3(d.roll, d.pitch, d.yaw)?,
        }),
        M::GIMBAL_DEVICE_ATTITUDE_STATUS(d) => {
            let earth_frame = super::gimbal::yaw_in_earth_frame(d.flags);
            Ok(Event::GimbalAttitude {
                src,
                time_boot_ms: d.time_boot_ms,
                q: unit_quaternion(d.q)?,
                earth_frame,
            })
        }
        M::GIMBAL_MANAGER_INFORMATION(d) => {
            let [pitch_min_rad, pitch_max_rad, yaw_min_rad, yaw_max_rad] =
                finite_all([d.pitch_min, d.pitch_max, d.yaw_min, d.yaw_max])?;
            let turn = std::f64::consts::TAU + 1e-3;
            let ok = |lo: f64, hi: f64| lo <= hi && lo >= -turn && hi <= turn;
            if !ok(pitch_min_rad, pitch_max_rad) || !ok(yaw_min_rad, yaw_max_rad) {
                return Err(DropReason::OutOfRange);
            }
            Ok(Event::GimbalLimits {
                src,
                pitch_min_rad,
                pitch_max_rad,
                yaw_min_rad,
                yaw_max_rad,
            })
        }
        M::SYS_STATUS(d) => {
            let bit = apm::MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
            Ok(Event::SysStatus {
                src,
                prearm_ok: d
                    .onboard_control_sensors_present
                    .contains(bit)
                    .then(|| d.onboard_control_sensors_health.contains(bit)),
            })
        }
        M::EXTENDED_SYS_STATE(d) => Ok(Event::ExtendedState {
            src,
            landed: match d.landed_state {
                apm::MavLandedState::MAV_LANDED_STATE_ON_GROUND => LandedState::OnGround,
                apm::MavLandedState::MAV_LANDED_STATE_IN_AIR => LandedState::InAir,
                apm::MavLandedState::MAV_LANDED_STATE_TAKEOFF => LandedState::Takeoff,
                apm::MavLandedState::MAV_LANDED_STATE_LANDING => LandedState::Landing,
                apm::MavLandedState::MAV_LANDED_STATE_UNDEFINED => LandedState::Undefined,
            },
        }),
        M::EKF_STATUS_REPORT(d) => {
            use apm::EkfStatusFlags as F;
            let good = F::EKF_POS_HORIZ_ABS | F::EKF_PRED_POS_HORIZ_ABS;
            let bad = F::EKF_GPS_GLITCHING | F::EKF_UNINITIALIZED;
            Ok(Event::EkfStatus {
                src,
                horizontal_position_ok: d.flags.contains(good) && !d.flags.intersects(bad),
            })
        }
        M::PARAM_VALUE(d) => Ok(Event::ParamValue {
            src,
            name: param_name(&d.param_id)?,
            value: d.param_value,
            param_type: d.param_type as u8,
        }),
        M::GIMBAL_MANAGER_STATUS(d) => Ok(Event::GimbalManagerStatus {
            src,
            gimbal_device_id: d.gimbal_device_id,
            primary: Source {
                system: d.primary_control_sysid,
                component: d.primary_control_compid,
            },
        }),
        M::COMMAND_ACK(d) => Ok(Event::CommandAck {
            src,
            command: d.command as u16,
            result: d.result as u8,
        }),
        M::CAMERA_TRACKING_IMAGE_STATUS(d) => tracking_image(src, d),
        M::BATTERY_STATUS(d) => Ok(Event::Battery {
            src,
            remaining_pct: match d.battery_remaining {
                -1 => None,
                p @ 0..=100 => Some(f64::from(p)),
                _ => return Err(DropReason::OutOfRange),
            },
        }),
        _ => Err(DropReason::Unused),
    }
}

/// CAMERA_TRACKING_IMAGE_STATUS as a detection: idle is "no target in view"; active gives the
/// tracked point (point mode) or the centre of the tracked rectangle (rectangle mode). An
/// error, a coasting tracker (predicting a target it does not see) or an active status without
/// a point or rectangle is not a measurement.
fn tracking_image(
    src: Source,
    d: &apm::CAMERA_TRACKING_IMAGE_STATUS_DATA,
) -> Result<Event, DropReason> {
    use apm::{CameraTrackingMode as Mode, CameraTrackingStatusFlags as Flags};
    let status = d.tracking_status;
    if status.intersects(Flags::CAMERA_TRACKING_STATUS_FLAGS_ERROR)
        || status.intersects(Flags::CAMERA_TRACKING_STATUS_FLAGS_COASTING)
    {
        return Err(DropReason::Unused);
    }
    let unit = (0.0, 1.0);
    let detection = if !status.contains(Flags::CAMERA_TRACKING_STATUS_FLAGS_ACTIVE) {
        None
    } else {
        match d.tracking_mode {
            Mode::CAMERA_TRACKING_MODE_POINT => Some((
                in_range(finite(d.point_x)?, unit)?,
                in_range(finite(d.point_y)?, unit)?,
            )),
            Mode::CAMERA_TRACKING_MODE_RECTANGLE => {
                let [x0, y0, x1, y1] =
                    finite_all([d.rec_top_x, d.rec_top_y, d.rec_bottom_x, d.rec_bottom_y])?;
                for c in [x0, y0, x1, y1] {
                    in_range(c, unit)?;
                }
                Some((0.5 * (x0 + x1), 0.5 * (y0 + y1)))
            }
            _ => return Err(DropReason::Unused),
        }
    };
    Ok(Event::TrackingImage { src, detection })
}

fn decode_rv(src: Source, msg: &radiovis::MavMessage) -> Result<Event, DropReason> {
    use radiovis::MavMessage as M;
    match msg {
        M::RADIOVIS_RSSI(d) => {
            let rssi_dbm = in_range(finite(d.rssi_dbm)?, RSSI_RANGE_DBM)?;
            let noise_dbm = if d.noise_dbm.is_nan() {
                None
            } else {
                Some(in_range(finite(d.noise_dbm)?, RSSI_RANGE_DBM)?)
            };
            Ok(Event::Rssi {
                src,
                time_usec: d.time_usec,
                rssi_dbm,
                noise_dbm,
                beacon_id: d.beacon_id,
                receiver_id: d.receiver_id,
            })
        }
        M::RADIOVIS_DETECTION(d) => {
            let detection = match d.detected {
                0 => None,
                1 => {
                    let u = in_range(finite(d.u)?, (0.0, 1.0))?;
                    let v = in_range(finite(d.v)?, (0.0, 1.0))?;
                    Some((u, v))
                }
                _ => return Err(DropReason::OutOfRange),
            };
            Ok(Event::Detection {
                src,
                time_usec: d.time_usec,
                frame_seq: d.frame_seq,
                detection,
                confidence: in_range(finite(d.confidence)?, (0.0, 1.0))?,
                class_id: d.class_id,
            })
        }
        // Our own output: a second radiovis instance or a GCS echo is of no use to the filter.
        M::RADIOVIS_ESTIMATE(_) => Err(DropReason::Unused),
    }
}

/// Whether `msg`, one of the messages [`decode`] turns into an [`Event`], carries a NaN or
/// infinity in a float field the service ignores: ATTITUDE's angular rates,
/// GIMBAL_DEVICE_ATTITUDE_STATUS's angular velocities and yaw deltas,
/// GIMBAL_MANAGER_INFORMATION's roll limits, EKF_STATUS_REPORT's variances, and the image
/// coordinates of a RADIOVIS_DETECTION without a detection. Pure; `false` for every other
/// message (their float fields are all used and checked by [`decode`]).
pub fn has_nonfinite_ignored(msg: &Msg) -> bool {
    use apm::MavMessage as M;
    use radiovis::MavMessage as R;
    let any = |xs: &[f32]| xs.iter().any(|x| !x.is_finite());
    match msg {
        Msg::Std(M::ATTITUDE(d)) => any(&[d.rollspeed, d.pitchspeed, d.yawspeed]),
        Msg::Std(M::GIMBAL_DEVICE_ATTITUDE_STATUS(d)) => any(&[
            d.angular_velocity_x,
            d.angular_velocity_y,
            d.angular_velocity_z,
            d.delta_yaw,
            d.delta_yaw_velocity,
        ]),
        Msg::Std(M::GIMBAL_MANAGER_INFORMATION(d)) => any(&[d.roll_min, d.roll_max]),
        Msg::Std(M::EKF_STATUS_REPORT(d)) => any(&[
            d.velocity_variance,
            d.pos_horiz_variance,
            d.pos_vert_variance,
            d.compass_variance,
            d.terrain_alt_variance,
            d.airspeed_variance,
        ]),
        Msg::Rv(R::RADIOVIS_DETECTION(d)) if d.detected == 0 => any(&[d.u, d.v]),
        _ => false,
    }
}

/// A MAVLink parameter name: up to 16 bytes, NUL-padded (no NUL when all 16 are used), ASCII.
fn param_name(raw: &[u8; 16]) -> Result<String, DropReason> {
    let len = raw.iter().position(|&b| b == 0).unwrap_or(raw.len());
    let name = &raw[..len];
    if name.is_empty() || !name.iter().all(|b| b.is_ascii_graphic()) {
        return Err(DropReason::OutOfRange);
    }
    Ok(String::from_utf8_lossy(name).into_owned())
}

fn finite(x: f32) -> Result<f64, DropReason> {
    if x.is_finite() {
        Ok(f64::from(x))
    } else {
        Err(DropReason::NotFinite)
    }
}

fn finite_all<const N: usize>(xs: [f32; N]) -> Result<[f64; N], DropReason> {
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(xs) {
        *o = finite(x)?;
    }
    Ok(out)
}

fn finite3(x: f32, y: f32, z: f32) -> Result<Vector3<f64>, DropReason> {
    let [x, y, z] = finite_all([x, y, z])?;
    Ok(Vector3::new(x, y, z))
}

fn in_range(x: f64, (lo, hi): (f64, f64)) -> Result<f64, DropReason> {
    if (lo..=hi).contains(&x) {
        Ok(x)
    } else {
        Err(DropReason::OutOfRange)
    }
}

/// A wire quaternion `[w, x, y, z]`, checked for finiteness and a norm near 1, normalised.
fn unit_quaternion(q: [f32; 4]) -> Result<UnitQuaternion<f64>, DropReason> {
    let [w, x, y, z] = finite_all(q)?;
    let q = Quaternion::new(w, x, y, z);
    in_range(q.norm(), QUATERNION_NORM_RANGE)?;
    Ok(UnitQuaternion::from_quaternion(q))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use mavlink::MavHeader;

    const HDR: MavHeader = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 9,
    };
    const SRC: Source = Source::new(1, 1);

    fn std(m: apm::MavMessage) -> Result<Event, DropReason> {
        decode(&HDR, &Msg::Std(m))
    }

    fn rssi(rssi_dbm: f32, noise_dbm: f32) -> Msg {
        Msg::Rv(radiovis::MavMessage::RADIOVIS_RSSI(
            radiovis::RADIOVIS_RSSI_DATA {
                time_usec: 123,
                rssi_dbm,
                noise_dbm,
                beacon_id: 7,
                receiver_id: 1,
            },
        ))
    }

    fn detection(detected: u8, u: f32, v: f32, confidence: f32) -> Msg {
        Msg::Rv(radiovis::MavMessage::RADIOVIS_DETECTION(
            radiovis::RADIOVIS_DETECTION_DATA {
                time_usec: 456,
                frame_seq: 42,
                detected,
                u,
                v,
                confidence,
                class_id: 3,
            },
        ))
    }

    fn gimbal_status(q: [f32; 4], flags: u16) -> apm::MavMessage {
        apm::MavMessage::GIMBAL_DEVICE_ATTITUDE_STATUS(apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA {
            time_boot_ms: 1000,
            q,
            flags: apm::GimbalDeviceFlags::from_bits_retain(flags),
            angular_velocity_x: f32::NAN,
            ..apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA::DEFAULT
        })
    }

    #[test]
    fn heartbeat_fields() {
        let hb = apm::HEARTBEAT_DATA {
            custom_mode: 4,
            mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
                | apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            system_status: apm::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        };
        assert_eq!(
            std(apm::MavMessage::HEARTBEAT(hb.clone())),
            Ok(Event::Heartbeat {
                src: SRC,
                autopilot: Some(AutopilotKind::ArduPilot),
                mav_type: 2,
                custom_mode: 4,
                armed: true,
                system_status: 4,
            })
        );
        let px4 = apm::HEARTBEAT_DATA {
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_PX4,
            base_mode: apm::MavModeFlag::empty(),
            custom_mode: 6 << 16,
            ..hb.clone()
        };
        match std(apm::MavMessage::HEARTBEAT(px4)) {
            Ok(Event::Heartbeat {
                autopilot: Some(AutopilotKind::Px4),
                armed: false,
                custom_mode,
                ..
            }) => assert_eq!(custom_mode, 6 << 16),
            other => panic!("{other:?}"),
        }
        let gimbal = apm::HEARTBEAT_DATA {
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
            mavtype: apm::MavType::MAV_TYPE_GIMBAL,
            ..hb
        };
        match std(apm::MavMessage::HEARTBEAT(gimbal)) {
            Ok(Event::Heartbeat {
                autopilot: None,
                mav_type: 26,
                ..
            }) => {}
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn sysid_above_255_is_unknown_source() {
        let hdr = MavHeader {
            system_id: 300,
            ..HDR
        };
        assert_eq!(
            decode(&hdr, &rssi(-60.0, f32::NAN)),
            Err(DropReason::UnknownSource)
        );
    }

    #[test]
    fn local_position_and_attitude() {
        let lp = apm::LOCAL_POSITION_NED_DATA {
            time_boot_ms: 77,
            x: 1.5,
            y: -2.0,
            z: -10.0,
            vx: 0.5,
            vy: 0.0,
            vz: -0.25,
        };
        assert_eq!(
            std(apm::MavMessage::LOCAL_POSITION_NED(lp.clone())),
            Ok(Event::LocalPosition {
                src: SRC,
                time_boot_ms: 77,
                position_ned_m: Vector3::new(1.5, -2.0, -10.0),
                velocity_ned_mps: Vector3::new(0.5, 0.0, -0.25),
            })
        );
        let bad = apm::LOCAL_POSITION_NED_DATA { vz: f32::NAN, ..lp };
        assert_eq!(
            std(apm::MavMessage::LOCAL_POSITION_NED(bad)),
            Err(DropReason::NotFinite)
        );
        let att = apm::ATTITUDE_DATA {
            time_boot_ms: 5,
            roll: 0.1,
            pitch: -0.2,
            yaw: f32::INFINITY,
            ..apm::ATTITUDE_DATA::DEFAULT
        };
        assert_eq!(
            std(apm::MavMessage::ATTITUDE(att.clone())),
            Err(DropReason::NotFinite)
        );
        let att = apm::ATTITUDE_DATA { yaw: 3.0, ..att };
        match std(apm::MavMessage::ATTITUDE(att)) {
            Ok(Event::Attitude { rpy_rad, .. }) => {
                assert_relative_eq!(rpy_rad, Vector3::new(0.1f32 as f64, -0.2f32 as f64, 3.0))
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn global_position_units_and_range() {
        let gp = apm::GLOBAL_POSITION_INT_DATA {
            time_boot_ms: 10,
            lat: 455_000_000,
            lon: 118_000_000,
            alt: 50_000,
            relative_alt: 10_250,
            ..apm::GLOBAL_POSITION_INT_DATA::DEFAULT
        };
        match std(apm::MavMessage::GLOBAL_POSITION_INT(gp.clone())) {
            Ok(Event::GlobalPosition {
                lat_deg,
                lon_deg,
                relative_alt_m,
                alt_amsl_m,
                time_boot_ms: 10,
                ..
            }) => {
                assert_relative_eq!(lat_deg, 45.5, epsilon = 1e-9);
                assert_relative_eq!(lon_deg, 11.8, epsilon = 1e-9);
                assert_relative_eq!(relative_alt_m, 10.25, epsilon = 1e-12);
                assert_relative_eq!(alt_amsl_m, 50.0, epsilon = 1e-12);
            }
            other => panic!("{other:?}"),
        }
        let bad = apm::GLOBAL_POSITION_INT_DATA {
            lat: 910_000_000,
            ..gp
        };
        assert_eq!(
            std(apm::MavMessage::GLOBAL_POSITION_INT(bad)),
            Err(DropReason::OutOfRange)
        );
    }

    #[test]
    fn gimbal_attitude_frames_and_quaternion_checks() {
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let q = [h, 0.0, -h, 0.0]; // pitch -90 deg
        for (flags, earth) in [
            (0u16, false),
            (16, true),       // YAW_LOCK, legacy
            (64, true),       // YAW_IN_EARTH_FRAME
            (32, false),      // YAW_IN_VEHICLE_FRAME
            (16 | 32, false), // explicit vehicle frame wins over YAW_LOCK
            (32 | 64, false), // and over YAW_IN_EARTH_FRAME (types.rs)
            (12, false),      // ROLL_LOCK | PITCH_LOCK (ArduPilot's device status)
        ] {
            match std(gimbal_status(q, flags)) {
                Ok(Event::GimbalAttitude {
                    q: got,
                    earth_frame,
                    time_boot_ms: 1000,
                    ..
                }) => {
                    assert_eq!(earth_frame, earth, "flags {flags}");
                    // Pitch -90 deg: the body x axis points down (Euler angles are
                    // ill-conditioned there).
                    assert_relative_eq!(got * Vector3::x(), Vector3::z(), epsilon = 1e-6);
                }
                other => panic!("{other:?}"),
            }
        }
        assert_eq!(
            std(gimbal_status([1.0, f32::NAN, 0.0, 0.0], 0)),
            Err(DropReason::NotFinite)
        );
        assert_eq!(
            std(gimbal_status([0.0, 0.0, 0.0, 0.0], 0)),
            Err(DropReason::OutOfRange)
        );
        assert_eq!(
            std(gimbal_status([1.2, 0.0, 0.0, 0.0], 0)),
            Err(DropReason::OutOfRange)
        );
        // Slightly off unit (float rounding on the sender): accepted and normalised.
        match std(gimbal_status([1.05, 0.0, 0.0, 0.0], 0)) {
            Ok(Event::GimbalAttitude { q, .. }) => {
                assert_relative_eq!(q.quaternion().norm(), 1.0)
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn gimbal_limits() {
        let info = apm::GIMBAL_MANAGER_INFORMATION_DATA {
            pitch_min: -1.5,
            pitch_max: 0.5,
            yaw_min: -3.0,
            yaw_max: 3.0,
            ..apm::GIMBAL_MANAGER_INFORMATION_DATA::DEFAULT
        };
        assert_eq!(
            std(apm::MavMessage::GIMBAL_MANAGER_INFORMATION(info.clone())),
            Ok(Event::GimbalLimits {
                src: SRC,
                pitch_min_rad: -1.5,
                pitch_max_rad: 0.5,
                yaw_min_rad: -3.0,
                yaw_max_rad: 3.0,
            })
        );
        let swapped = apm::GIMBAL_MANAGER_INFORMATION_DATA {
            pitch_min: 0.6,
            ..info.clone()
        };
        assert_eq!(
            std(apm::MavMessage::GIMBAL_MANAGER_INFORMATION(swapped)),
            Err(DropReason::OutOfRange)
        );
        let nan = apm::GIMBAL_MANAGER_INFORMATION_DATA {
            yaw_max: f32::NAN,
            ..info
        };
        assert_eq!(
            std(apm::MavMessage::GIMBAL_MANAGER_INFORMATION(nan)),
            Err(DropReason::NotFinite)
        );
    }

    #[test]
    fn command_ack_and_battery() {
        let ack = apm::COMMAND_ACK_DATA {
            command: apm::MavCmd::MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
            result: apm::MavResult::MAV_RESULT_DENIED,
            ..apm::COMMAND_ACK_DATA::DEFAULT
        };
        assert_eq!(
            std(apm::MavMessage::COMMAND_ACK(ack)),
            Ok(Event::CommandAck {
                src: SRC,
                command: 1001,
                result: 2,
            })
        );
        for (wire, want) in [
            (-1i8, Ok(None)),
            (0, Ok(Some(0.0))),
            (87, Ok(Some(87.0))),
            (100, Ok(Some(100.0))),
            (101, Err(DropReason::OutOfRange)),
            (-5, Err(DropReason::OutOfRange)),
        ] {
            let b = apm::BATTERY_STATUS_DATA {
                battery_remaining: wire,
                ..apm::BATTERY_STATUS_DATA::DEFAULT
            };
            let got = std(apm::MavMessage::BATTERY_STATUS(b)).map(|e| match e {
                Event::Battery { remaining_pct, .. } => remaining_pct,
                other => panic!("{other:?}"),
            });
            assert_eq!(got, want, "battery_remaining {wire}");
        }
    }

    #[test]
    fn rssi_validation() {
        assert_eq!(
            decode(&HDR, &rssi(-71.5, -98.25)),
            Ok(Event::Rssi {
                src: SRC,
                time_usec: 123,
                rssi_dbm: -71.5,
                noise_dbm: Some(-98.25),
                beacon_id: 7,
                receiver_id: 1,
            })
        );
        match decode(&HDR, &rssi(-150.0, f32::NAN)) {
            Ok(Event::Rssi {
                noise_dbm: None,
                rssi_dbm,
                ..
            }) => assert_eq!(rssi_dbm, -150.0),
            other => panic!("{other:?}"),
        }
        assert!(decode(&HDR, &rssi(0.0, f32::NAN)).is_ok());
        for (r, n, want) in [
            (f32::NAN, f32::NAN, DropReason::NotFinite),
            (f32::NEG_INFINITY, f32::NAN, DropReason::NotFinite),
            (-60.0, f32::INFINITY, DropReason::NotFinite),
            (0.5, f32::NAN, DropReason::OutOfRange),
            (-150.5, f32::NAN, DropReason::OutOfRange),
            (-60.0, 3.0, DropReason::OutOfRange),
        ] {
            assert_eq!(decode(&HDR, &rssi(r, n)), Err(want), "{r} {n}");
        }
    }

    #[test]
    fn tracking_image_status_is_a_detection() {
        use apm::{CameraTrackingMode as Mode, CameraTrackingStatusFlags as Flags};
        let msg = |status: Flags, mode: Mode, point: [f32; 2], rect: [f32; 4]| {
            std(apm::MavMessage::CAMERA_TRACKING_IMAGE_STATUS(
                apm::CAMERA_TRACKING_IMAGE_STATUS_DATA {
                    tracking_status: status,
                    tracking_mode: mode,
                    point_x: point[0],
                    point_y: point[1],
                    rec_top_x: rect[0],
                    rec_top_y: rect[1],
                    rec_bottom_x: rect[2],
                    rec_bottom_y: rect[3],
                    ..Default::default()
                },
            ))
        };
        let nan2 = [f32::NAN; 2];
        let nan4 = [f32::NAN; 4];
        let active = Flags::CAMERA_TRACKING_STATUS_FLAGS_ACTIVE;
        let (point, rect) = (
            Mode::CAMERA_TRACKING_MODE_POINT,
            Mode::CAMERA_TRACKING_MODE_RECTANGLE,
        );
        let hit = |e: Result<Event, DropReason>| match e {
            Ok(Event::TrackingImage { src, detection }) => {
                assert_eq!(src, SRC);
                detection
            }
            other => panic!("{other:?}"),
        };
        assert_eq!(
            hit(msg(active, point, [0.25, 0.75], nan4)),
            Some((0.25, 0.75))
        );
        // A rectangle's centre.
        assert_eq!(
            hit(msg(active, rect, nan2, [0.5, 0.25, 0.75, 0.5])),
            Some((0.625, 0.375))
        );
        // Idle: no target in view.
        let idle = Flags::CAMERA_TRACKING_STATUS_FLAGS_IDLE;
        assert_eq!(
            hit(msg(idle, Mode::CAMERA_TRACKING_MODE_NONE, nan2, nan4)),
            None
        );
        for (status, mode, p, r, want) in [
            (
                Flags::CAMERA_TRACKING_STATUS_FLAGS_ERROR,
                point,
                [0.5, 0.5],
                nan4,
                DropReason::Unused,
            ),
            (
                active | Flags::CAMERA_TRACKING_STATUS_FLAGS_COASTING,
                point,
                [0.5, 0.5],
                nan4,
                DropReason::Unused,
            ),
            (
                active,
                Mode::CAMERA_TRACKING_MODE_NONE,
                nan2,
                nan4,
                DropReason::Unused,
            ),
            (active, point, nan2, nan4, DropReason::NotFinite),
            (active, point, [1.5, 0.5], nan4, DropReason::OutOfRange),
            (
                active,
                rect,
                nan2,
                [0.5, 0.25, f32::NAN, 0.5],
                DropReason::NotFinite,
            ),
            (
                active,
                rect,
                nan2,
                [0.5, -0.25, 0.75, 0.5],
                DropReason::OutOfRange,
            ),
        ] {
            assert_eq!(msg(status, mode, p, r), Err(want), "{status:?} {mode:?}");
        }
    }

    #[test]
    fn detection_validation() {
        assert_eq!(
            decode(&HDR, &detection(1, 0.625, 0.375, 0.875)),
            Ok(Event::Detection {
                src: SRC,
                time_usec: 456,
                frame_seq: 42,
                detection: Some((0.625, 0.375)),
                confidence: 0.875,
                class_id: 3,
            })
        );
        // Not detected: u, v are NaN on the wire and ignored.
        match decode(&HDR, &detection(0, f32::NAN, f32::NAN, 0.0)) {
            Ok(Event::Detection {
                detection: None,
                frame_seq: 42,
                ..
            }) => {}
            other => panic!("{other:?}"),
        }
        // Edges are inside.
        assert!(decode(&HDR, &detection(1, 0.0, 1.0, 1.0)).is_ok());
        for (det, u, v, c, want) in [
            (1, f32::NAN, 0.5, 0.5, DropReason::NotFinite),
            (1, 0.5, f32::INFINITY, 0.5, DropReason::NotFinite),
            (1, 1.01, 0.5, 0.5, DropReason::OutOfRange),
            (1, 0.5, -0.01, 0.5, DropReason::OutOfRange),
            (2, 0.5, 0.5, 0.5, DropReason::OutOfRange),
            (0, f32::NAN, f32::NAN, f32::NAN, DropReason::NotFinite),
            (1, 0.5, 0.5, 1.5, DropReason::OutOfRange),
        ] {
            assert_eq!(
                decode(&HDR, &detection(det, u, v, c)),
                Err(want),
                "{det} {u} {v} {c}"
            );
        }
    }

    #[test]
    fn readiness_landed_state_params_and_gimbal_control() {
        use apm::MavSysStatusSensor as B;
        let sys = |present: B, health: B| {
            std(apm::MavMessage::SYS_STATUS(apm::SYS_STATUS_DATA {
                onboard_control_sensors_present: present,
                onboard_control_sensors_enabled: present,
                onboard_control_sensors_health: health,
                ..apm::SYS_STATUS_DATA::DEFAULT
            }))
        };
        let prearm = B::MAV_SYS_STATUS_PREARM_CHECK;
        let gps = B::MAV_SYS_STATUS_SENSOR_GPS;
        let ok = |e: Result<Event, DropReason>| match e {
            Ok(Event::SysStatus { prearm_ok, .. }) => prearm_ok,
            other => panic!("{other:?}"),
        };
        assert_eq!(ok(sys(gps | prearm, gps | prearm)), Some(true));
        assert_eq!(ok(sys(gps | prearm, gps)), Some(false));
        assert_eq!(ok(sys(gps, gps)), None, "not reported");
        for (wire, want) in [
            (
                apm::MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                LandedState::OnGround,
            ),
            (
                apm::MavLandedState::MAV_LANDED_STATE_IN_AIR,
                LandedState::InAir,
            ),
            (
                apm::MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                LandedState::Takeoff,
            ),
            (
                apm::MavLandedState::MAV_LANDED_STATE_LANDING,
                LandedState::Landing,
            ),
            (
                apm::MavLandedState::MAV_LANDED_STATE_UNDEFINED,
                LandedState::Undefined,
            ),
        ] {
            let got = std(apm::MavMessage::EXTENDED_SYS_STATE(
                apm::EXTENDED_SYS_STATE_DATA {
                    landed_state: wire,
                    ..apm::EXTENDED_SYS_STATE_DATA::DEFAULT
                },
            ));
            assert!(
                matches!(got, Ok(Event::ExtendedState { landed, .. }) if landed == want),
                "{got:?}"
            );
        }
        use apm::EkfStatusFlags as F;
        let ekf = |flags: F| match std(apm::MavMessage::EKF_STATUS_REPORT(
            apm::EKF_STATUS_REPORT_DATA {
                flags,
                ..apm::EKF_STATUS_REPORT_DATA::DEFAULT
            },
        )) {
            Ok(Event::EkfStatus {
                horizontal_position_ok,
                ..
            }) => horizontal_position_ok,
            other => panic!("{other:?}"),
        };
        let good = F::EKF_ATTITUDE | F::EKF_POS_HORIZ_ABS | F::EKF_PRED_POS_HORIZ_ABS;
        assert!(ekf(good));
        assert!(
            !ekf(F::EKF_ATTITUDE | F::EKF_POS_HORIZ_ABS),
            "not predicted"
        );
        assert!(!ekf(good | F::EKF_GPS_GLITCHING));
        let param = |name: &str| {
            std(apm::MavMessage::PARAM_VALUE(apm::PARAM_VALUE_DATA {
                param_value: 1000.0,
                param_count: 10,
                param_index: 3,
                param_id: name.into(),
                param_type: apm::MavParamType::MAV_PARAM_TYPE_REAL32,
            }))
        };
        match param("WPNAV_SPEED") {
            Ok(Event::ParamValue {
                name,
                value,
                param_type,
                ..
            }) => {
                assert_eq!(name, "WPNAV_SPEED");
                assert_eq!(value, 1000.0);
                assert_eq!(param_type, 9);
            }
            other => panic!("{other:?}"),
        }
        // All 16 bytes used (no NUL) is a valid name; an empty or non-ASCII one is not.
        assert!(matches!(
            param("ABCDEFGHIJKLMNOP"),
            Ok(Event::ParamValue { name, .. }) if name == "ABCDEFGHIJKLMNOP"
        ));
        assert_eq!(param(""), Err(DropReason::OutOfRange));
        let status = std(apm::MavMessage::GIMBAL_MANAGER_STATUS(
            apm::GIMBAL_MANAGER_STATUS_DATA {
                gimbal_device_id: 154,
                primary_control_sysid: 255,
                primary_control_compid: 190,
                ..apm::GIMBAL_MANAGER_STATUS_DATA::DEFAULT
            },
        ));
        assert!(matches!(
            status,
            Ok(Event::GimbalManagerStatus {
                gimbal_device_id: 154,
                primary: Source {
                    system: 255,
                    component: 190
                },
                ..
            })
        ));
    }

    #[test]
    fn unused_messages() {
        assert_eq!(
            std(apm::MavMessage::VFR_HUD(apm::VFR_HUD_DATA::DEFAULT)),
            Err(DropReason::Unused)
        );
        let est = Msg::Rv(radiovis::MavMessage::RADIOVIS_ESTIMATE(
            radiovis::RADIOVIS_ESTIMATE_DATA::DEFAULT,
        ));
        assert_eq!(decode(&HDR, &est), Err(DropReason::Unused));
    }

    #[test]
    fn nonfinite_in_ignored_fields_is_reported_not_dropped() {
        // ArduPilot's and PX4's gimbal devices send NaN angular velocities: decoded, flagged.
        let nan_rates = Msg::Std(gimbal_status([1.0, 0.0, 0.0, 0.0], 0));
        assert!(decode(&HDR, &nan_rates).is_ok());
        assert!(has_nonfinite_ignored(&nan_rates));
        let clean = Msg::Std(apm::MavMessage::GIMBAL_DEVICE_ATTITUDE_STATUS(
            apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA {
                q: [1.0, 0.0, 0.0, 0.0],
                ..apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA::DEFAULT
            },
        ));
        assert!(!has_nonfinite_ignored(&clean));

        let att = |yawspeed: f32| {
            Msg::Std(apm::MavMessage::ATTITUDE(apm::ATTITUDE_DATA {
                yawspeed,
                ..apm::ATTITUDE_DATA::DEFAULT
            }))
        };
        assert!(has_nonfinite_ignored(&att(f32::INFINITY)));
        assert!(decode(&HDR, &att(f32::INFINITY)).is_ok());
        assert!(!has_nonfinite_ignored(&att(0.5)));

        let limits = Msg::Std(apm::MavMessage::GIMBAL_MANAGER_INFORMATION(
            apm::GIMBAL_MANAGER_INFORMATION_DATA {
                roll_min: f32::NAN,
                ..apm::GIMBAL_MANAGER_INFORMATION_DATA::DEFAULT
            },
        ));
        assert!(decode(&HDR, &limits).is_ok());
        assert!(has_nonfinite_ignored(&limits));

        let ekf = Msg::Std(apm::MavMessage::EKF_STATUS_REPORT(
            apm::EKF_STATUS_REPORT_DATA {
                compass_variance: f32::NAN,
                ..apm::EKF_STATUS_REPORT_DATA::DEFAULT
            },
        ));
        assert!(has_nonfinite_ignored(&ekf));

        // No detection: u and v are ignored; with a detection they are checked (and rejected).
        let miss = detection(0, f32::NAN, f32::NAN, 0.2);
        assert!(decode(&HDR, &miss).is_ok());
        assert!(has_nonfinite_ignored(&miss));
        let hit = detection(1, f32::NAN, 0.5, 0.9);
        assert_eq!(decode(&HDR, &hit), Err(DropReason::NotFinite));
        assert!(!has_nonfinite_ignored(&hit));

        // Used floats are not "ignored": NaN noise is "unknown", a NaN position is rejected.
        assert!(!has_nonfinite_ignored(&rssi(-60.0, f32::NAN)));
        let pos = Msg::Std(apm::MavMessage::LOCAL_POSITION_NED(
            apm::LOCAL_POSITION_NED_DATA {
                x: f32::NAN,
                ..apm::LOCAL_POSITION_NED_DATA::DEFAULT
            },
        ));
        assert!(!has_nonfinite_ignored(&pos));
        assert_eq!(decode(&HDR, &pos), Err(DropReason::NotFinite));
    }
}
