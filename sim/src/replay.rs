//! `radiovis-sim replay`: a recorded flight fed through the service's own core offline, call by
//! call, with the flight's configuration or another one (`docs/replay.md`).
//!
//! - [`Flight::load`] reads what was recorded. The service writes, beside its tlog, a core log
//!   (`<tlog>.core`, [`radiovis::mavlink::tlog::CoreLog`]): every call into its core (tick,
//!   event with its link and raw frame, stop) with the service time it was made at, and the
//!   configuration. Replayed from it ([`core_steps`]) the core makes the same decisions on the
//!   same data at the same times: with the same configuration and seed the estimates are the
//!   flight's, bit for bit. A tlog alone (a GCS's, or the service's without its core log) has
//!   no core times, links or ticks: [`tlog_steps`] rebuilds them, and the replay is then
//!   approximate.
//! - [`replay`] builds a [`Core`] from a configuration and makes the calls: ticks, events decoded
//!   from the recorded frames, the stop. After every filter step it records the belief
//!   ([`ReplayStep`]); what the core sends is discarded.
//! - [`write_outputs`] writes `map.svg` (the demo's map, [`crate::demo::plot_frames`]),
//!   `frames.csv` and `summary.json` ([`ReplaySummary`]); [`run`] is the whole command.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use nalgebra::UnitQuaternion;
use serde::Serialize;

use crate::demo::{plot_frames, MapFrame};
use crate::e2e::FrameEstimate;
use radiovis::config::Config;
use radiovis::mavlink::tlog::{core_log_path, is_core_log, read_core_log, CoreRecord, TlogError};
use radiovis::mavlink::{
    apm, decode, deframe, radiovis as rv, read_tlog, Command, DropReason, Event, Msg, Received,
    TlogRecord,
};
use radiovis::models::gimbal::{gimbal_q_to_pan_tilt, vehicle_relative_to_earth};
use radiovis::service::counters::{CounterSnapshot, Counters};
use radiovis::service::{Core, Inbound, LinkRole, Outbox, Status};

/// The live loop's tick period, service time, us (`radiovis::service::run`).
pub const TICK_PERIOD_US: u64 = 20_000;

/// A forward jump of the record stamps larger than this, with nothing recorded in between, is
/// taken for a clock step (the tlog's clock set forward), not for time that passed, us.
pub const MAX_GAP_US: u64 = 600_000_000;

/// One call into the core.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step<'a> {
    /// `Core::on_tick` at service time `now_us`.
    Tick {
        /// Service time, us.
        now_us: u64,
    },
    /// `Core::on_event` of the event decoded from `frame`, which came in on `role`.
    Event {
        /// Service time, us.
        now_us: u64,
        /// The link it came in on.
        role: LinkRole,
        /// The raw MAVLink frame.
        frame: &'a [u8],
    },
    /// `Core::begin_stop` at service time `now_us`.
    Stop {
        /// Service time, us.
        now_us: u64,
    },
}

/// What was read from disk: the core log, the tlog, or both.
#[derive(Debug, Clone, Default)]
pub struct Flight {
    /// The core log read, if any.
    pub core_log: Option<PathBuf>,
    /// Its records.
    pub core_records: Vec<CoreRecord>,
    /// The tlog read, if any.
    pub tlog: Option<PathBuf>,
    /// Its records.
    pub tlog_records: Vec<TlogRecord>,
    /// What reading met on the way (a cut-short tail is dropped and noted here).
    pub notes: Vec<String>,
}

/// `read` of `bytes`, or, when a record is bad (a log cut short by a crash), of the records
/// before it, with a note.
fn lenient<T>(
    bytes: &[u8],
    read: fn(&[u8]) -> Result<Vec<T>, TlogError>,
    what: &Path,
    notes: &mut Vec<String>,
) -> Vec<T> {
    match read(bytes) {
        Ok(r) => r,
        Err(e) => {
            let r = read(&bytes[..e.offset]).unwrap_or_default();
            notes.push(format!(
                "{}: {e}; the {} records before it are replayed",
                what.display(),
                r.len()
            ));
            r
        }
    }
}

/// `path` without its `.core` suffix, if it has one.
fn tlog_of_core_log(path: &Path) -> Option<PathBuf> {
    let name = path.to_str()?;
    name.strip_suffix(".core").map(PathBuf::from)
}

impl Flight {
    /// Read `path`: a tlog, with its core log `<tlog>.core` when that exists (exact), or a core
    /// log, with its tlog beside it when that exists (for the in-flight estimates).
    pub fn load(path: &Path) -> anyhow::Result<Self> {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let mut flight = Flight::default();
        if is_core_log(&bytes) {
            flight.core_records = lenient(&bytes, read_core_log, path, &mut flight.notes);
            flight.core_log = Some(path.to_path_buf());
            if let Some(t) = tlog_of_core_log(path).filter(|t| t.is_file()) {
                let tb =
                    std::fs::read(&t).with_context(|| format!("cannot read {}", t.display()))?;
                flight.tlog_records = lenient(&tb, read_tlog, &t, &mut flight.notes);
                flight.tlog = Some(t);
            }
        } else {
            flight.tlog_records = lenient(&bytes, read_tlog, path, &mut flight.notes);
            flight.tlog = Some(path.to_path_buf());
            let c = core_log_path(path);
            if c.is_file() {
                let cb =
                    std::fs::read(&c).with_context(|| format!("cannot read {}", c.display()))?;
                flight.core_records = lenient(&cb, read_core_log, &c, &mut flight.notes);
                flight.core_log = Some(c);
            }
        }
        Ok(flight)
    }

