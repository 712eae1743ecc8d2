//! MAVLink links over tokio sockets, with drop counting, MAVLink 2 signing and link trust.
//!
//! rust-mavlink's connection objects skip bad CRCs, unknown ids and bad signatures silently
//! and retry UDP errors forever, so this module frames bytes itself: every datagram (or the
//! buffered TCP stream) is scanned for MAVLink 1 (`0xFE`) and MAVLink 2 (`0xFD`) frames whose
//! CRC checks with the CRC_EXTRA of [`Msg`]; each run of bytes between valid frames (garbage,
//! truncated frames, bad CRCs, unknown ids, unsupported incompat flags) is reported once as
//! [`DropReason::Malformed`], and so are empty datagrams and payloads longer than their
//! message's full length. With a signing key, signed frames must verify (replays included)
//! and, with `require_signed`, unsigned ones are dropped as [`DropReason::Unsigned`].
//!
//! Link trust ([`TrustOptions`], `docs/mavlink.md`, "Link trust"): a [`SourceFilter`] of
//! accepted sender systems (`UnknownSource`), a locked peer address on `udpin` and the target
//! only on `udpout` (`UnknownPeer`), a cap of frames per datagram and a token bucket of frames
//! per second (`RateLimited`).
//!
//! - [`Endpoint`]: `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT`, `serial:PATH:BAUD`.
//! - [`Link::recv`] yields [`Received::Frame`] (header, message, raw bytes, signature state) or
//!   [`Received::Dropped`] (one per dropped frame or byte run); it is cancel-safe (use it in
//!   `select!`).
//! - [`Link::send`] writes MAVLink 2, signed when a key is configured, with a sequence counter
//!   per sender (system, component): receivers count loss per component, and several
//!   components may share a link. `udpin` replies to its locked peer and sends nothing
//!   (`Ok(0)`) before one was accepted.
//! - [`RawSink`] (e.g. [`Tlog`](super::tlog::Tlog)) sees every accepted frame in (after the
//!   trust checks) and every frame out.
//! - [`deframe`] and [`to_frame`] are the pure byte-level halves, for tests and tools.

use std::collections::{HashMap, VecDeque};
use std::fmt;
use std::io;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, ToSocketAddrs};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use mavlink::{
    MAVLinkV2MessageRaw, MavHeader, MavlinkVersion, Message, SigningConfig, SigningData, MAV_STX,
    MAV_STX_V2,
};
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::{TcpStream, UdpSocket};
use tokio::time::Instant;
use tracing::info;

use super::dialect::{apm, Msg};
use super::types::DropReason;

const IFLAG_SIGNED: u8 = mavlink::consts::v2::IFLAG_SIGNED;
const V1_HEADER: usize = 6; // STX, len, seq, sysid, compid, msgid
const V2_HEADER: usize = 10; // STX, len, incompat, compat, seq, sysid, compid, msgid x3
const CHECKSUM: usize = 2;
const SIGNATURE: usize = 13;
const DATAGRAM_MAX: usize = 65_536;

// ---------------------------------------------------------------------------------------------
// Endpoints

/// Where a link connects: parsed from `udpin:HOST:PORT`, `udpout:HOST:PORT`,
/// `tcpout:HOST:PORT` or `serial:PATH:BAUD` (the `Display` form parses back).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// Bind this address and reply to the last peer heard from.
    UdpIn(SocketAddr),
    /// Send to this address from an ephemeral port; replies arrive on that port.
    UdpOut(SocketAddr),
    /// Connect a TCP stream to this address.
    TcpOut(SocketAddr),
    /// A serial device at `baud` bits per second (8N1, no flow control).
    Serial {
        /// Device path, e.g. `/dev/ttyACM0`.
        path: String,
        /// Baud rate.
        baud: u32,
    },
}

/// An endpoint string that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid MAVLink endpoint `{input}`: {reason}")]
pub struct EndpointError {
    /// The string given.
    pub input: String,
    /// What is wrong with it.
    pub reason: String,
}

const ENDPOINT_FORMS: &str =
    "expected udpin:HOST:PORT, udpout:HOST:PORT, tcpout:HOST:PORT or serial:PATH:BAUD";

impl FromStr for Endpoint {
    type Err = EndpointError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let err = |reason: String| EndpointError {
            input: s.to_string(),
            reason,
        };
        let (scheme, rest) = s
            .split_once(':')
            .ok_or_else(|| err(ENDPOINT_FORMS.into()))?;
        match scheme {
            "udpin" => resolve(rest).map(Endpoint::UdpIn).map_err(err),
            "udpout" => resolve(rest).map(Endpoint::UdpOut).map_err(err),
            "tcpout" => resolve(rest).map(Endpoint::TcpOut).map_err(err),
            "serial" => {
                let (path, baud) = rest.rsplit_once(':').ok_or_else(|| {
                    err("serial needs PATH:BAUD, e.g. serial:/dev/ttyACM0:57600".into())
                })?;
                if path.is_empty() {
                    return Err(err("empty serial device path".into()));
                }
                let baud =
                    baud.parse::<u32>().ok().filter(|&b| b > 0).ok_or_else(|| {
                        err(format!("baud rate `{baud}` is not a positive integer"))
                    })?;
                Ok(Endpoint::Serial {
                    path: path.to_string(),
                    baud,
                })
            }
            other => Err(err(format!("unknown scheme `{other}`; {ENDPOINT_FORMS}"))),
        }
    }
}

/// `HOST:PORT` (IPv6 in brackets) to a socket address; host names resolve, IPv4 first.
fn resolve(host_port: &str) -> Result<SocketAddr, String> {
    let (host, port) = host_port
        .rsplit_once(':')
        .ok_or_else(|| format!("`{host_port}` has no port; expected HOST:PORT"))?;
    let port: u16 = port
        .parse()
        .map_err(|_| format!("port `{port}` is not a number in 0..=65535"))?;
    let host = host
        .strip_prefix('[')
        .and_then(|h| h.strip_suffix(']'))
        .unwrap_or(host);
    if host.is_empty() {
        return Err("empty host".into());
    }
    if let Ok(ip) = host.parse::<IpAddr>() {
        return Ok(SocketAddr::new(ip, port));
    }
    let addrs: Vec<SocketAddr> = (host, port)
        .to_socket_addrs()
        .map_err(|e| format!("cannot resolve host `{host}`: {e}"))?
        .collect();
    addrs
        .iter()
        .find(|a| a.is_ipv4())
        .or_else(|| addrs.first())
        .copied()
        .ok_or_else(|| format!("host `{host}` resolves to no address"))
}

