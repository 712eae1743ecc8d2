//! Builders of the messages the SITL sends. Every field is set explicitly: the generated
//! `*_DATA::DEFAULT` constants set bitflag fields to their first flag, not to empty.

use nalgebra::{UnitQuaternion, Vector3};
use radiovis::mavlink::dialect::{apm, radiovis as rv, Msg};
use radiovis::mavlink::encode::encode;
use radiovis::mavlink::types::{AutopilotKind, Command, Source};

use super::config::HomeSection;
use super::gimbal::GimbalLimits;

/// HEARTBEAT of a component that is no autopilot (gimbal, radio, camera, or a test's GCS):
/// MAV_AUTOPILOT_INVALID, no custom mode, active.
pub fn component_heartbeat(mavtype: apm::MavType) -> Msg {
    heartbeat(
        mavtype,
        apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
        0,
        false,
        apm::MavState::MAV_STATE_ACTIVE,
    )
}

/// HEARTBEAT of the simulated quadrotor's `kind` autopilot.
pub fn autopilot_heartbeat(
    kind: AutopilotKind,
    custom_mode: u32,
    armed: bool,
    system_status: apm::MavState,
) -> Msg {
    heartbeat(
        apm::MavType::MAV_TYPE_QUADROTOR,
        kind.mav(),
        custom_mode,
        armed,
        system_status,
    )
}