    /// Read the tlog at `path` alone, ignoring any core log beside it (an approximate replay).
    pub fn load_tlog(path: &Path) -> anyhow::Result<Self> {
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        let mut flight = Self::from_tlog_bytes(&bytes);
        flight.tlog = Some(path.to_path_buf());
        Ok(flight)
    }

    /// A flight of the tlog `bytes` alone.
    pub fn from_tlog_bytes(bytes: &[u8]) -> Self {
        let mut notes = Vec::new();
        let tlog_records = lenient(bytes, read_tlog, Path::new("tlog"), &mut notes);
        Flight {
            tlog_records,
            notes,
            ..Flight::default()
        }
    }

    /// Whether the replay is exact: there is a core log, read from the service's start.
    pub fn exact(&self) -> bool {
        matches!(self.core_records.first(), Some(CoreRecord::Start { .. }))
    }

    /// The configuration the flight's core was built from (TOML), from the core log.
    pub fn recorded_config(&self) -> Option<&str> {
        self.core_records.iter().find_map(|r| match r {
            CoreRecord::Start { config_toml, .. } if !config_toml.is_empty() => {
                Some(config_toml.as_str())
            }
            _ => None,
        })
    }

    /// Whether the flight had a sensors link and a GCS link, from the core log.
    pub fn recorded_links(&self) -> Option<(bool, bool)> {
        self.core_records.iter().find_map(|r| match r {
            CoreRecord::Start {
                sensors_link,
                gcs_link,
                ..
            } => Some((*sensors_link, *gcs_link)),
            _ => None,
        })
    }

    /// The configuration the flight's core was built from, parsed and validated.
    pub fn recorded(&self) -> Option<anyhow::Result<Config>> {
        let text = self.recorded_config()?;
        Some(parse_recorded(text, self.recorded_links()))
    }

    /// UNIX time of the flight's service time 0, us, from the core log.
    pub fn start_unix_us(&self) -> Option<u64> {
        self.core_records.iter().find_map(|r| match r {
            CoreRecord::Start { unix_us, .. } => Some(*unix_us),
            _ => None,
        })
    }
}

/// The recorded configuration `text`, with the optional links the start record says were
/// configured (TOML cannot say that `links.sensors` is absent: the field defaults to a link).
fn parse_recorded(text: &str, links: Option<(bool, bool)>) -> anyhow::Result<Config> {
    let origin = "the configuration recorded in the core log";
    let mut cfg: Config = toml::from_str(text).context(origin)?;
    if let Some((sensors, gcs)) = links {
        if !sensors {
            cfg.links.sensors = None;
        }
        if !gcs {
            cfg.links.gcs = None;
        }
    }
    cfg.validate(origin).map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(cfg)
}

/// Records not fed to the core as recorded, by why: skipped, or (out of order, clock steps)
/// fed at another time.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct NotFed {
    /// The service's own frames (the tlog's outgoing direction).
    pub outgoing: u64,
    /// Records stamped before the service started (tlog).
    pub before_start: u64,
    /// Frames from a system no configured link accepts (tlog: e.g. a GCS's own frames without
    /// a `links.gcs`).
    pub no_link: u64,
    /// Records whose bytes are no MAVLink frame, or of an unknown link.
    pub unreadable: u64,
    /// Records stamped before the one before them: fed at that one's time (tlog).
    pub out_of_order: u64,
    /// Forward jumps of the stamps larger than [`MAX_GAP_US`], taken for clock steps (tlog).
    pub clock_steps: u64,
}

/// The calls of a core log, as they were made.
pub fn core_steps(records: &[CoreRecord]) -> (Vec<Step<'_>>, NotFed) {
    let mut not_fed = NotFed::default();
    let mut steps = Vec::with_capacity(records.len());
    for r in records {
        match r {
            CoreRecord::Start { .. } => {}
            CoreRecord::Tick { now_us } => steps.push(Step::Tick { now_us: *now_us }),
            CoreRecord::Stop { now_us } => steps.push(Step::Stop { now_us: *now_us }),
            CoreRecord::Event {
                now_us,
                link,
                frame,
            } => match LinkRole::from_log_index(*link) {
                Some(role) => steps.push(Step::Event {
                    now_us: *now_us,
                    role,
                    frame,
                }),
                None => not_fed.unreadable += 1,
            },
        }
    }
    (steps, not_fed)
}

/// Sender (system, component) from a raw frame's header.
fn raw_source(frame: &[u8]) -> Option<(u8, u8)> {
    match frame.first()? {
        0xFD => Some((*frame.get(5)?, *frame.get(6)?)),
        0xFE => Some((*frame.get(3)?, *frame.get(4)?)),
        _ => None,
    }
}

/// Message id from a raw frame's header.
fn raw_message_id(frame: &[u8]) -> Option<u32> {
    match frame.first()? {
        0xFD => Some(u32::from_le_bytes([
            *frame.get(7)?,
            *frame.get(8)?,
            *frame.get(9)?,
            0,
        ])),
        0xFE => frame.get(5).map(|&id| u32::from(id)),
        _ => None,
    }
}