impl fmt::Display for Endpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Endpoint::UdpIn(a) => write!(f, "udpin:{a}"),
            Endpoint::UdpOut(a) => write!(f, "udpout:{a}"),
            Endpoint::TcpOut(a) => write!(f, "tcpout:{a}"),
            Endpoint::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
        }
    }
}

impl serde::Serialize for Endpoint {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for Endpoint {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

// ---------------------------------------------------------------------------------------------
// Errors, keys, options

/// A link failure (dropped frames are not errors: they are [`Received::Dropped`]).
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// A socket operation failed.
    #[error("{link}: {source}")]
    Io {
        /// The link (endpoint string).
        link: String,
        /// The OS error.
        #[source]
        source: io::Error,
    },
    /// The stream peer closed or reset the connection (reopen the link to reconnect).
    #[error("{0}: connection closed by the peer")]
    Closed(String),
    /// The endpoint kind is not available in this build.
    #[error("{0}")]
    Unsupported(String),
    /// The signing key file is unreadable or malformed.
    #[error("signing key {}: {reason}", path.display())]
    Key {
        /// The key file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Read a MAVLink 2 signing key: a file of exactly 32 bytes (raw key) or 64 hexadecimal
/// characters (surrounding whitespace ignored).
pub fn load_key(path: &Path) -> Result<[u8; 32], LinkError> {
    let key_err = |reason: String| LinkError::Key {
        path: path.to_path_buf(),
        reason,
    };
    let bytes = std::fs::read(path).map_err(|e| key_err(e.to_string()))?;
    if let Ok(raw) = <[u8; 32]>::try_from(bytes.as_slice()) {
        return Ok(raw);
    }
    let text = std::str::from_utf8(&bytes).map(str::trim).unwrap_or("");
    parse_hex_key(text).ok_or_else(|| {
        key_err(format!(
            "expected 32 raw bytes or 64 hexadecimal characters, found {} bytes",
            bytes.len()
        ))
    })
}

/// 64 hexadecimal characters to a 32-byte key.
pub fn parse_hex_key(text: &str) -> Option<[u8; 32]> {
    let text = text.as_bytes();
    if text.len() != 64 {
        return None;
    }
    let nibble = |c: u8| (c as char).to_digit(16).map(|d| d as u8);
    let mut key = [0u8; 32];
    for (k, pair) in key.iter_mut().zip(text.chunks_exact(2)) {
        *k = (nibble(pair[0])? << 4) | nibble(pair[1])?;
    }
    Some(key)
}

/// MAVLink 2 signing settings of a link.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningOptions {
    /// Secret key shared by every peer of the link.
    pub key: [u8; 32],
    /// Link id written into the signatures we send.
    pub link_id: u8,
    /// Drop unsigned frames (MAVLink 1 included) instead of accepting them.
    pub require_signed: bool,
}

impl fmt::Debug for SigningOptions {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("SigningOptions")
            .field("key", &"<redacted>")
            .field("link_id", &self.link_id)
            .field("require_signed", &self.require_signed)
            .finish()
    }
}

/// How a link is opened.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LinkOptions {
    /// Sign outgoing frames and verify incoming signatures (None: no signing, signatures of
    /// incoming frames are not checked).
    pub signing: Option<SigningOptions>,
}

/// Signing state of a link: the key, our link id, replay timestamps per stream.
pub struct Signing {
    data: SigningData,
    require_signed: bool,
}

impl Signing {
    /// Signing state from its options.
    pub fn new(options: &SigningOptions) -> Self {
        Self {
            data: SigningData::from_config(SigningConfig::new(
                options.key,
                options.link_id,
                true,
                !options.require_signed,
            )),
            require_signed: options.require_signed,
        }
    }
}

impl fmt::Debug for Signing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Signing")
            .field("require_signed", &self.require_signed)
            .finish_non_exhaustive()
    }
}

// ---------------------------------------------------------------------------------------------
// Link trust: who may talk on a link, and how much

/// Frames taken from one datagram; the rest are counted [`DropReason::RateLimited`] unparsed.
/// A datagram within a 1500-byte Ethernet MTU (1472 bytes of UDP payload) holds at most 113
/// MAVLink 2 frames (the smallest is 13 bytes: a one-byte payload), so no MAVLink 2 sender
/// that stays within the MTU is ever cut.
pub const FRAMES_PER_DATAGRAM: usize = 128;

/// Sustained accepted frames per second of one link (token-bucket refill rate). The service's
/// own stream requests plus the gimbal's attitude come to about 70 frames/s from a real
/// autopilot; the SITL at 30x simulated speed sends about 2000 frames/s.
pub const FRAMES_PER_S: u32 = 4000;

/// Accepted frames one link may take in a burst above [`FRAMES_PER_S`] (token-bucket depth):
/// a full parameter download (about 1000 PARAM_VALUE) fits with room to spare.
pub const FRAME_BURST: u32 = 2000;

/// How long a `udpin` link stays locked to a silent peer by default (the default
/// `autopilot.link_timeout_s`).
pub const PEER_TIMEOUT: Duration = Duration::from_secs(2);

/// Which senders, by header system id, a link accepts.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum SourceFilter {
    /// Every system (a ground-station link).
    #[default]
    Any,
    /// Only frames whose header system id is one of `systems` (any component).
    Systems {
        /// The accepted system ids.
        systems: Vec<u8>,
        /// A HEARTBEAT of MAV_TYPE_GCS from another system is dropped as
        /// [`DropReason::Unused`] (a ground station's heartbeat routed by the autopilot, as
        /// ArduPilot does), not as [`DropReason::UnknownSource`].
        gcs_heartbeat_unused: bool,
    },
}

impl SourceFilter {
    /// `Ok` if the sender of `msg` is accepted, else why the frame is dropped.
    pub fn check(&self, header: &MavHeader, msg: &Msg) -> Result<(), DropReason> {
        let Self::Systems {
            systems,
            gcs_heartbeat_unused,
        } = self
        else {
            return Ok(());
        };
        if u8::try_from(header.system_id).is_ok_and(|s| systems.contains(&s)) {
            Ok(())
        } else if *gcs_heartbeat_unused && is_gcs_heartbeat(msg) {
            Err(DropReason::Unused)
        } else {
            Err(DropReason::UnknownSource)
        }
    }
}

/// A HEARTBEAT of a ground station (MAV_TYPE_GCS).
fn is_gcs_heartbeat(msg: &Msg) -> bool {
    matches!(msg, Msg::Std(apm::MavMessage::HEARTBEAT(d)) if d.mavtype == apm::MavType::MAV_TYPE_GCS)
}

/// Frame-rate limits of a link.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RateLimits {
    /// Frames parsed from one datagram; further frames are counted as dropped, unparsed.
    pub frames_per_datagram: usize,
    /// Accepted frames per second, sustained (token-bucket refill rate).
    pub frames_per_s: u32,
    /// Accepted frames in a burst (token-bucket depth).
    pub burst: u32,
}

