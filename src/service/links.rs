//! Link tasks: one per configured endpoint. Each owns its [`Link`], decodes accepted frames to
//! events for the core (each with its raw frame, which the core loop writes to the core log
//! beside the tlog), counts what it drops, and sends what the core queues for it.
//!
//! Link trust ([`trust_options`], `docs/mavlink.md` "Link trust"): the autopilot link accepts
//! the autopilot's system (and the sensors' when they share the link), the sensors link the
//! sensors' system, the GCS link any system; a `udpin` link answers only its locked peer; rates
//! per datagram and per link are capped. What the link drops never reaches the core or the
//! tlog. On shutdown every task ends: those still opening their endpoint at once, the others
//! after sending what is queued (bounded; then aborted).

use std::collections::HashSet;
use std::io;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tracing::{debug, info, warn};

use super::counters::Counters;
use super::{Inbound, RunOptions, ServiceError};
use crate::config::Config;
use crate::mavlink::decode::has_nonfinite_ignored;
use crate::mavlink::link::{
    load_key, Endpoint, Link, LinkError, LinkOptions, RateLimits, Received, SigningOptions,
    SourceFilter, TrustOptions,
};
use crate::mavlink::types::{DropReason, Source};
use crate::mavlink::{decode, MavHeader, Msg, Tlog};

/// How long [`Links::finish`] lets the tasks send what is queued before aborting them.
const FINISH_TIMEOUT: Duration = Duration::from_secs(2);

/// At most one "core busy" summary warning per link in this period.
const CORE_BUSY_WARN_PERIOD: Duration = Duration::from_secs(1);

/// Which link an event came in on, or a frame goes out on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinkRole {
    /// The autopilot's link.
    Autopilot,
    /// The radio and camera link (the autopilot link when not configured).
    Sensors,
    /// The ground station link.
    Gcs,
}

impl LinkRole {
    /// The role's number in the core log ([`crate::mavlink::tlog::CoreLog`]): autopilot 0,
    /// sensors 1, GCS 2.
    pub fn log_index(self) -> u8 {
        match self {
            LinkRole::Autopilot => 0,
            LinkRole::Sensors => 1,
            LinkRole::Gcs => 2,
        }
    }

    /// The configuration key of the role's endpoint, e.g. `links.autopilot`.
    pub fn config_key(self) -> &'static str {
        match self {
            LinkRole::Autopilot => "links.autopilot",
            LinkRole::Sensors => "links.sensors",
            LinkRole::Gcs => "links.gcs",
        }
    }

    /// The role numbered `index` in the core log ([`LinkRole::log_index`]).
    pub fn from_log_index(index: u8) -> Option<Self> {
        match index {
            0 => Some(LinkRole::Autopilot),
            1 => Some(LinkRole::Sensors),
            2 => Some(LinkRole::Gcs),
            _ => None,
        }
    }
}

/// An event for the core with the frame it was decoded from (the core log records both).
#[derive(Debug)]
pub(crate) struct Arrival {
    /// The event and its link.
    pub inbound: Inbound,
    /// The frame's bytes as received.
    pub frame: Vec<u8>,
}

type Queue = mpsc::Sender<(MavHeader, Msg)>;

/// Where the core queues outgoing frames; never blocks (a full queue drops and counts).
#[derive(Clone)]
pub(crate) struct Outbound {
    autopilot: Queue,
    sensors: Option<Queue>,
    gcs: Option<Queue>,
    counters: Counters,
}

impl Outbound {
    fn queue(&self, role: LinkRole) -> Option<&Queue> {
        match role {
            LinkRole::Autopilot => Some(&self.autopilot),
            LinkRole::Sensors => self.sensors.as_ref(),
            LinkRole::Gcs => self.gcs.as_ref(),
        }
    }

    /// Queue `msg` from `own` on the link of `role` (if that link exists).
    pub(crate) fn send(&self, role: LinkRole, own: Source, msg: Msg) {
        let Some(q) = self.queue(role) else { return };
        let header = MavHeader {
            system_id: own.system.into(),
            component_id: own.component,
            sequence: 0,
        };
        if q.try_send((header, msg)).is_err() {
            self.counters.send_failure();
        }
    }
}

