//! `radiovis-sim calibrate`: fit the `[radio]` model to a calibration walk
//! (`docs/field.md`, "Calibrating the radio model from a walk").
//!
//! The edges of the fit: read the walk (a CSV of ranges or positions, or the service's
//! `.tlog`), hand `(distance, rssi)` pairs to the pure
//! [`radiovis::estimator::calibration::fit`], print the result and write `radio.toml`,
//! `samples.csv` and `residuals.svg`.
//!
//! Which reader: a file named `*.tlog` (any case) is a tlog; any other file is a tlog if its
//! ninth byte is a MAVLink start byte (0xFD or 0xFE, bytes that never occur in UTF-8 text),
//! otherwise a CSV.
//!
//! From a tlog: RADIOVIS_RSSI gives `rssi_dbm` at `time_usec` of the receiver's clock, mapped
//! to the log's clock with the service's own [`ClockMap`] (the smallest `record time -
//! time_usec` per receiver, restarted when a receiver's clock goes back); the receiver is
//! where LOCAL_POSITION_NED (stamped with its record time) puts the vehicle then, linearly
//! interpolated between the two samples around that time.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::Context;
use nalgebra::Vector3;
use plotters::prelude::*;

use radiovis::estimator::calibration::{
    fit, CalibrationSample, FitOptions, FittedSample, RadioFit, SampleFlag,
};
use radiovis::mavlink::{apm, deframe, radiovis as rv, read_tlog, Msg, Received};
use radiovis::service::tracker::ClockMap;
use radiovis_sim::report::{draw_legend, legend_line, svg_figure};

/// Longest gap between the two position samples an RSSI sample is interpolated between, us.
const MAX_POSITION_GAP_US: u64 = 1_000_000;
/// Furthest an RSSI sample before the first or after the last position may be and still take
/// that position, us.
const MAX_POSITION_EDGE_US: u64 = 500_000;

/// `radiovis-sim calibrate`'s command line.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    /// The walk: a CSV with a header (`rssi_dbm` and `range_m`, or `rx_n,rx_e,rx_d` with
    /// `beacon_n,beacon_e,beacon_d` or --beacon; `#` lines are comments) or the service's
    /// tlog (`*.tlog`, or tlog content; needs --beacon).
    #[arg(long, value_name = "FILE")]
    pub rssi: PathBuf,
    /// The beacon's position in the local NED frame (the autopilot's), metres.
    #[arg(long, value_name = "N,E,D", value_parser = parse_ned, allow_hyphen_values = true)]
    pub beacon: Option<[f64; 3]>,
    /// tlog only: fit this beacon's RSSI (RADIOVIS_RSSI beacon_id); default: the first heard.
    #[arg(long, value_name = "ID")]
    pub beacon_id: Option<u32>,
    /// Reference distance d0 of the model, metres (> 0).
    #[arg(long, value_name = "M", default_value_t = 1.0)]
    pub d0: f64,
    /// The receiver's noise floor: samples at or below it are flagged and not fitted, dBm.
    #[arg(long, value_name = "DBM", allow_hyphen_values = true)]
    pub noise_floor: Option<f64>,
    /// The receiver's saturation level: samples at or above it are flagged, dBm.
    #[arg(long, value_name = "DBM", allow_hyphen_values = true)]
    pub saturation: Option<f64>,
    /// Confidence level of the intervals, in (0, 1).
    #[arg(long, default_value_t = 0.95)]
    pub level: f64,
    /// Output directory: radio.toml, samples.csv, residuals.svg.
    #[arg(long, value_name = "DIR", default_value = "out/calibrate")]
    pub out: PathBuf,
}

/// `N,E,D` in metres.
fn parse_ned(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let [n, e, d] = parts[..] else {
        return Err(format!("`{s}`: expected N,E,D (three numbers, metres)"));
    };
    let num = |x: &str| {
        x.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| format!("`{x}` in `{s}` is not a finite number"))
    };
    Ok([num(n)?, num(e)?, num(d)?])
}

