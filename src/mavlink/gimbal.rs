//! The gimbal's wire rules: which GIMBAL_DEVICE_FLAGS / GIMBAL_MANAGER_FLAGS bits say in which
//! frame a quaternion's yaw is. The geometry (pan/tilt <-> quaternion, vehicle to earth frame)
//! is in [`crate::models::gimbal`].

use super::apm::GimbalDeviceFlags;

/// Whether a gimbal quaternion's yaw is relative to north, from GIMBAL_DEVICE_FLAGS (the
/// GIMBAL_MANAGER_FLAGS bits are the same): YAW_IN_VEHICLE_FRAME and YAW_IN_EARTH_FRAME name
/// the frame, the vehicle frame winning if both are set; with neither (older devices),
/// YAW_LOCK means the earth frame.
pub fn yaw_in_earth_frame(flags: GimbalDeviceFlags) -> bool {
    use GimbalDeviceFlags as F;
    if flags.contains(F::GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME) {
        false
    } else {
        flags.contains(F::GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME)
            || flags.contains(F::GIMBAL_DEVICE_FLAGS_YAW_LOCK)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manager_yaw_frame_bits_are_the_device_bits() {
        use crate::mavlink::apm::GimbalManagerFlags as M;
        use GimbalDeviceFlags as D;
        for (m, d) in [
            (
                M::GIMBAL_MANAGER_FLAGS_YAW_LOCK,
                D::GIMBAL_DEVICE_FLAGS_YAW_LOCK,
            ),
            (
                M::GIMBAL_MANAGER_FLAGS_YAW_IN_VEHICLE_FRAME,
                D::GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME,
            ),
            (
                M::GIMBAL_MANAGER_FLAGS_YAW_IN_EARTH_FRAME,
                D::GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME,
            ),
        ] {
            assert_eq!(m.bits(), u32::from(d.bits()));
        }
    }
}
