//! The autopilot's parameters, served over the MAVLink parameter protocol as each firmware
//! does: typed (ArduPilot INT8/INT16/INT32/REAL32, PX4 INT32/REAL32) and encoded in
//! PARAM_VALUE.param_value as a C cast of the value (ArduPilot, `AP_Param::cast_to_float`) or
//! bytewise (PX4: an INT32 travels as its four bytes in the float field).
//!
//! The set holds what MAVSDK and MAVProxy read when they connect (MAVSDK's PX4 take-off and
//! speed parameters MIS_TAKEOFF_ALT, MPC_XY_CRUISE, RTL_RETURN_ALT; MAVProxy downloads the
//! whole list) and the ones that map onto the simulation ([`Setting`]): setting WPNAV_SPEED
//! (ArduPilot, cm/s) or MPC_XY_VEL_MAX (PX4, m/s) changes the vehicle's speed limit, and so on.
//! The others are stored and echoed, like a firmware parameter that needs a reboot.

use radiovis::mavlink::apm::MavParamType;
use radiovis::mavlink::AutopilotKind;

use super::config::{LinkLossAction, SitlConfig};
use super::vehicle::{Setting, DEFAULT_JERK_MPS3};

/// A parameter's type on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// MAV_PARAM_TYPE_INT8.
    Int8,
    /// MAV_PARAM_TYPE_INT16.
    Int16,
    /// MAV_PARAM_TYPE_INT32.
    Int32,
    /// MAV_PARAM_TYPE_REAL32.
    Real32,
}

impl Kind {
    /// The MAV_PARAM_TYPE.
    pub fn mav_type(self) -> MavParamType {
        match self {
            Kind::Int8 => MavParamType::MAV_PARAM_TYPE_INT8,
            Kind::Int16 => MavParamType::MAV_PARAM_TYPE_INT16,
            Kind::Int32 => MavParamType::MAV_PARAM_TYPE_INT32,
            Kind::Real32 => MavParamType::MAV_PARAM_TYPE_REAL32,
        }
    }

    fn range(self) -> (f64, f64) {
        match self {
            Kind::Int8 => (f64::from(i8::MIN), f64::from(i8::MAX)),
            Kind::Int16 => (f64::from(i16::MIN), f64::from(i16::MAX)),
            Kind::Int32 => (f64::from(i32::MIN), f64::from(i32::MAX)),
            Kind::Real32 => (f64::from(f32::MIN), f64::from(f32::MAX)),
        }
    }

    /// `value` as this type holds it (integers rounded and saturated, floats to f32).
    fn hold(self, value: f64) -> f64 {
        let (lo, hi) = self.range();
        match self {
            Kind::Real32 => f64::from(value.clamp(lo, hi) as f32),
            _ => value.round().clamp(lo, hi),
        }
    }
}

/// How PARAM_VALUE.param_value carries a value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Encoding {
    /// ArduPilot: the value cast to float.
    CCast,
    /// PX4: the value's bytes (an INT32's bit pattern in the float).
    Bytewise,
}

/// One parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct Param {
    /// Name (at most 16 characters).
    pub name: &'static str,
    /// Type.
    pub kind: Kind,
    /// Value, in the parameter's own unit.
    pub value: f64,
    /// The vehicle setting it drives, with the factor from the parameter's unit to the
    /// setting's (e.g. 0.01 for cm/s to m/s).
    pub setting: Option<(Setting, f64)>,
}

fn param(name: &'static str, kind: Kind, value: f64) -> Param {
    Param {
        name,
        kind,
        value: kind.hold(value),
        setting: None,
    }
}

/// A parameter that drives `setting`, in the setting's own unit.
fn driving(name: &'static str, kind: Kind, value: f64, setting: Setting) -> Param {
    Param {
        setting: Some((setting, 1.0)),
        ..param(name, kind, value)
    }
}