/// The samples of a walk, whichever file they came from.
#[derive(Debug, Clone)]
struct Walk {
    /// `line` (CSV line numbers) or `time_us` (tlog: measurement time on the log's clock).
    key_name: &'static str,
    /// One key per sample.
    keys: Vec<u64>,
    /// The samples, in file order.
    samples: Vec<CalibrationSample>,
    /// What the reader saw, one line each (how the distance was formed, what was skipped).
    notes: Vec<String>,
    /// The beacon fitted (tlog only).
    beacon_id: Option<u32>,
}

/// Read the walk, fit it, write the outputs to `args.out`; returns the text to print.
pub fn run(args: &CalibrateArgs) -> anyhow::Result<String> {
    let path = &args.rssi;
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let walk = if is_tlog(path, &bytes) {
        let beacon = args.beacon.ok_or_else(|| {
            anyhow::anyhow!(
                "{}: a tlog has no beacon position: give --beacon N,E,D (local NED, metres)",
                path.display()
            )
        })?;
        read_tlog_walk(&bytes, Vector3::from(beacon), args.beacon_id)
            .with_context(|| format!("{}", path.display()))?
    } else {
        anyhow::ensure!(
            args.beacon_id.is_none(),
            "--beacon-id selects a beacon in a tlog; {} is a CSV",
            path.display()
        );
        let text = std::str::from_utf8(&bytes)
            .with_context(|| format!("{}: neither a tlog nor UTF-8 text", path.display()))?;
        read_csv_walk(text, args.beacon.map(Vector3::from))
            .with_context(|| format!("{}", path.display()))?
    };
    let opts = FitOptions {
        d0_m: args.d0,
        noise_floor_dbm: args.noise_floor,
        saturation_dbm: args.saturation,
        level: args.level,
    };
    let fit =
        fit(&walk.samples, &opts).with_context(|| format!("cannot fit {}", path.display()))?;

    let out = &args.out;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let source = path.display().to_string();
    let write = |name: &str, text: String| {
        std::fs::write(out.join(name), text)
            .with_context(|| format!("cannot write {}", out.join(name).display()))
    };
    write("radio.toml", radio_toml(&fit, &source, walk.beacon_id))?;
    write("samples.csv", samples_csv(&fit, &walk))?;
    plot_residuals(&out.join("residuals.svg"), &fit)?;

    let mut text = String::new();
    let _ = writeln!(text, "calibration walk {source}");
    for note in &walk.notes {
        let _ = writeln!(text, "  {note}");
    }
    text += &summary(&fit);
    let _ = writeln!(
        text,
        "wrote radio.toml, samples.csv and residuals.svg to {}",
        out.display()
    );
    Ok(text)
}

/// `*.tlog`, or a MAVLink start byte right after the first 8-byte timestamp.
fn is_tlog(path: &Path, bytes: &[u8]) -> bool {
    let by_name = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("tlog"));
    by_name || matches!(bytes.get(8), Some(0xFD | 0xFE))
}

// ---------------------------------------------------------------------------------------------
// CSV

/// Where each sample's distance comes from.
enum Geometry {
    /// The `range_m` column.
    Range(usize),
    /// Receiver columns and the beacon's position.
    Positions { rx: [usize; 3], beacon: Beacon },
}

/// Where the beacon is.
enum Beacon {
    /// `beacon_n,beacon_e,beacon_d` columns.
    Columns([usize; 3]),
    /// `--beacon`.
    Fixed(Vector3<f64>),
}

