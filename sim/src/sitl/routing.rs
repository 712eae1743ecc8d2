//! MAVLink routing as ArduPilot does it (`MAVLink_routing::check_and_forward`), for the
//! SITL autopilot between its companion (autopilot) link and its GCS link: every sender heard
//! on a link is a learned route; a frame is forwarded to the other link when it is broadcast
//! (no target system, or 0) or addressed to a system/component learned there, and processed
//! locally when it is for us (or broadcast, or for our system with no route elsewhere).
//! HEARTBEATs go to every other link that is not a known source of that sender. Only ids of
//! the standard dialect are forwarded: ArduPilot drops frames whose id it does not know, so
//! the radiovis messages never cross it. RADIO and RADIO_STATUS are never forwarded.

use std::collections::HashSet;

use radiovis::mavlink::dialect::{apm, Msg};
use radiovis::mavlink::types::Source;

macro_rules! targets_of {
    ($msg:expr; both: $($b:ident),* ; system: $($s:ident),* $(,)?) => {
        match $msg {
            $(apm::MavMessage::$b(d) => (Some(d.target_system), Some(d.target_component)),)*
            $(apm::MavMessage::$s(d) => (Some(d.target_system), None),)*
            apm::MavMessage::MANUAL_CONTROL(d) => (Some(d.target), None),
            _ => (None, None),
        }
    };
}

/// The (target_system, target_component) fields of `msg`, where it has them (every message
/// of the ardupilotmega dialect with a target, as its generated `target_system_id` lists).
#[allow(deprecated)]
pub fn targets(msg: &Msg) -> (Option<u8>, Option<u8>) {
    let Msg::Std(msg) = msg else {
        return (None, None);
    };
    targets_of!(msg;
        both:
        AUTOPILOT_STATE_FOR_GIMBAL_DEVICE, AUTOPILOT_VERSION_REQUEST, CANFD_FRAME,
        CAN_FILTER_MODIFY, CAN_FRAME, COMMAND_ACK, COMMAND_CANCEL, COMMAND_INT, COMMAND_LONG,
        CUBEPILOT_FIRMWARE_UPDATE_RESP, CUBEPILOT_FIRMWARE_UPDATE_START, DEVICE_OP_READ,
        DEVICE_OP_WRITE, DIGICAM_CONFIGURE, DIGICAM_CONTROL, FENCE_FETCH_POINT, FENCE_POINT,
        FILE_TRANSFER_PROTOCOL, GIMBAL_CONTROL, GIMBAL_DEVICE_ATTITUDE_STATUS,
        GIMBAL_DEVICE_SET_ATTITUDE, GIMBAL_MANAGER_SET_ATTITUDE,
        GIMBAL_MANAGER_SET_MANUAL_CONTROL, GIMBAL_MANAGER_SET_PITCHYAW, GIMBAL_REPORT,
        GIMBAL_TORQUE_CMD_REPORT, GLOBAL_POSITION_SENSOR, GOPRO_GET_REQUEST, GOPRO_SET_REQUEST,
        GPS_INJECT_DATA, LED_CONTROL, LOGGING_ACK, LOGGING_DATA, LOGGING_DATA_ACKED, LOG_ERASE,
        LOG_REQUEST_DATA, LOG_REQUEST_END, LOG_REQUEST_LIST, MISSION_ACK, MISSION_CLEAR_ALL,
        MISSION_COUNT, MISSION_ITEM, MISSION_ITEM_INT, MISSION_REQUEST, MISSION_REQUEST_INT,
        MISSION_REQUEST_LIST, MISSION_REQUEST_PARTIAL_LIST, MISSION_SET_CURRENT,
        MISSION_WRITE_PARTIAL_LIST, MOUNT_CONFIGURE, MOUNT_CONTROL, MOUNT_STATUS,
        OPEN_DRONE_ID_AUTHENTICATION, OPEN_DRONE_ID_BASIC_ID, OPEN_DRONE_ID_LOCATION,
        OPEN_DRONE_ID_MESSAGE_PACK, OPEN_DRONE_ID_OPERATOR_ID, OPEN_DRONE_ID_SELF_ID,
        OPEN_DRONE_ID_SYSTEM, OPEN_DRONE_ID_SYSTEM_UPDATE, OSD_PARAM_CONFIG,
        OSD_PARAM_SHOW_CONFIG, PARAM_ERROR, PARAM_EXT_REQUEST_LIST, PARAM_EXT_REQUEST_READ,
        PARAM_EXT_SET, PARAM_MAP_RC, PARAM_REQUEST_LIST, PARAM_REQUEST_READ, PARAM_SET, PING,
        PLAY_TUNE, PLAY_TUNE_V2, RALLY_FETCH_POINT, RALLY_POINT, RC_CHANNELS_OVERRIDE,
        REMOTE_LOG_BLOCK_STATUS, REMOTE_LOG_DATA_BLOCK, REQUEST_DATA_STREAM, REQUEST_EVENT,
        RESPONSE_EVENT_ERROR, SAFETY_SET_ALLOWED_AREA, SECURE_COMMAND, SERIAL_CONTROL,
        SETUP_SIGNING, SET_ACTUATOR_CONTROL_TARGET, SET_ATTITUDE_TARGET, SET_MAG_OFFSETS,
        SET_POSITION_TARGET_GLOBAL_INT, SET_POSITION_TARGET_LOCAL_NED, SUPPORTED_TUNES, TIMESYNC,
        TUNNEL, V2_EXTENSION;
        system:
        CAMERA_FEEDBACK, CAMERA_STATUS, CHANGE_OPERATOR_CONTROL,
        SET_GPS_GLOBAL_ORIGIN, SET_HOME_POSITION, SET_MODE
    )
}