/// A parameter that drives `setting` in hundredths of the setting's unit (ArduPilot's cm,
/// cm/s, cm/s^2 for metres, m/s, m/s^2); `value` is in the setting's unit.
fn driving_centi(name: &'static str, kind: Kind, value: f64, setting: Setting) -> Param {
    Param {
        setting: Some((setting, 0.01)),
        ..param(name, kind, value * 100.0)
    }
}

/// PX4's NAV_DLL_ACT number of a link-loss action.
pub fn nav_dll_act(a: LinkLossAction) -> f64 {
    match a {
        LinkLossAction::None => 0.0,
        LinkLossAction::Hold => 1.0,
        LinkLossAction::Rtl => 2.0,
        LinkLossAction::Land => 3.0,
        LinkLossAction::Disarm => 6.0,
    }
}

/// The parameter set of one autopilot.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamTable {
    encoding: Encoding,
    params: Vec<Param>,
}

impl ParamTable {
    /// The parameters of `firmware` with the values of `cfg`.
    pub fn new(cfg: &SitlConfig, firmware: AutopilotKind) -> Self {
        use Kind::*;
        use Setting as S;
        let v = &cfg.vehicle;
        let g = &cfg.gimbal;
        let x = &cfg.px4;
        let sys = f64::from(cfg.ids.system_id);
        let mut params = match firmware {
            // ArduCopter 4.7 names, types and units (Parameters.cpp, AC_WPNav, AC_PosControl,
            // AP_Mount_Params, GCS_MAVLink; MAV_SYSID was SYSID_THISMAV before 4.7).
            AutopilotKind::ArduPilot => vec![
                param("ANGLE_MAX", Int16, 3000.0),
                param("ARMING_CHECK", Int32, 1.0),
                driving("DISARM_DELAY", Int8, v.disarm_delay_s, S::DisarmDelay),
                param("FLTMODE1", Int8, 0.0),
                param("FLTMODE_CH", Int8, 5.0),
                param("FRAME_CLASS", Int8, 1.0),
                param("FRAME_TYPE", Int8, 1.0),
                param("FS_GCS_ENABLE", Int8, 0.0),
                param("GUID_TIMEOUT", Real32, 3.0),
                driving_centi("LAND_SPEED", Int16, v.land_speed_mps, S::LandSpeed),
                param("MAV_GCS_SYSID", Int16, 255.0),
                param("MAV_SYSID", Int16, sys),
                param("MNT1_DEFLT_MODE", Int8, 2.0),
                param("MNT1_PITCH_MAX", Int16, g.pitch_max_deg),
                param("MNT1_PITCH_MIN", Int16, g.pitch_min_deg),
                param("MNT1_TYPE", Int8, 6.0),
                param("MNT1_YAW_MAX", Int16, g.yaw_max_deg),
                param("MNT1_YAW_MIN", Int16, g.yaw_min_deg),
                param("MOT_SPOOL_TIME", Real32, 0.5),
                param("PILOT_SPEED_UP", Int16, 250.0),
                param("PILOT_TKOFF_ALT", Real32, 0.0),
                driving("PSC_JERK_XY", Real32, DEFAULT_JERK_MPS3, S::Jerk),
                driving_centi("RTL_ALT", Int32, v.rtl_altitude_m, S::RtlAltitude),
                param("SERIAL1_PROTOCOL", Int8, 2.0),
                param("SERIAL2_PROTOCOL", Int8, 2.0),
                param("TKOFF_SLEW_TIME", Real32, 2.0),
                driving_centi("WPNAV_ACCEL", Real32, v.max_accel_mps2, S::MaxAccel),
                driving_centi("WPNAV_SPEED", Real32, v.max_speed_mps, S::MaxSpeed),
                driving_centi("WPNAV_SPEED_DN", Real32, v.descent_rate_mps, S::DescentRate),
                driving_centi("WPNAV_SPEED_UP", Real32, v.climb_rate_mps, S::ClimbRate),
            ],
            // PX4 names, types and units (PARAM_DEFINE_* in commander, mc_pos_control,
            // navigator, gimbal, mavlink, systemlib).
            AutopilotKind::Px4 => vec![
                param("CAL_ACC0_ID", Int32, 1_310_988.0),
                param("CAL_GYRO0_ID", Int32, 1_310_988.0),
                param("CAL_MAG0_ID", Int32, 197_388.0),
                param("COM_DISARM_LAND", Real32, 2.0),
                driving("COM_DISARM_PRFLT", Real32, v.disarm_delay_s, S::DisarmDelay),
                driving(
                    "COM_DL_LOSS_T",
                    Int32,
                    x.link_loss_timeout_s,
                    S::LinkLossTimeout,
                ),
                driving(
                    "COM_OF_LOSS_T",
                    Real32,
                    x.offboard_loss_timeout_s,
                    S::OffboardLoss,
                ),
                driving("COM_SPOOLUP_TIME", Real32, v.takeoff_spool_s, S::SpoolTime),
                param(
                    "MAV_COMP_ID",
                    Int32,
                    f64::from(cfg.ids.autopilot_component_id),
                ),
                param("MAV_SYS_ID", Int32, sys),
                driving(
                    "MIS_TAKEOFF_ALT",
                    Real32,
                    x.takeoff_altitude_m,
                    S::TakeoffAltitude,
                ),
                param(
                    "MNT_MAV_COMPID",
                    Int32,
                    f64::from(cfg.ids.gimbal_component_id),
                ),
                param("MNT_MAV_SYSID", Int32, sys),
                param("MNT_MODE_IN", Int32, 4.0),
                param("MNT_MODE_OUT", Int32, 2.0),
                driving("MPC_ACC_HOR", Real32, v.max_accel_mps2, S::MaxAccel),
                driving("MPC_LAND_SPEED", Real32, v.land_speed_mps, S::LandSpeed),
                param("MPC_XY_CRUISE", Real32, 5.0f64.min(v.max_speed_mps)),
                driving("MPC_XY_VEL_MAX", Real32, v.max_speed_mps, S::MaxSpeed),
                driving(
                    "MPC_Z_VEL_MAX_DN",
                    Real32,
                    v.descent_rate_mps,
                    S::DescentRate,
                ),
                driving("MPC_Z_VEL_MAX_UP", Real32, v.climb_rate_mps, S::ClimbRate),
                driving(
                    "NAV_DLL_ACT",
                    Int32,
                    nav_dll_act(x.link_loss_action),
                    S::LinkLossAction,
                ),
                driving("RTL_RETURN_ALT", Real32, x.rtl_altitude_m, S::RtlAltitude),
                param("SYS_AUTOSTART", Int32, 10040.0),
                param("SYS_HITL", Int32, 0.0),
            ],
        };
        params.sort_by(|a, b| a.name.cmp(b.name));
        Self {
            encoding: match firmware {
                AutopilotKind::ArduPilot => Encoding::CCast,
                AutopilotKind::Px4 => Encoding::Bytewise,
            },
            params,
        }
    }