/// HEARTBEAT; an autopilot's says its custom mode is set.
fn heartbeat(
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

/// Flat-earth latitude/longitude of a local NED offset from home, degrees (the model the
/// service uses for its map marker).
pub use radiovis::models::geodesy::ned_to_lat_lon;

/// The global position of the local NED point `p` around `home` in MAVLink's integers:
/// latitude and longitude in degE7, altitude above mean sea level in mm.
fn global_int(home: &HomeSection, p: &Vector3<f64>) -> (i32, i32, i32) {
    let (lat, lon) = ned_to_lat_lon(home.lat_deg, home.lon_deg, p.x, p.y);
    (
        (lat * 1e7).round() as i32,
        (lon * 1e7).round() as i32,
        ((home.alt_m - p.z) * 1000.0).round() as i32,
    )
}

/// GLOBAL_POSITION_INT around home.
pub fn global_position(
    time_boot_ms: u32,
    home: &HomeSection,
    p: Vector3<f64>,
    v: Vector3<f64>,
    yaw_rad: f64,
) -> Msg {
    let (lat, lon, alt) = global_int(home, &p);
    let hdg = yaw_rad.to_degrees().rem_euclid(360.0);
    let cm = |x: f64| (x * 100.0).round().clamp(-32767.0, 32767.0) as i16;
    apm::MavMessage::GLOBAL_POSITION_INT(apm::GLOBAL_POSITION_INT_DATA {
        time_boot_ms,
        lat,
        lon,
        alt,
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

/// GIMBAL_DEVICE_ATTITUDE_STATUS: `q` in the earth frame (yaw relative to north, flag
/// YAW_IN_EARTH_FRAME) or relative to the vehicle heading (YAW_IN_VEHICLE_FRAME).
/// `gimbal_device_id` is 0 from a separate gimbal device component and 1..6 from a gimbal
/// manager that re-broadcasts its device (ArduPilot's copy from 1/1 says 1, with `delta_yaw`
/// NaN: `AP_Mount_Backend::send_gimbal_device_attitude_status`).
pub fn gimbal_device_attitude_status(
    time_boot_ms: u32,
    q: &UnitQuaternion<f64>,
    earth_frame: bool,
    yaw_locked: bool,
    rates_rps: (f64, f64),
    delta_yaw_rad: f64,
    gimbal_device_id: u8,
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
        delta_yaw: delta_yaw_rad as f32,
        delta_yaw_velocity: f32::NAN,
        gimbal_device_id,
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
    apm::MavMessage::GIMBAL_DEVICE_INFORMATION(device_information(time_boot_ms, l)).into()
}

fn device_information(time_boot_ms: u32, l: &GimbalLimits) -> apm::GIMBAL_DEVICE_INFORMATION_DATA {
    use apm::GimbalDeviceCapFlags as C;
    let cap16 = device_capabilities(l);
    apm::GIMBAL_DEVICE_INFORMATION_DATA {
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
    }
}

/// GIMBAL_MANAGER_INFORMATION from the autopilot: the device's capabilities and ranges
/// (common.xml: the manager's capability bits are the device's).
pub fn gimbal_manager_information(time_boot_ms: u32, l: &GimbalLimits, device_id: u8) -> Msg {
    let d = device_information(time_boot_ms, l);
    apm::MavMessage::GIMBAL_MANAGER_INFORMATION(apm::GIMBAL_MANAGER_INFORMATION_DATA {
        time_boot_ms,
        cap_flags: apm::GimbalManagerCapFlags::from_bits_truncate(u32::from(d.cap_flags.bits())),
        roll_min: d.roll_min,
        roll_max: d.roll_max,
        pitch_min: d.pitch_min,
        pitch_max: d.pitch_max,
        yaw_min: d.yaw_min,
        yaw_max: d.yaw_max,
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

/// MAV_SYS_STATUS_SENSOR bits the simulated autopilot has: gyro, accelerometer, compass,
/// barometer, GPS, AHRS, motor outputs, battery (ArduPilot's `GCS::update_sensor_status_flags`
/// has these for a SITL copter without RC).
pub fn sensors_present() -> apm::MavSysStatusSensor {
    use apm::MavSysStatusSensor as S;
    S::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | S::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | S::MAV_SYS_STATUS_SENSOR_3D_MAG
        | S::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | S::MAV_SYS_STATUS_SENSOR_GPS
        | S::MAV_SYS_STATUS_AHRS
        | S::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | S::MAV_SYS_STATUS_SENSOR_BATTERY
}

/// SYS_STATUS: every sensor of [`sensors_present`] present, enabled and healthy, except the GPS
/// before its fix; the pre-arm check (MAV_SYS_STATUS_PREARM_CHECK) present and enabled, and
/// healthy when `prearm_ok` (armed, or arming would be accepted).
pub fn sys_status(
    gps_fix: bool,
    prearm_ok: bool,
    voltage_v: f64,
    current_a: f64,
    remaining_pct: f64,
) -> Msg {
    use apm::MavSysStatusSensor as S;
    let present = sensors_present() | S::MAV_SYS_STATUS_PREARM_CHECK;
    let mut health = sensors_present();
    if !gps_fix {
        health.remove(S::MAV_SYS_STATUS_SENSOR_GPS);
    }
    if prearm_ok {
        health |= S::MAV_SYS_STATUS_PREARM_CHECK;
    }
    apm::MavMessage::SYS_STATUS(apm::SYS_STATUS_DATA {
        onboard_control_sensors_present: present,
        onboard_control_sensors_enabled: present,
        onboard_control_sensors_health: health,
        load: 200,
        voltage_battery: (voltage_v * 1000.0).round().clamp(0.0, 65534.0) as u16,
        current_battery: (current_a * 100.0).round().clamp(-1.0, 32767.0) as i16,
        drop_rate_comm: 0,
        errors_comm: 0,
        errors_count1: 0,
        errors_count2: 0,
        errors_count3: 0,
        errors_count4: 0,
        battery_remaining: remaining_pct.round().clamp(0.0, 100.0) as i8,
        onboard_control_sensors_present_extended: apm::MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_enabled_extended: apm::MavSysStatusSensorExtended::empty(),
        onboard_control_sensors_health_extended: apm::MavSysStatusSensorExtended::empty(),
    })
    .into()
}

/// GPS_RAW_INT: a 3D fix with 10 satellites at the vehicle's position, or no fix (and no
/// satellites) before the GPS is ready.
pub fn gps_raw_int(
    time_usec: u64,
    home: &HomeSection,
    p: Vector3<f64>,
    v: Vector3<f64>,
    fix: bool,
) -> Msg {
    let (lat, lon, alt) = if fix { global_int(home, &p) } else { (0, 0, 0) };
    let ground_speed = v.xy().norm();
    let cog = if ground_speed > 0.1 {
        (v.y.atan2(v.x).to_degrees().rem_euclid(360.0) * 100.0).round() as u16 % 36000
    } else {
        0
    };
    apm::MavMessage::GPS_RAW_INT(apm::GPS_RAW_INT_DATA {
        time_usec,
        lat,
        lon,
        alt,
        eph: if fix { 121 } else { u16::MAX },
        epv: if fix { 200 } else { u16::MAX },
        vel: (ground_speed * 100.0).round().min(65534.0) as u16,
        cog,
        fix_type: if fix {
            apm::GpsFixType::GPS_FIX_TYPE_3D_FIX
        } else {
            apm::GpsFixType::GPS_FIX_TYPE_NO_FIX
        },
        satellites_visible: if fix { 10 } else { 0 },
        alt_ellipsoid: 0,
        h_acc: if fix { 300 } else { 0 },
        v_acc: if fix { 500 } else { 0 },
        vel_acc: if fix { 100 } else { 0 },
        hdg_acc: 0,
        yaw: 0,
    })
    .into()
}

/// EKF_STATUS_REPORT (ArduPilot): attitude, velocity and vertical position from boot, a
/// constant-position mode until the EKF uses GPS, then horizontal positions relative and
/// absolute, also predicted (0x33f, the flags of a healthy ArduPilot).
pub fn ekf_status_report(using_gps: bool) -> Msg {
    use apm::EkfStatusFlags as F;
    let mut flags =
        F::EKF_ATTITUDE | F::EKF_VELOCITY_HORIZ | F::EKF_VELOCITY_VERT | F::EKF_POS_VERT_ABS;
    if using_gps {
        flags |= F::EKF_POS_HORIZ_REL
            | F::EKF_POS_HORIZ_ABS
            | F::EKF_PRED_POS_HORIZ_REL
            | F::EKF_PRED_POS_HORIZ_ABS;
    } else {
        flags |= F::EKF_CONST_POS_MODE;
    }
    apm::MavMessage::EKF_STATUS_REPORT(apm::EKF_STATUS_REPORT_DATA {
        velocity_variance: 0.02,
        pos_horiz_variance: if using_gps { 0.01 } else { 0.0 },
        pos_vert_variance: 0.01,
        compass_variance: 0.01,
        terrain_alt_variance: 0.0,
        flags,
        airspeed_variance: 0.0,
    })
    .into()
}

/// EXTENDED_SYS_STATE.
pub fn extended_sys_state(vtol: apm::MavVtolState, landed: apm::MavLandedState) -> Msg {
    apm::MavMessage::EXTENDED_SYS_STATE(apm::EXTENDED_SYS_STATE_DATA {
        vtol_state: vtol,
        landed_state: landed,
    })
    .into()
}

/// HOME_POSITION at the local origin (home), its local position `home_ned_m`.
pub fn home_position(time_usec: u64, home: &HomeSection, home_ned_m: Vector3<f64>) -> Msg {
    let (latitude, longitude, altitude) = global_int(home, &home_ned_m);
    apm::MavMessage::HOME_POSITION(apm::HOME_POSITION_DATA {
        latitude,
        longitude,
        altitude,
        x: home_ned_m.x as f32,
        y: home_ned_m.y as f32,
        z: home_ned_m.z as f32,
        q: [1.0, 0.0, 0.0, 0.0],
        approach_x: 0.0,
        approach_y: 0.0,
        approach_z: 0.0,
        time_usec,
    })
    .into()
}

/// What an AUTOPILOT_VERSION says about one firmware.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VersionInfo {
    /// MAV_PROTOCOL_CAPABILITY bits.
    pub capabilities: apm::MavProtocolCapability,
    /// major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE.
    pub flight_sw_version: u32,
    /// Hardware unique id.
    pub uid: u64,
}

/// AUTOPILOT_VERSION.
pub fn autopilot_version(v: &VersionInfo) -> Msg {
    let mut uid2 = [0u8; 18];
    uid2[..8].copy_from_slice(&v.uid.to_le_bytes());
    apm::MavMessage::AUTOPILOT_VERSION(apm::AUTOPILOT_VERSION_DATA {
        capabilities: v.capabilities,
        uid: v.uid,
        flight_sw_version: v.flight_sw_version,
        middleware_sw_version: v.flight_sw_version,
        os_sw_version: 0,
        board_version: 0,
        vendor_id: 0,
        product_id: 0,
        // The first bytes of a git hash, as the firmwares put theirs here.
        flight_custom_version: *b"radiovis",
        middleware_custom_version: [0; 8],
        os_custom_version: [0; 8],
        uid2,
    })
    .into()
}

/// PARAM_VALUE.
pub fn param_value(
    name: &str,
    value: f32,
    param_type: apm::MavParamType,
    count: usize,
    index: u16,
) -> Msg {
    apm::MavMessage::PARAM_VALUE(apm::PARAM_VALUE_DATA {
        param_value: value,
        param_count: count.min(usize::from(u16::MAX)) as u16,
        param_index: index,
        param_id: name.into(),
        param_type,
    })
    .into()
}

/// MISSION_COUNT of an empty mission (the SITL flies no missions).
pub fn mission_count(to: Source, mission_type: apm::MavMissionType) -> Msg {
    apm::MavMessage::MISSION_COUNT(apm::MISSION_COUNT_DATA {
        count: 0,
        target_system: to.system,
        target_component: to.component,
        mission_type,
        opaque_id: 0,
    })
    .into()
}

/// MAVLink FTP opcode of a NAK.
const FTP_NAK: u8 = 129;
/// MAVLink FTP error: the file does not exist.
const FTP_ERR_FILE_NOT_FOUND: u8 = 10;

/// The NAK "file not found" for a MAVLink FTP request `request` (the SITL has no files; a
/// client such as MAVProxy's parameter download then falls back to PARAM_REQUEST_LIST).
pub fn ftp_nak(to: Source, request: &[u8; 251]) -> Msg {
    let mut payload = [0u8; 251];
    let seq = u16::from_le_bytes([request[0], request[1]]).wrapping_add(1);
    payload[0..2].copy_from_slice(&seq.to_le_bytes());
    payload[2] = request[2]; // session
    payload[3] = FTP_NAK;
    payload[4] = 1; // size: one error byte
    payload[5] = request[3]; // req_opcode
    payload[12] = FTP_ERR_FILE_NOT_FOUND;
    apm::MavMessage::FILE_TRANSFER_PROTOCOL(apm::FILE_TRANSFER_PROTOCOL_DATA {
        target_network: 0,
        target_system: to.system,
        target_component: to.component,
        payload,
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

/// CAMERA_TRACKING_IMAGE_STATUS of a camera with onboard tracking in point mode: active with
/// the tracked point `(u, v)` (normalised), or idle.
pub fn tracking_image(uv: Option<(f64, f64)>) -> Msg {
    use apm::CameraTrackingTargetData as Data;
    use apm::{CameraTrackingMode as Mode, CameraTrackingStatusFlags as Flags};
    let (status, mode, data, x, y) = match uv {
        Some((u, v)) => (
            Flags::CAMERA_TRACKING_STATUS_FLAGS_ACTIVE,
            Mode::CAMERA_TRACKING_MODE_POINT,
            Data::CAMERA_TRACKING_TARGET_DATA_IN_STATUS,
            u as f32,
            v as f32,
        ),
        None => (
            Flags::CAMERA_TRACKING_STATUS_FLAGS_IDLE,
            Mode::CAMERA_TRACKING_MODE_NONE,
            Data::empty(),
            f32::NAN,
            f32::NAN,
        ),
    };
    apm::MavMessage::CAMERA_TRACKING_IMAGE_STATUS(apm::CAMERA_TRACKING_IMAGE_STATUS_DATA {
        tracking_status: status,
        tracking_mode: mode,
        target_data: data,
        point_x: x,
        point_y: y,
        radius: f32::NAN,
        rec_top_x: f32::NAN,
        rec_top_y: f32::NAN,
        rec_bottom_x: f32::NAN,
        rec_bottom_y: f32::NAN,
        camera_device_id: 0,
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
