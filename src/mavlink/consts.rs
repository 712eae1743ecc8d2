//! Numbers the dialect's enums do not name, and the enum values as the service's typed
//! [`Event`](super::Event)s carry them (plain integers): flight-stack custom modes, MAV_SEVERITY,
//! MAV_CMD and MAV_RESULT. One place for the service, the SITL and the tests.

use super::apm::{MavCmd, MavResult, MavSeverity};

/// ArduPilot Copter custom modes (`HEARTBEAT.custom_mode`, DO_SET_MODE param2).
pub mod ardupilot {
    /// STABILIZE.
    pub const STABILIZE: u32 = 0;
    /// GUIDED: follows SET_POSITION_TARGET_*.
    pub const GUIDED: u32 = 4;
    /// LOITER.
    pub const LOITER: u32 = 5;
    /// RTL.
    pub const RTL: u32 = 6;
    /// LAND.
    pub const LAND: u32 = 9;
    /// BRAKE: stop at the braking deceleration, then hold.
    pub const BRAKE: u32 = 17;
}

/// PX4 custom modes: the main mode in bits 16..24 and the AUTO sub mode in bits 24..32 of
/// `custom_mode` ([`px4::mode`]).
pub mod px4 {
    /// The custom mode of `main` and `sub`.
    pub const fn mode(main: u32, sub: u32) -> u32 {
        (main << 16) | (sub << 24)
    }

    /// The main mode of a custom mode.
    pub const fn main_mode(custom_mode: u32) -> u32 {
        (custom_mode >> 16) & 0xff
    }

    /// MANUAL.
    pub const MANUAL: u32 = 1;
    /// ALTCTL.
    pub const ALTCTL: u32 = 2;
    /// POSCTL.
    pub const POSCTL: u32 = 3;
    /// AUTO.
    pub const AUTO: u32 = 4;
    /// OFFBOARD: follows SET_POSITION_TARGET_* after a >= 2 Hz stream.
    pub const OFFBOARD: u32 = 6;
    /// AUTO.TAKEOFF.
    pub const SUB_TAKEOFF: u32 = 2;
    /// AUTO.LOITER.
    pub const SUB_LOITER: u32 = 3;
    /// AUTO.RTL.
    pub const SUB_RTL: u32 = 5;
    /// AUTO.LAND.
    pub const SUB_LAND: u32 = 6;
    /// OFFBOARD as a custom mode.
    pub const OFFBOARD_MODE: u32 = mode(OFFBOARD, 0);
}

/// MAV_SEVERITY of STATUSTEXT.
pub mod severity {
    use super::MavSeverity;
    /// MAV_SEVERITY_WARNING.
    pub const WARNING: u8 = MavSeverity::MAV_SEVERITY_WARNING as u8;
    /// MAV_SEVERITY_NOTICE.
    pub const NOTICE: u8 = MavSeverity::MAV_SEVERITY_NOTICE as u8;
    /// MAV_SEVERITY_INFO.
    pub const INFO: u8 = MavSeverity::MAV_SEVERITY_INFO as u8;
}

/// MAV_CMD numbers the service sends and checks acks of.
pub mod command {
    use super::MavCmd;
    /// MAV_CMD_NAV_RETURN_TO_LAUNCH.
    pub const NAV_RETURN_TO_LAUNCH: u16 = MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH as u16;
    /// MAV_CMD_NAV_TAKEOFF.
    pub const NAV_TAKEOFF: u16 = MavCmd::MAV_CMD_NAV_TAKEOFF as u16;
    /// MAV_CMD_DO_SET_MODE.
    pub const DO_SET_MODE: u16 = MavCmd::MAV_CMD_DO_SET_MODE as u16;
    /// MAV_CMD_COMPONENT_ARM_DISARM.
    pub const COMPONENT_ARM_DISARM: u16 = MavCmd::MAV_CMD_COMPONENT_ARM_DISARM as u16;
    /// MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE.
    pub const DO_GIMBAL_MANAGER_CONFIGURE: u16 = MavCmd::MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE as u16;
    /// MAV_CMD_SET_MESSAGE_INTERVAL.
    pub const SET_MESSAGE_INTERVAL: u16 = MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL as u16;
}

/// MAV_RESULT values of COMMAND_ACK.
pub mod result {
    use super::MavResult;
    /// MAV_RESULT_ACCEPTED.
    pub const ACCEPTED: u8 = MavResult::MAV_RESULT_ACCEPTED as u8;
    /// MAV_RESULT_IN_PROGRESS.
    pub const IN_PROGRESS: u8 = MavResult::MAV_RESULT_IN_PROGRESS as u8;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_numbers_of_the_mavlink_definitions() {
        assert_eq!(command::DO_SET_MODE, 176);
        assert_eq!(command::COMPONENT_ARM_DISARM, 400);
        assert_eq!(command::NAV_TAKEOFF, 22);
        assert_eq!(command::NAV_RETURN_TO_LAUNCH, 20);
        assert_eq!(command::DO_GIMBAL_MANAGER_CONFIGURE, 1001);
        assert_eq!((result::ACCEPTED, result::IN_PROGRESS), (0, 5));
        assert_eq!(
            (severity::WARNING, severity::NOTICE, severity::INFO),
            (4, 5, 6)
        );
        assert_eq!(px4::OFFBOARD_MODE, 6 << 16);
        assert_eq!(px4::mode(px4::AUTO, px4::SUB_LOITER), 0x0304_0000);
        assert_eq!(
            px4::main_mode(px4::mode(px4::AUTO, px4::SUB_LAND)),
            px4::AUTO
        );
    }
}