    /// How values are encoded.
    pub fn encoding(&self) -> Encoding {
        self.encoding
    }

    /// Number of parameters (PARAM_VALUE.param_count).
    pub fn len(&self) -> usize {
        self.params.len()
    }

    /// No parameters.
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// The parameter at `index`.
    pub fn get(&self, index: usize) -> Option<&Param> {
        self.params.get(index)
    }

    /// The index of `name` (exact, case-sensitive, as the firmwares match it).
    pub fn find(&self, name: &str) -> Option<usize> {
        self.params.iter().position(|p| p.name == name)
    }

    /// The value of `name`, in its own unit.
    pub fn value(&self, name: &str) -> Option<f64> {
        self.find(name).map(|i| self.params[i].value)
    }

    /// PARAM_VALUE.param_value of the parameter at `index`.
    pub fn wire_value(&self, index: usize) -> Option<f32> {
        let p = self.params.get(index)?;
        Some(match (self.encoding, p.kind) {
            (Encoding::Bytewise, Kind::Int32 | Kind::Int16 | Kind::Int8) => {
                f32::from_bits(p.value as i32 as u32)
            }
            _ => p.value as f32,
        })
    }

    /// The value a PARAM_SET of `wire` means for the parameter at `index` (None: not a
    /// usable value, e.g. NaN, which ArduPilot ignores).
    pub fn decode(&self, index: usize, wire: f32) -> Option<f64> {
        let p = self.params.get(index)?;
        let value = match (self.encoding, p.kind) {
            (Encoding::Bytewise, Kind::Int32 | Kind::Int16 | Kind::Int8) => {
                f64::from(wire.to_bits() as i32)
            }
            _ => f64::from(wire),
        };
        value.is_finite().then(|| p.kind.hold(value))
    }