/// The link a frame from `(system, component)` reached the service on, by the link trust
/// rules of `cfg` (`docs/mavlink.md`, "Link trust"): the sensors' system on the sensors link
/// (when there is one; a sensor component when it shares the autopilot's system), the
/// autopilot's and the sensors' systems otherwise on the autopilot link, any other system on
/// the GCS link. `None`: no configured link accepts it.
pub fn infer_role(cfg: &Config, system: u8, component: u8) -> Option<LinkRole> {
    let s = &cfg.sensors;
    let sensor_component = [
        s.camera_component_id,
        s.radio_component_id,
        s.gimbal_component_id,
    ]
    .contains(&component);
    let sensors_system = system == s.system_id;
    let autopilot_system = system == cfg.autopilot.system_id;
    if cfg.links.sensors.is_some() && sensors_system && (!autopilot_system || sensor_component) {
        Some(LinkRole::Sensors)
    } else if autopilot_system || sensors_system {
        Some(LinkRole::Autopilot)
    } else {
        cfg.links.gcs.as_ref().map(|_| LinkRole::Gcs)
    }
}

/// Whether a raw frame is from the service itself (`service.system_id`/`component_id`).
fn is_own(cfg: &Config, frame: &[u8]) -> bool {
    raw_source(frame) == Some((cfg.service.system_id, cfg.service.component_id))
}

/// The calls a tlog stands for, approximately: its frames from others as events, at their
/// stamps' offset from the service's start, on the links [`infer_role`] gives them, with a
/// tick every [`TICK_PERIOD_US`] before them. The service's start is the earliest of its own
/// first frame's stamp and `stamp - time_boot_ms` of its SET_POSITION_TARGET_LOCAL_NED (which
/// carry its service time): its first HEARTBEAT goes out at its first tick. Without frames of
/// its own the first record is taken for the start. The stamps are the link's (or the GCS's)
/// arrival times, not the core's, and the ticks' phase is a guess: the result is close to the
/// flight's, not equal.
pub fn tlog_steps<'a>(records: &'a [TlogRecord], cfg: &Config) -> (Vec<Step<'a>>, NotFed) {
    let mut not_fed = NotFed::default();
    let mut start: Option<u64> = None;
    for r in records.iter().filter(|r| is_own(cfg, &r.frame)) {
        let mut t = r.time_us;
        if raw_message_id(&r.frame) == Some(84) {
            let items = deframe(&r.frame, None);
            if let [Received::Frame(f)] = &items[..] {
                if let Msg::Std(apm::MavMessage::SET_POSITION_TARGET_LOCAL_NED(d)) = &f.msg {
                    t = t.saturating_sub(u64::from(d.time_boot_ms) * 1000);
                }
            }
        }
        start = Some(start.map_or(t, |s| s.min(t)));
    }
    let start = start
        .or_else(|| records.first().map(|r| r.time_us))
        .unwrap_or(0);
    let mut steps = Vec::with_capacity(records.len() * 2);
    let (mut next_tick, mut last, mut shift) = (0u64, 0u64, 0u64);
    for r in records {
        if is_own(cfg, &r.frame) {
            not_fed.outgoing += 1;
            continue;
        }
        let Some((system, component)) = raw_source(&r.frame) else {
            not_fed.unreadable += 1;
            continue;
        };
        if r.time_us < start {
            not_fed.before_start += 1;
            continue;
        }
        let mut t = (r.time_us - start).saturating_sub(shift);
        if t < last {
            not_fed.out_of_order += 1;
            t = last;
        } else if t - last > MAX_GAP_US {
            not_fed.clock_steps += 1;
            shift += t - last - TICK_PERIOD_US;
            t = last + TICK_PERIOD_US;
        }
        last = t;
        let Some(role) = infer_role(cfg, system, component) else {
            not_fed.no_link += 1;
            continue;
        };
        while next_tick <= t {
            steps.push(Step::Tick { now_us: next_tick });
            next_tick += TICK_PERIOD_US;
        }
        steps.push(Step::Event {
            now_us: t,
            role,
            frame: &r.frame,
        });
    }
    (steps, not_fed)
}

/// A RADIOVIS_ESTIMATE the service sent in flight (recorded in its tlog).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightEstimate {
    /// The step's service time (exposure of the frame, or the RF-only step), us.
    pub time_usec: u64,
    /// MAP estimate, north/east metres.
    pub map_ne_m: [f32; 2],
    /// Mean estimate, north/east metres.
    pub mean_ne_m: [f32; 2],
}

/// The service's RADIOVIS_ESTIMATE in a tlog, once per step (copies on other links dropped).
pub fn flight_estimates(records: &[TlogRecord], cfg: &Config) -> Vec<FlightEstimate> {
    let mut seen = std::collections::HashSet::new();
    let mut out = Vec::new();
    for r in records.iter().filter(|r| is_own(cfg, &r.frame)) {
        if raw_message_id(&r.frame) != Some(radiovis::mavlink::dialect::RADIOVIS_ESTIMATE_ID) {
            continue;
        }
        let items = deframe(&r.frame, None);
        let [Received::Frame(f)] = &items[..] else {
            continue;
        };
        if let Msg::Rv(rv::MavMessage::RADIOVIS_ESTIMATE(d)) = &f.msg {
            if seen.insert(d.time_usec) {
                out.push(FlightEstimate {
                    time_usec: d.time_usec,
                    map_ne_m: [d.map_n_m, d.map_e_m],
                    mean_ne_m: [d.mean_n_m, d.mean_e_m],
                });
            }
        }
    }
    out
}

