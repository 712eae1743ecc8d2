//! # SITL: the vehicle, gimbal, target, radio and camera over MAVLink/UDP
//!
//! A software-in-the-loop simulator that the radiovis service (or pymavlink, MAVProxy) talks
//! to as if it were a real vehicle (`docs/sitl.md`, `docs/deployment.md`). It plays, on system 1:
//! - the **autopilot** (component 1), ArduPilot Copter-like or PX4-like
//!   ([`SitlAutopilot`], the rules in [`vehicle`]): it boots (ArduPilot switches to
//!   STABILIZE as it finishes), refuses arming until its estimator uses GPS, spools up before
//!   a take-off and, as ArduPilot does, stays on the ground when a setpoint replaces the
//!   take-off target before lift-off; HEARTBEAT with modes, arming and system status,
//!   COMMAND_LONG/COMMAND_INT with COMMAND_ACK on the link the command came in on
//!   (DO_SET_MODE, COMPONENT_ARM_DISARM, NAV_TAKEOFF, NAV_RETURN_TO_LAUNCH, NAV_LAND,
//!   SET_MESSAGE_INTERVAL per link, REQUEST_MESSAGE, REQUEST_AUTOPILOT_CAPABILITIES,
//!   DO_GIMBAL_MANAGER_CONFIGURE, DO_GIMBAL_MANAGER_PITCHYAW), SET_MODE,
//!   SET_POSITION_TARGET_LOCAL_NED followed by a point mass with speed and acceleration
//!   limits and a position lag, LOCAL_POSITION_NED, ATTITUDE, GLOBAL_POSITION_INT around
//!   home, BATTERY_STATUS, SYS_STATUS, GPS_RAW_INT, EKF_STATUS_REPORT (ArduPilot),
//!   EXTENDED_SYS_STATE, HOME_POSITION, AUTOPILOT_VERSION, its parameters ([`params`]) and
//!   the gimbal manager (GIMBAL_MANAGER_SET_ATTITUDE, GIMBAL_MANAGER_INFORMATION/STATUS, and in
//!   ArduPilot mode its own copy of the device attitude); it routes frames between its
//!   autopilot and GCS links like ArduPilot ([`routing`]);
//! - the **gimbal device** (component 154): HEARTBEAT type GIMBAL, rate-limited pitch/yaw,
//!   GIMBAL_DEVICE_ATTITUDE_STATUS, GIMBAL_DEVICE_INFORMATION on request,
//!   GIMBAL_DEVICE_SET_ATTITUDE;
//! - the **radio receiver** (component 25) and the **camera detector** (component 100) on the
//!   sensors link: HEARTBEATs, RADIOVIS_RSSI every `T_RF` frames, one RADIOVIS_DETECTION per
//!   camera frame, stamped in simulation time;
//! - the hidden **target** ([`truth`]), with the Monte Carlo runner's truth models.
//!
//! With `autopilot = "external"` a real autopilot (e.g. ArduPilot SITL with `MNT1_TYPE 6`)
//! flies the vehicle: the SITL reads its LOCAL_POSITION_NED and ATTITUDE and is only the
//! gimbal device, the target, the radio and the camera.
//!
//! Simulation time is real time x `speedup` ([`SimClock`]); the vehicle and gimbal integrate
//! in fixed steps of simulation time, and every timestamp the SITL sends (time_boot_ms,
//! time_usec) is simulation time. Ground truth is kept per camera frame ([`TruthRow`]),
//! written to `truth_path` as CSV and returned in the [`SitlReport`].
//!
//! ```no_run
//! # async fn demo() -> anyhow::Result<()> {
//! use radiovis_sim::sitl::{self, SitlConfig};
//! let cfg = SitlConfig::load("config/sitl.toml")?;
//! let report = sitl::run(cfg, async {
//!     let _ = tokio::signal::ctrl_c().await;
//! })
//! .await?;
//! println!("first detection: {:?}", report.first_detection_frame);
//! # Ok(())
//! # }
//! ```
//!
//! Every input goes through [`radiovis::mavlink::link::Link`] (bad bytes, bad CRCs, unknown ids
//! counted as `malformed`) and is validated before use; what is dropped is counted per reason
//! in [`SitlReport::drops`] and logged with `tracing`. Nothing an input contains makes the
//! SITL panic.