    /// Store `value` (already decoded) at `index`; returns the stored value.
    pub fn set(&mut self, index: usize, value: f64) -> Option<f64> {
        let p = self.params.get_mut(index)?;
        p.value = p.kind.hold(value);
        Some(p.value)
    }

    /// The index of the parameter that drives `setting`, if any.
    pub fn find_setting(&self, setting: Setting) -> Option<usize> {
        self.params
            .iter()
            .position(|p| p.setting.is_some_and(|(s, _)| s == setting))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ardupilot_values_are_c_cast_and_typed() {
        let t = ParamTable::new(&SitlConfig::default(), AutopilotKind::ArduPilot);
        assert_eq!(t.encoding(), Encoding::CCast);
        let i = t.find("WPNAV_SPEED").unwrap();
        assert_eq!(t.get(i).unwrap().kind, Kind::Real32);
        assert_eq!(t.wire_value(i), Some(1000.0), "cm/s");
        assert_eq!(t.value("WPNAV_ACCEL"), Some(250.0));
        let d = t.find("DISARM_DELAY").unwrap();
        assert_eq!(
            t.get(d).unwrap().kind.mav_type(),
            MavParamType::MAV_PARAM_TYPE_INT8
        );
        assert_eq!(t.wire_value(d), Some(10.0), "an integer cast to float");
        assert_eq!(t.value("MNT1_TYPE"), Some(6.0));
        assert_eq!(t.value("MAV_SYSID"), Some(1.0));
        // A PARAM_SET value is rounded and saturated to the type.
        assert_eq!(t.decode(d, 12.6), Some(13.0));
        assert_eq!(t.decode(d, 1000.0), Some(127.0));
        assert_eq!(t.decode(d, f32::NAN), None);
        // Sorted, unique names within the 16 characters of param_id.
        let names: Vec<&str> = (0..t.len()).map(|i| t.get(i).unwrap().name).collect();
        assert!(names.windows(2).all(|w| w[0] < w[1]), "{names:?}");
        assert!(names.iter().all(|n| n.len() <= 16));
    }

    #[test]
    fn px4_int32_values_travel_bytewise() {
        let mut cfg = SitlConfig::default();
        cfg.px4.link_loss_action = LinkLossAction::Rtl;
        let t = ParamTable::new(&cfg, AutopilotKind::Px4);
        assert_eq!(t.encoding(), Encoding::Bytewise);
        let i = t.find("NAV_DLL_ACT").unwrap();
        assert_eq!(t.get(i).unwrap().kind, Kind::Int32);
        let wire = t.wire_value(i).unwrap();
        assert_eq!(wire.to_bits(), 2, "the int's bytes, not 2.0");
        assert_eq!(t.decode(i, f32::from_bits(6)), Some(6.0));
        let m = t.find("MPC_XY_VEL_MAX").unwrap();
        assert_eq!(t.wire_value(m), Some(10.0), "a float is a float");
        assert_eq!(t.value("MIS_TAKEOFF_ALT"), Some(2.5));
        assert_eq!(t.value("MNT_MODE_IN"), Some(4.0));
        assert_eq!(t.value("MNT_MAV_COMPID"), Some(154.0));
        assert_eq!(t.value("SYS_HITL"), Some(0.0));
        assert!(t.find("WPNAV_SPEED").is_none());
        assert_eq!(t.find_setting(Setting::MaxSpeed), Some(m));
    }
}