impl Default for RateLimits {
    fn default() -> Self {
        Self {
            frames_per_datagram: FRAMES_PER_DATAGRAM,
            frames_per_s: FRAMES_PER_S,
            burst: FRAME_BURST,
        }
    }
}

/// What a link accepts beyond CRC and signing: senders, peer locking, rates.
///
/// A frame is accepted when it passes, in order: CRC and length, signing, the peer check
/// (`udpin`: while a peer is locked, frames from other addresses are
/// [`DropReason::UnknownPeer`]; `udpout`: datagrams from anyone but the target are, unparsed),
/// the [`SourceFilter`], and the token bucket ([`DropReason::RateLimited`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TrustOptions {
    /// Accepted sender systems.
    pub sources: SourceFilter,
    /// `udpin`: the locked peer is released after this long without an accepted frame from
    /// it; the next accepted peer is then locked.
    pub peer_timeout: Duration,
    /// Frames per datagram and per second.
    pub limits: RateLimits,
}

impl Default for TrustOptions {
    fn default() -> Self {
        Self {
            sources: SourceFilter::Any,
            peer_timeout: PEER_TIMEOUT,
            limits: RateLimits::default(),
        }
    }
}

/// A token bucket of frames: `rate` tokens per second up to `burst`, starting full.
#[derive(Debug, Clone)]
struct TokenBucket {
    rate: f64,
    burst: f64,
    tokens: f64,
    last: Option<Instant>,
}

impl TokenBucket {
    fn new(limits: &RateLimits) -> Self {
        let burst = f64::from(limits.burst.max(1));
        Self {
            rate: f64::from(limits.frames_per_s),
            burst,
            tokens: burst,
            last: None,
        }
    }

    /// Take one token at `now`; `false` if the bucket is empty.
    fn take(&mut self, now: Instant) -> bool {
        if let Some(last) = self.last {
            let dt = now.saturating_duration_since(last).as_secs_f64();
            self.tokens = (self.tokens + dt * self.rate).min(self.burst);
        }
        self.last = Some(now);
        if self.tokens >= 1.0 {
            self.tokens -= 1.0;
            true
        } else {
            false
        }
    }
}

/// The `udpin` peer: the address replies go to, locked by its first accepted frame.
#[derive(Debug, Clone, Default)]
struct PeerLock {
    addr: Option<SocketAddr>,
    last_accepted: Option<Instant>,
}

impl PeerLock {
    /// `from` is not the locked peer, and the locked peer sent an accepted frame within
    /// `timeout` of `now`.
    fn rejects(&self, from: SocketAddr, now: Instant, timeout: Duration) -> bool {
        match (self.addr, self.last_accepted) {
            (Some(peer), Some(t)) => peer != from && now.saturating_duration_since(t) < timeout,
            _ => false,
        }
    }

    /// An accepted frame from `from` at `now`: lock it (logged when the peer changes).
    fn accepted(&mut self, from: SocketAddr, now: Instant, label: &str) {
        match self.addr {
            Some(peer) if peer == from => {}
            Some(peer) => info!(
                link = label,
                old = %peer,
                new = %from,
                "peer changed: the locked peer was silent for the peer timeout"
            ),
            None => info!(link = label, peer = %from, "peer locked: the link answers only it"),
        }
        self.addr = Some(from);
        self.last_accepted = Some(now);
    }
}

/// The trust state of one link: options, token bucket, `udpin` peer.
#[derive(Debug, Clone)]
struct Admission {
    trust: TrustOptions,
    bucket: TokenBucket,
    peer: PeerLock,
}

impl Admission {
    fn new(trust: TrustOptions) -> Self {
        Self {
            bucket: TokenBucket::new(&trust.limits),
            trust,
            peer: PeerLock::default(),
        }
    }

    /// The trust checks of one parsed item at `now`: drops pass through; a frame from `from`
    /// goes through the peer lock (when `locks`, i.e. `udpin`), the source filter and the
    /// token bucket.
    fn admit(
        &mut self,
        item: Received,
        from: Option<SocketAddr>,
        locks: bool,
        now: Instant,
        label: &str,
    ) -> Received {
        let Received::Frame(frame) = item else {
            return item;
        };
        let locked_from = from.filter(|_| locks);
        if let Some(addr) = locked_from {
            if self.peer.rejects(addr, now, self.trust.peer_timeout) {
                return Received::Dropped(DropReason::UnknownPeer);
            }
        }
        if let Err(reason) = self.trust.sources.check(&frame.header, &frame.msg) {
            return Received::Dropped(reason);
        }
        if !self.bucket.take(now) {
            // Over the rate, yet from the accepted sender: the locked peer is alive.
            if locked_from.is_some() && locked_from == self.peer.addr {
                self.peer.last_accepted = Some(now);
            }
            return Received::Dropped(DropReason::RateLimited);
        }
        if let Some(addr) = locked_from {
            self.peer.accepted(addr, now, label);
        }
        Received::Frame(frame)
    }
}

/// An entry of a link's receive queue: one item, or `n` drops of one reason (the frames of a
/// datagram beyond the cap, counted without parsing them).
#[derive(Debug, Clone)]
#[allow(clippy::large_enum_variant)] // Nearly every item is one frame; boxing = one more alloc.
enum Item {
    One(Received),
    Repeat(DropReason, u32),
}

/// The items of one datagram from `from` at `now`: `target` is `Some` for `udpout` (only the
/// target is heard), `None` for `udpin` (peer locking). Pure given the state.
#[allow(clippy::too_many_arguments)] // The split borrows of one link.
fn admit_datagram(
    bytes: &[u8],
    from: SocketAddr,
    target: Option<SocketAddr>,
    now: Instant,
    signing: Option<&Signing>,
    admission: &mut Admission,
    label: &str,
    out: &mut VecDeque<Item>,
) {
    if target.is_some_and(|t| t.ip() != from.ip() || t.port() != from.port()) {
        out.push_back(Item::One(Received::Dropped(DropReason::UnknownPeer)));
        return;
    }
    if bytes.is_empty() {
        out.push_back(Item::One(Received::Dropped(DropReason::Malformed)));
        return;
    }
    let locks = target.is_none();
    let cap = admission.trust.limits.frames_per_datagram;
    // A datagram is complete: no garbage run continues into the next one.
    let mut in_garbage = false;
    let (used, capped) = deframe_each(
        bytes,
        true,
        &mut in_garbage,
        signing,
        Some(from),
        cap,
        |r| {
            out.push_back(Item::One(admission.admit(r, Some(from), locks, now, label)));
        },
    );
    if capped {
        let n = count_frames(&bytes[used..]);
        if n > 0 {
            out.push_back(Item::Repeat(DropReason::RateLimited, n));
        }
    }
}