/// One filter step of the replay.
#[derive(Debug, Clone)]
pub struct ReplayStep {
    /// The camera frame's sequence number; `None` for an RF-only step (camera failsafe).
    pub frame_seq: Option<u32>,
    /// Service time of the step, us.
    pub time_us: u64,
    /// Service time the step was projected at (the frame's exposure), us.
    pub exposure_us: u64,
    /// The vehicle's latest position the core accepted, NED metres.
    pub uav_ned_m: Option<[f64; 3]>,
    /// The gimbal's latest attitude the core accepted, earth frame.
    pub gimbal_q: Option<UnitQuaternion<f64>>,
    /// The frame was a detection.
    pub detected: bool,
    /// The belief after the step.
    pub estimate: FrameEstimate,
    /// The MAP estimate as the service sends it (RADIOVIS_ESTIMATE), north/east metres.
    pub sent_map_ne_m: [f32; 2],
    /// The mean estimate as the service sends it, north/east metres.
    pub sent_mean_ne_m: [f32; 2],
}

impl ReplayStep {
    /// Pan and tilt of the gimbal's latest attitude, radians.
    pub fn pan_tilt_rad(&self) -> Option<(f64, f64)> {
        self.gimbal_q.as_ref().map(gimbal_q_to_pan_tilt)
    }
}

/// How many frames of one message the replay fed, and how many of them were dropped (by the
/// decoder, which the live link would have done, or by the core's gate).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct KindCount {
    /// Accepted by the core.
    pub used: u64,
    /// Dropped.
    pub dropped: u64,
}

/// What a replay produced.
#[derive(Debug, Clone)]
pub struct Replay {
    /// Replayed from a core log, from the service's start.
    pub exact: bool,
    /// Every filter step, in order.
    pub steps: Vec<ReplayStep>,
    /// The core's status at the end.
    pub status: Status,
    /// Frames fed per message name.
    pub inputs: BTreeMap<String, KindCount>,
    /// Drops per reason (decoder and core, as the service counts them).
    pub drops: CounterSnapshot,
    /// Records not fed as recorded.
    pub not_fed: NotFed,
    /// Ticks given to the core.
    pub ticks: u64,
    /// Service time of the last call, us.
    pub end_us: u64,
    /// Wall-clock seconds the replay took.
    pub wall_s: f64,
}

/// What a frame event tells the map and `frames.csv`, taken before the core consumes it.
#[derive(Debug, Clone, Copy)]
enum Seen {
    Position([f64; 3]),
    Yaw(f64),
    Gimbal(UnitQuaternion<f64>, bool),
    Camera(bool),
    Other,
}

impl Seen {
    fn of(event: &Event) -> Self {
        match event {
            Event::LocalPosition { position_ned_m, .. } => {
                Seen::Position([position_ned_m.x, position_ned_m.y, position_ned_m.z])
            }
            Event::Attitude { rpy_rad, .. } => Seen::Yaw(rpy_rad.z),
            Event::GimbalAttitude { q, earth_frame, .. } => Seen::Gimbal(*q, *earth_frame),
            Event::Detection { detection, .. } | Event::TrackingImage { detection, .. } => {
                Seen::Camera(detection.is_some())
            }
            _ => Seen::Other,
        }
    }
}

/// The message's name (`HEARTBEAT`, `RADIOVIS_DETECTION`, ...), from its debug form.
fn message_name(msg: &Msg) -> String {
    let text = format!("{msg:?}");
    let inner = text.split_once('(').map_or(text.as_str(), |(_, rest)| rest);
    inner
        .split(['(', ' ', '{'])
        .next()
        .filter(|n| !n.is_empty())
        .unwrap_or("?")
        .to_string()
}

/// The core's state the map and `frames.csv` need, kept from the events it accepted.
#[derive(Debug, Default)]
struct Pose {
    uav_ned_m: Option<[f64; 3]>,
    yaw_rad: f64,
    gimbal_q: Option<UnitQuaternion<f64>>,
}

