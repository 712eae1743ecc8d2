//! The radiovis service: tokio tasks around the pure core.
//!
//! ```text
//!   autopilot link ─┐                         ┌─> autopilot link (setpoints, gimbal, commands)
//!   sensors link  ──┼─ link tasks ─ mpsc ─> core ─┼─> sensors link (RADIOVIS_ESTIMATE)
//!   gcs link      ──┘  (decode,   Inbound   │     └─> gcs link (status, estimates)
//!                       count drops)         └─ watch<Status> (latest state, for tests and status)
//! ```
//! - link tasks (`links.rs`): one per endpoint (UDP and serial opened before the run starts,
//!   so that a port in use fails it); parse frames, verify signatures, record the tlog, decode
//!   to [`Event`](crate::mavlink::types::Event)s and send what the core queues for them.
//! - core (`Core` below): the input gate, the autopilot [`supervisor::Supervisor`], the
//!   [`tracker::Tracker`] (filter + controller per camera frame), streaming and failsafes. It
//!   selects on inbound events, a 20 ms tick and the shutdown future; nothing in it blocks.
//! - shutdown: on the shutdown future the core sends a hold setpoint, releases gimbal control,
//!   lets the link tasks drain their queues and flush the tlog, and `run` returns.
//! - core log: with a tlog, every call into the core (start and configuration, tick, event
//!   with its link and raw frame, stop) is also recorded with its service time in
//!   `<tlog>.core` ([`crate::mavlink::tlog::CoreLog`]), so a replay reproduces the flight's
//!   estimates exactly (`docs/replay.md`).

mod core;
pub mod counters;
pub mod gate;
mod links;
pub mod supervisor;
pub mod tracker;

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{mpsc, watch};
use tokio::time::Instant;
use tracing::info;

pub use self::core::{Core, Inbound, Outbox, Outgoing};
use crate::config::Config;
use crate::mavlink::encode::encode;
use crate::mavlink::link::{Endpoint, LinkError};
use crate::mavlink::tlog::{self, core_log_path, CoreLog};
use crate::mavlink::types::Source;
use counters::{CounterSnapshot, Counters};
pub use links::LinkRole;
use links::{Arrival, Outbound};
use supervisor::Phase;

/// Why the service could not run.
#[derive(Debug, thiserror::Error)]
pub enum ServiceError {
    /// The signing key file could not be read or parsed.
    #[error(
        "cannot load signing.key_file: {0} — create the key as config/default.toml [signing] \
         says, or correct signing.key_file"
    )]
    SigningKey(#[source] LinkError),
    /// A link could not be opened at start (a UDP port, a serial device).
    #[error(
        "cannot open {} {endpoint}: {}",
        .role.config_key(),
        links::open_failure(.endpoint, .source)
    )]
    LinkOpen {
        /// The link.
        role: LinkRole,
        /// Its endpoint.
        endpoint: Endpoint,
        /// Why it did not open.
        #[source]
        source: LinkError,
    },
    /// The tlog file could not be created.
    #[error("cannot create the tlog {}: {source}", path.display())]
    Tlog {
        /// Where.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The filter could not be built from the configuration.
    #[error("filter: {0}")]
    Filter(#[from] crate::estimator::FilterError),
}

/// Options that are not part of the configuration file.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Record every accepted frame in and every frame out to this pymavlink-compatible .tlog
    /// file (frames dropped at a link are not recorded), and every call into the core to its
    /// core log `<tlog>.core` (for exact replays).
    pub tlog: Option<PathBuf>,
    /// Size cap of the tlog, and separately of its core log: before a record would take the
    /// file past it, the file is renamed to `<file>.1` (replacing an older one) and a fresh
    /// file is started. `None`: no cap (the command line defaults to 256 MiB).
    pub tlog_max_bytes: Option<u64>,
}

