//! The message set the service speaks: the standard `ardupilotmega` dialect (which includes
//! `common`) plus the three radiovis messages of `src/mavlink/radiovis.xml`.
//!
//! `radiovis.xml` is standalone (no `<include>`): `build.rs` runs mavlink-bindgen on it into
//! `OUT_DIR`, giving the module [`radiovis`]. [`Msg`] joins it with
//! [`apm::MavMessage`](mavlink::dialects::ardupilotmega::MavMessage) by message id, so one
//! reader, writer and link handle both. The ids (61500..61502) collide with nothing in the
//! crate's `ardupilotmega` (a test in this module) nor in pymavlink's `all` dialect
//! (`tests/pymavlink/test_dialect.py`).

use mavlink::error::ParserError;
use mavlink::{MavlinkVersion, Message};

// Generated: `pub mod radiovis;` -> OUT_DIR/radiovis.rs (RADIOVIS_RSSI_DATA, ...).
include!(concat!(env!("OUT_DIR"), "/radiovis_mod.rs"));

/// The standard dialect (ardupilotmega, which includes common), re-exported.
pub use mavlink::dialects::ardupilotmega as apm;

/// Message id of RADIOVIS_RSSI.
pub const RADIOVIS_RSSI_ID: u32 = 61500;
/// Message id of RADIOVIS_DETECTION.
pub const RADIOVIS_DETECTION_ID: u32 = 61501;
/// Message id of RADIOVIS_ESTIMATE.
pub const RADIOVIS_ESTIMATE_ID: u32 = 61502;

/// Every message the service speaks: a standard ardupilotmega (+ common) message or a radiovis
/// one. Implements [`mavlink::Message`] by dispatching on the message id.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)] // apm::MavMessage is large itself; Msg lives on the stack.
pub enum Msg {
    /// A message of the standard ardupilotmega dialect.
    Std(apm::MavMessage),
    /// A radiovis message.
    Rv(radiovis::MavMessage),
}

impl Msg {
    /// True if `id` is one of the radiovis message ids.
    pub fn is_radiovis_id(id: u32) -> bool {
        radiovis::MavMessage::all_ids().contains(&id)
    }

    /// True if `id` is known to either dialect (a frame of any other id cannot be
    /// CRC-checked and is dropped).
    pub fn is_known_id(id: u32) -> bool {
        Self::is_radiovis_id(id) || apm::MavMessage::all_ids().binary_search(&id).is_ok()
    }

    /// CRC_EXTRA of `id`, or `None` if neither dialect knows it ([`Message::extra_crc`]
    /// returns 0 for unknown ids, which cannot be told from a real 0).
    pub fn checked_extra_crc(id: u32) -> Option<u8> {
        Self::is_known_id(id).then(|| <Self as Message>::extra_crc(id))
    }
}

impl From<apm::MavMessage> for Msg {
    fn from(m: apm::MavMessage) -> Self {
        Msg::Std(m)
    }
}

impl From<radiovis::MavMessage> for Msg {
    fn from(m: radiovis::MavMessage) -> Self {
        Msg::Rv(m)
    }
}

macro_rules! both {
    ($self:expr, $m:ident => $e:expr) => {
        match $self {
            Msg::Std($m) => $e,
            Msg::Rv($m) => $e,
        }
    };
}

impl Message for Msg {
    fn message_id(&self) -> u32 {
        both!(self, m => m.message_id())
    }

    fn message_name(&self) -> &'static str {
        both!(self, m => m.message_name())
    }

    fn target_system_id(&self) -> Option<u8> {
        both!(self, m => m.target_system_id())
    }

    fn target_component_id(&self) -> Option<u8> {
        both!(self, m => m.target_component_id())
    }

    fn target_system_id_mut(&mut self) -> Option<&mut u8> {
        both!(self, m => m.target_system_id_mut())
    }

    fn target_component_id_mut(&mut self) -> Option<&mut u8> {
        both!(self, m => m.target_component_id_mut())
    }

    fn ser(&self, version: MavlinkVersion, bytes: &mut [u8]) -> usize {
        both!(self, m => m.ser(version, bytes))
    }

    fn parse(version: MavlinkVersion, msgid: u32, payload: &[u8]) -> Result<Self, ParserError> {
        if Self::is_radiovis_id(msgid) {
            radiovis::MavMessage::parse(version, msgid, payload).map(Msg::Rv)
        } else {
            apm::MavMessage::parse(version, msgid, payload).map(Msg::Std)
        }
    }

    fn message_id_from_name(name: &str) -> Option<u32> {
        radiovis::MavMessage::message_id_from_name(name)
            .or_else(|| apm::MavMessage::message_id_from_name(name))
    }

    fn default_message_from_id(id: u32) -> Option<Self> {
        if Self::is_radiovis_id(id) {
            radiovis::MavMessage::default_message_from_id(id).map(Msg::Rv)
        } else {
            apm::MavMessage::default_message_from_id(id).map(Msg::Std)
        }
    }

    // `random_message_from_id` is part of the trait only with mavlink-core's `arbitrary`
    // feature; if feature unification ever enables it, add it here too.

    /// The CRC_EXTRA of `id`; 0 for an id neither dialect knows (see
    /// [`Msg::checked_extra_crc`]).
    fn extra_crc(id: u32) -> u8 {
        if Self::is_radiovis_id(id) {
            radiovis::MavMessage::extra_crc(id)
        } else {
            apm::MavMessage::extra_crc(id)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn apm_ids_sorted_for_binary_search() {
        let ids = apm::MavMessage::all_ids();
        assert!(ids.windows(2).all(|w| w[0] < w[1]));
    }

    #[test]
    fn radiovis_ids_free_in_ardupilotmega() {
        let mut ids = radiovis::MavMessage::all_ids().to_vec();
        ids.sort_unstable();
        assert_eq!(
            ids,
            [
                RADIOVIS_RSSI_ID,
                RADIOVIS_DETECTION_ID,
                RADIOVIS_ESTIMATE_ID
            ]
        );
        for id in ids {
            assert!(
                !apm::MavMessage::all_ids().contains(&id),
                "{id} in ardupilotmega"
            );
            assert!(apm::MavMessage::default_message_from_id(id).is_none());
            assert!(Msg::default_message_from_id(id).is_some());
            assert!(Msg::is_known_id(id));
        }
        for (name, _) in radiovis::MavMessage::all_messages() {
            assert!(
                apm::MavMessage::message_id_from_name(name).is_none(),
                "{name}"
            );
        }
        assert!(Msg::is_known_id(0));
        assert!(!Msg::is_known_id(61503));
        assert_eq!(Msg::checked_extra_crc(61503), None);
        assert_eq!(
            Msg::message_id_from_name("RADIOVIS_RSSI"),
            Some(RADIOVIS_RSSI_ID)
        );
        assert_eq!(Msg::message_id_from_name("HEARTBEAT"), Some(0));
    }

    #[test]
    fn crc_extra_matches_pymavlink() {
        // The values mavgen computes for radiovis.xml (tests/pymavlink checks the same frames).
        assert_eq!(Msg::checked_extra_crc(RADIOVIS_RSSI_ID), Some(50));
        assert_eq!(Msg::checked_extra_crc(RADIOVIS_DETECTION_ID), Some(187));
        assert_eq!(Msg::checked_extra_crc(RADIOVIS_ESTIMATE_ID), Some(151));
        assert_eq!(Msg::checked_extra_crc(0), Some(50)); // HEARTBEAT
    }
}
