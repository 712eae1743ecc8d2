//! Builders of the messages the SITL sends. Every field is set explicitly: the generated
//! `*_DATA::DEFAULT` constants set bitflag fields to their first flag, not to empty.

use nalgebra::{UnitQuaternion, Vector3};
use radiovis::mavlink::dialect::{apm, radiovis as rv, Msg};
use radiovis::mavlink::encode::encode;
use radiovis::mavlink::types::{Command, Source};

use super::gimbal::GimbalLimits;

/// HEARTBEAT.
pub fn heartbeat(
    mavtype: apm::MavType,
    autopilot: apm::MavAutopilot,
    custom_mode: u32,
    armed: bool,
    system_status: apm::MavState,
) -> Msg {
    let mut base_mode = apm::MavModeFlag::empty();
    if autopilot != apm::MavAutopilot::MAV_AUTOPILOT_INVALID {
        base_mode |= apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    }
    if armed {
        base_mode |= apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode,
        mavtype,
        autopilot,
        base_mode,
        system_status,
        mavlink_version: 3,
    })
    .into()
}

/// COMMAND_ACK addressed to the command's sender.
pub fn command_ack(command: apm::MavCmd, result: apm::MavResult, to: Source) -> Msg {
    apm::MavMessage::COMMAND_ACK(apm::COMMAND_ACK_DATA {
        command,
        result,
        progress: 0,
        result_param2: 0,
        target_system: to.system,
        target_component: to.component,
    })
    .into()
}

/// STATUSTEXT.
pub fn status_text(severity: u8, text: &str) -> Msg {
    encode(
        &Command::StatusText {
            severity,
            text: text.to_string(),
        },
        Source {
            system: 0,
            component: 0,
        },
    )
}

/// MAV_CMD_SET_MESSAGE_INTERVAL to `target`.
pub fn set_message_interval(message_id: u32, interval_us: i32, target: Source) -> Msg {
    encode(
        &Command::SetMessageInterval {
            message_id,
            interval_us,
        },
        target,
    )
}

/// LOCAL_POSITION_NED.
pub fn local_position(time_boot_ms: u32, p: Vector3<f64>, v: Vector3<f64>) -> Msg {
    apm::MavMessage::LOCAL_POSITION_NED(apm::LOCAL_POSITION_NED_DATA {
        time_boot_ms,
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        vx: v.x as f32,
        vy: v.y as f32,
        vz: v.z as f32,
    })
    .into()
}

/// ATTITUDE.
pub fn attitude(time_boot_ms: u32, rpy: Vector3<f64>, yaw_rate: f64) -> Msg {
    apm::MavMessage::ATTITUDE(apm::ATTITUDE_DATA {
        time_boot_ms,
        roll: rpy.x as f32,
        pitch: rpy.y as f32,
        yaw: rpy.z as f32,
        rollspeed: 0.0,
        pitchspeed: 0.0,
        yawspeed: yaw_rate as f32,
    })
    .into()
}

/// Flat-earth latitude/longitude of a local NED offset from home, degrees.
pub fn ned_to_lat_lon(home_lat_deg: f64, home_lon_deg: f64, n_m: f64, e_m: f64) -> (f64, f64) {
    const R_EARTH_M: f64 = 6_378_137.0;
    let lat = home_lat_deg + (n_m / R_EARTH_M).to_degrees();
    let lon = home_lon_deg + (e_m / (R_EARTH_M * home_lat_deg.to_radians().cos())).to_degrees();
    (lat, lon)
}

/// GLOBAL_POSITION_INT around home.
pub fn global_position(
    time_boot_ms: u32,
    home: (f64, f64, f64),
    p: Vector3<f64>,
    v: Vector3<f64>,
    yaw_rad: f64,
) -> Msg {
    let (lat, lon) = ned_to_lat_lon(home.0, home.1, p.x, p.y);
    let hdg = yaw_rad.to_degrees().rem_euclid(360.0);
    let cm = |x: f64| (x * 100.0).round().clamp(-32767.0, 32767.0) as i16;
    apm::MavMessage::GLOBAL_POSITION_INT(apm::GLOBAL_POSITION_INT_DATA {
        time_boot_ms,
        lat: (lat * 1e7).round() as i32,
        lon: (lon * 1e7).round() as i32,
        alt: ((home.2 - p.z) * 1000.0).round() as i32,
        relative_alt: (-p.z * 1000.0).round() as i32,
        vx: cm(v.x),
        vy: cm(v.y),
        vz: cm(v.z),
        hdg: ((hdg * 100.0).round() as u16).min(35999),
    })
    .into()
}

