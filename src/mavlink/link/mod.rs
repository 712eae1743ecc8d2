//! MAVLink links over tokio sockets, with drop counting, MAVLink 2 signing and link trust.
//!
//! rust-mavlink's connection objects skip bad CRCs, unknown ids and bad signatures silently
//! and retry UDP errors forever, so this module frames bytes itself: every datagram (or the
//! buffered TCP stream) is scanned for MAVLink 1 (`0xFE`) and MAVLink 2 (`0xFD`) frames whose
//! CRC checks with the CRC_EXTRA of [`Msg`]; each run of bytes between valid frames (garbage,
//! truncated frames, bad CRCs, unknown ids, unsupported incompat flags) is reported once as
//! `Malformed`, and so are empty datagrams and payloads longer than their message's full
//! length. With a signing key, signed frames must verify (replays included) and, with
//! `require_signed`, unsigned ones are dropped as `Unsigned`
//! ([`DropReason`](super::types::DropReason)).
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
//! - [`deframe`], [`StreamDeframer`] and [`to_frame`] are the pure byte-level halves, for tests
//!   and tools.
//!
//! The pieces: `endpoint` (parsing and printing endpoints), `framing` (pure: bytes to frames
//! and drops, messages to bytes), `signing` (keys, signing state, the signature policy),
//! `trust` (sources, peer lock, rate limits), `transport` (the sockets); this file joins them
//! into [`Link`].

mod endpoint;
mod framing;
mod signing;
mod transport;
mod trust;

use std::collections::{HashMap, VecDeque};
use std::fmt;
use std::io;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;

use mavlink::MavHeader;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::time::Instant;

pub use self::endpoint::{Endpoint, EndpointError};
pub use self::framing::{deframe, frame_len, to_frame, Frame, Received, StreamDeframer};
pub use self::signing::{load_key, parse_hex_key, Signing, SigningOptions};
use self::transport::{Incoming, Transport};
use self::trust::{admit_datagram, Admission, Item};
pub use self::trust::{
    RateLimits, SourceFilter, TrustOptions, FRAMES_PER_DATAGRAM, FRAMES_PER_S, FRAME_BURST,
    PEER_TIMEOUT,
};
use super::dialect::Msg;