/// The latest state of the service, published on a `watch` channel.
#[derive(Debug, Clone, PartialEq)]
pub struct Status {
    /// Phase of the autopilot state machine.
    pub phase: Phase,
    /// Camera frames processed.
    pub frames: u64,
    /// Filter steps run without a camera frame (camera failsafe).
    pub rf_only_steps: u64,
    /// Latest MAP estimate, north/east metres.
    pub map_ne_m: Option<[f64; 2]>,
    /// Latest mean estimate, north/east metres.
    pub mean_ne_m: Option<[f64; 2]>,
    /// Latest belief covariance `[nn, ne, ee]`, m^2.
    pub cov_m2: Option<[f64; 3]>,
    /// frame_seq of the last camera frame processed.
    pub last_frame_seq: Option<u32>,
    /// frame_seq of the first detection.
    pub first_detection_seq: Option<u32>,
    /// Energy used under control, metres.
    pub energy_used_m: f64,
    /// Filter re-initialisations from the prior (every weight vanished).
    pub reinitialisations: u64,
    /// RSSI samples fused.
    pub rssi_fused: u64,
    /// Up to [`STATUS_PARTICLES`] particles (north, east) of the latest belief, evenly strided
    /// through the filter's arrays: a picture of the cloud for plots and ground stations.
    pub particles_ne_m: Arc<[[f64; 2]]>,
    /// Who holds primary control of the gimbal.
    pub gimbal_control: GimbalControl,
    /// Camera frames received before the search started (not fused: the vehicle was not yet
    /// at the search altitude).
    pub frames_before_search: u64,
    /// The horizontal speed the per-frame step is limited by, m/s (configuration, capped by the
    /// autopilot's own limit once read).
    pub speed_limit_mps: f64,
    /// Sensor failsafe: neither camera frames nor RSSI for `sensors.data_timeout_s`; the
    /// vehicle holds position until data returns.
    pub sensor_hold: bool,
    /// Counters.
    pub counters: CounterSnapshot,
}

/// Who holds primary control of the gimbal, as far as the service knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GimbalControl {
    /// Not asked for (the service has not engaged yet).
    Idle,
    /// Asking for it (MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, retried).
    Requesting,
    /// Ours: acknowledged, or named by GIMBAL_MANAGER_STATUS.
    InControl,
    /// Another component holds primary control: no gimbal commands until it lets go.
    TakenBy(Source),
    /// Every attempt went unanswered or was refused.
    Failed,
}

/// Particles carried in [`Status::particles_ne_m`] at most.
pub const STATUS_PARTICLES: usize = 256;

impl Status {
    /// The status before anything happened.
    pub fn initial() -> Self {
        Self {
            phase: Phase::WaitingForAutopilot,
            frames: 0,
            rf_only_steps: 0,
            map_ne_m: None,
            mean_ne_m: None,
            cov_m2: None,
            last_frame_seq: None,
            first_detection_seq: None,
            energy_used_m: 0.0,
            reinitialisations: 0,
            rssi_fused: 0,
            particles_ne_m: Arc::from(Vec::new()),
            gimbal_control: GimbalControl::Idle,
            frames_before_search: 0,
            speed_limit_mps: 0.0,
            sensor_hold: false,
            counters: CounterSnapshot::default(),
        }
    }

    /// Belief spread `sqrt(trace cov)`, metres.
    pub fn spread_m(&self) -> Option<f64> {
        self.cov_m2.map(|c| (c[0] + c[2]).max(0.0).sqrt())
    }
}

/// Run the service until `shutdown` completes. Every problem in `cfg` must have been found by
/// `Config::validate` before; sockets are opened here.
pub async fn run(
    cfg: Config,
    opts: RunOptions,
    shutdown: impl Future<Output = ()>,
) -> Result<Status, ServiceError> {
    let (status_tx, _status_rx) = watch::channel(Status::initial());
    run_with_status(cfg, opts, shutdown, status_tx).await
}