/// BATTERY_STATUS.
pub fn battery(remaining_pct: f64, voltage_v: f64, current_a: f64, consumed_mah: f64) -> Msg {
    let mut voltages = [u16::MAX; 10];
    voltages[0] = (voltage_v * 1000.0).round().clamp(0.0, 65534.0) as u16;
    let charge_state = if remaining_pct > 30.0 {
        apm::MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_OK
    } else if remaining_pct > 15.0 {
        apm::MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_LOW
    } else {
        apm::MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_CRITICAL
    };
    apm::MavMessage::BATTERY_STATUS(apm::BATTERY_STATUS_DATA {
        current_consumed: consumed_mah.round() as i32,
        energy_consumed: -1,
        temperature: i16::MAX,
        voltages,
        current_battery: (current_a * 100.0).round() as i16,
        id: 0,
        battery_function: apm::MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
        mavtype: apm::MavBatteryType::MAV_BATTERY_TYPE_LIPO,
        battery_remaining: remaining_pct.round().clamp(0.0, 100.0) as i8,
        time_remaining: 0,
        charge_state,
        voltages_ext: [0; 4],
        mode: apm::MavBatteryMode::MAV_BATTERY_MODE_UNKNOWN,
        fault_bitmask: apm::MavBatteryFault::empty(),
    })
    .into()
}

