//! Pure MAVLink framing: bytes from a datagram or a stream into frames and drops, and messages
//! into bytes. No sockets, no clock (signature timestamps aside, which rust-mavlink takes from
//! the system clock when it signs or checks a new stream).
//!
//! Every complete buffer (a datagram, a file; [`deframe`]) or growing stream
//! ([`StreamDeframer`]) is scanned for MAVLink 1 (`0xFE`) and MAVLink 2 (`0xFD`) frames whose
//! CRC checks with the CRC_EXTRA of [`Msg`]; each run of bytes between valid frames (garbage,
//! truncated frames, bad CRCs, unknown ids, unsupported incompat flags) is one
//! [`DropReason::Malformed`], and so is a payload longer than its message's full length.
//! With [`Signing`], each frame then goes through the signature policy
//! ([`DropReason::Unsigned`]). [`to_frame`] writes MAVLink 2, signed when asked.

use std::net::SocketAddr;
use std::ops::ControlFlow;

use mavlink::{MavHeader, MavlinkVersion, Message, MAV_STX, MAV_STX_V2};

use super::signing::Signing;
use crate::mavlink::dialect::Msg;
use crate::mavlink::types::DropReason;

/// The incompat flag of a signed MAVLink 2 frame.
pub(super) const IFLAG_SIGNED: u8 = mavlink::consts::v2::IFLAG_SIGNED;
const V1_HEADER: usize = 6; // STX, len, seq, sysid, compid, msgid
const V2_HEADER: usize = 10; // STX, len, incompat, compat, seq, sysid, compid, msgid x3
const CHECKSUM: usize = 2;
/// Bytes of a MAVLink 2 signature: link id, 48-bit timestamp, 48-bit signature.
pub(super) const SIGNATURE: usize = 13;

/// A received, CRC-valid and accepted frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Sender and sequence.
    pub header: MavHeader,
    /// The parsed message.
    pub msg: Msg,
    /// MAVLink 1 or 2.
    pub version: MavlinkVersion,
    /// The signature was verified with the link's key.
    pub signed: bool,
    /// The frame's bytes as received.
    pub raw: Vec<u8>,
    /// The datagram's or stream's source address, if any.
    pub peer: Option<SocketAddr>,
}

/// What [`Link::recv`](super::Link::recv) yields.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)] // Nearly every item is a frame; boxing = one more alloc.
pub enum Received {
    /// An accepted frame.
    Frame(Frame),
    /// Bytes or a frame that were dropped: `Malformed` (one per run of non-frame bytes or an
    /// unparsable payload) or `Unsigned` (missing or bad signature while signing is on).
    Dropped(DropReason),
}

enum Layout {
    Frame(MavlinkVersion, usize),
    NeedMore,
    Invalid,
}

/// Frame version and length from the first bytes of `buf` (no CRC check).
fn layout(buf: &[u8]) -> Layout {
    match (buf.first(), buf.get(1), buf.get(2)) {
        (Some(&MAV_STX), Some(&len), _) => {
            Layout::Frame(MavlinkVersion::V1, V1_HEADER + usize::from(len) + CHECKSUM)
        }
        (Some(&MAV_STX_V2), Some(&len), Some(&incompat)) => {
            // Only the signing flag is standard MAVLink 2 (a receiver must drop frames with
            // incompat flags it does not understand).
            if incompat & !IFLAG_SIGNED != 0 {
                return Layout::Invalid;
            }
            let sig = if incompat & IFLAG_SIGNED != 0 {
                SIGNATURE
            } else {
                0
            };
            Layout::Frame(
                MavlinkVersion::V2,
                V2_HEADER + usize::from(len) + CHECKSUM + sig,
            )
        }
        (Some(&MAV_STX), None, _) | (Some(&MAV_STX_V2), _, None) | (None, _, _) => Layout::NeedMore,
        _ => Layout::Invalid,
    }
}

/// Length of the frame starting at `buf[0]`, from its header (no CRC check); `None` if `buf`
/// does not start with a MAVLink 1/2 header.
pub fn frame_len(buf: &[u8]) -> Option<usize> {
    match layout(buf) {
        Layout::Frame(_, n) => Some(n),
        _ => None,
    }
}

fn message_id(frame: &[u8], version: MavlinkVersion) -> u32 {
    match version {
        MavlinkVersion::V1 => u32::from(frame[5]),
        MavlinkVersion::V2 => u32::from_le_bytes([frame[7], frame[8], frame[9], 0]),
    }
}

fn header_len(version: MavlinkVersion) -> usize {
    match version {
        MavlinkVersion::V1 => V1_HEADER,
        MavlinkVersion::V2 => V2_HEADER,
    }
}