/// The running link tasks.
pub(crate) struct Links {
    /// Queues to the links.
    pub outbound: Outbound,
    tasks: Vec<JoinHandle<()>>,
    tlog: Option<Tlog>,
    /// Set to `true` (or dropped) on shutdown: ends the tasks still opening their endpoint.
    stop: watch::Sender<bool>,
}

impl Links {
    /// Close the queues and signal the stop; let each open link send what is queued (within
    /// [`FINISH_TIMEOUT`] for all), abort what is left, and flush the tlog. When this returns,
    /// no link task is running.
    pub(crate) async fn finish(self) {
        let Links {
            outbound,
            tasks,
            tlog,
            stop,
        } = self;
        drop(outbound);
        stop.send_replace(true);
        let deadline = Instant::now() + FINISH_TIMEOUT;
        for mut t in tasks {
            if tokio::time::timeout_at(deadline, &mut t).await.is_err() {
                warn!(
                    timeout_s = FINISH_TIMEOUT.as_secs_f64(),
                    "a link task did not finish in time: aborted"
                );
                t.abort();
                // Resolves once the task is gone (cancelled at its next await point).
                let _ = t.await;
            }
        }
        if let Some(t) = tlog {
            match t.flush() {
                Ok(()) => info!(
                    frames = t.frames(),
                    rotations = t.rotations(),
                    "tlog flushed"
                ),
                Err(e) => warn!(error = %e, "tlog flush failed"),
            }
        }
    }
}

/// The trust options of the link of `role`: its accepted source systems (autopilot link: the
/// autopilot's system, plus the sensors' when they have no link of their own, and ground
/// stations' HEARTBEATs counted `Unused`; sensors link: the sensors' system; GCS link: any),
/// the peer timeout (`autopilot.link_timeout_s`) and the default rate limits.
pub(crate) fn trust_options(cfg: &Config, role: LinkRole) -> TrustOptions {
    let sources = match role {
        LinkRole::Autopilot => {
            let mut systems = vec![cfg.autopilot.system_id];
            if cfg.links.sensors.is_none() && cfg.sensors.system_id != cfg.autopilot.system_id {
                systems.push(cfg.sensors.system_id);
            }
            SourceFilter::Systems {
                systems,
                gcs_heartbeat_unused: true,
            }
        }
        LinkRole::Sensors => SourceFilter::Systems {
            systems: vec![cfg.sensors.system_id],
            gcs_heartbeat_unused: false,
        },
        LinkRole::Gcs => SourceFilter::Any,
    };
    TrustOptions {
        sources,
        peer_timeout: Duration::try_from_secs_f64(cfg.autopilot.link_timeout_s)
            .unwrap_or(crate::mavlink::link::PEER_TIMEOUT),
        limits: RateLimits::default(),
    }
}

