//! Link tasks: one per configured endpoint. Each owns its [`Link`], decodes accepted frames to
//! events for the core, counts what it drops, and sends what the core queues for it.

use std::collections::HashSet;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tracing::{debug, info, warn};

use super::counters::Counters;
use super::{Inbound, RunOptions};
use crate::config::Config;
use crate::mavlink::encode::encode;
use crate::mavlink::link::{load_key, Endpoint, Link, LinkOptions, Received, SigningOptions};
use crate::mavlink::types::{Command, DropReason, Source};
use crate::mavlink::{decode, MavHeader, Msg, Tlog};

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

    /// Queue `cmd` on every link (HEARTBEAT).
    pub(crate) fn send_all(&self, own: Source, cmd: &Command) {
        for role in [LinkRole::Autopilot, LinkRole::Sensors, LinkRole::Gcs] {
            if self.queue(role).is_some() {
                self.send(role, own, encode(cmd, broadcast()));
            }
        }
    }

    /// Queue a status message (RADIOVIS_ESTIMATE) for the sensors and GCS links. The autopilot
    /// link is skipped when it is separate: ArduPilot drops ids it does not know.
    pub(crate) fn send_status(&self, own: Source, cmd: &Command) {
        let msg = encode(cmd, broadcast());
        match &self.sensors {
            Some(_) => self.send(LinkRole::Sensors, own, msg.clone()),
            None => self.send(LinkRole::Autopilot, own, msg.clone()),
        }
        self.send(LinkRole::Gcs, own, msg);
    }

    /// Queue `cmd` for the GCS link only.
    pub(crate) fn send_gcs(&self, own: Source, cmd: &Command) {
        if self.gcs.is_some() {
            self.send(LinkRole::Gcs, own, encode(cmd, broadcast()));
        }
    }
}

fn broadcast() -> Source {
    Source {
        system: 0,
        component: 0,
    }
}

/// The running link tasks.
pub(crate) struct Links {
    /// Queues to the links.
    pub outbound: Outbound,
    tasks: Vec<JoinHandle<()>>,
    tlog: Option<Tlog>,
}

impl Links {
    /// Close the queues, let each task send what is queued, and flush the tlog.
    pub(crate) async fn finish(self) {
        let Links {
            outbound,
            tasks,
            tlog,
        } = self;
        drop(outbound);
        for t in tasks {
            if tokio::time::timeout(Duration::from_secs(2), t)
                .await
                .is_err()
            {
                warn!("a link task did not finish within 2 s");
            }
        }
        if let Some(t) = tlog {
            match t.flush() {
                Ok(()) => info!(frames = t.frames(), "tlog flushed"),
                Err(e) => warn!(error = %e, "tlog flush failed"),
            }
        }
    }
}

/// Open every configured link and start its task.
pub(crate) async fn start(
    cfg: &Config,
    opts: &RunOptions,
    counters: Counters,
    inbound: mpsc::Sender<Inbound>,
) -> anyhow::Result<Links> {
    let signing = match &cfg.signing.key_file {
        Some(path) => Some(SigningOptions {
            key: load_key(path)?,
            link_id: cfg.signing.link_id,
            require_signed: cfg.signing.require_signed,
        }),
        None => None,
    };
    let options = LinkOptions { signing };
    let tlog = match &opts.tlog {
        Some(p) => Some(Tlog::create(p).with_context(|| format!("cannot create {}", p.display()))?),
        None => None,
    };
    let mut tasks = Vec::new();
    let mut open = |role: LinkRole, spec: &str| -> anyhow::Result<Queue> {
        let endpoint: Endpoint = spec
            .parse()
            .with_context(|| format!("bad endpoint {spec:?}"))?;
        let (tx, rx) = mpsc::channel(256);
        let options = options.clone();
        let counters = counters.clone();
        let inbound = inbound.clone();
        let tlog = tlog.clone();
        let spec = spec.to_string();
        // Opening is synchronous for UDP; TCP connects inside the task with retries.
        tasks.push(tokio::spawn(async move {
            let mut rx = rx;
            // A stream link (TCP, serial) whose peer closes is reopened.
            loop {
                let Some(mut link) = open_with_retry(&endpoint, &options, &spec).await else {
                    return;
                };
                if let Some(t) = &tlog {
                    link.set_raw_sink(Arc::new(t.clone()));
                }
                match run_link(role, link, &mut rx, &counters, &inbound).await {
                    LinkEnd::Finished => return,
                    LinkEnd::Closed => warn!(link = %spec, "link closed by the peer, reopening"),
                }
            }
        }));
        Ok(tx)
    };
    let autopilot = open(LinkRole::Autopilot, &cfg.links.autopilot)?;
    let sensors = cfg
        .links
        .sensors
        .as_deref()
        .map(|s| open(LinkRole::Sensors, s))
        .transpose()?;
    let gcs = cfg
        .links
        .gcs
        .as_deref()
        .map(|s| open(LinkRole::Gcs, s))
        .transpose()?;
    Ok(Links {
        outbound: Outbound {
            autopilot,
            sensors,
            gcs,
            counters,
        },
        tasks,
        tlog,
    })
}

async fn open_with_retry(endpoint: &Endpoint, options: &LinkOptions, spec: &str) -> Option<Link> {
    let mut delay = Duration::from_millis(200);
    loop {
        match tokio::time::timeout(Duration::from_secs(5), Link::open(endpoint, options)).await {
            Ok(Ok(link)) => {
                info!(link = spec, local = ?link.local_addr(), "link open");
                return Some(link);
            }
            Ok(Err(e @ crate::mavlink::link::LinkError::Unsupported(_))) => {
                warn!(error = %e, "link unavailable");
                return None;
            }
            Ok(Err(e)) => warn!(link = spec, error = %e, "cannot open link, retrying"),
            Err(_) => warn!(link = spec, "opening the link timed out, retrying"),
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

async fn run_link(
    role: LinkRole,
    mut link: Link,
    outgoing: &mut mpsc::Receiver<(MavHeader, Msg)>,
    counters: &Counters,
    inbound: &mpsc::Sender<Inbound>,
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
                            if inbound.try_send(Inbound { role, event }).is_err() {
                                warn!(link = link.label(), "core busy: event dropped");
                                counters.send_failure();
                            }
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
                    if first_drops.insert((reason, u32::MAX)) {
                        info!(
                            link = link.label(),
                            reason = reason.name(),
                            "dropped bytes that are no valid MAVLink frame (bad CRC, an id \
                             outside the dialect, truncated, or unsigned where signing is \
                             required); later ones at debug"
                        );
                    } else {
                        debug!(link = link.label(), reason = reason.name(), "dropped bytes");
                    }
                }
                Err(crate::mavlink::link::LinkError::Closed(_)) => return LinkEnd::Closed,
                Err(e) => {
                    warn!(link = link.label(), error = %e, "receive failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                }
            },
        }
    }
}
