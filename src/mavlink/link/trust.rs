//! Link trust (`docs/mavlink.md`, "Link trust"): who may talk on a link, and how much.
//!
//! A CRC-valid frame (after the signature policy) is accepted when it passes, in order: the
//! peer check (`udpin`: while a peer is locked, frames from other addresses are
//! [`DropReason::UnknownPeer`]; `udpout`: datagrams from anyone but the target are, unparsed),
//! the [`SourceFilter`] of accepted sender systems ([`DropReason::UnknownSource`]), and a token
//! bucket of frames per second ([`DropReason::RateLimited`]); frames of one datagram beyond a
//! cap are counted [`DropReason::RateLimited`] without being parsed.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::time::Duration;

use mavlink::MavHeader;
use tokio::time::Instant;
use tracing::info;

use super::framing::{count_frames, deframe_each, Received};
use super::signing::Signing;
use crate::mavlink::dialect::{apm, Msg};
use crate::mavlink::types::DropReason;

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
pub(super) struct Admission {
    trust: TrustOptions,
    bucket: TokenBucket,
    peer: PeerLock,
}

impl Admission {
    pub(super) fn new(trust: TrustOptions) -> Self {
        Self {
            bucket: TokenBucket::new(&trust.limits),
            trust,
            peer: PeerLock::default(),
        }
    }

    /// Apply `trust` from now on (a fresh token bucket); a locked `udpin` peer stays locked.
    pub(super) fn set_trust(&mut self, trust: TrustOptions) {
        let peer = std::mem::take(&mut self.peer);
        *self = Self::new(trust);
        self.peer = peer;
    }

    /// The trust options in force.
    pub(super) fn trust(&self) -> &TrustOptions {
        &self.trust
    }

    /// The locked `udpin` peer, if any.
    pub(super) fn peer(&self) -> Option<SocketAddr> {
        self.peer.addr
    }

    /// The trust checks of one parsed item at `now`: drops pass through; a frame from `from`
    /// goes through the peer lock (when `locks`, i.e. `udpin`), the source filter and the
    /// token bucket.
    pub(super) fn admit(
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
pub(super) enum Item {
    One(Received),
    Repeat(DropReason, u32),
}

/// The items of one datagram from `from` at `now`: `target` is `Some` for `udpout` (only the
/// target is heard), `None` for `udpin` (peer locking). Pure given the state.
#[allow(clippy::too_many_arguments)] // The split borrows of one link.
pub(super) fn admit_datagram(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mavlink::dialect::radiovis;
    use crate::mavlink::link::framing::to_frame;
    use crate::mavlink::link::testing::{
        addr, from_sys, heartbeat, only, reasons, rssi, trust, HDR,
    };

    fn gcs_heartbeat() -> Msg {
        Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            mavtype: apm::MavType::MAV_TYPE_GCS,
            ..apm::HEARTBEAT_DATA::DEFAULT
        }))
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
}