/// Frames in `buf` by their header lengths alone (no CRC): the cheap count of frames that are
/// not parsed.
fn count_frames(buf: &[u8]) -> u32 {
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

// ---------------------------------------------------------------------------------------------
// Pure framing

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

/// What [`Link::recv`] yields.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)] // Nearly every item is a frame; boxing = one more alloc.
pub enum Received {
    /// An accepted frame.
    Frame(Frame),
    /// Bytes or a frame that were dropped: `Malformed` (one per run of non-frame bytes or an
    /// unparsable payload) or `Unsigned` (missing or bad signature while signing is on).
    Dropped(DropReason),
}

/// Direction of a frame seen by a [`RawSink`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Direction {
    /// Received and accepted.
    In,
    /// Sent.
    Out,
}

/// Receives the raw bytes of every accepted incoming frame and every sent frame.
pub trait RawSink: Send + Sync {
    /// One frame; must not block for long (it runs on the link task).
    fn record(&self, direction: Direction, frame: &[u8]);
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
    let mut signed = false;
    if let Some(s) = signing {
        if signed_flag {
            let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
            buf[..raw.len()].copy_from_slice(raw);
            if !s
                .data
                .verify_signature(&MAVLinkV2MessageRaw::from_bytes_unparsed(buf))
            {
                return Received::Dropped(DropReason::Unsigned);
            }
            signed = true;
        } else if s.require_signed {
            return Received::Dropped(DropReason::Unsigned);
        }
    }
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
fn deframe_each(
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

/// One message as a MAVLink 2 frame, signed when `signing` is given.
pub fn to_frame(header: MavHeader, msg: &Msg, signing: Option<&Signing>) -> Vec<u8> {
    let mut out = Vec::with_capacity(mavlink::consts::MAX_FRAME_SIZE);
    // Writing to a Vec cannot fail, and MAVLink 2 has no MAVLink2Only error.
    let _ = mavlink::write_versioned_msg_signed(
        &mut out,
        MavlinkVersion::V2,
        header,
        msg,
        signing.map(|s| &s.data),
    );
    out
}

// ---------------------------------------------------------------------------------------------
// The link

trait StreamIo: AsyncRead + AsyncWrite + Send + Unpin {}
impl<T: AsyncRead + AsyncWrite + Send + Unpin> StreamIo for T {}

enum Transport {
    /// The peer is the link's [`Admission`] peer lock.
    UdpIn { socket: UdpSocket },
    UdpOut {
        socket: UdpSocket,
        target: SocketAddr,
    },
    Stream {
        io: Box<dyn StreamIo>,
        peer: Option<SocketAddr>,
        local: Option<SocketAddr>,
        pending: Vec<u8>,
    },
}

/// A MAVLink link: one socket, its framing state, signing and a sequence counter per sender.
pub struct Link {
    label: String,
    transport: Transport,
    signing: Option<Signing>,
    /// The next sequence number of each (system, component) sending on this link.
    sequences: HashMap<(u32, u8), u8>,
    queue: VecDeque<Item>,
    in_garbage: bool,
    rx_buf: Box<[u8]>,
    sink: Option<Arc<dyn RawSink>>,
    admission: Admission,
}

impl fmt::Debug for Link {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Link")
            .field("link", &self.label)
            .field("signing", &self.signing)
            .field("peer", &self.peer_addr())
            .finish_non_exhaustive()
    }
}

impl Link {
    /// Open `endpoint` (binds, or connects for TCP; wrap in a timeout for TCP), with the
    /// default [`TrustOptions`] (any source; see [`Link::set_trust`]). `udpout` binds
    /// `127.0.0.1:0` (`[::1]:0`) when the target is a loopback address, `0.0.0.0:0` (`[::]:0`)
    /// otherwise.
    pub async fn open(endpoint: &Endpoint, options: &LinkOptions) -> Result<Self, LinkError> {
        let label = endpoint.to_string();
        let io_err = |source| LinkError::Io {
            link: label.clone(),
            source,
        };
        let transport = match endpoint {
            Endpoint::UdpIn(addr) => Transport::UdpIn {
                socket: UdpSocket::bind(addr).await.map_err(io_err)?,
            },
            Endpoint::UdpOut(target) => Transport::UdpOut {
                socket: UdpSocket::bind(udpout_bind_addr(target))
                    .await
                    .map_err(io_err)?,
                target: *target,
            },
            Endpoint::TcpOut(addr) => {
                let stream = TcpStream::connect(addr).await.map_err(io_err)?;
                stream.set_nodelay(true).map_err(io_err)?;
                Transport::Stream {
                    peer: stream.peer_addr().ok(),
                    local: stream.local_addr().ok(),
                    io: Box::new(stream),
                    pending: Vec::new(),
                }
            }
            Endpoint::Serial { path, baud } => {
                use tokio_serial::SerialPortBuilderExt;
                let port = tokio_serial::new(path.as_str(), *baud)
                    .open_native_async()
                    .map_err(|e| io_err(io::Error::other(e)))?;
                Transport::Stream {
                    io: Box::new(port),
                    peer: None,
                    local: None,
                    pending: Vec::new(),
                }
            }
        };
        Ok(Self::with_transport(label, transport, options))
    }

    /// A link over any byte stream (a serial port opened elsewhere, an in-memory pipe).
    pub fn from_stream(
        label: impl Into<String>,
        io: impl AsyncRead + AsyncWrite + Send + Unpin + 'static,
        options: &LinkOptions,
    ) -> Self {
        let transport = Transport::Stream {
            io: Box::new(io),
            peer: None,
            local: None,
            pending: Vec::new(),
        };
        Self::with_transport(label.into(), transport, options)
    }

    fn with_transport(label: String, transport: Transport, options: &LinkOptions) -> Self {
        Self {
            label,
            transport,
            signing: options.signing.as_ref().map(Signing::new),
            sequences: HashMap::new(),
            queue: VecDeque::new(),
            in_garbage: false,
            rx_buf: vec![0u8; DATAGRAM_MAX].into_boxed_slice(),
            sink: None,
            admission: Admission::new(TrustOptions::default()),
        }
    }

    /// Apply `trust` (sources, peer timeout, rate limits) to the frames received from now on;
    /// a locked `udpin` peer stays locked.
    pub fn set_trust(&mut self, trust: TrustOptions) {
        let peer = std::mem::take(&mut self.admission.peer);
        self.admission = Admission::new(trust);
        self.admission.peer = peer;
    }