/// Parse a calibration CSV (`docs/field.md`): a header line, then one sample a line; `#` lines
/// and blank lines are skipped; columns other than the ones used are ignored.
fn read_csv_walk(text: &str, beacon_arg: Option<Vector3<f64>>) -> anyhow::Result<Walk> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i as u64 + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'));
    let (header_line, header) = lines
        .next()
        .ok_or_else(|| anyhow::anyhow!("no header line (and no samples)"))?;
    let names: Vec<&str> = header.split(',').map(str::trim).collect();
    let bad_header = |problem: String| anyhow::anyhow!("line {header_line} (header): {problem}");
    for (i, n) in names.iter().enumerate() {
        if names[..i].contains(n) {
            return Err(bad_header(format!("column `{n}` appears twice")));
        }
    }
    let col = |name: &str| names.iter().position(|n| *n == name);
    let cols = |set: [&'static str; 3]| -> anyhow::Result<Option<[usize; 3]>> {
        let found = set.map(col);
        match found {
            [Some(a), Some(b), Some(c)] => Ok(Some([a, b, c])),
            [None, None, None] => Ok(None),
            _ => {
                let missing: Vec<&str> = set
                    .iter()
                    .zip(found)
                    .filter(|(_, f)| f.is_none())
                    .map(|(n, _)| *n)
                    .collect();
                Err(bad_header(format!(
                    "{} given without {}",
                    set.join(","),
                    missing.join(",")
                )))
            }
        }
    };
    let rssi_col = col("rssi_dbm").ok_or_else(|| {
        bad_header(format!(
            "no `rssi_dbm` column (columns: {})",
            names.join(",")
        ))
    })?;
    let rx = cols(["rx_n", "rx_e", "rx_d"])?;
    let beacon_cols = cols(["beacon_n", "beacon_e", "beacon_d"])?;
    let geometry = match (col("range_m"), rx) {
        (Some(_), Some(_)) => {
            return Err(bad_header(
                "give range_m or rx_n,rx_e,rx_d, not both".into(),
            ))
        }
        (Some(r), None) => {
            if beacon_cols.is_some() || beacon_arg.is_some() {
                return Err(bad_header(
                    "range_m is the distance itself: a beacon position (columns or --beacon) \
                     is not used with it"
                        .into(),
                ));
            }
            Geometry::Range(r)
        }
        (None, Some(rx)) => {
            let beacon =
                match (beacon_cols, beacon_arg) {
                    (Some(_), Some(_)) => {
                        return Err(bad_header(
                            "the beacon position is given twice (beacon_n,beacon_e,beacon_d \
                         columns and --beacon)"
                                .into(),
                        ))
                    }
                    (Some(c), None) => Beacon::Columns(c),
                    (None, Some(b)) => Beacon::Fixed(b),
                    (None, None) => return Err(bad_header(
                        "rx_n,rx_e,rx_d need the beacon's position: beacon_n,beacon_e,beacon_d \
                         columns or --beacon N,E,D"
                            .into(),
                    )),
                };
            Geometry::Positions { rx, beacon }
        }
        (None, None) => {
            return Err(bad_header(
                "no distance: give a range_m column or rx_n,rx_e,rx_d".into(),
            ))
        }
    };

    let mut walk = Walk {
        key_name: "line",
        keys: Vec::new(),
        samples: Vec::new(),
        notes: vec![match &geometry {
            Geometry::Range(_) => "CSV: distance from range_m".to_string(),
            Geometry::Positions {
                beacon: Beacon::Columns(_),
                ..
            } => "CSV: distance from rx_n,rx_e,rx_d to beacon_n,beacon_e,beacon_d".into(),
            Geometry::Positions {
                beacon: Beacon::Fixed(b),
                ..
            } => format!(
                "CSV: distance from rx_n,rx_e,rx_d to --beacon N {} E {} D {}",
                b.x, b.y, b.z
            ),
        }],
        beacon_id: None,
    };
    for (line, row) in lines {
        let fields: Vec<&str> = row.split(',').map(str::trim).collect();
        anyhow::ensure!(
            fields.len() == names.len(),
            "line {line}: {} fields, the header has {}",
            fields.len(),
            names.len()
        );
        let value = |i: usize| -> anyhow::Result<f64> {
            let raw = fields[i];
            anyhow::ensure!(!raw.is_empty(), "line {line}: column {} is empty", names[i]);
            raw.parse::<f64>().map_err(|_| {
                anyhow::anyhow!("line {line}: column {}: `{raw}` is not a number", names[i])
            })
        };
        let point = |c: [usize; 3]| -> anyhow::Result<Vector3<f64>> {
            Ok(Vector3::new(value(c[0])?, value(c[1])?, value(c[2])?))
        };
        let distance_m = match &geometry {
            Geometry::Range(r) => value(*r)?,
            Geometry::Positions { rx, beacon } => {
                let b = match beacon {
                    Beacon::Columns(c) => point(*c)?,
                    Beacon::Fixed(b) => *b,
                };
                (point(*rx)? - b).norm()
            }
        };
        walk.samples.push(CalibrationSample {
            distance_m,
            rssi_dbm: value(rssi_col)?,
        });
        walk.keys.push(line);
    }
    Ok(walk)
}