/// The CRC of a complete candidate frame checks with its id's CRC_EXTRA.
fn crc_ok(frame: &[u8], version: MavlinkVersion) -> bool {
    let Some(extra) = Msg::checked_extra_crc(message_id(frame, version)) else {
        return false;
    };
    let crc_at = header_len(version) + usize::from(frame[1]);
    mavlink::calculate_crc(&frame[1..crc_at], extra)
        == u16::from_le_bytes([frame[crc_at], frame[crc_at + 1]])
}

/// Split `buf` into CRC-valid frames (`Some`) and garbage runs (`None`), in order; `on_item`
/// may stop the scan after a frame with [`ControlFlow::Break`]. `complete`: no more bytes will
/// follow (a datagram), so an incomplete candidate is garbage; otherwise (a stream) scanning
/// stops there. `in_garbage` carries an open garbage run across calls. Returns bytes consumed.
fn scan<'a>(
    buf: &'a [u8],
    complete: bool,
    in_garbage: &mut bool,
    mut on_item: impl FnMut(Option<(&'a [u8], MavlinkVersion)>) -> ControlFlow<()>,
) -> usize {
    let is_stx = |b: &u8| *b == MAV_STX || *b == MAV_STX_V2;
    let mut pos = 0;
    while pos < buf.len() {
        let rest = &buf[pos..];
        if !is_stx(&rest[0]) {
            *in_garbage = true;
            pos += rest.iter().position(is_stx).unwrap_or(rest.len());
            continue;
        }
        match layout(rest) {
            Layout::Frame(version, n) if rest.len() >= n => {
                if crc_ok(&rest[..n], version) {
                    if std::mem::take(in_garbage) {
                        // A garbage run is never a reason to stop.
                        let _ = on_item(None);
                    }
                    pos += n;
                    if on_item(Some((&rest[..n], version))).is_break() {
                        return pos;
                    }
                } else {
                    // Retry from the next byte: a real frame may start inside this one.
                    *in_garbage = true;
                    pos += 1;
                }
            }
            Layout::Invalid => {
                *in_garbage = true;
                pos += 1;
            }
            Layout::Frame(..) | Layout::NeedMore if complete => {
                *in_garbage = true;
                pos += 1;
            }
            Layout::Frame(..) | Layout::NeedMore => break,
        }
    }
    if (complete || pos == buf.len()) && std::mem::take(in_garbage) {
        let _ = on_item(None);
    }
    pos
}

/// Signature policy and payload parsing of one CRC-valid frame.
fn accept(
    raw: &[u8],
    version: MavlinkVersion,
    signing: Option<&Signing>,
    peer: Option<SocketAddr>,
) -> Received {
    let signed_flag = version == MavlinkVersion::V2 && raw[2] & IFLAG_SIGNED != 0;
    let signed = match signing.map(|s| s.check(raw, signed_flag)) {
        Some(Err(reason)) => return Received::Dropped(reason),
        Some(Ok(signed)) => signed,
        None => false,
    };
    let (header, id) = match version {
        MavlinkVersion::V1 => (
            MavHeader {
                sequence: raw[2],
                system_id: u32::from(raw[3]),
                component_id: raw[4],
            },
            u32::from(raw[5]),
        ),
        MavlinkVersion::V2 => (
            MavHeader {
                sequence: raw[4],
                system_id: u32::from(raw[5]),
                component_id: raw[6],
            },
            message_id(raw, version),
        ),
    };
    let start = header_len(version);
    let payload = &raw[start..start + usize::from(raw[1])];
    // MAVLink 2 may truncate trailing zero bytes (shorter is fine); longer than the message's
    // full length is not MAVLink (rust-mavlink would ignore the excess).
    if payload.len() > max_payload_len(id) {
        return Received::Dropped(DropReason::Malformed);
    }
    match Msg::parse(version, id, payload) {
        Ok(msg) => Received::Frame(Frame {
            header,
            msg,
            version,
            signed,
            raw: raw.to_vec(),
            peer,
        }),
        Err(_) => Received::Dropped(DropReason::Malformed),
    }
}

/// The full (untruncated) payload length of message `id`, extension fields included; 255 for
/// an id neither dialect knows. Serialises the default message into buffers pre-filled with
/// two different bytes: the serialiser writes every byte of the full payload (MAVLink 2
/// truncation only shortens the length it returns), so the longer of the two written spans is
/// the full length.
fn max_payload_len(id: u32) -> usize {
    let Some(msg) = Msg::default_message_from_id(id) else {
        return usize::from(u8::MAX);
    };
    let mut longest = 0;
    for fill in [0x00u8, 0xFF] {
        let mut buf = [fill; 255];
        msg.ser(MavlinkVersion::V2, &mut buf);
        let written = buf.iter().rposition(|&b| b != fill).map_or(0, |i| i + 1);
        longest = longest.max(written);
    }
    longest.max(1)
}

/// Every frame and drop in one complete buffer (a datagram, a file): pure. No trust checks
/// (sources, peers, rates): those need a link's state.
pub fn deframe(bytes: &[u8], signing: Option<&Signing>) -> Vec<Received> {
    let mut out = Vec::new();
    deframe_each(bytes, true, &mut false, signing, None, usize::MAX, |r| {
        out.push(r)
    });
    out
}

/// Scan `bytes` and hand each item to `emit`: a CRC-valid frame after the signature policy and
/// payload parsing ([`accept`]), a garbage run as `Malformed`. Stops after `max_frames` frames.
/// Returns the bytes consumed and whether the scan stopped at the cap with bytes left.
pub(super) fn deframe_each(
    bytes: &[u8],
    complete: bool,
    in_garbage: &mut bool,
    signing: Option<&Signing>,
    peer: Option<SocketAddr>,
    max_frames: usize,
    mut emit: impl FnMut(Received),
) -> (usize, bool) {
    let mut frames = 0usize;
    let used = scan(bytes, complete, in_garbage, |item| match item {
        Some((raw, version)) => {
            emit(accept(raw, version, signing, peer));
            frames += 1;
            if frames >= max_frames {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        }
        None => {
            emit(Received::Dropped(DropReason::Malformed));
            ControlFlow::Continue(())
        }
    });
    (used, frames >= max_frames && used < bytes.len())
}

/// The framing state of a byte stream (TCP, serial): the bytes of a frame cut by the end of a
/// read wait for the next read, with the garbage run before them, if any.
#[derive(Debug, Default)]
pub struct StreamDeframer {
    pending: Vec<u8>,
    in_garbage: bool,
}

impl StreamDeframer {
    /// Append `bytes` read from the stream and hand each complete frame (from `peer`) or
    /// finished garbage run to `emit`, as [`deframe`] does for a whole buffer.
    pub fn push(
        &mut self,
        bytes: &[u8],
        signing: Option<&Signing>,
        peer: Option<SocketAddr>,
        emit: impl FnMut(Received),
    ) {
        self.pending.extend_from_slice(bytes);
        let (used, _) = deframe_each(
            &self.pending,
            false,
            &mut self.in_garbage,
            signing,
            peer,
            usize::MAX,
            emit,
        );
        self.pending.drain(..used);
    }
}

/// One message as a MAVLink 2 frame, signed when `signing` is given.
pub fn to_frame(header: MavHeader, msg: &Msg, signing: Option<&Signing>) -> Vec<u8> {
    let mut out = Vec::with_capacity(mavlink::consts::MAX_FRAME_SIZE);
    // Writing to a Vec cannot fail, and MAVLink 2 has no MAVLink2Only error.
    let _ = mavlink::write_versioned_msg_signed(
        &mut out,
        MavlinkVersion::V2,
        header,
        msg,
        signing.map(Signing::data),
    );
    out
}

/// Frames in `buf` by their header lengths alone (no CRC): the cheap count of frames that are
/// not parsed.
pub(super) fn count_frames(buf: &[u8]) -> u32 {
    let is_stx = |b: &u8| *b == MAV_STX || *b == MAV_STX_V2;
    let mut pos = 0;
    let mut n = 0u32;
    while pos < buf.len() {
        match layout(&buf[pos..]) {
            Layout::Frame(_, len) if len <= buf.len() - pos => {
                n = n.saturating_add(1);
                pos += len;
            }
            _ => {
                pos += 1;
                pos += buf[pos..]
                    .iter()
                    .position(is_stx)
                    .unwrap_or(buf.len() - pos);
            }
        }
    }
    n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mavlink::link::testing::{heartbeat, rssi, HDR};

    fn frames(r: &[Received]) -> Vec<&Msg> {
        r.iter()
            .filter_map(|r| match r {
                Received::Frame(f) => Some(&f.msg),
                Received::Dropped(_) => None,
            })
            .collect()
    }

    fn drops(r: &[Received]) -> usize {
        r.iter()
            .filter(|r| matches!(r, Received::Dropped(DropReason::Malformed)))
            .count()
    }

    #[test]
    fn datagram_with_garbage_between_frames() {
        let mut bytes = b"junk".to_vec();
        bytes.extend(to_frame(HDR, &heartbeat(), None));
        bytes.extend([0xFD, 0x09, 0x00, 0x01]); // a truncated frame ...
        bytes.extend(b"more junk"); // ... then garbage: one run
        bytes.extend(to_frame(HDR, &rssi(), None));
        let mut v1 = Vec::new();
        mavlink::write_v1_msg(&mut v1, HDR, &heartbeat()).unwrap();
        bytes.extend(&v1);
        bytes.push(0xFE); // trailing lone STX
        let got = deframe(&bytes, None);
        assert_eq!(frames(&got), vec![&heartbeat(), &rssi(), &heartbeat()]);
        assert_eq!(drops(&got), 3, "{got:?}");
        assert!(matches!(got[0], Received::Dropped(DropReason::Malformed)));
        match &got[4] {
            Received::Frame(f) => {
                assert_eq!(f.version, MavlinkVersion::V1);
                assert_eq!(f.raw, v1);
                assert_eq!(f.header, HDR);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn bad_crc_unknown_id_and_flags_are_malformed() {
        let good = to_frame(HDR, &rssi(), None);
        let mut bad_crc = good.clone();
        *bad_crc.last_mut().unwrap() ^= 0xff;
        assert_eq!(
            deframe(&bad_crc, None),
            vec![Received::Dropped(DropReason::Malformed)]
        );
        let mut unknown = good.clone();
        unknown[7..10].copy_from_slice(&61503u32.to_le_bytes()[..3]);
        assert_eq!(
            deframe(&unknown, None),
            vec![Received::Dropped(DropReason::Malformed)]
        );
        let mut flags = good.clone();
        flags[2] = 0x02; // SYSID32 (not standard MAVLink 2)
        assert_eq!(
            deframe(&flags, None),
            vec![Received::Dropped(DropReason::Malformed)]
        );
        // A bad frame followed by a good one: one drop, then the frame.
        let both = [bad_crc, good].concat();
        let got = deframe(&both, None);
        assert_eq!(got.len(), 2);
        assert_eq!(frames(&got), vec![&rssi()]);
    }

    #[test]
    fn stream_frames_split_across_reads() {
        let mut all = b"\x00\x01".to_vec();
        for _ in 0..3 {
            all.extend(to_frame(HDR, &rssi(), None));
        }
        for chunk in [1, 2, 7, 40, all.len()] {
            let mut stream = StreamDeframer::default();
            let mut out = Vec::new();
            for piece in all.chunks(chunk) {
                stream.push(piece, None, None, |r| out.push(r));
            }
            assert_eq!(frames(&out).len(), 3, "chunk {chunk}");
            assert!(stream.pending.is_empty());
        }
    }

    #[test]
    fn frame_len_from_header() {
        let f = to_frame(HDR, &rssi(), None);
        assert_eq!(frame_len(&f), Some(f.len()));
        assert_eq!(frame_len(&f[..2]), None);
        assert_eq!(frame_len(b"x"), None);
    }

    /// A MAVLink 2 frame with any payload and a valid CRC.
    fn raw_v2(msgid: u32, payload: &[u8]) -> Vec<u8> {
        let id = msgid.to_le_bytes();
        let mut f = vec![
            0xFD,
            payload.len() as u8,
            0,
            0,
            0,
            1,
            1,
            id[0],
            id[1],
            id[2],
        ];
        f.extend_from_slice(payload);
        let extra = Msg::checked_extra_crc(msgid).unwrap();
        let crc = mavlink::calculate_crc(&f[1..], extra);
        f.extend_from_slice(&crc.to_le_bytes());
        f
    }

    #[test]
    fn payload_longer_than_the_message_is_malformed() {
        // Full payload lengths, extension fields included.
        assert_eq!(max_payload_len(0), 9); // HEARTBEAT
        assert_eq!(max_payload_len(30), 28); // ATTITUDE
        assert_eq!(max_payload_len(77), 10); // COMMAND_ACK (3 + 7 extension bytes)
        assert_eq!(max_payload_len(285), 49); // GIMBAL_DEVICE_ATTITUDE_STATUS
        assert_eq!(max_payload_len(61500), 21); // RADIOVIS_RSSI
        let mut hb = vec![0u8; 9];
        hb[4] = 2; // MAV_TYPE_QUADROTOR
        hb[8] = 3;
        assert!(matches!(
            deframe(&raw_v2(0, &hb), None)[..],
            [Received::Frame(_)]
        ));
        // Truncated trailing zeros (MAVLink 2) are fine.
        assert!(matches!(
            deframe(&raw_v2(0, &hb[..5]), None)[..],
            [Received::Frame(_)]
        ));
        // One byte too many: not MAVLink, even though rust-mavlink would parse it.
        let mut long = hb.clone();
        long.push(0x55);
        assert_eq!(
            deframe(&raw_v2(0, &long), None),
            [Received::Dropped(DropReason::Malformed)]
        );
        assert!(Msg::parse(MavlinkVersion::V2, 0, &long).is_ok());
    }
}