pub mod clock;
pub mod config;
mod engine;
pub mod gimbal;
pub mod messages;
pub mod params;
pub mod routing;
pub mod truth;
pub mod vehicle;

use std::collections::BTreeMap;
use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use radiovis::mavlink::link::{Endpoint, Link, LinkError, LinkOptions, Received};
use tokio::sync::watch;
use tokio::time::MissedTickBehavior;
use tracing::{debug, info, warn};

pub use clock::SimClock;
pub use config::{LinkLossAction, OffboardLossAction, SitlAutopilot, SitlConfig, SitlConfigError};
pub use engine::{Port, DROP_NOT_FOR_US, DROP_NOT_IN_CONTROL, DROP_UNSUPPORTED};
pub use truth::TruthRow;

use engine::Engine;
use truth::TruthCsv;

/// Inputs dropped, per reason: the link's and decoder's [`DropReason`] names (`malformed`,
/// `unsigned`, `not_finite`, `out_of_range`, `unknown_source`, `unused`) and the SITL's own
/// (`not_for_us`, `unsupported`, `not_in_control`).
///
/// [`DropReason`]: radiovis::mavlink::DropReason
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Drops {
    counts: BTreeMap<String, u64>,
}

impl Drops {
    /// Count one drop.
    pub fn add(&mut self, reason: &str) {
        *self.counts.entry(reason.to_string()).or_default() += 1;
    }

    /// Drops for `reason`.
    pub fn get(&self, reason: &str) -> u64 {
        self.counts.get(reason).copied().unwrap_or(0)
    }

    /// All drops.
    pub fn total(&self) -> u64 {
        self.counts.values().sum()
    }

    /// Every reason with its count, in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, u64)> {
        self.counts.iter().map(|(k, v)| (k.as_str(), *v))
    }
}

impl std::fmt::Display for Drops {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.counts.is_empty() {
            return write!(f, "none");
        }
        let parts: Vec<String> = self.iter().map(|(k, v)| format!("{k}={v}")).collect();
        write!(f, "{}", parts.join(" "))
    }
}

/// The simulated vehicle at the end of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSummary {
    /// Position, NED metres.
    pub position_ned_m: [f64; 3],
    /// Armed.
    pub armed: bool,
    /// On the ground.
    pub landed: bool,
    /// Custom mode as in HEARTBEAT.
    pub custom_mode: u32,
}

/// What a run produced.
#[derive(Debug, Clone, PartialEq)]
pub struct SitlReport {
    /// Ground truth, one row per camera frame.
    pub frames: Vec<TruthRow>,
    /// Inputs dropped per reason.
    pub drops: Drops,
    /// frame_seq of the first frame in which the target was detected.
    pub first_detection_frame: Option<u32>,
    /// Simulation time reached, seconds.
    pub sim_time_s: f64,
    /// Frames accepted from the links.
    pub frames_in: u64,
    /// Frames sent.
    pub frames_out: u64,
    /// Sends that failed.
    pub send_errors: u64,
    /// The simulated vehicle at the end (None with an external autopilot).
    pub vehicle: Option<VehicleSummary>,
    /// Where the truth CSV was written.
    pub truth_path: Option<PathBuf>,
    /// Frames forwarded between the autopilot link and the GCS link (ArduPilot's routing).
    pub forwarded: u64,
    /// External autopilot: how far the world (target and UAV start) was moved to the real
    /// vehicle's position when it started, north/east metres.
    pub world_offset_ne_m: Option<[f64; 2]>,
}

/// Local addresses of the SITL's sockets (for OS-chosen ports).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SitlAddrs {
    /// The autopilot link.
    pub autopilot: Option<SocketAddr>,
    /// The sensors link.
    pub sensors: Option<SocketAddr>,
    /// The GCS link.
    pub gcs: Option<SocketAddr>,
}

const SEND_TIMEOUT: Duration = Duration::from_millis(500);

struct Ports {
    autopilot: Option<Link>,
    sensors: Option<Link>,
    gcs: Option<Link>,
}

impl Ports {
    fn get(&mut self, port: Port) -> Option<&mut Link> {
        match port {
            Port::Autopilot => self.autopilot.as_mut(),
            Port::Sensors => self.sensors.as_mut(),
            Port::Gcs => self.gcs.as_mut(),
        }
    }