// ---------------------------------------------------------------------------------------------
// tlog

/// One RADIOVIS_RSSI of the chosen beacon.
struct RssiRecord {
    record_us: u64,
    time_usec: u64,
    rssi_dbm: f64,
    receiver_id: u8,
}

/// Pair every RADIOVIS_RSSI of the beacon with the receiver position at its measurement time
/// (module doc) and the distance to `beacon_ned_m`.
fn read_tlog_walk(
    bytes: &[u8],
    beacon_ned_m: Vector3<f64>,
    beacon_id: Option<u32>,
) -> anyhow::Result<Walk> {
    let records = read_tlog(bytes)?;
    let mut track: Vec<(u64, Vector3<f64>)> = Vec::new();
    let mut position_source = None;
    let mut rssi = Vec::new();
    let mut chosen = beacon_id;
    let (mut other_beacons, mut other_position_sources, mut bad_positions, mut malformed) =
        (0usize, 0usize, 0usize, 0usize);
    for rec in &records {
        for item in deframe(&rec.frame, None) {
            let f = match item {
                Received::Frame(f) => f,
                Received::Dropped(_) => {
                    malformed += 1;
                    continue;
                }
            };
            match &f.msg {
                Msg::Std(apm::MavMessage::LOCAL_POSITION_NED(d)) => {
                    let src = (f.header.system_id, f.header.component_id);
                    if *position_source.get_or_insert(src) != src {
                        other_position_sources += 1;
                        continue;
                    }
                    let p = Vector3::new(f64::from(d.x), f64::from(d.y), f64::from(d.z));
                    if p.iter().all(|v| v.is_finite()) {
                        track.push((rec.time_us, p));
                    } else {
                        bad_positions += 1;
                    }
                }
                Msg::Rv(rv::MavMessage::RADIOVIS_RSSI(d)) => {
                    if *chosen.get_or_insert(d.beacon_id) != d.beacon_id {
                        other_beacons += 1;
                        continue;
                    }
                    rssi.push(RssiRecord {
                        record_us: rec.time_us,
                        time_usec: d.time_usec,
                        rssi_dbm: f64::from(d.rssi_dbm),
                        receiver_id: d.receiver_id,
                    });
                }
                _ => {}
            }
        }
    }
    anyhow::ensure!(
        !rssi.is_empty(),
        "no RADIOVIS_RSSI{} in {} records",
        beacon_id.map_or(String::new(), |b| format!(" of beacon {b}")),
        records.len()
    );
    anyhow::ensure!(
        !track.is_empty(),
        "no LOCAL_POSITION_NED in {} records: the receiver positions are unknown",
        records.len()
    );
    track.sort_by_key(|(t, _)| *t);

    // One clock per receiver and per run of its stamps that does not go back.
    let mut segment_of = Vec::with_capacity(rssi.len());
    let mut last: BTreeMap<u8, (u64, u32)> = BTreeMap::new();
    for r in &rssi {
        let (prev, mut seg) = last.get(&r.receiver_id).copied().unwrap_or((0, 0));
        if r.time_usec < prev {
            seg += 1;
        }
        last.insert(r.receiver_id, (r.time_usec, seg));
        segment_of.push((r.receiver_id, seg));
    }
    let mut clocks: BTreeMap<(u8, u32), ClockMap> = BTreeMap::new();
    for (r, key) in rssi.iter().zip(&segment_of) {
        clocks
            .entry(*key)
            .or_default()
            .observe(r.time_usec, r.record_us);
    }

    let mut walk = Walk {
        key_name: "time_us",
        keys: Vec::new(),
        samples: Vec::new(),
        notes: Vec::new(),
        beacon_id: chosen,
    };
    let mut unpositioned = 0usize;
    for (r, key) in rssi.iter().zip(&segment_of) {
        let t_us = clocks[key].to_local(r.time_usec);
        match position_at(&track, t_us) {
            Some(rx) => {
                walk.samples.push(CalibrationSample {
                    distance_m: (rx - beacon_ned_m).norm(),
                    rssi_dbm: r.rssi_dbm,
                });
                walk.keys.push(t_us);
            }
            None => unpositioned += 1,
        }
    }
    let receivers: Vec<String> = last.keys().map(|r| r.to_string()).collect();
    walk.notes.push(format!(
        "tlog: {} records, {} RADIOVIS_RSSI of beacon {} (receiver {}), {} LOCAL_POSITION_NED; \
         distance to --beacon N {} E {} D {}",
        records.len(),
        rssi.len(),
        chosen.map_or("-".into(), |b| b.to_string()),
        receivers.join(", "),
        track.len(),
        beacon_ned_m.x,
        beacon_ned_m.y,
        beacon_ned_m.z
    ));
    let skipped = [
        (
            unpositioned,
            "RSSI samples without a position within 1 s: not used",
        ),
        (
            other_beacons,
            "RSSI samples of other beacons: ignored (--beacon-id)",
        ),
        (
            other_position_sources,
            "LOCAL_POSITION_NED from another component: ignored",
        ),
        (bad_positions, "non-finite LOCAL_POSITION_NED: ignored"),
        (malformed, "unparsable frames: ignored"),
    ];
    for (n, what) in skipped {
        if n > 0 {
            walk.notes.push(format!("{n} {what}"));
        }
    }
    if receivers.len() > 1 {
        walk.notes.push(
            "warning: several receivers in one fit; each antenna may need its own model".into(),
        );
    }
    Ok(walk)
}