/// What happens to a (non-HEARTBEAT) frame that arrived on one link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Decision {
    /// The SITL's own components handle it.
    pub local: bool,
    /// It goes out on the other link.
    pub forward: bool,
}

/// ArduPilot's rule for a frame with `targets`, for a vehicle `own_system` whose components
/// are `own_components`, given the senders learned on the other link.
pub fn decide(
    own_system: u8,
    own_components: &[u8],
    targets: (Option<u8>, Option<u8>),
    other_routes: &HashSet<Source>,
) -> Decision {
    let (ts, tc) = targets;
    let broadcast_system = ts.is_none_or(|s| s == 0);
    let broadcast_component = tc.is_none_or(|c| c == 0);
    let match_system = broadcast_system || ts == Some(own_system);
    let match_component =
        match_system && (broadcast_component || tc.is_some_and(|c| own_components.contains(&c)));
    let mut local = match_system && match_component;
    if local && !broadcast_system && !broadcast_component {
        return Decision {
            local: true,
            forward: false,
        };
    }
    let forward = other_routes.iter().any(|r| {
        broadcast_system
            || (ts == Some(r.system)
                && (broadcast_component || tc == Some(r.component) || !match_system))
    });
    if (!forward && match_system) || broadcast_system {
        local = true;
    }
    Decision { local, forward }
}

/// A frame ArduPilot never forwards: the radiovis messages (an unknown id to it), RADIO and
/// RADIO_STATUS.
#[allow(deprecated)] // RADIO: still what some radios send.
pub fn never_forwarded(msg: &Msg) -> bool {
    matches!(
        msg,
        Msg::Rv(_) | Msg::Std(apm::MavMessage::RADIO(_) | apm::MavMessage::RADIO_STATUS(_))
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    const GCS: Source = Source::new(255, 190);
    const COMPANION: Source = Source::new(1, 191);
    const OURS: [u8; 4] = [1, 154, 25, 100];

    fn routes(r: &[Source]) -> HashSet<Source> {
        r.iter().copied().collect()
    }

    #[test]
    fn targets_of_targeted_and_broadcast_messages() {
        let cmd = radiovis::mavlink::encode::command_long(
            COMPANION,
            apm::MavCmd::MAV_CMD_DO_SET_MODE,
            [0.0; 7],
        );
        assert_eq!(targets(&cmd), (Some(1), Some(191)));
        let text = super::super::messages::status_text(6, "hi");
        assert_eq!(targets(&text), (None, None));
        #[allow(deprecated)]
        let set_mode = Msg::Std(apm::MavMessage::SET_MODE(apm::SET_MODE_DATA {
            custom_mode: 4,
            target_system: 1,
            base_mode: apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        }));
        assert_eq!(targets(&set_mode), (Some(1), None));
    }

    #[test]
    fn ardupilot_forwarding_rules() {
        let gcs_side = routes(&[GCS]);
        let companion_side = routes(&[COMPANION]);
        let nobody = HashSet::new();
        // (the message's target system and component, the routes on the other side, then
        // whether it is ours and whether it is forwarded)
        let cases = [
            // The companion's STATUSTEXT (no target): to the GCS, and ours too.
            ((None, None), &gcs_side, true, true),
            // A GCS command to the companion: forwarded, not ours.
            ((Some(1), Some(191)), &companion_side, false, true),
            // ... with no route to the companion yet: ArduPilot keeps it (and drops it).
            ((Some(1), Some(191)), &nobody, true, false),
            // A command to our autopilot: only ours.
            ((Some(1), Some(1)), &companion_side, true, false),
            // The companion's ack to the GCS (system 255): forwarded where 255 was heard.
            ((Some(255), Some(190)), &gcs_side, false, true),
            ((Some(255), Some(0)), &gcs_side, false, true),
            // To our system, any component (target 1/0): ours and forwarded.
            ((Some(1), Some(0)), &companion_side, true, true),
            // Broadcast with nobody heard on the other side: nowhere to forward.
            ((Some(0), Some(0)), &nobody, true, false),
        ];
        for (i, (targets, other_routes, local, forward)) in cases.into_iter().enumerate() {
            assert_eq!(
                decide(1, &OURS, targets, other_routes),
                Decision { local, forward },
                "case {i}: targets {targets:?}, routes {other_routes:?}"
            );
        }
    }
}