/// [`run`], publishing the latest [`Status`] on `status` (tests and embedding applications
/// watch it).
pub async fn run_with_status(
    cfg: Config,
    opts: RunOptions,
    shutdown: impl Future<Output = ()>,
    status: watch::Sender<Status>,
) -> Result<Status, ServiceError> {
    let counters = Counters::default();
    let (in_tx, mut in_rx) = mpsc::channel(1024);
    let journal = Journal::create(&opts)?;
    let links = links::start(&cfg, &opts, counters.clone(), in_tx).await?;
    // After the links opened: a start that fails says one thing only.
    if cfg.signing.key_file.is_none() {
        tracing::warn!(
            "MAVLink signing is off (no signing.key_file): any sender that can reach the links \
             and knows the autopilot's and sensors' ids is accepted; config/default.toml says \
             how to create a key and set signing.require_signed"
        );
    }
    let mut core = Core::new(&cfg, counters.clone())?;
    let own = Source {
        system: cfg.service.system_id,
        component: cfg.service.component_id,
    };
    info!(
        autopilot = %cfg.links.autopilot,
        sensors = ?cfg.links.sensors,
        gcs = ?cfg.links.gcs,
        particles = cfg.filter.particles,
        "radiovis running"
    );
    // The one clock: service time, microseconds since start, read here and nowhere else.
    let start = Instant::now();
    let now_us = || start.elapsed().as_micros() as u64;
    journal.start(tlog::now_us(), &cfg);
    let mut io = CoreIo {
        out: &links.outbound,
        status: &status,
        own,
    };
    let period = Duration::from_millis(20);
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tokio::pin!(shutdown);
    loop {
        let outbox = tokio::select! {
            _ = &mut shutdown => break,
            inbound = in_rx.recv() => match inbound {
                Some(a) => journal.event(&mut core, now_us(), a),
                None => break,
            },
            _ = tick.tick() => journal.tick(&mut core, now_us()),
        };
        io.deliver(&mut core, outbox);
    }
    info!("shutting down");
    if journal.begin_stop(&mut core, now_us()) {
        let outbox = core.drain();
        io.deliver(&mut core, outbox);
        // Hand the vehicle over to the autopilot's hold mode before going: stream the hold
        // setpoint and wait (bounded) until the autopilot reports the mode.
        let deadline = Instant::now() + Duration::from_secs_f64(cfg.autopilot.stop_timeout_s);
        while !core.stop_done() {
            let outbox = tokio::select! {
                _ = tokio::time::sleep_until(deadline) => {
                    core.stop_timed_out();
                    break;
                }
                inbound = in_rx.recv() => match inbound {
                    Some(a) => journal.event(&mut core, now_us(), a),
                    None => break,
                },
                _ = tick.tick() => journal.tick(&mut core, now_us()),
            };
            io.deliver(&mut core, outbox);
        }
    }
    core.on_shutdown(now_us());
    let outbox = core.drain();
    io.deliver(&mut core, outbox);
    let mut final_status = core.status();
    status.send_replace(final_status.clone());
    drop(core);
    journal.finish();
    links.finish().await;
    // The links received (and counted, and recorded) until they ended: the final counters.
    final_status.counters = counters.snapshot();
    status.send_replace(final_status.clone());
    Ok(final_status)
}

/// The core log of a run (none without a tlog): each call into the core is recorded, with the
/// service time it is made at, just before it is made.
struct Journal(Option<CoreLog>);

impl Journal {
    /// The core log beside `opts.tlog`, if any, with the tlog's cap.
    fn create(opts: &RunOptions) -> Result<Self, ServiceError> {
        let Some(tlog) = &opts.tlog else {
            return Ok(Self(None));
        };
        let path = core_log_path(tlog);
        CoreLog::create_capped(&path, opts.tlog_max_bytes)
            .map(|l| Self(Some(l)))
            .map_err(|source| ServiceError::Tlog { path, source })
    }

    /// Service time 0 is `unix_us` (UNIX time, us); the core is built from `cfg`.
    fn start(&self, unix_us: u64, cfg: &Config) {
        if let Some(log) = &self.0 {
            let text = toml::to_string(cfg).unwrap_or_else(|e| {
                tracing::warn!(error = %e, "core log: the configuration does not serialise");
                String::new()
            });
            let l = &cfg.links;
            log.start(unix_us, &text, l.sensors.is_some(), l.gcs.is_some());
        }
    }

    fn event(&self, core: &mut Core, now_us: u64, a: Arrival) -> Outbox {
        if let Some(log) = &self.0 {
            log.event(now_us, a.inbound.role.log_index(), &a.frame);
        }
        core.on_event(now_us, a.inbound)
    }

    fn tick(&self, core: &mut Core, now_us: u64) -> Outbox {
        if let Some(log) = &self.0 {
            log.tick(now_us);
        }
        core.on_tick(now_us)
    }

    fn begin_stop(&self, core: &mut Core, now_us: u64) -> bool {
        if let Some(log) = &self.0 {
            log.stop(now_us);
        }
        core.begin_stop(now_us)
    }

    /// Flush the core log (the core is done).
    fn finish(self) {
        if let Some(log) = self.0 {
            match log.flush() {
                Ok(()) => info!(
                    records = log.records(),
                    rotations = log.rotations(),
                    "core log flushed"
                ),
                Err(e) => tracing::warn!(error = %e, "core log flush failed"),
            }
        }
    }
}

/// The IO side of the core: encodes what it sends (the one place commands become frames),
/// queues it on the links, and publishes the status when it changed.
struct CoreIo<'a> {
    out: &'a Outbound,
    status: &'a watch::Sender<Status>,
    own: Source,
}

impl CoreIo<'_> {
    fn deliver(&mut self, core: &mut Core, outbox: Outbox) {
        for Outgoing {
            role,
            target,
            command,
        } in outbox
        {
            self.out.send(role, self.own, encode(&command, target));
        }
        if core.take_status_changed() {
            self.status.send_replace(core.status());
        }
    }
}