/// The receiver position at `t_us`: linear between the samples around it when they are at
/// most [`MAX_POSITION_GAP_US`] apart; the first or last sample within
/// [`MAX_POSITION_EDGE_US`] of the ends. `track` is sorted by time.
fn position_at(track: &[(u64, Vector3<f64>)], t_us: u64) -> Option<Vector3<f64>> {
    let i = track.partition_point(|(t, _)| *t <= t_us);
    match (i.checked_sub(1).map(|j| track[j]), track.get(i)) {
        (Some((t0, p0)), _) if t0 == t_us => Some(p0),
        (Some((t0, p0)), Some(&(t1, p1))) => {
            // t0 < t_us < t1.
            (t1 - t0 <= MAX_POSITION_GAP_US).then(|| {
                let w = (t_us - t0) as f64 / (t1 - t0) as f64;
                p0 + (p1 - p0) * w
            })
        }
        (Some((t0, p0)), None) => (t_us - t0 <= MAX_POSITION_EDGE_US).then_some(p0),
        (None, Some(&(t1, p1))) => (t1 - t_us <= MAX_POSITION_EDGE_US).then_some(p1),
        (None, None) => None,
    }
}

// ---------------------------------------------------------------------------------------------
// Outputs

/// `95` for 0.95, `99.5` for 0.995.
fn percent(level: f64) -> String {
    let p = (level * 100.0 * 1e6).round() / 1e6;
    format!("{p}")
}

/// `used 400, flagged 12 (noise-floor 9, saturated 3)`.
fn counts(fit: &RadioFit) -> String {
    let parts: Vec<String> = SampleFlag::ALL[1..]
        .iter()
        .map(|&f| (f, fit.count(f)))
        .filter(|(_, n)| *n > 0)
        .map(|(f, n)| format!("{f} {n}"))
        .collect();
    let mut s = format!("{} samples used, {} flagged", fit.used, fit.flagged);
    if !parts.is_empty() {
        let _ = write!(s, " ({})", parts.join(", "));
    }
    s
}

/// The printed result: estimates, intervals, sample counts.
fn summary(fit: &RadioFit) -> String {
    let pl = &fit.path_loss;
    let pct = percent(fit.level);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{}; distances {:.1} to {:.1} m, d0 {} m",
        counts(fit),
        fit.distance_range_m.0,
        fit.distance_range_m.1,
        pl.d0_m
    );
    let _ = writeln!(
        s,
        "kappa_dbm = {:8.2}   {pct} % [{:.2}, {:.2}] dBm",
        pl.kappa_dbm, fit.kappa_ci_dbm.lo, fit.kappa_ci_dbm.hi
    );
    let _ = writeln!(
        s,
        "exponent  = {:8.3}   {pct} % [{:.3}, {:.3}]",
        pl.exponent, fit.exponent_ci.lo, fit.exponent_ci.hi
    );
    let _ = writeln!(
        s,
        "sigma_db  = {:8.2}   {pct} % [{:.2}, {:.2}] dB (maximum likelihood; unbiased {:.2})",
        fit.sigma_db, fit.sigma_ci_db.lo, fit.sigma_ci_db.hi, fit.sigma_unbiased_db
    );
    if fit.sigma_db <= 0.0 {
        let _ = writeln!(
            s,
            "warning: sigma_db is 0 (the samples lie exactly on the curve); the service needs \
             sigma_db > 0"
        );
    }
    s
}