/// Feed `flight` to a core built from `cfg` (validated): its core log's calls when it has one
/// ([`Flight::exact`]), else its tlog's ([`tlog_steps`]).
pub fn replay(flight: &Flight, cfg: &Config) -> anyhow::Result<Replay> {
    let started = Instant::now();
    let exact = flight.exact();
    let (steps, not_fed) = if !flight.core_records.is_empty() {
        core_steps(&flight.core_records)
    } else {
        tlog_steps(&flight.tlog_records, cfg)
    };
    let counters = Counters::default();
    let mut core = Core::new(cfg, counters.clone()).context("cannot build the filter")?;
    let mut out = Replay {
        exact,
        steps: Vec::new(),
        status: Status::initial(),
        inputs: BTreeMap::new(),
        drops: CounterSnapshot::default(),
        not_fed,
        ticks: 0,
        end_us: 0,
        wall_s: 0.0,
    };
    let mut names: HashMap<u32, String> = HashMap::new();
    let mut pose = Pose::default();
    let total_drops = |c: &Counters| c.snapshot().dropped.iter().sum::<u64>();
    for step in steps {
        match step {
            Step::Tick { now_us } => {
                out.ticks += 1;
                out.end_us = now_us;
                let outbox = core.on_tick(now_us);
                record_step(&mut out, &core, &outbox, now_us, &pose, None);
            }
            Step::Stop { now_us } => {
                out.end_us = now_us;
                core.begin_stop(now_us);
                let outbox = core.drain();
                record_step(&mut out, &core, &outbox, now_us, &pose, None);
            }
            Step::Event {
                now_us,
                role,
                frame,
            } => {
                out.end_us = now_us;
                let Some(Received::Frame(f)) = deframe(frame, None).into_iter().next() else {
                    out.not_fed.unreadable += 1;
                    continue;
                };
                let id = raw_message_id(frame).unwrap_or(u32::MAX);
                let name = names.entry(id).or_insert_with(|| message_name(&f.msg));
                let count = out.inputs.entry(name.clone()).or_default();
                counters.frame_in();
                let event = match decode(&f.header, &f.msg) {
                    Ok(e) => e,
                    Err(reason) => {
                        counters.drop(reason);
                        count.dropped += 1;
                        continue;
                    }
                };
                let seen = Seen::of(&event);
                let before = total_drops(&counters);
                let outbox = core.on_event(now_us, Inbound { role, event });
                if total_drops(&counters) > before {
                    count.dropped += 1;
                    continue;
                }
                count.used += 1;
                let camera = match seen {
                    Seen::Position(p) => {
                        pose.uav_ned_m = Some(p);
                        None
                    }
                    Seen::Yaw(y) => {
                        pose.yaw_rad = y;
                        None
                    }
                    Seen::Gimbal(q, earth) => {
                        pose.gimbal_q = Some(if earth {
                            q
                        } else {
                            vehicle_relative_to_earth(&q, pose.yaw_rad)
                        });
                        None
                    }
                    Seen::Camera(hit) => Some(hit),
                    Seen::Other => None,
                };
                record_step(&mut out, &core, &outbox, now_us, &pose, camera);
            }
        }
    }
    out.status = core.status();
    out.drops = counters.snapshot();
    out.wall_s = started.elapsed().as_secs_f64();
    Ok(out)
}

/// If `outbox` holds a RADIOVIS_ESTIMATE, the core ran a filter step: record it. `camera` is
/// `Some(detected)` when the call was a camera frame.
fn record_step(
    out: &mut Replay,
    core: &Core,
    outbox: &Outbox,
    now_us: u64,
    pose: &Pose,
    camera: Option<bool>,
) {
    let Some(report) = outbox.iter().find_map(|o| match &o.command {
        Command::Estimate(r) => Some(*r),
        _ => None,
    }) else {
        return;
    };
    let s = core.status();
    let (Some(map), Some(mean), Some(cov)) = (s.map_ne_m, s.mean_ne_m, s.cov_m2) else {
        return;
    };
    let frame_seq = camera.and(s.last_frame_seq);
    out.steps.push(ReplayStep {
        frame_seq,
        time_us: now_us,
        exposure_us: report.time_usec,
        uav_ned_m: pose.uav_ned_m,
        gimbal_q: pose.gimbal_q,
        detected: camera.unwrap_or(false),
        estimate: FrameEstimate {
            frame_seq: frame_seq.or(s.last_frame_seq).unwrap_or(0),
            map_ne_m: map,
            mean_ne_m: mean,
            cov_m2: cov,
            particles_ne_m: s.particles_ne_m.clone(),
            energy_used_m: s.energy_used_m,
        },
        sent_map_ne_m: report.map_ne_m,
        sent_mean_ne_m: report.mean_ne_m,
    });
}

/// How the replay's estimates compare with the RADIOVIS_ESTIMATE the service sent in flight.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FlightComparison {
    /// Estimates the service sent (one per step).
    pub flight_estimates: usize,
    /// Pairs compared.
    pub compared: usize,
    /// How they were paired: "time" (same step time, as in an exact replay) or "order".
    pub paired_by: &'static str,
    /// Largest distance between a replayed MAP or mean estimate (as the service sends it, f32)
    /// and the flight's, metres.
    pub max_difference_m: f64,
}

/// Compare `replay` with the service's own `flight` estimates: by step time where most of them
/// match (an exact replay), else in order.
pub fn compare_with_flight(replay: &Replay, flight: &[FlightEstimate]) -> Option<FlightComparison> {
    if flight.is_empty() || replay.steps.is_empty() {
        return None;
    }
    let by_time: HashMap<u64, &FlightEstimate> = flight.iter().map(|e| (e.time_usec, e)).collect();
    let timed: Vec<(&ReplayStep, &FlightEstimate)> = replay
        .steps
        .iter()
        .filter_map(|s| by_time.get(&s.exposure_us).map(|f| (s, *f)))
        .collect();
    let (pairs, paired_by) = if 2 * timed.len() >= flight.len().min(replay.steps.len()) {
        (timed, "time")
    } else {
        (replay.steps.iter().zip(flight).collect(), "order")
    };
    let dist = |a: [f32; 2], b: [f32; 2]| {
        (f64::from(a[0]) - f64::from(b[0])).hypot(f64::from(a[1]) - f64::from(b[1]))
    };
    let max_difference_m = pairs
        .iter()
        .map(|(s, f)| dist(s.sent_map_ne_m, f.map_ne_m).max(dist(s.sent_mean_ne_m, f.mean_ne_m)))
        .fold(0.0, f64::max);
    Some(FlightComparison {
        flight_estimates: flight.len(),
        compared: pairs.len(),
        paired_by,
        max_difference_m,
    })
}