/// Completes when the stop is signalled or its sender is gone.
async fn stopped(stop: &mut watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// Open every configured link and start its task. UDP and serial endpoints are opened here,
/// so that a port in use or a missing device fails the start ([`ServiceError::LinkOpen`]);
/// `tcpout` connects inside its task, retrying until the peer listens.
pub(crate) async fn start(
    cfg: &Config,
    opts: &RunOptions,
    counters: Counters,
    inbound: mpsc::Sender<Arrival>,
) -> Result<Links, ServiceError> {
    let signing = match &cfg.signing.key_file {
        Some(path) => Some(SigningOptions {
            key: load_key(path).map_err(ServiceError::SigningKey)?,
            link_id: cfg.signing.link_id,
            require_signed: cfg.signing.require_signed,
        }),
        None => None,
    };
    let options = LinkOptions { signing };
    let tlog = match &opts.tlog {
        Some(p) => Some(
            Tlog::create_capped(p, opts.tlog_max_bytes).map_err(|source| ServiceError::Tlog {
                path: p.clone(),
                source,
            })?,
        ),
        None => None,
    };
    let autopilot = open_at_start(LinkRole::Autopilot, &cfg.links.autopilot, &options).await?;
    let sensors = match &cfg.links.sensors {
        Some(spec) => Some(open_at_start(LinkRole::Sensors, spec, &options).await?),
        None => None,
    };
    let gcs = match &cfg.links.gcs {
        Some(spec) => Some(open_at_start(LinkRole::Gcs, spec, &options).await?),
        None => None,
    };
    let (stop, stop_rx) = watch::channel(false);
    let mut tasks = Vec::new();
    let mut spawn = |opening: Opening| -> Queue {
        let (tx, rx) = mpsc::channel(256);
        let task = LinkTask {
            role: opening.role,
            endpoint: opening.endpoint,
            options: options.clone(),
            trust: trust_options(cfg, opening.role),
            tlog: tlog.clone(),
            counters: counters.clone(),
            inbound: inbound.clone(),
            stop: stop_rx.clone(),
        };
        tasks.push(tokio::spawn(task.run(opening.link, rx)));
        tx
    };
    let autopilot = spawn(autopilot);
    let sensors = sensors.map(&mut spawn);
    let gcs = gcs.map(&mut spawn);
    Ok(Links {
        outbound: Outbound {
            autopilot,
            sensors,
            gcs,
            counters,
        },
        tasks,
        tlog,
        stop,
    })
}

/// A configured link at start: its endpoint, and the link unless it is `tcpout`.
struct Opening {
    role: LinkRole,
    endpoint: Endpoint,
    /// `None` for `tcpout`: its task connects.
    link: Option<Link>,
}

/// Open the endpoint of `role` now unless it is `tcpout`.
async fn open_at_start(
    role: LinkRole,
    endpoint: &Endpoint,
    options: &LinkOptions,
) -> Result<Opening, ServiceError> {
    let endpoint = endpoint.clone();
    let link = match endpoint {
        Endpoint::TcpOut(_) => None,
        _ => match Link::open(&endpoint, options).await {
            Ok(link) => Some(link),
            Err(source) => {
                return Err(ServiceError::LinkOpen {
                    role,
                    endpoint,
                    source,
                })
            }
        },
    };
    Ok(Opening {
        role,
        endpoint,
        link,
    })
}

/// Why opening `endpoint` failed and what to do, for the one line the service prints: the
/// OS's words (without the error number), then a hint by the kind of error.
pub(crate) fn open_failure(endpoint: &Endpoint, error: &LinkError) -> String {
    let LinkError::Io { source, .. } = error else {
        return error.to_string();
    };
    let os_text = source.to_string();
    let text = lower_first(os_text.split(" (os error ").next().unwrap_or(&os_text));
    let serial = matches!(endpoint, Endpoint::Serial { .. });
    let hint = match source.kind() {
        io::ErrorKind::AddrInUse => {
            "another process holds the port; stop it or choose another address in [links]"
        }
        io::ErrorKind::AddrNotAvailable => {
            "no interface of this machine has that address; use one of its addresses (or \
             0.0.0.0) in [links]"
        }
        io::ErrorKind::NotFound if serial => {
            "check the device path and that the device is plugged in, or correct it in [links]"
        }
        io::ErrorKind::PermissionDenied if serial => {
            "give this user access to the device (e.g. the dialout group) or choose another \
             in [links]"
        }
        io::ErrorKind::PermissionDenied => {
            "ports below 1024 need privileges; choose another port in [links]"
        }
        _ => "check the endpoint in [links]",
    };
    format!("{text} — {hint}")
}

/// `text` with its first character in lower case ("Address already in use" -> "address ...").
fn lower_first(text: &str) -> String {
    let mut chars = text.chars();
    chars
        .next()
        .map(|c| c.to_lowercase().chain(chars).collect())
        .unwrap_or_default()
}

/// What one link task needs besides its link and its queue.
struct LinkTask {
    role: LinkRole,
    endpoint: Endpoint,
    options: LinkOptions,
    trust: TrustOptions,
    tlog: Option<Tlog>,
    counters: Counters,
    inbound: mpsc::Sender<Arrival>,
    stop: watch::Receiver<bool>,
}

impl LinkTask {
    /// Run the link (`first`, if opened at start; else opened here) until the core is gone;
    /// a stream link (TCP, serial) whose peer closes is reopened.
    async fn run(mut self, mut first: Option<Link>, mut rx: mpsc::Receiver<(MavHeader, Msg)>) {
        loop {
            let opened = match first.take() {
                Some(link) => Some(link),
                None => tokio::select! {
                    link = open_with_retry(&self.endpoint, &self.options) => link,
                    () = stopped(&mut self.stop) => None,
                },
            };
            let Some(mut link) = opened else {
                return;
            };
            info!(link = %self.endpoint, local = ?link.local_addr(), "link open");
            link.set_trust(self.trust.clone());
            if let Some(t) = &self.tlog {
                link.set_raw_sink(Arc::new(t.clone()));
            }
            match run_link(self.role, link, &mut rx, &self.counters, &self.inbound).await {
                LinkEnd::Finished => return,
                LinkEnd::Closed => {
                    warn!(link = %self.endpoint, "link closed by the peer, reopening")
                }
            }
        }
    }
}

/// Open `endpoint`, retrying with a growing delay (up to 5 s) until it opens.
async fn open_with_retry(endpoint: &Endpoint, options: &LinkOptions) -> Option<Link> {
    let mut delay = Duration::from_millis(200);
    loop {
        match tokio::time::timeout(Duration::from_secs(5), Link::open(endpoint, options)).await {
            Ok(Ok(link)) => return Some(link),
            Ok(Err(e)) => warn!(link = %endpoint, error = %e, "cannot open link, retrying"),
            Err(_) => warn!(link = %endpoint, "opening the link timed out, retrying"),
        }
        tokio::time::sleep(delay).await;
        delay = (delay * 2).min(Duration::from_secs(5));
    }
}

enum LinkEnd {
    /// The core is gone and everything queued was sent.
    Finished,
    /// The stream peer closed the connection.
    Closed,
}

/// Rate-limits a repeated warning: the first occurrence is reported at once, later ones at
/// most once per `period`, with the count since the last report.
#[derive(Debug)]
struct WarnLimiter {
    period: Duration,
    last: Option<Instant>,
    pending: u64,
}

impl WarnLimiter {
    fn new(period: Duration) -> Self {
        Self {
            period,
            last: None,
            pending: 0,
        }
    }

    /// One more occurrence at `now`: `Some(n)` when a warning is due, `n` occurrences since
    /// the last one (this one included); `None` while within the period.
    fn hit(&mut self, now: Instant) -> Option<u64> {
        self.pending += 1;
        match self.last {
            Some(t) if now.saturating_duration_since(t) < self.period => None,
            _ => {
                self.last = Some(now);
                Some(std::mem::take(&mut self.pending))
            }
        }
    }

    /// Occurrences not yet reported (for a last summary).
    fn take_pending(&mut self) -> u64 {
        std::mem::take(&mut self.pending)
    }
}

/// Hand `arrival` to the core without waiting; a full queue drops it as `CoreBusy` (warned at
/// most once a second per link, with the count).
fn forward(
    inbound: &mpsc::Sender<Arrival>,
    arrival: Arrival,
    counters: &Counters,
    busy: &mut WarnLimiter,
    label: &str,
) {
    if inbound.try_send(arrival).is_ok() {
        return;
    }
    counters.drop(DropReason::CoreBusy);
    match busy.hit(Instant::now()) {
        Some(1) => warn!(
            link = label,
            "core busy: event dropped (later ones summarised at most once a second; all \
             counted as core_busy)"
        ),
        Some(n) => warn!(link = label, dropped = n, "core busy: events dropped"),
        None => {}
    }
}

/// What a drop reason at the link means, for the first log line of each kind.
fn link_drop_text(reason: DropReason) -> &'static str {
    match reason {
        DropReason::UnknownSource => "dropped a frame from a system this link does not accept",
        DropReason::UnknownPeer => {
            "dropped input from an address other than the link's peer (udpin: the locked \
             peer; udpout: the target)"
        }
        DropReason::RateLimited => {
            "dropped frames over the link's rate limits (frames per datagram or per second)"
        }
        _ => {
            "dropped bytes that are no valid MAVLink frame (bad CRC, an id outside the \
             dialect, truncated, too long, empty, or unsigned where signing is required)"
        }
    }
}