    /// The trust options in force.
    pub fn trust(&self) -> &TrustOptions {
        &self.admission.trust
    }

    /// Record every accepted incoming and every outgoing frame to `sink` (e.g. a tlog).
    pub fn set_raw_sink(&mut self, sink: Arc<dyn RawSink>) {
        self.sink = Some(sink);
    }

    /// The endpoint string the link was opened with.
    pub fn label(&self) -> &str {
        &self.label
    }

    /// The local socket address (the OS-chosen port of `udpin:...:0` / `udpout`).
    pub fn local_addr(&self) -> Option<SocketAddr> {
        match &self.transport {
            Transport::UdpIn { socket, .. } | Transport::UdpOut { socket, .. } => {
                socket.local_addr().ok()
            }
            Transport::Stream { local, .. } => *local,
        }
    }

    /// Where [`Link::send`] goes: the locked peer (`udpin`), the target (`udpout`), the
    /// stream peer (`tcpout`).
    pub fn peer_addr(&self) -> Option<SocketAddr> {
        match &self.transport {
            Transport::UdpIn { .. } => self.admission.peer.addr,
            Transport::Stream { peer, .. } => *peer,
            Transport::UdpOut { target, .. } => Some(*target),
        }
    }

    /// Signing is configured (outgoing frames are signed).
    pub fn is_signing(&self) -> bool {
        self.signing.is_some()
    }

    /// The next accepted frame or drop. Cancel-safe: a cancelled call loses nothing.
    pub async fn recv(&mut self) -> Result<Received, LinkError> {
        loop {
            match self.queue.front_mut() {
                Some(Item::Repeat(reason, n)) => {
                    let reason = *reason;
                    *n = n.saturating_sub(1);
                    if *n == 0 {
                        self.queue.pop_front();
                    }
                    return Ok(Received::Dropped(reason));
                }
                Some(Item::One(_)) => {
                    if let Some(Item::One(r)) = self.queue.pop_front() {
                        return Ok(r);
                    }
                }
                None => self.fill().await?,
            }
        }
    }

    async fn fill(&mut self) -> Result<(), LinkError> {
        let Self {
            label,
            transport,
            signing,
            queue,
            in_garbage,
            rx_buf,
            sink,
            admission,
            ..
        } = self;
        let first_new = queue.len();
        match transport {
            Transport::UdpIn { socket } => {
                let Some((n, from)) = recv_datagram(socket, rx_buf, label).await? else {
                    return Ok(());
                };
                let now = Instant::now();
                let bytes = &rx_buf[..n];
                admit_datagram(
                    bytes,
                    from,
                    None,
                    now,
                    signing.as_ref(),
                    admission,
                    label,
                    queue,
                );
            }
            Transport::UdpOut { socket, target } => {
                let Some((n, from)) = recv_datagram(socket, rx_buf, label).await? else {
                    return Ok(());
                };
                let now = Instant::now();
                let (bytes, target) = (&rx_buf[..n], Some(*target));
                admit_datagram(
                    bytes,
                    from,
                    target,
                    now,
                    signing.as_ref(),
                    admission,
                    label,
                    queue,
                );
            }
            Transport::Stream {
                io, peer, pending, ..
            } => {
                let n = match io.read(rx_buf).await {
                    Ok(0) => return Err(LinkError::Closed(label.clone())),
                    Ok(n) => n,
                    Err(e) if is_closed(&e) => return Err(LinkError::Closed(label.clone())),
                    Err(source) => {
                        return Err(LinkError::Io {
                            link: label.clone(),
                            source,
                        })
                    }
                };
                pending.extend_from_slice(&rx_buf[..n]);
                let now = Instant::now();
                let peer = *peer;
                let (used, _) = deframe_each(
                    pending,
                    false,
                    in_garbage,
                    signing.as_ref(),
                    peer,
                    usize::MAX,
                    |r| {
                        queue.push_back(Item::One(admission.admit(r, peer, false, now, label)));
                    },
                );
                pending.drain(..used);
            }
        }
        if let Some(sink) = sink {
            for item in queue.iter().skip(first_new) {
                if let Item::One(Received::Frame(f)) = item {
                    sink.record(Direction::In, &f.raw);
                }
            }
        }
        Ok(())
    }

    /// Send `msg` as MAVLink 2 from `header`'s system/component (its sequence is replaced by
    /// that sender's counter on this link), signed when a key is configured. Returns the bytes
    /// sent; `Ok(0)` from `udpin` before any peer was heard (no sequence number is used).
    pub async fn send(&mut self, header: MavHeader, msg: &Msg) -> Result<usize, LinkError> {
        let udpin_peer = self.admission.peer.addr;
        if matches!(self.transport, Transport::UdpIn { .. }) && udpin_peer.is_none() {
            return Ok(0);
        }
        let sender = (header.system_id, header.component_id);
        let header = MavHeader {
            sequence: self.sequences.get(&sender).copied().unwrap_or(0),
            ..header
        };
        let bytes = to_frame(header, msg, self.signing.as_ref());
        let io_err = |source| LinkError::Io {
            link: self.label.clone(),
            source,
        };
        match &mut self.transport {
            Transport::UdpIn { socket } => match udpin_peer {
                Some(peer) => {
                    socket.send_to(&bytes, peer).await.map_err(io_err)?;
                }
                None => return Ok(0),
            },
            Transport::UdpOut { socket, target } => {
                socket.send_to(&bytes, *target).await.map_err(io_err)?;
            }
            Transport::Stream { io, .. } => {
                let written = match io.write_all(&bytes).await {
                    Ok(()) => io.flush().await,
                    Err(e) => Err(e),
                };
                match written {
                    Ok(()) => {}
                    Err(e) if is_closed(&e) => return Err(LinkError::Closed(self.label.clone())),
                    Err(e) => return Err(io_err(e)),
                }
            }
        }
        self.sequences
            .insert(sender, header.sequence.wrapping_add(1));
        if let Some(sink) = &self.sink {
            sink.record(Direction::Out, &bytes);
        }
        Ok(bytes.len())
    }
}

/// The local address a `udpout` link binds for `target`: loopback for a loopback target (only
/// local processes can reach the socket), any interface otherwise; an OS-chosen port.
fn udpout_bind_addr(target: &SocketAddr) -> SocketAddr {
    let ip: IpAddr = match (target.ip().is_loopback(), target.is_ipv4()) {
        (true, true) => Ipv4Addr::LOCALHOST.into(),
        (true, false) => Ipv6Addr::LOCALHOST.into(),
        (false, true) => Ipv4Addr::UNSPECIFIED.into(),
        (false, false) => Ipv6Addr::UNSPECIFIED.into(),
    };
    SocketAddr::new(ip, 0)
}

/// A stream error that means the peer went away.
fn is_closed(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionReset
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::BrokenPipe
            | io::ErrorKind::UnexpectedEof
    )
}