/// The configuration a replay runs with, and where it came from: `config` (a service TOML such
/// as `config/default.toml`) if given, else the one recorded in the flight's core log; `seed`
/// overrides `service.seed`.
pub fn resolve_config(
    flight: &Flight,
    config: Option<&Path>,
    seed: Option<u64>,
) -> anyhow::Result<(Config, String)> {
    let (mut cfg, origin) = match config {
        Some(p) => (
            Config::load(p).map_err(|e| anyhow::anyhow!("{e}"))?,
            p.display().to_string(),
        ),
        None => {
            let cfg = flight.recorded().with_context(|| {
                "no core log with the flight's configuration beside this tlog: give --config \
                 (the service's TOML, as config/default.toml)"
            })??;
            (
                cfg,
                "the flight's own (recorded in its core log)".to_string(),
            )
        }
    };
    if let Some(s) = seed {
        cfg.service.seed = s;
        cfg.validate(&origin).map_err(|e| anyhow::anyhow!("{e}"))?;
    }
    Ok((cfg, origin))
}

/// Where `cfg` would route inputs differently from the flight's recorded configuration (links,
/// system and component ids): the replay then drops or accepts other frames than the flight.
pub fn routing_differences(flight: &Flight, cfg: &Config) -> Vec<&'static str> {
    let Some(Ok(recorded)) = flight.recorded() else {
        return Vec::new();
    };
    let mut d = Vec::new();
    if recorded.links.sensors.is_some() != cfg.links.sensors.is_some() {
        d.push("links.sensors");
    }
    if recorded.links.gcs.is_some() != cfg.links.gcs.is_some() {
        d.push("links.gcs");
    }
    let ids = |c: &Config| {
        (
            c.autopilot.system_id,
            c.autopilot.component_id,
            c.sensors.system_id,
            c.sensors.camera_component_id,
            c.sensors.radio_component_id,
            c.sensors.gimbal_component_id,
        )
    };
    if ids(&recorded) != ids(cfg) {
        d.push("autopilot/sensors ids");
    }
    if recorded.sensors.camera_source != cfg.sensors.camera_source {
        d.push("sensors.camera_source");
    }
    d
}

/// The numbers of a replay, as `summary.json` has them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReplaySummary {
    /// The tlog read.
    pub tlog: Option<String>,
    /// The core log read.
    pub core_log: Option<String>,
    /// Replayed exactly (from the core log): with the flight's configuration and seed, the
    /// flight's estimates.
    pub exact: bool,
    /// Where the configuration came from.
    pub config: String,
    /// The filter's seed.
    pub seed: u64,
    /// Particles.
    pub particles: usize,
    /// Camera frames fused.
    pub frames: usize,
    /// RF-only filter steps (camera failsafe).
    pub rf_only_steps: usize,
    /// Fused frames that were detections.
    pub detections: usize,
    /// frame_seq of the first detection.
    pub first_detection_seq: Option<u32>,
    /// Service time of the first detection, seconds.
    pub first_detection_time_s: Option<f64>,
    /// MAP estimate after the last step, north/east metres.
    pub final_map_ne_m: Option<[f64; 2]>,
    /// Mean estimate after the last step, north/east metres.
    pub final_mean_ne_m: Option<[f64; 2]>,
    /// Belief spread `sqrt(trace cov)` after the last step, metres.
    pub final_spread_m: Option<f64>,
    /// Energy (planar path under control) used, metres.
    pub energy_used_m: f64,
    /// Service time replayed, seconds.
    pub service_time_s: f64,
    /// Ticks given to the core.
    pub ticks: u64,
    /// Frames fed per message: used by the core, or dropped (decoder or gate).
    pub inputs: BTreeMap<String, KindCount>,
    /// Drops per reason.
    pub dropped: BTreeMap<String, u64>,
    /// Records not fed as recorded, by why.
    pub not_fed: NotFed,
    /// Against the RADIOVIS_ESTIMATE the service sent in flight (when its tlog is there).
    pub flight: Option<FlightComparison>,
    /// What reading and configuring met on the way.
    pub notes: Vec<String>,
    /// Wall-clock seconds of the replay itself.
    pub wall_s: f64,
}

impl ReplaySummary {
    /// Summarise `r`, replayed from `flight` with `cfg` (from `origin`).
    pub fn new(flight: &Flight, r: &Replay, cfg: &Config, origin: &str) -> Self {
        let frames: Vec<&ReplayStep> = r.steps.iter().filter(|s| s.frame_seq.is_some()).collect();
        let first = frames.iter().find(|s| s.detected);
        let last = r.steps.last();
        let mut notes = flight.notes.clone();
        if !r.exact && flight.core_records.is_empty() {
            notes.push(
                "approximate: no core log, so event times are the tlog's stamps (arrival at \
                 the link or the GCS, not at the core), links are inferred from the senders \
                 and ticks are every 20 ms from the service's estimated start"
                    .into(),
            );
        } else if !r.exact {
            notes.push(
                "approximate: the core log does not begin at the service's start (a rotated \
                 part?): the calls are the flight's, the core's state before them is not"
                    .into(),
            );
        }
        let routing = routing_differences(flight, cfg);
        if !routing.is_empty() {
            notes.push(format!(
                "the configuration routes inputs unlike the flight's ({}): frames may be \
                 dropped or accepted where the flight did otherwise",
                routing.join(", ")
            ));
        }
        let estimates = flight_estimates(&flight.tlog_records, cfg);
        Self {
            tlog: flight.tlog.as_ref().map(|p| p.display().to_string()),
            core_log: flight.core_log.as_ref().map(|p| p.display().to_string()),
            exact: r.exact,
            config: origin.to_string(),
            seed: cfg.service.seed,
            particles: cfg.filter.particles,
            frames: frames.len(),
            rf_only_steps: r.steps.len() - frames.len(),
            detections: frames.iter().filter(|s| s.detected).count(),
            first_detection_seq: r.status.first_detection_seq,
            first_detection_time_s: first.map(|s| s.time_us as f64 * 1e-6),
            final_map_ne_m: last.map(|s| s.estimate.map_ne_m),
            final_mean_ne_m: last.map(|s| s.estimate.mean_ne_m),
            final_spread_m: last.map(|s| s.estimate.spread_m()),
            energy_used_m: r.status.energy_used_m,
            service_time_s: r.end_us as f64 * 1e-6,
            ticks: r.ticks,
            inputs: r.inputs.clone(),
            dropped: DropReason::ALL
                .iter()
                .filter(|d| r.drops.dropped(**d) > 0)
                .map(|d| (d.name().to_string(), r.drops.dropped(*d)))
                .collect(),
            not_fed: r.not_fed,
            flight: compare_with_flight(r, &estimates),
            notes,
            wall_s: r.wall_s,
        }
    }