/// A `[radio]` table to paste into the service configuration, with the intervals and counts
/// in a comment.
fn radio_toml(fit: &RadioFit, source: &str, beacon_id: Option<u32>) -> String {
    let pl = &fit.path_loss;
    let mut s = format!(
        "# [radio] fitted by `radiovis-sim calibrate` from {source}; sigma_db is the maximum-\
         likelihood value.\n"
    );
    let _ = writeln!(
        s,
        "# {} % intervals: kappa_dbm [{:.2}, {:.2}], exponent [{:.3}, {:.3}], sigma_db [{:.2}, \
         {:.2}]; {}; distances {:.1} to {:.1} m.",
        percent(fit.level),
        fit.kappa_ci_dbm.lo,
        fit.kappa_ci_dbm.hi,
        fit.exponent_ci.lo,
        fit.exponent_ci.hi,
        fit.sigma_ci_db.lo,
        fit.sigma_ci_db.hi,
        counts(fit),
        fit.distance_range_m.0,
        fit.distance_range_m.1
    );
    let _ = writeln!(s, "[radio]");
    let _ = writeln!(s, "kappa_dbm = {:.2}", pl.kappa_dbm);
    let _ = writeln!(s, "exponent = {:.3}", pl.exponent);
    let _ = writeln!(s, "d0_m = {:?}", pl.d0_m);
    let _ = writeln!(s, "sigma_db = {:.2}", fit.sigma_db);
    match beacon_id {
        Some(id) => {
            let _ = writeln!(s, "# beacon_id = {id}   # the beacon this walk measured");
        }
        None => {
            let _ = writeln!(
                s,
                "# beacon_id = 1    # keep your configuration's beacon_id"
            );
        }
    }
    s
}

/// One row per input sample: its key, distance, RSSI, prediction, residual and flag.
fn samples_csv(fit: &RadioFit, walk: &Walk) -> String {
    let mut s = format!(
        "{},distance_m,log_distance_db,rssi_dbm,predicted_dbm,residual_db,flag\n",
        walk.key_name
    );
    let opt = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.3}"));
    for (key, f) in walk.keys.iter().zip(&fit.samples) {
        let _ = writeln!(
            s,
            "{key},{:.3},{},{:.3},{},{},{}",
            f.sample.distance_m,
            opt(f.log_distance_db),
            f.sample.rssi_dbm,
            opt(f.predicted_dbm),
            opt(f.residual_db),
            f.flag
        );
    }
    s
}