/// One datagram; `None` after an ICMP-induced error that only concerns an earlier send.
async fn recv_datagram(
    socket: &UdpSocket,
    buf: &mut [u8],
    label: &str,
) -> Result<Option<(usize, SocketAddr)>, LinkError> {
    match socket.recv_from(buf).await {
        Ok(r) => Ok(Some(r)),
        Err(e)
            if matches!(
                e.kind(),
                io::ErrorKind::ConnectionRefused | io::ErrorKind::ConnectionReset
            ) =>
        {
            Ok(None)
        }
        Err(source) => Err(LinkError::Io {
            link: label.to_string(),
            source,
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mavlink::dialect::{apm, radiovis};

    const HDR: MavHeader = MavHeader {
        system_id: 1,
        component_id: 191,
        sequence: 7,
    };

    fn heartbeat() -> Msg {
        Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::DEFAULT))
    }

    fn rssi() -> Msg {
        Msg::Rv(radiovis::MavMessage::RADIOVIS_RSSI(
            radiovis::RADIOVIS_RSSI_DATA {
                time_usec: 5,
                rssi_dbm: -60.0,
                noise_dbm: -95.0,
                beacon_id: 1,
                receiver_id: 0,
            },
        ))
    }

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
    fn endpoints_parse_and_print() {
        for s in [
            "udpin:0.0.0.0:14550",
            "udpout:127.0.0.1:14551",
            "tcpout:127.0.0.1:5760",
            "udpin:[::1]:14550",
            "serial:/dev/ttyACM0:921600",
        ] {
            let e: Endpoint = s.parse().unwrap();
            assert_eq!(e.to_string(), s);
        }
        assert_eq!(
            "udpout:localhost:14550".parse::<Endpoint>().unwrap(),
            Endpoint::UdpOut("127.0.0.1:14550".parse().unwrap())
        );
        assert_eq!(
            "serial:COM3:57600".parse::<Endpoint>().unwrap(),
            Endpoint::Serial {
                path: "COM3".into(),
                baud: 57600
            }
        );
        for (bad, needle) in [
            ("14550", "expected udpin"),
            ("udp:1.2.3.4:5", "unknown scheme `udp`"),
            ("udpin:1.2.3.4", "no port"),
            ("udpin:1.2.3.4:99999", "port `99999`"),
            ("udpin::14550", "empty host"),
            ("serial:/dev/ttyUSB0", "PATH:BAUD"),
            ("serial:/dev/ttyUSB0:fast", "baud rate `fast`"),
            ("serial::57600", "empty serial device path"),
        ] {
            let e = bad.parse::<Endpoint>().unwrap_err();
            assert!(e.to_string().contains(needle), "{bad}: {e}");
            assert!(e.to_string().contains(bad), "{bad}: {e}");
        }
    }

    #[test]
    fn hex_keys() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899AABBCCDDEEFF";
        let key = parse_hex_key(hex).unwrap();
        assert_eq!(key[0..4], [0x00, 0x11, 0x22, 0x33]);
        assert_eq!(key[31], 0xff);
        assert!(parse_hex_key(&hex[..62]).is_none());
        assert!(parse_hex_key(&hex.replace('a', "g")).is_none());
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
            let mut pending = Vec::new();
            let mut garbage = false;
            let mut out = Vec::new();
            for piece in all.chunks(chunk) {
                pending.extend_from_slice(piece);
                let (used, _) =
                    deframe_each(&pending, false, &mut garbage, None, None, usize::MAX, |r| {
                        out.push(r)
                    });
                pending.drain(..used);
            }
            assert_eq!(frames(&out).len(), 3, "chunk {chunk}");
            assert!(pending.is_empty());
        }
    }

    #[test]
    fn signing_policy() {
        let opts = SigningOptions {
            key: [7; 32],
            link_id: 3,
            require_signed: true,
        };
        let tx = Signing::new(&opts);
        let signed = to_frame(HDR, &rssi(), Some(&tx));
        assert_eq!(signed[2] & IFLAG_SIGNED, IFLAG_SIGNED);
        let unsigned = to_frame(HDR, &rssi(), None);
        assert_eq!(signed.len(), unsigned.len() + SIGNATURE);

        let strict = Signing::new(&SigningOptions {
            link_id: 0,
            ..opts.clone()
        });
        let got = deframe(&[unsigned.clone(), signed.clone()].concat(), Some(&strict));
        assert_eq!(got[0], Received::Dropped(DropReason::Unsigned));
        match &got[1] {
            Received::Frame(f) => assert!(f.signed),
            other => panic!("{other:?}"),
        }
        // Replay of the same signed frame.
        assert_eq!(
            deframe(&signed, Some(&strict)),
            vec![Received::Dropped(DropReason::Unsigned)]
        );
        // Lax: unsigned accepted, a bad signature still rejected.
        let lax = Signing::new(&SigningOptions {
            key: [8; 32],
            require_signed: false,
            ..opts
        });
        let got = deframe(&[unsigned, signed.clone()].concat(), Some(&lax));
        assert!(matches!(&got[0], Received::Frame(f) if !f.signed));
        assert_eq!(got[1], Received::Dropped(DropReason::Unsigned));
        // No signing: signed frames parse, unverified.
        assert!(matches!(&deframe(&signed, None)[0], Received::Frame(f) if !f.signed));
    }

    #[tokio::test]
    async fn sequence_numbers_count_per_sender() {
        use tokio::io::AsyncReadExt;
        let (ours, mut theirs) = tokio::io::duplex(4096);
        let mut link = Link::from_stream("duplex", ours, &LinkOptions::default());
        let from = |component_id: u8| MavHeader {
            system_id: 1,
            component_id,
            sequence: 200, // replaced by the sender's counter
        };
        // The autopilot, the gimbal and the autopilot again, interleaved on one link.
        for comp in [1, 154, 1, 1, 154, 25] {
            link.send(from(comp), &heartbeat()).await.unwrap();
        }
        drop(link);
        let mut bytes = Vec::new();
        theirs.read_to_end(&mut bytes).await.unwrap();
        let seqs: Vec<(u8, u8)> = deframe(&bytes, None)
            .into_iter()
            .map(|r| match r {
                Received::Frame(f) => (f.header.component_id, f.header.sequence),
                other => panic!("{other:?}"),
            })
            .collect();
        assert_eq!(
            seqs,
            [(1, 0), (154, 0), (1, 1), (1, 2), (154, 1), (25, 0)],
            "one counter per (system, component), not per link"
        );
    }

    #[test]
    fn frame_len_from_header() {
        let f = to_frame(HDR, &rssi(), None);
        assert_eq!(frame_len(&f), Some(f.len()));
        assert_eq!(frame_len(&f[..2]), None);
        assert_eq!(frame_len(b"x"), None);
    }

    // -- Link trust ------------------------------------------------------------------------

    fn from_sys(system_id: u32, msg: &Msg) -> Vec<u8> {
        to_frame(MavHeader { system_id, ..HDR }, msg, None)
    }

    fn gcs_heartbeat() -> Msg {
        Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            mavtype: apm::MavType::MAV_TYPE_GCS,
            ..apm::HEARTBEAT_DATA::DEFAULT
        }))
    }

    fn only(systems: &[u8], gcs_heartbeat_unused: bool) -> SourceFilter {
        SourceFilter::Systems {
            systems: systems.to_vec(),
            gcs_heartbeat_unused,
        }
    }

    fn trust(sources: SourceFilter) -> TrustOptions {
        TrustOptions {
            sources,
            ..TrustOptions::default()
        }
    }

    /// The items of one datagram, with repeated drops expanded.
    fn datagram(
        adm: &mut Admission,
        bytes: &[u8],
        from: SocketAddr,
        target: Option<SocketAddr>,
        now: Instant,
    ) -> Vec<Received> {
        let mut q = VecDeque::new();
        admit_datagram(bytes, from, target, now, None, adm, "test", &mut q);
        q.into_iter()
            .flat_map(|item| match item {
                Item::One(r) => vec![r],
                Item::Repeat(reason, n) => vec![Received::Dropped(reason); n as usize],
            })
            .collect()
    }

    fn reasons(r: &[Received]) -> Vec<Option<DropReason>> {
        r.iter()
            .map(|r| match r {
                Received::Frame(_) => None,
                Received::Dropped(d) => Some(*d),
            })
            .collect()
    }

    fn addr(s: &str) -> SocketAddr {
        s.parse().unwrap()
    }

    #[test]
    fn source_filter_accepts_listed_systems_only() {
        let ap = only(&[1], true);
        let hdr = |system_id| MavHeader { system_id, ..HDR };
        for comp_hdr in [
            HDR,
            MavHeader {
                component_id: 154,
                ..HDR
            },
        ] {
            assert_eq!(ap.check(&comp_hdr, &heartbeat()), Ok(()), "any component");
        }
        assert_eq!(
            ap.check(&hdr(9), &heartbeat()),
            Err(DropReason::UnknownSource)
        );
        assert_eq!(ap.check(&hdr(9), &rssi()), Err(DropReason::UnknownSource));
        assert_eq!(ap.check(&hdr(300), &rssi()), Err(DropReason::UnknownSource));
        // A ground station's heartbeat routed by the autopilot: Unused, not a stranger.
        assert_eq!(
            ap.check(&hdr(255), &gcs_heartbeat()),
            Err(DropReason::Unused)
        );
        let sensors = only(&[2], false);
        assert_eq!(
            sensors.check(&hdr(255), &gcs_heartbeat()),
            Err(DropReason::UnknownSource)
        );
        assert_eq!(sensors.check(&hdr(2), &rssi()), Ok(()));
        assert_eq!(SourceFilter::Any.check(&hdr(77), &rssi()), Ok(()));
    }

    #[test]
    fn udpin_locks_its_first_accepted_peer_until_it_falls_silent() {
        let mut adm = Admission::new(trust(only(&[1], true)));
        let (a, b) = (addr("127.0.0.1:5000"), addr("127.0.0.1:6000"));
        let t0 = Instant::now();
        let ms = |n: u64| t0 + Duration::from_millis(n);
        let hb1 = from_sys(1, &heartbeat());
        let hb9 = from_sys(9, &heartbeat());
        // Dropped frames never lock: a stranger system, garbage, a GCS heartbeat.
        assert_eq!(
            reasons(&datagram(&mut adm, &hb9, b, None, ms(0))),
            [Some(DropReason::UnknownSource)]
        );
        assert_eq!(
            reasons(&datagram(&mut adm, b"junk", b, None, ms(0))),
            [Some(DropReason::Malformed)]
        );
        let gcs = from_sys(255, &gcs_heartbeat());
        assert_eq!(
            reasons(&datagram(&mut adm, &gcs, b, None, ms(0))),
            [Some(DropReason::Unused)]
        );
        assert_eq!(adm.peer.addr, None);
        // The first accepted frame locks its sender.
        assert_eq!(reasons(&datagram(&mut adm, &hb1, a, None, ms(10))), [None]);
        assert_eq!(adm.peer.addr, Some(a));
        // Others are unknown peers, whatever system they claim; the lock does not move.
        for f in [&hb1, &hb9, &gcs] {
            assert_eq!(
                reasons(&datagram(&mut adm, f, b, None, ms(20))),
                [Some(DropReason::UnknownPeer)]
            );
        }
        // A frame the filter drops does not refresh the lock; an accepted one does.
        assert_eq!(
            reasons(&datagram(&mut adm, &hb9, a, None, ms(1500))),
            [Some(DropReason::UnknownSource)]
        );
        assert_eq!(
            reasons(&datagram(&mut adm, &hb1, b, None, ms(2009))),
            [Some(DropReason::UnknownPeer)],
            "within the timeout of the last accepted frame"
        );
        assert_eq!(
            reasons(&datagram(&mut adm, &hb1, a, None, ms(2000))),
            [None]
        );
        assert_eq!(
            reasons(&datagram(&mut adm, &hb1, b, None, ms(3999))),
            [Some(DropReason::UnknownPeer)]
        );
        // Silent for the timeout: the next accepted peer is locked.
        assert_eq!(
            reasons(&datagram(&mut adm, &hb1, b, None, ms(4000))),
            [None]
        );
        assert_eq!(adm.peer.addr, Some(b));
        assert_eq!(
            reasons(&datagram(&mut adm, &hb1, a, None, ms(4001))),
            [Some(DropReason::UnknownPeer)]
        );
    }

    #[test]
    fn udpout_hears_only_its_target() {
        let mut adm = Admission::new(TrustOptions::default());
        let target = addr("127.0.0.1:14550");
        let three = [rssi(), heartbeat(), rssi()]
            .iter()
            .flat_map(|m| to_frame(HDR, m, None))
            .collect::<Vec<u8>>();
        let now = Instant::now();
        // One drop per datagram from anyone else, unparsed (garbage or frames alike).
        for stranger in ["127.0.0.1:14551", "10.0.0.1:14550"] {
            for bytes in [&three[..], b"junk", &[]] {
                assert_eq!(
                    reasons(&datagram(
                        &mut adm,
                        bytes,
                        addr(stranger),
                        Some(target),
                        now
                    )),
                    [Some(DropReason::UnknownPeer)]
                );
            }
        }
        assert_eq!(
            reasons(&datagram(&mut adm, &three, target, Some(target), now)),
            [None, None, None]
        );
        assert_eq!(adm.peer.addr, None, "udpout does not lock");
    }

    #[test]
    fn empty_datagrams_are_malformed() {
        let mut adm = Admission::new(TrustOptions::default());
        let a = addr("127.0.0.1:5000");
        let now = Instant::now();
        assert_eq!(
            reasons(&datagram(&mut adm, &[], a, None, now)),
            [Some(DropReason::Malformed)]
        );
        assert_eq!(
            reasons(&datagram(&mut adm, &[], a, Some(a), now)),
            [Some(DropReason::Malformed)]
        );
    }

    #[test]
    fn frames_beyond_the_datagram_cap_are_counted_rate_limited() {
        // An all-zero RSSI truncates to a 1-byte payload: the smallest frame, 13 bytes.
        let zero = radiovis::RADIOVIS_RSSI_DATA {
            time_usec: 0,
            rssi_dbm: 0.0,
            noise_dbm: 0.0,
            beacon_id: 0,
            receiver_id: 0,
        };
        let tiny = from_sys(1, &Msg::Rv(radiovis::MavMessage::RADIOVIS_RSSI(zero)));
        assert_eq!(tiny.len(), 13);
        let n = 5000;
        let bytes = tiny.repeat(n);
        assert!(bytes.len() <= 65_507, "fits one UDP datagram");
        let mut adm = Admission::new(trust(only(&[1], true)));
        let got = datagram(
            &mut adm,
            &bytes,
            addr("127.0.0.1:5000"),
            None,
            Instant::now(),
        );
        assert_eq!(got.len(), n);
        let passed = got
            .iter()
            .filter(|r| matches!(r, Received::Frame(_)))
            .count();
        assert_eq!(passed, FRAMES_PER_DATAGRAM);
        assert!(got[FRAMES_PER_DATAGRAM..]
            .iter()
            .all(|r| *r == Received::Dropped(DropReason::RateLimited)));
        // The count of the unparsed rest uses header lengths: garbage in between is skipped.
        let mut mixed = tiny.repeat(3);
        mixed.extend(b"xx\xfd");
        mixed.extend(tiny.repeat(2));
        assert_eq!(count_frames(&mixed), 5);
        assert_eq!(count_frames(&tiny[..5]), 0);
    }

    #[test]
    fn token_bucket_limits_accepted_frames() {
        let limits = RateLimits {
            frames_per_datagram: 1000,
            frames_per_s: 10,
            burst: 5,
        };
        let mut bucket = TokenBucket::new(&limits);
        let t0 = Instant::now();
        assert_eq!(
            (0..6).map(|_| bucket.take(t0)).collect::<Vec<_>>(),
            [true, true, true, true, true, false]
        );
        assert!(
            bucket.take(t0 + Duration::from_millis(100)),
            "10/s: one token in 100 ms"
        );
        assert!(!bucket.take(t0 + Duration::from_millis(100)));
        // A long pause refills up to the burst only.
        let later = t0 + Duration::from_secs(60);
        assert_eq!((0..6).filter(|_| bucket.take(later)).count(), 5);

        // Through the link: over the rate is RateLimited, and the locked peer stays locked.
        let mut adm = Admission::new(TrustOptions {
            limits,
            ..TrustOptions::default()
        });
        let (a, b) = (addr("127.0.0.1:5000"), addr("127.0.0.1:6000"));
        let eight = to_frame(HDR, &rssi(), None).repeat(8);
        let got = reasons(&datagram(&mut adm, &eight, a, None, t0));
        assert_eq!(got[..5], [None; 5]);
        assert_eq!(got[5..], [Some(DropReason::RateLimited); 3]);
        // Rate-limited frames from the peer still count as signs of life.
        let rssi1 = to_frame(HDR, &rssi(), None);
        let t = t0 + PEER_TIMEOUT - Duration::from_millis(1);
        assert_eq!(
            reasons(&datagram(&mut adm, &rssi1.repeat(30), a, None, t))
                .iter()
                .filter(|r| r.is_none())
                .count(),
            5
        );
        assert_eq!(
            reasons(&datagram(
                &mut adm,
                &rssi1,
                b,
                None,
                t + Duration::from_millis(2)
            )),
            [Some(DropReason::UnknownPeer)]
        );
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

    #[test]
    fn udpout_binds_loopback_for_a_loopback_target() {
        assert_eq!(
            udpout_bind_addr(&addr("127.0.0.1:14550")),
            addr("127.0.0.1:0")
        );
        assert_eq!(udpout_bind_addr(&addr("[::1]:14550")), addr("[::1]:0"));
        assert_eq!(
            udpout_bind_addr(&addr("192.168.1.5:14550")),
            addr("0.0.0.0:0")
        );
        assert_eq!(
            udpout_bind_addr(&addr("[2001:db8::1]:14550")),
            addr("[::]:0")
        );
    }

    #[derive(Default)]
    struct Capture(std::sync::Mutex<Vec<(Direction, Vec<u8>)>>);

    impl RawSink for Capture {
        fn record(&self, direction: Direction, frame: &[u8]) {
            self.0.lock().unwrap().push((direction, frame.to_vec()));
        }
    }

    #[tokio::test]
    async fn sink_records_only_accepted_frames() {
        use tokio::io::AsyncWriteExt;
        let (ours, mut theirs) = tokio::io::duplex(4096);
        let mut link = Link::from_stream("duplex", ours, &LinkOptions::default());
        link.set_trust(trust(only(&[1], false)));
        let capture = Arc::new(Capture::default());
        link.set_raw_sink(capture.clone());
        let good = from_sys(1, &rssi());
        let bytes = [from_sys(9, &rssi()), b"junk".to_vec(), good.clone()].concat();
        theirs.write_all(&bytes).await.unwrap();
        let mut got = Vec::new();
        for _ in 0..3 {
            let r = tokio::time::timeout(Duration::from_secs(2), link.recv())
                .await
                .unwrap()
                .unwrap();
            got.push(r);
        }
        assert_eq!(
            reasons(&got),
            [
                Some(DropReason::UnknownSource),
                Some(DropReason::Malformed),
                None
            ]
        );
        link.send(HDR, &heartbeat()).await.unwrap();
        let cap = capture.0.lock().unwrap();
        assert_eq!(cap.len(), 2, "the accepted frame in and the frame out");
        assert_eq!(cap[0], (Direction::In, good));
        assert_eq!(cap[1].0, Direction::Out);
    }
}