    /// Printable lines.
    pub fn text(&self) -> String {
        let mut s = String::new();
        let source = self
            .core_log
            .as_deref()
            .filter(|_| self.exact)
            .or(self.tlog.as_deref())
            .unwrap_or("-");
        let _ = writeln!(
            s,
            "replayed {source} ({}), configuration: {}, seed {}, {} particles",
            if self.exact { "exact" } else { "approximate" },
            self.config,
            self.seed,
            self.particles
        );
        let _ = writeln!(
            s,
            "{} frames fused ({} detections), {} RF-only steps, {:.1} s of service time",
            self.frames, self.detections, self.rf_only_steps, self.service_time_s
        );
        let _ = match (self.first_detection_seq, self.first_detection_time_s) {
            (Some(q), Some(t)) => writeln!(s, "first detection: frame {q} at {t:.1} s"),
            (Some(q), None) => writeln!(s, "first detection: frame {q}"),
            _ => writeln!(s, "first detection: none"),
        };
        if let (Some(m), Some(spread)) = (self.final_map_ne_m, self.final_spread_m) {
            let _ = writeln!(
                s,
                "final estimate: MAP N{:.1} E{:.1}, spread {spread:.1} m",
                m[0], m[1]
            );
        }
        let used: u64 = self.inputs.values().map(|c| c.used).sum();
        let dropped: u64 = self.inputs.values().map(|c| c.dropped).sum();
        let drops: Vec<String> = self
            .dropped
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        let _ = writeln!(
            s,
            "inputs: {used} used, {dropped} dropped ({})",
            if drops.is_empty() {
                "none".to_string()
            } else {
                drops.join(" ")
            }
        );
        let n = &self.not_fed;
        let not_fed: Vec<String> = [
            (n.outgoing, "the service's own"),
            (n.before_start, "before its start"),
            (n.no_link, "from a system no link accepts"),
            (n.unreadable, "unreadable"),
            (n.out_of_order, "out of order (fed at the time before)"),
            (n.clock_steps, "clock steps"),
        ]
        .iter()
        .filter(|(k, _)| *k > 0)
        .map(|(k, what)| format!("{k} {what}"))
        .collect();
        if !not_fed.is_empty() {
            let _ = writeln!(s, "records not fed as recorded: {}", not_fed.join(", "));
        }
        if let Some(c) = &self.flight {
            let _ = writeln!(
                s,
                "against the flight's RADIOVIS_ESTIMATE: {} of {} compared (by {}), largest \
                 difference {:.3e} m",
                c.compared, c.flight_estimates, c.paired_by, c.max_difference_m
            );
        }
        for n in &self.notes {
            let _ = writeln!(s, "note: {n}");
        }
        let _ = writeln!(s, "{:.2} s wall", self.wall_s);
        s
    }
}

/// `frame,time_s,uav_n,uav_e,pan_rad,tilt_rad,detected,map_n,map_e,mean_n,mean_e,spread_m`:
/// the demo's columns without the truth, one row per filter step (an RF-only step has an
/// empty `frame` and `detected`).
pub fn frames_csv(r: &Replay) -> String {
    let mut s = String::from(
        "frame,time_s,uav_n,uav_e,pan_rad,tilt_rad,detected,map_n,map_e,mean_n,mean_e,spread_m\n",
    );
    for st in &r.steps {
        let e = &st.estimate;
        let uav = st
            .uav_ned_m
            .map_or(",".to_string(), |p| format!("{:.3},{:.3}", p[0], p[1]));
        let pt = st
            .pan_tilt_rad()
            // `+ 0.0`: no "-0.00000" for a gimbal at nadir.
            .map_or(",".to_string(), |(p, t)| {
                format!("{:.5},{:.5}", p + 0.0, t + 0.0)
            });
        let (frame, detected) = match st.frame_seq {
            Some(q) => (q.to_string(), u8::from(st.detected).to_string()),
            None => (String::new(), String::new()),
        };
        let _ = writeln!(
            s,
            "{frame},{:.3},{uav},{pt},{detected},{:.3},{:.3},{:.3},{:.3},{:.3}",
            st.time_us as f64 * 1e-6,
            e.map_ne_m[0],
            e.map_ne_m[1],
            e.mean_ne_m[0],
            e.mean_ne_m[1],
            e.spread_m()
        );
    }
    s
}

