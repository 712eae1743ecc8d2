//! The golden frames of `tests/fixtures/golden_frames.toml` (bytes packed by pymavlink; the
//! pymavlink side is `tests/pymavlink/test_golden_frames.py`) through the Rust link layer:
//! each parses to exactly one frame with the stated header and field values, writes back to the
//! same bytes, and the signed frame verifies with its key only.

use std::collections::BTreeSet;

use mavlink::{MavHeader, MavlinkVersion, Message};
use radiovis::mavlink::link::{deframe, parse_hex_key, to_frame, Signing, SigningOptions};
use radiovis::mavlink::{apm, radiovis as rv, DropReason, Frame, Msg, Received};
use serde::Deserialize;
use toml::{Table, Value};

/// Bytes of a MAVLink 2 signature: link id, 48-bit timestamp, 48-bit signature.
const SIGNATURE: usize = 13;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Fixture {
    frame: Vec<Golden>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Golden {
    name: String,
    message: String,
    mavlink: u8,
    system_id: u8,
    component_id: u8,
    sequence: u8,
    hex: String,
    fields: Table,
    signing: Option<GoldenSigning>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct GoldenSigning {
    key: String,
    link_id: u8,
    timestamp: u64,
}

impl Golden {
    fn bytes(&self) -> Vec<u8> {
        assert!(self.hex.len() % 2 == 0, "{}: odd hex length", self.name);
        (0..self.hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&self.hex[i..i + 2], 16))
            .collect::<Result<_, _>>()
            .unwrap_or_else(|e| panic!("{}: bad hex: {e}", self.name))
    }

    fn header(&self) -> MavHeader {
        MavHeader {
            system_id: self.system_id.into(),
            component_id: self.component_id,
            sequence: self.sequence,
        }
    }

    fn version(&self) -> MavlinkVersion {
        match self.mavlink {
            1 => MavlinkVersion::V1,
            2 => MavlinkVersion::V2,
            v => panic!("{}: mavlink = {v}", self.name),
        }
    }
}

fn fixture() -> Fixture {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/golden_frames.toml"
    );
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    toml::from_str(&text).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// The one frame `bytes` holds, parsed with `signing`.
fn only_frame(name: &str, bytes: &[u8], signing: Option<&Signing>) -> Frame {
    match &deframe(bytes, signing)[..] {
        [Received::Frame(f)] => f.clone(),
        other => panic!("{name}: expected one frame, got {other:?}"),
    }
}

fn table<const N: usize>(fields: [(&str, Value); N]) -> Table {
    fields
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
}

fn int(x: impl Into<i64>) -> Value {
    Value::Integer(x.into())
}

fn float(x: f32) -> Value {
    Value::Float(x.into())
}

/// The fields of `msg` by their XML names, as the fixture writes them.
fn fields_of(msg: &Msg) -> Table {
    match msg {
        Msg::Rv(rv::MavMessage::RADIOVIS_RSSI(d)) => table([
            ("time_usec", int(i64::try_from(d.time_usec).unwrap())),
            ("rssi_dbm", float(d.rssi_dbm)),
            ("noise_dbm", float(d.noise_dbm)),
            ("beacon_id", int(d.beacon_id)),
            ("receiver_id", int(d.receiver_id)),
        ]),
        Msg::Rv(rv::MavMessage::RADIOVIS_DETECTION(d)) => table([
            ("time_usec", int(i64::try_from(d.time_usec).unwrap())),
            ("frame_seq", int(d.frame_seq)),
            ("detected", int(d.detected)),
            ("u", float(d.u)),
            ("v", float(d.v)),
            ("confidence", float(d.confidence)),
            ("class_id", int(d.class_id)),
        ]),
        Msg::Rv(rv::MavMessage::RADIOVIS_ESTIMATE(d)) => table([
            ("time_usec", int(i64::try_from(d.time_usec).unwrap())),
            ("mean_n_m", float(d.mean_n_m)),
            ("mean_e_m", float(d.mean_e_m)),
            ("map_n_m", float(d.map_n_m)),
            ("map_e_m", float(d.map_e_m)),
            ("cov_nn", float(d.cov_nn)),
            ("cov_ne", float(d.cov_ne)),
            ("cov_ee", float(d.cov_ee)),
            ("n_eff", float(d.n_eff)),
            ("energy_used_m", float(d.energy_used_m)),
            ("particles", int(d.particles)),
            ("first_detection_seq", int(d.first_detection_seq)),
            ("detected", int(d.detected)),
        ]),
        Msg::Std(apm::MavMessage::HEARTBEAT(d)) => table([
            ("type", int(d.mavtype as u32)),
            ("autopilot", int(d.autopilot as u32)),
            ("base_mode", int(d.base_mode.bits())),
            ("custom_mode", int(d.custom_mode)),
            ("system_status", int(d.system_status as u32)),
            ("mavlink_version", int(d.mavlink_version)),
        ]),
        other => panic!("no golden fields for {}", other.message_name()),
    }
}

#[test]
fn golden_frames_parse_to_their_fields_and_write_back_byte_for_byte() {
    let fixture = fixture();
    for g in &fixture.frame {
        let bytes = g.bytes();
        let f = only_frame(&g.name, &bytes, None);
        assert_eq!(f.msg.message_name(), g.message, "{}", g.name);
        assert_eq!(f.version, g.version(), "{}", g.name);
        assert_eq!(f.header, g.header(), "{}", g.name);
        assert_eq!(f.raw, bytes, "{}", g.name);
        assert!(!f.signed, "{}: not verified without a key", g.name);
        assert_eq!(fields_of(&f.msg), g.fields, "{}", g.name);
        if g.signing.is_some() {
            continue; // The signature's timestamp comes from the clock when Rust signs.
        }
        let mut written = Vec::new();
        match g.version() {
            MavlinkVersion::V1 => {
                mavlink::write_v1_msg(&mut written, g.header(), &f.msg).unwrap();
            }
            MavlinkVersion::V2 => written = to_frame(g.header(), &f.msg, None),
        }
        assert_eq!(written, bytes, "{}: Rust writes other bytes", g.name);
    }
}

#[test]
fn golden_frames_cover_every_radiovis_message_signing_and_mavlink_1() {
    let fixture = fixture();
    let names: BTreeSet<&str> = fixture.frame.iter().map(|g| g.message.as_str()).collect();
    for (name, _) in rv::MavMessage::all_messages() {
        assert!(names.contains(name), "no golden frame of {name}");
    }
    assert!(fixture.frame.iter().any(|g| g.signing.is_some()));
    assert!(fixture.frame.iter().any(|g| g.mavlink == 1));
}

#[test]
fn golden_signed_frame_verifies_with_its_key_only() {
    let fixture = fixture();
    let signed: Vec<&Golden> = fixture
        .frame
        .iter()
        .filter(|g| g.signing.is_some())
        .collect();
    assert!(!signed.is_empty());
    for g in signed {
        let s = g.signing.as_ref().unwrap();
        let bytes = g.bytes();
        // The trailer holds the stated link id and timestamp.
        let trailer = &bytes[bytes.len() - SIGNATURE..];
        assert_eq!(trailer[0], s.link_id, "{}", g.name);
        let mut ts = [0u8; 8];
        ts[..6].copy_from_slice(&trailer[1..7]);
        assert_eq!(u64::from_le_bytes(ts), s.timestamp, "{}", g.name);

        let key = parse_hex_key(&s.key).unwrap_or_else(|| panic!("{}: bad key", g.name));
        let options = SigningOptions {
            key,
            link_id: 0,
            require_signed: true,
        };
        let ours = Signing::new(&options);
        let f = only_frame(&g.name, &bytes, Some(&ours));
        assert!(f.signed, "{}", g.name);
        assert_eq!(fields_of(&f.msg), g.fields, "{}", g.name);
        assert_eq!(
            deframe(&bytes, Some(&ours)),
            [Received::Dropped(DropReason::Unsigned)],
            "{}: a replay does not verify",
            g.name
        );
        let mut other_key = key;
        other_key[0] ^= 1;
        let theirs = Signing::new(&SigningOptions {
            key: other_key,
            ..options
        });
        assert_eq!(
            deframe(&bytes, Some(&theirs)),
            [Received::Dropped(DropReason::Unsigned)],
            "{}: verifies with another key",
            g.name
        );
    }
}