fn wxyz(q: &UnitQuaternion<f64>) -> [f32; 4] {
    [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
}

/// GIMBAL_DEVICE_ATTITUDE_STATUS from the device: `q` in the earth frame (yaw relative to
/// north, flag YAW_IN_EARTH_FRAME) or relative to the vehicle heading (YAW_IN_VEHICLE_FRAME).
pub fn gimbal_device_attitude_status(
    time_boot_ms: u32,
    q: &UnitQuaternion<f64>,
    earth_frame: bool,
    yaw_locked: bool,
    rates_rps: (f64, f64),
    vehicle_yaw_rad: f64,
) -> Msg {
    use apm::GimbalDeviceFlags as F;
    let mut flags = F::GIMBAL_DEVICE_FLAGS_ROLL_LOCK | F::GIMBAL_DEVICE_FLAGS_PITCH_LOCK;
    flags |= if earth_frame {
        F::GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
    } else {
        F::GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME
    };
    if yaw_locked {
        flags |= F::GIMBAL_DEVICE_FLAGS_YAW_LOCK;
    }
    apm::MavMessage::GIMBAL_DEVICE_ATTITUDE_STATUS(apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA {
        time_boot_ms,
        q: wxyz(q),
        angular_velocity_x: 0.0,
        angular_velocity_y: rates_rps.0 as f32,
        angular_velocity_z: rates_rps.1 as f32,
        failure_flags: apm::GimbalDeviceErrorFlags::empty(),
        flags,
        target_system: 0,
        target_component: 0,
        delta_yaw: vehicle_yaw_rad as f32,
        delta_yaw_velocity: f32::NAN,
        gimbal_device_id: 0,
    })
    .into()
}

/// What the simulated pitch/yaw gimbal can do (infinite yaw if its yaw range is a full turn).
fn device_capabilities(l: &GimbalLimits) -> apm::GimbalDeviceCapFlagsU16 {
    use apm::GimbalDeviceCapFlagsU16 as C16;
    let mut cap = C16::GIMBAL_DEVICE_CAP_FLAGS_HAS_NEUTRAL
        | C16::GIMBAL_DEVICE_CAP_FLAGS_HAS_ROLL_LOCK
        | C16::GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_AXIS
        | C16::GIMBAL_DEVICE_CAP_FLAGS_HAS_PITCH_LOCK
        | C16::GIMBAL_DEVICE_CAP_FLAGS_HAS_YAW_AXIS
        | C16::GIMBAL_DEVICE_CAP_FLAGS_HAS_YAW_FOLLOW
        | C16::GIMBAL_DEVICE_CAP_FLAGS_HAS_YAW_LOCK
        | C16::GIMBAL_DEVICE_CAP_FLAGS_SUPPORTS_YAW_IN_EARTH_FRAME;
    if l.continuous_yaw() {
        cap |= C16::GIMBAL_DEVICE_CAP_FLAGS_SUPPORTS_INFINITE_YAW;
    }
    cap
}

/// GIMBAL_DEVICE_INFORMATION (the answer to MAV_CMD_REQUEST_MESSAGE(283)).
pub fn gimbal_device_information(time_boot_ms: u32, l: &GimbalLimits) -> Msg {
    use apm::GimbalDeviceCapFlags as C;
    let cap16 = device_capabilities(l);
    apm::MavMessage::GIMBAL_DEVICE_INFORMATION(apm::GIMBAL_DEVICE_INFORMATION_DATA {
        uid: 0x5256_5349_544c_0001,
        time_boot_ms,
        firmware_version: 1,
        hardware_version: 1,
        roll_min: 0.0,
        roll_max: 0.0,
        pitch_min: l.pitch_min_rad as f32,
        pitch_max: l.pitch_max_rad as f32,
        yaw_min: l.yaw_min_rad as f32,
        yaw_max: l.yaw_max_rad as f32,
        cap_flags: cap16,
        custom_cap_flags: 0,
        vendor_name: "radiovis".into(),
        model_name: "sitl pitch-yaw gimbal".into(),
        custom_name: "".into(),
        gimbal_device_id: 0,
        cap_flags2: C::from_bits_truncate(u32::from(cap16.bits())),
    })
    .into()
}

/// GIMBAL_MANAGER_INFORMATION from the autopilot.
pub fn gimbal_manager_information(time_boot_ms: u32, l: &GimbalLimits, device_id: u8) -> Msg {
    // The manager's capability bits are the device's (common.xml).
    let cap =
        apm::GimbalManagerCapFlags::from_bits_truncate(u32::from(device_capabilities(l).bits()));
    apm::MavMessage::GIMBAL_MANAGER_INFORMATION(apm::GIMBAL_MANAGER_INFORMATION_DATA {
        time_boot_ms,
        cap_flags: cap,
        roll_min: 0.0,
        roll_max: 0.0,
        pitch_min: l.pitch_min_rad as f32,
        pitch_max: l.pitch_max_rad as f32,
        yaw_min: l.yaw_min_rad as f32,
        yaw_max: l.yaw_max_rad as f32,
        gimbal_device_id: device_id,
    })
    .into()
}

/// GIMBAL_MANAGER_STATUS from the autopilot.
pub fn gimbal_manager_status(
    time_boot_ms: u32,
    yaw_locked: bool,
    device_id: u8,
    primary: Option<Source>,
    secondary: Option<Source>,
) -> Msg {
    use apm::GimbalManagerFlags as F;
    let mut flags = F::GIMBAL_MANAGER_FLAGS_ROLL_LOCK | F::GIMBAL_MANAGER_FLAGS_PITCH_LOCK;
    if yaw_locked {
        flags |= F::GIMBAL_MANAGER_FLAGS_YAW_LOCK;
    }
    let ids = |s: Option<Source>| s.map_or((0, 0), |s| (s.system, s.component));
    let (ps, pc) = ids(primary);
    let (ss, sc) = ids(secondary);
    apm::MavMessage::GIMBAL_MANAGER_STATUS(apm::GIMBAL_MANAGER_STATUS_DATA {
        time_boot_ms,
        flags,
        gimbal_device_id: device_id,
        primary_control_sysid: ps,
        primary_control_compid: pc,
        secondary_control_sysid: ss,
        secondary_control_compid: sc,
    })
    .into()
}

/// RADIOVIS_RSSI.
pub fn rssi(time_usec: u64, rssi_dbm: f64, beacon_id: u32, receiver_id: u8) -> Msg {
    rv::MavMessage::RADIOVIS_RSSI(rv::RADIOVIS_RSSI_DATA {
        time_usec,
        rssi_dbm: rssi_dbm as f32,
        noise_dbm: f32::NAN,
        beacon_id,
        receiver_id,
    })
    .into()
}

/// RADIOVIS_DETECTION (u, v NaN when not detected).
pub fn detection(
    time_usec: u64,
    frame_seq: u32,
    uv: Option<(f64, f64)>,
    confidence: f64,
    class_id: u16,
) -> Msg {
    let (detected, u, v) = match uv {
        Some((u, v)) => (1, u as f32, v as f32),
        None => (0, f32::NAN, f32::NAN),
    };
    rv::MavMessage::RADIOVIS_DETECTION(rv::RADIOVIS_DETECTION_DATA {
        time_usec,
        frame_seq,
        detected,
        u,
        v,
        confidence: confidence.clamp(0.0, 1.0) as f32,
        class_id,
    })
    .into()
}

/// A short name of a message for logs (the variant name).
pub fn name(msg: &Msg) -> String {
    let s = format!("{msg:?}");
    let inner = s
        .strip_prefix("Std(")
        .or_else(|| s.strip_prefix("Rv("))
        .unwrap_or(&s);
    inner
        .split(['(', ' ', '{'])
        .next()
        .unwrap_or("?")
        .to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manager_capabilities_are_the_device_capabilities() {
        use apm::GimbalManagerCapFlags as C;
        let l = GimbalLimits::from_section(&crate::sitl::SitlConfig::default().gimbal);
        let Msg::Std(apm::MavMessage::GIMBAL_MANAGER_INFORMATION(d)) =
            gimbal_manager_information(0, &l, 154)
        else {
            panic!("not GIMBAL_MANAGER_INFORMATION");
        };
        // The default gimbal yaws a full turn: infinite yaw.
        let want = C::GIMBAL_MANAGER_CAP_FLAGS_HAS_NEUTRAL
            | C::GIMBAL_MANAGER_CAP_FLAGS_HAS_ROLL_LOCK
            | C::GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_AXIS
            | C::GIMBAL_MANAGER_CAP_FLAGS_HAS_PITCH_LOCK
            | C::GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_AXIS
            | C::GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_FOLLOW
            | C::GIMBAL_MANAGER_CAP_FLAGS_HAS_YAW_LOCK
            | C::GIMBAL_MANAGER_CAP_FLAGS_SUPPORTS_YAW_IN_EARTH_FRAME
            | C::GIMBAL_MANAGER_CAP_FLAGS_SUPPORTS_INFINITE_YAW;
        assert_eq!(d.cap_flags, want);
    }
}