/// The camera frames of `r` as the demo's map draws them (no truth), and the index of the
/// first detection among them.
pub fn map_frames(r: &Replay) -> (Vec<MapFrame>, Option<u32>) {
    let frames: Vec<MapFrame> = r
        .steps
        .iter()
        .filter(|s| s.frame_seq.is_some())
        .map(|s| {
            // The footprint's pitch and yaw; nadir when no gimbal attitude was reported.
            let (pitch, yaw) = s.gimbal_q.map_or((-std::f64::consts::FRAC_PI_2, 0.0), |q| {
                let (_, p, y) = q.euler_angles();
                (p, y)
            });
            MapFrame {
                target_ne_m: None,
                uav_ned_m: s.uav_ned_m.unwrap_or([0.0; 3]),
                gimbal_pitch_rad: pitch,
                gimbal_yaw_rad: yaw,
                detected: s.detected,
                estimate: Some(s.estimate.clone()),
            }
        })
        .collect();
    let t_d = frames.iter().position(|f| f.detected).map(|k| k as u32);
    (frames, t_d)
}

/// Write `map.svg` (when a camera frame was fused), `frames.csv`, `summary.json` and
/// `config.toml` (the configuration replayed, to edit and pass back with `--config`) to `out`;
/// returns the names written.
pub fn write_outputs(
    r: &Replay,
    summary: &ReplaySummary,
    cfg: &Config,
    out: &Path,
    title: &str,
) -> anyhow::Result<Vec<String>> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut files = Vec::new();
    let (frames, t_d) = map_frames(r);
    if !frames.is_empty() {
        plot_frames(
            &out.join("map.svg"),
            title,
            &frames,
            t_d,
            cfg.camera,
            cfg.filter.estimate,
        )?;
        files.push("map.svg".to_string());
    }
    std::fs::write(out.join("frames.csv"), frames_csv(r)).context("cannot write frames.csv")?;
    files.push("frames.csv".to_string());
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(summary)? + "\n",
    )
    .context("cannot write summary.json")?;
    files.push("summary.json".to_string());
    let mut text = format!(
        "# The configuration of this replay: {}.\n# Edit it and replay with --config.\n",
        summary.config
    );
    if cfg.links.sensors.is_none() {
        text.push_str(
            "# The flight had no sensors link, which TOML cannot express (links.sensors \
             defaults to one):\n# the replay's default, the core log's own record, keeps it.\n",
        );
    }
    text.push_str(&toml::to_string(cfg).context("cannot serialise the configuration")?);
    std::fs::write(out.join("config.toml"), text).context("cannot write config.toml")?;
    files.push("config.toml".to_string());
    Ok(files)
}

/// `radiovis-sim replay`: read `tlog` (and its core log), configure (`config`, else the
/// flight's own; `seed` overrides), replay, write the outputs to `out`.
pub fn run(
    tlog: &Path,
    config: Option<&Path>,
    out: &Path,
    seed: Option<u64>,
) -> anyhow::Result<ReplaySummary> {
    let flight = Flight::load(tlog)?;
    let (cfg, origin) = resolve_config(&flight, config, seed)?;
    let r = replay(&flight, &cfg)?;
    let summary = ReplaySummary::new(&flight, &r, &cfg, &origin);
    let title = format!(
        "radiovis replay of {} ({}, seed {})",
        tlog.file_name().unwrap_or_default().to_string_lossy(),
        if r.exact { "exact" } else { "approximate" },
        cfg.service.seed
    );
    write_outputs(&r, &summary, &cfg, out, &title)?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roles_follow_the_link_trust_rules() {
        let mut cfg = Config::default();
        cfg.autopilot.system_id = 1;
        cfg.sensors.system_id = 2;
        cfg.links.sensors = Some("udpin:127.0.0.1:14560".parse().unwrap());
        cfg.links.gcs = None;
        let cam = cfg.sensors.camera_component_id;
        assert_eq!(infer_role(&cfg, 1, 1), Some(LinkRole::Autopilot));
        assert_eq!(infer_role(&cfg, 2, cam), Some(LinkRole::Sensors));
        assert_eq!(infer_role(&cfg, 2, 250), Some(LinkRole::Sensors));
        assert_eq!(infer_role(&cfg, 255, 190), None, "no GCS link");
        cfg.links.gcs = Some("udpout:127.0.0.1:14570".parse().unwrap());
        assert_eq!(infer_role(&cfg, 255, 190), Some(LinkRole::Gcs));
        // Shared system: the sensor components on the sensors link, the rest the autopilot's.
        cfg.sensors.system_id = 1;
        assert_eq!(infer_role(&cfg, 1, cam), Some(LinkRole::Sensors));
        assert_eq!(infer_role(&cfg, 1, 1), Some(LinkRole::Autopilot));
        // No sensors link: everything of both systems on the autopilot link.
        cfg.sensors.system_id = 2;
        cfg.links.sensors = None;
        assert_eq!(infer_role(&cfg, 2, cam), Some(LinkRole::Autopilot));
    }

    #[test]
    fn message_names_from_the_debug_form() {
        let hb = Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::DEFAULT));
        assert_eq!(message_name(&hb), "HEARTBEAT");
        let est = Msg::Rv(rv::MavMessage::RADIOVIS_ESTIMATE(
            rv::RADIOVIS_ESTIMATE_DATA::default(),
        ));
        assert_eq!(message_name(&est), "RADIOVIS_ESTIMATE");
    }
}