    fn slot(&mut self, port: Port) -> &mut Option<Link> {
        match port {
            Port::Autopilot => &mut self.autopilot,
            Port::Sensors => &mut self.sensors,
            Port::Gcs => &mut self.gcs,
        }
    }
}

/// A SITL whose sockets are open, ready to [`Sitl::run`].
pub struct Sitl {
    cfg: SitlConfig,
    ports: Ports,
    truth: watch::Sender<Option<TruthRow>>,
}

async fn open(endpoint: &Endpoint) -> anyhow::Result<Link> {
    let link = tokio::time::timeout(
        Duration::from_secs(5),
        Link::open(endpoint, &LinkOptions::default()),
    )
    .await
    .with_context(|| format!("opening {endpoint} timed out"))?
    .with_context(|| format!("cannot open {endpoint}"))?;
    Ok(link)
}

/// An optional link's endpoint for the log, or `none` without one.
fn link_or(link: &Option<Endpoint>, none: &str) -> String {
    link.as_ref()
        .map_or_else(|| none.to_owned(), Endpoint::to_string)
}

/// `link.recv()` or, without a link, never.
async fn recv_opt(link: Option<&mut Link>) -> Result<Received, LinkError> {
    match link {
        Some(l) => l.recv().await,
        None => std::future::pending().await,
    }
}

impl Sitl {
    /// Validate `cfg` and open its links (sockets on the configured addresses).
    pub async fn bind(cfg: SitlConfig) -> anyhow::Result<Self> {
        cfg.validate()?;
        let autopilot = Some(open(&cfg.links.autopilot_link).await?);
        let sensors = match &cfg.links.sensors_link {
            Some(e) => Some(open(e).await?),
            None => None,
        };
        let gcs = match &cfg.links.gcs_link {
            Some(e) => Some(open(e).await?),
            None => None,
        };
        Ok(Self {
            cfg,
            ports: Ports {
                autopilot,
                sensors,
                gcs,
            },
            truth: watch::channel(None).0,
        })
    }

    /// The ground truth of the latest camera frame, live (for progress displays; the whole
    /// record is in the [`SitlReport`]).
    pub fn subscribe_truth(&self) -> watch::Receiver<Option<TruthRow>> {
        self.truth.subscribe()
    }

    /// The local socket addresses.
    pub fn local_addrs(&self) -> SitlAddrs {
        SitlAddrs {
            autopilot: self.ports.autopilot.as_ref().and_then(Link::local_addr),
            sensors: self.ports.sensors.as_ref().and_then(Link::local_addr),
            gcs: self.ports.gcs.as_ref().and_then(Link::local_addr),
        }
    }