/// Bytes of the largest UDP datagram (the receive buffer).
const DATAGRAM_MAX: usize = 65_536;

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
    /// The signing key file is unreadable or malformed.
    #[error("signing key {}: {reason}", path.display())]
    Key {
        /// The key file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// How a link is opened.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct LinkOptions {
    /// Sign outgoing frames and verify incoming signatures (None: no signing, signatures of
    /// incoming frames are not checked).
    pub signing: Option<SigningOptions>,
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

/// A MAVLink link: one socket, its framing state, signing and a sequence counter per sender.
pub struct Link {
    label: String,
    transport: Transport,
    signing: Option<Signing>,
    /// The next sequence number of each (system, component) sending on this link.
    sequences: HashMap<(u32, u8), u8>,
    queue: VecDeque<Item>,
    /// The framing state of a stream transport (datagrams are framed one by one).
    stream: StreamDeframer,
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
        match Transport::open(endpoint).await {
            Ok(transport) => Ok(Self::with_transport(label, transport, options)),
            Err(source) => Err(LinkError::Io {
                link: label,
                source,
            }),
        }
    }

    /// A link over any byte stream (a serial port opened elsewhere, an in-memory pipe).
    pub fn from_stream(
        label: impl Into<String>,
        io: impl AsyncRead + AsyncWrite + Send + Unpin + 'static,
        options: &LinkOptions,
    ) -> Self {
        Self::with_transport(label.into(), Transport::stream(io), options)
    }

    fn with_transport(label: String, transport: Transport, options: &LinkOptions) -> Self {
        Self {
            label,
            transport,
            signing: options.signing.as_ref().map(Signing::new),
            sequences: HashMap::new(),
            queue: VecDeque::new(),
            stream: StreamDeframer::default(),
            rx_buf: vec![0u8; DATAGRAM_MAX].into_boxed_slice(),
            sink: None,
            admission: Admission::new(TrustOptions::default()),
        }
    }

    /// Apply `trust` (sources, peer timeout, rate limits) to the frames received from now on;
    /// a locked `udpin` peer stays locked.
    pub fn set_trust(&mut self, trust: TrustOptions) {
        self.admission.set_trust(trust);
    }

    /// The trust options in force.
    pub fn trust(&self) -> &TrustOptions {
        self.admission.trust()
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
        self.transport.local_addr()
    }

    /// Where [`Link::send`] goes: the locked peer (`udpin`), the target (`udpout`), the
    /// stream peer (`tcpout`).
    pub fn peer_addr(&self) -> Option<SocketAddr> {
        if self.transport.is_udpin() {
            self.admission.peer()
        } else {
            self.transport.target().or(self.transport.stream_peer())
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

    /// Read once from the transport and queue what the bytes hold, after the trust checks.
    async fn fill(&mut self) -> Result<(), LinkError> {
        let Self {
            label,
            transport,
            signing,
            queue,
            stream,
            rx_buf,
            sink,
            admission,
            ..
        } = self;
        let first_new = queue.len();
        let incoming = transport.read(rx_buf, label).await?;
        let now = Instant::now();
        match incoming {
            Incoming::Datagram { len, from } => admit_datagram(
                &rx_buf[..len],
                from,
                transport.target(),
                now,
                signing.as_ref(),
                admission,
                label,
                queue,
            ),
            Incoming::Stream { len } => {
                let peer = transport.stream_peer();
                stream.push(&rx_buf[..len], signing.as_ref(), peer, |r| {
                    queue.push_back(Item::One(admission.admit(r, peer, false, now, label)));
                });
            }
            Incoming::Nothing => return Ok(()),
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
        let udpin_peer = self.admission.peer();
        if self.transport.is_udpin() && udpin_peer.is_none() {
            return Ok(0);
        }
        let sender = (header.system_id, header.component_id);
        let header = MavHeader {
            sequence: self.sequences.get(&sender).copied().unwrap_or(0),
            ..header
        };
        let bytes = to_frame(header, msg, self.signing.as_ref());
        if !self
            .transport
            .write(&bytes, udpin_peer, &self.label)
            .await?
        {
            return Ok(0);
        }
        self.sequences
            .insert(sender, header.sequence.wrapping_add(1));
        if let Some(sink) = &self.sink {
            sink.record(Direction::Out, &bytes);
        }
        Ok(bytes.len())
    }
}

/// Messages, headers and trust settings shared by the tests of the link modules.
#[cfg(test)]
mod testing {
    use std::net::SocketAddr;

    use mavlink::MavHeader;

    use super::{to_frame, Received, SourceFilter, TrustOptions};
    use crate::mavlink::dialect::{apm, radiovis, Msg};
    use crate::mavlink::types::DropReason;

    pub(super) const HDR: MavHeader = MavHeader {
        system_id: 1,
        component_id: 191,
        sequence: 7,
    };

    pub(super) fn heartbeat() -> Msg {
        Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::DEFAULT))
    }

    pub(super) fn rssi() -> Msg {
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

    /// An unsigned frame of `msg` from system `system_id`.
    pub(super) fn from_sys(system_id: u32, msg: &Msg) -> Vec<u8> {
        to_frame(MavHeader { system_id, ..HDR }, msg, None)
    }

    pub(super) fn only(systems: &[u8], gcs_heartbeat_unused: bool) -> SourceFilter {
        SourceFilter::Systems {
            systems: systems.to_vec(),
            gcs_heartbeat_unused,
        }
    }

    pub(super) fn trust(sources: SourceFilter) -> TrustOptions {
        TrustOptions {
            sources,
            ..TrustOptions::default()
        }
    }

    /// The drop reason of each item, `None` for a frame.
    pub(super) fn reasons(r: &[Received]) -> Vec<Option<DropReason>> {
        r.iter()
            .map(|r| match r {
                Received::Frame(_) => None,
                Received::Dropped(d) => Some(*d),
            })
            .collect()
    }

    pub(super) fn addr(s: &str) -> SocketAddr {
        s.parse().unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    use super::testing::{from_sys, heartbeat, only, reasons, rssi, trust, HDR};
    use crate::mavlink::types::DropReason;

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