async fn run_link(
    role: LinkRole,
    mut link: Link,
    outgoing: &mut mpsc::Receiver<(MavHeader, Msg)>,
    counters: &Counters,
    inbound: &mpsc::Sender<Arrival>,
) -> LinkEnd {
    let mut busy = WarnLimiter::new(CORE_BUSY_WARN_PERIOD);
    let end = link_loop(role, &mut link, outgoing, counters, inbound, &mut busy).await;
    let unreported = busy.take_pending();
    if unreported > 0 {
        warn!(
            link = link.label(),
            dropped = unreported,
            "core busy: events dropped"
        );
    }
    end
}

async fn link_loop(
    role: LinkRole,
    link: &mut Link,
    outgoing: &mut mpsc::Receiver<(MavHeader, Msg)>,
    counters: &Counters,
    inbound: &mpsc::Sender<Arrival>,
    busy: &mut WarnLimiter,
) -> LinkEnd {
    // Kinds of drop already logged at info: (reason, message id; u32::MAX for raw bytes).
    let mut first_drops: HashSet<(DropReason, u32)> = HashSet::new();
    loop {
        tokio::select! {
            biased;
            out = outgoing.recv() => match out {
                Some((header, msg)) => match link.send(header, &msg).await {
                    Ok(_) => counters.frame_out(),
                    Err(e) => {
                        counters.send_failure();
                        debug!(link = link.label(), error = %e, "send failed");
                    }
                },
                // The core is gone: everything queued has been sent.
                None => return LinkEnd::Finished,
            },
            received = link.recv() => match received {
                Ok(Received::Frame(frame)) => {
                    counters.frame_in();
                    match decode(&frame.header, &frame.msg) {
                        Ok(event) => {
                            if has_nonfinite_ignored(&frame.msg) {
                                counters.ignored_nonfinite();
                            }
                            let arrival = Arrival { inbound: Inbound { role, event }, frame: frame.raw };
                            forward(inbound, arrival, counters, busy, link.label());
                        }
                        Err(reason) => {
                            counters.drop(reason);
                            let id = mavlink::Message::message_id(&frame.msg);
                            let name = mavlink::Message::message_name(&frame.msg);
                            let src = (frame.header.system_id, frame.header.component_id);
                            if reason != DropReason::Unused && first_drops.insert((reason, id)) {
                                info!(
                                    link = link.label(),
                                    reason = reason.name(),
                                    message = name,
                                    id,
                                    ?src,
                                    "dropped input (the first of its kind is logged here; \
                                     later ones at debug, all in the drop counters)"
                                );
                            } else {
                                debug!(link = link.label(), reason = reason.name(), message = name, ?src, "dropped frame");
                            }
                        }
                    }
                }
                Ok(Received::Dropped(reason)) => {
                    counters.drop(reason);
                    if reason != DropReason::Unused && first_drops.insert((reason, u32::MAX)) {
                        info!(
                            link = link.label(),
                            reason = reason.name(),
                            "{}; later ones at debug, all in the drop counters",
                            link_drop_text(reason)
                        );
                    } else {
                        debug!(link = link.label(), reason = reason.name(), "dropped at the link");
                    }
                }
                Err(LinkError::Closed(_)) => return LinkEnd::Closed,
                Err(e) => {
                    warn!(link = link.label(), error = %e, "receive failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mavlink::types::Event;

    #[test]
    fn each_role_accepts_its_systems() {
        let mut cfg = Config::default();
        cfg.autopilot.system_id = 1;
        cfg.sensors.system_id = 2;
        cfg.autopilot.link_timeout_s = 0.75;
        cfg.links.sensors = None;
        let systems = |cfg: &Config, role| match trust_options(cfg, role).sources {
            SourceFilter::Systems {
                systems,
                gcs_heartbeat_unused,
            } => Some((systems, gcs_heartbeat_unused)),
            SourceFilter::Any => None,
        };
        // Sensors on the autopilot link: both systems there.
        assert_eq!(systems(&cfg, LinkRole::Autopilot), Some((vec![1, 2], true)));
        cfg.links.sensors = Some("udpin:127.0.0.1:14560".parse().unwrap());
        assert_eq!(systems(&cfg, LinkRole::Autopilot), Some((vec![1], true)));
        assert_eq!(systems(&cfg, LinkRole::Sensors), Some((vec![2], false)));
        assert_eq!(systems(&cfg, LinkRole::Gcs), None);
        // Shared system id: listed once.
        cfg.sensors.system_id = 1;
        cfg.links.sensors = None;
        assert_eq!(systems(&cfg, LinkRole::Autopilot), Some((vec![1], true)));
        let t = trust_options(&cfg, LinkRole::Gcs);
        assert_eq!(t.peer_timeout, Duration::from_millis(750));
        assert_eq!(t.limits, RateLimits::default());
    }

    #[test]
    fn warnings_are_summarised_at_most_once_a_period() {
        let mut w = WarnLimiter::new(Duration::from_secs(1));
        let t0 = Instant::now();
        let at = |ms| t0 + Duration::from_millis(ms);
        assert_eq!(w.hit(at(0)), Some(1), "the first at once");
        assert_eq!(w.hit(at(100)), None);
        assert_eq!(w.hit(at(999)), None);
        assert_eq!(
            w.hit(at(1000)),
            Some(3),
            "then the count since the last one"
        );
        assert_eq!(w.hit(at(1500)), None);
        assert_eq!(w.take_pending(), 1);
        assert_eq!(w.take_pending(), 0);
        assert_eq!(w.hit(at(5000)), Some(1));
    }

    #[test]
    fn a_full_core_queue_counts_core_busy() {
        let (tx, mut rx) = mpsc::channel(1);
        let counters = Counters::default();
        let mut busy = WarnLimiter::new(CORE_BUSY_WARN_PERIOD);
        let event = || Arrival {
            inbound: Inbound {
                role: LinkRole::Autopilot,
                event: Event::SysStatus {
                    src: Source {
                        system: 1,
                        component: 1,
                    },
                    prearm_ok: None,
                },
            },
            frame: Vec::new(),
        };
        for _ in 0..4 {
            forward(&tx, event(), &counters, &mut busy, "test");
        }
        let s = counters.snapshot();
        assert_eq!(s.dropped(DropReason::CoreBusy), 3);
        assert_eq!(s.send_failures, 0, "a busy core is not a send failure");
        assert!(rx.try_recv().is_ok());
    }

    #[test]
    fn open_failures_say_what_to_do() {
        let udp: Endpoint = "udpin:127.0.0.1:14550".parse().unwrap();
        let serial: Endpoint = "serial:/dev/ttyX:57600".parse().unwrap();
        let io_err = |kind: io::ErrorKind| LinkError::Io {
            link: "x".into(),
            source: io::Error::new(kind, "Some OS words"),
        };
        for (endpoint, kind, hint) in [
            (
                &udp,
                io::ErrorKind::AddrInUse,
                "another process holds the port",
            ),
            (
                &udp,
                io::ErrorKind::AddrNotAvailable,
                "no interface of this machine",
            ),
            (&udp, io::ErrorKind::PermissionDenied, "ports below 1024"),
            (&serial, io::ErrorKind::PermissionDenied, "dialout"),
            (&serial, io::ErrorKind::NotFound, "plugged in"),
            (&udp, io::ErrorKind::Other, "check the endpoint"),
        ] {
            let text = open_failure(endpoint, &io_err(kind));
            assert!(text.starts_with("some OS words — "), "{text}");
            assert!(text.contains(hint), "{kind:?}: {text}");
        }
        let closed = LinkError::Closed("tcpout:1.2.3.4:5".into());
        assert_eq!(open_failure(&udp, &closed), closed.to_string());
        let os = LinkError::Io {
            link: "x".into(),
            source: io::Error::from_raw_os_error(98),
        };
        assert!(!open_failure(&udp, &os).contains("os error"));
    }

    #[tokio::test]
    async fn finish_ends_a_task_stuck_opening_its_endpoint() {
        // A TCP port nobody listens on: the link task retries opening it forever.
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .unwrap();
        let mut cfg = Config::default();
        cfg.links.autopilot = format!("tcpout:127.0.0.1:{port}").parse().unwrap();
        cfg.links.sensors = None;
        cfg.links.gcs = None;
        let (tx, _rx) = mpsc::channel(8);
        let links = tokio::time::timeout(
            Duration::from_secs(2),
            start(&cfg, &RunOptions::default(), Counters::default(), tx),
        )
        .await
        .unwrap()
        .unwrap();
        let handles: Vec<_> = links.tasks.iter().map(|t| t.abort_handle()).collect();
        assert_eq!(handles.len(), 1);
        // Well before FINISH_TIMEOUT: the stop signal, not the abort, ended it.
        tokio::time::timeout(FINISH_TIMEOUT / 2, links.finish())
            .await
            .expect("finish returns at once");
        assert!(handles.iter().all(|h| h.is_finished()));
    }
}