    /// Run until `shutdown` completes, `max_sim_s` of simulation time has passed, `max_frames`
    /// camera frames were sent, or (with `stop_on_detection`) the target was detected.
    ///
    /// With `autopilot = "external"`, no LOCAL_POSITION_NED within `external_pose_timeout_s`
    /// of simulation time is an error naming the likely cause (PX4's gimbal-mode MAVLink
    /// instance, which ignores pose stream requests).
    pub async fn run(self, shutdown: impl Future<Output = ()>) -> anyhow::Result<SitlReport> {
        let Sitl {
            cfg,
            mut ports,
            truth,
        } = self;
        let csv = match &cfg.truth_path {
            Some(p) => Some(
                TruthCsv::create(p)
                    .with_context(|| format!("cannot create the truth CSV {}", p.display()))?,
            ),
            None => None,
        };
        let present = [
            ports.autopilot.is_some(),
            ports.sensors.is_some(),
            ports.gcs.is_some(),
        ];
        let mut engine = Engine::new(&cfg, present, csv);
        let clock = SimClock::start_now(cfg.speedup);
        let tick_real = clock
            .real_duration(cfg.physics_step_us())
            .clamp(Duration::from_millis(1), Duration::from_millis(20));
        let mut tick = tokio::time::interval(tick_real);
        tick.set_missed_tick_behavior(MissedTickBehavior::Skip);
        info!(
            autopilot = cfg.autopilot.name(),
            speedup = cfg.speedup,
            autopilot_link = %cfg.links.autopilot_link,
            sensors_link = %link_or(&cfg.links.sensors_link, "(autopilot link)"),
            gcs_link = %link_or(&cfg.links.gcs_link, "(none)"),
            "SITL running"
        );
        let mut frames_out = 0u64;
        let mut send_errors = 0u64;
        let mut frames_published = 0;
        tokio::pin!(shutdown);
        loop {
            let received = tokio::select! {
                biased;
                _ = &mut shutdown => break,
                _ = tick.tick() => {
                    engine.advance(clock.now_us());
                    None
                }
                r = recv_opt(ports.autopilot.as_mut()) => Some((Port::Autopilot, r)),
                r = recv_opt(ports.sensors.as_mut()) => Some((Port::Sensors, r)),
                r = recv_opt(ports.gcs.as_mut()) => Some((Port::Gcs, r)),
            };
            if let Some((port, r)) = received {
                engine.advance(clock.now_us());
                match r {
                    Ok(received) => engine.on_received(port, received),
                    Err(LinkError::Closed(label)) => {
                        warn!(link = %label, "link closed by the peer");
                        *ports.slot(port) = None;
                    }
                    Err(e) => {
                        warn!(error = %e, ?port, "receive failed");
                        // Do not spin on a failing socket; shutdown is checked right after.
                        tokio::time::sleep(Duration::from_millis(10)).await;
                    }
                }
            }
            if engine.rows().len() != frames_published {
                frames_published = engine.rows().len();
                truth.send_replace(engine.rows().last().copied());
            }
            for out in engine.outbox.drain(..) {
                let Some(link) = ports.get(out.port) else {
                    continue;
                };
                // A stalled stream peer must not hold the loop (and shutdown) for long.
                match tokio::time::timeout(SEND_TIMEOUT, link.send(out.header, &out.msg)).await {
                    Ok(Ok(0)) => {} // udpin before any peer: nobody to send to yet
                    Ok(Ok(_)) => frames_out += 1,
                    Ok(Err(e)) => {
                        send_errors += 1;
                        debug!(error = %e, port = ?out.port, "send failed");
                    }
                    Err(_) => {
                        send_errors += 1;
                        debug!(port = ?out.port, "send timed out");
                    }
                }
            }
            if engine.failure().is_some() {
                break;
            }
            if engine.finished() {
                info!(
                    sim_time_s = engine.sim_time_us() as f64 * 1e-6,
                    "stop condition reached (max_sim_s, max_frames or stop_on_detection)"
                );
                break;
            }
        }
        let result = engine.finish();
        let failure = result.failure;
        if let Some(csv) = result.csv {
            csv.finish().with_context(|| {
                format!(
                    "cannot write the truth CSV {}",
                    cfg.truth_path
                        .as_deref()
                        .unwrap_or_else(|| "?".as_ref())
                        .display()
                )
            })?;
        }
        let report = SitlReport {
            frames: result.rows,
            drops: result.drops,
            first_detection_frame: result.first_detection,
            sim_time_s: result.sim_time_us as f64 * 1e-6,
            frames_in: result.frames_in,
            frames_out,
            send_errors,
            vehicle: result.vehicle,
            truth_path: cfg.truth_path.clone(),
            forwarded: result.forwarded,
            world_offset_ne_m: result.world_offset_ne_m,
        };
        info!(
            sim_time_s = report.sim_time_s,
            camera_frames = report.frames.len(),
            first_detection = ?report.first_detection_frame,
            frames_in = report.frames_in,
            frames_out = report.frames_out,
            forwarded = report.forwarded,
            dropped = %report.drops,
            "SITL stopped"
        );
        if let Some(why) = failure {
            anyhow::bail!("SITL episode stopped: {why}");
        }
        Ok(report)
    }
}

/// Open the links of `cfg` and run until `shutdown` or a stop condition ([`Sitl::run`]).
pub async fn run(
    cfg: SitlConfig,
    shutdown: impl Future<Output = ()>,
) -> anyhow::Result<SitlReport> {
    Sitl::bind(cfg).await?.run(shutdown).await
}

/// Install a `tracing` subscriber printing to stderr with an `EnvFilter` directive (e.g.
/// "info" or "radiovis_sim=debug"); `RUST_LOG` wins when set. Does nothing if a subscriber is
/// installed already.
pub fn init_tracing(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .or_else(|_| tracing_subscriber::EnvFilter::try_new(default_filter))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}