/// Residual against distance (log scale): used samples as dots, each kind of flagged sample
/// with its own marker, the zero line and +-2 sigma.
fn plot_residuals(path: &Path, fit: &RadioFit) -> anyhow::Result<()> {
    let plotted: Vec<&FittedSample> = fit
        .samples
        .iter()
        .filter(|s| s.residual_db.is_some())
        .collect();
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut r_max = 1.0f64;
    for s in &plotted {
        lo = lo.min(s.sample.distance_m);
        hi = hi.max(s.sample.distance_m);
        r_max = r_max.max(s.residual_db.unwrap_or(0.0).abs());
    }
    let (lo, hi) = (lo / 1.15, hi * 1.15);
    let r_max = r_max.max(2.0 * fit.sigma_db) * 1.1;
    let pl = &fit.path_loss;

    let root = svg_figure(path, (760, 480))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            format!(
                "Residuals: kappa {:.2} dBm, n {:.3}, sigma {:.2} dB ({} used, {} flagged)",
                pl.kappa_dbm, pl.exponent, fit.sigma_db, fit.used, fit.flagged
            ),
            ("sans-serif", 16),
        )
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(52)
        .build_cartesian_2d((lo..hi).log_scale(), -r_max..r_max)?;
    chart
        .configure_mesh()
        .x_desc("distance [m] (log scale)")
        .y_desc("residual [dB]")
        .light_line_style(WHITE.mix(0.0))
        .draw()?;
    chart.draw_series(LineSeries::new(
        [(lo, 0.0), (hi, 0.0)],
        BLACK.stroke_width(1),
    ))?;
    let grey = RGBColor(120, 120, 120);
    for k in [-2.0, 2.0] {
        let y = k * fit.sigma_db;
        let s = chart.draw_series(LineSeries::new([(lo, y), (hi, y)], grey.stroke_width(2)))?;
        if k > 0.0 {
            s.label("+-2 sigma")
                .legend(legend_line(grey.stroke_width(2)));
        }
    }
    let blue = RGBColor(31, 119, 180);
    let pts = |flag: SampleFlag| {
        plotted
            .iter()
            .filter(move |s| s.flag == flag)
            .map(|s| (s.sample.distance_m, s.residual_db.unwrap_or(0.0)))
    };
    chart
        .draw_series(pts(SampleFlag::Used).map(|p| Circle::new(p, 3, blue.mix(0.6).filled())))?
        .label(format!("used ({})", fit.used))
        .legend(move |(x, y)| Circle::new((x + 9, y), 3, blue.filled()));
    let red = RGBColor(214, 39, 40);
    let orange = RGBColor(255, 127, 14);
    for (flag, colour) in [
        (SampleFlag::NoiseFloor, red),
        (SampleFlag::Saturated, orange),
    ] {
        let n = pts(flag).count();
        if n == 0 {
            continue;
        }
        chart
            .draw_series(pts(flag).map(|p| Cross::new(p, 4, colour.stroke_width(2))))?
            .label(format!("flagged {flag} ({n}, not fitted)"))
            .legend(move |(x, y)| Cross::new((x + 9, y), 4, colour.stroke_width(2)));
    }
    draw_legend(&mut chart, 0.8, SeriesLabelPosition::LowerLeft)?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn beacon_argument() {
        assert_eq!(parse_ned("12.5,-3,0").unwrap(), [12.5, -3.0, 0.0]);
        assert_eq!(parse_ned(" 1 , 2 , 3 ").unwrap(), [1.0, 2.0, 3.0]);
        assert!(parse_ned("1,2").is_err());
        assert!(parse_ned("1,2,x").unwrap_err().contains("`x`"));
        assert!(parse_ned("1,2,nan").is_err());
    }

    #[test]
    fn interpolation_between_and_at_the_ends() {
        let track = [
            (1_000_000, Vector3::new(0.0, 0.0, 0.0)),
            (1_500_000, Vector3::new(10.0, -5.0, 0.0)),
            (4_000_000, Vector3::new(20.0, 0.0, 0.0)),
        ];
        assert_eq!(
            position_at(&track, 1_250_000),
            Some(Vector3::new(5.0, -2.5, 0.0))
        );
        assert_eq!(position_at(&track, 1_500_000), Some(track[1].1));
        // A 2.5 s gap: no position.
        assert_eq!(position_at(&track, 2_000_000), None);
        assert_eq!(position_at(&track, 600_000), Some(track[0].1));
        assert_eq!(position_at(&track, 400_000), None);
        assert_eq!(position_at(&track, 4_400_000), Some(track[2].1));
        assert_eq!(position_at(&track, 4_600_000), None);
        assert_eq!(position_at(&[], 0), None);
    }

    #[test]
    fn tlog_by_name_or_content() {
        assert!(is_tlog(Path::new("a/walk.TLOG"), b"rssi_dbm,range_m\n"));
        let mut rec = 42u64.to_be_bytes().to_vec();
        rec.push(0xFD);
        assert!(is_tlog(Path::new("walk.bin"), &rec));
        assert!(!is_tlog(
            Path::new("walk.csv"),
            b"rssi_dbm,range_m\n-40,1\n"
        ));
        assert_eq!(percent(0.95), "95");
        assert_eq!(percent(0.995), "99.5");
    }
}
