//! `radiovis-sim calibrate` and the fit behind it: recovery and interval coverage on synthetic
//! walks drawn from the model, a hand-made CSV through the real binary, bad input, and a tlog
//! written with the service's own writer (`docs/field.md`, "Calibrating the radio model from a
//! walk").

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::TempDir;
use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use radiovis::config::Config;
use radiovis::estimator::calibration::{fit, CalibrationSample, FitOptions, RadioFit};
use radiovis::mavlink::{apm, header, radiovis as rv, to_frame, MavHeader, Msg, Tlog};
use radiovis::models::{PathLoss, RadioModel};
use radiovis_sim::sitl::messages;

/// Master seed of the synthetic walks; repetition `k` uses ChaCha8 stream `k`.
const SEED: u64 = 20_250_601;

/// The paper's radio: kappa -35 dBm, n 2, d0 1 m, sigma 3.5 dB.
const TRUTH: RadioModel = RadioModel::PAPER;

/// Shortest and longest distance of a synthetic walk, metres (log-uniform in between).
const WALK_M: (f64, f64) = (2.0, 100.0);

fn rng(rep: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    rng.set_stream(rep);
    rng
}

/// `m` samples of a calibration walk: distances log-uniform over [`WALK_M`], RSSI from the
/// model.
fn synthetic_walk(m: usize, rep: u64) -> Vec<CalibrationSample> {
    walk_between(m, rep, WALK_M, true)
}

/// `m` samples with distances over `range_m`, log-uniform or (`log = false`) uniform.
fn walk_between(m: usize, rep: u64, range_m: (f64, f64), log: bool) -> Vec<CalibrationSample> {
    let mut rng = rng(rep);
    let (lo, hi) = range_m;
    (0..m)
        .map(|_| {
            let u = rng.random::<f64>();
            let distance_m = if log {
                lo * (hi / lo).powf(u)
            } else {
                lo + (hi - lo) * u
            };
            CalibrationSample {
                distance_m,
                rssi_dbm: TRUTH.sample(distance_m, &mut rng),
            }
        })
        .collect()
}

/// Mean 95 % half-widths `(kappa dB, n, sigma dB)` over `reps` walks.
fn mean_half_widths(reps: u64, walk: impl Fn(u64) -> Vec<CalibrationSample>) -> [f64; 3] {
    let mut h = [0.0; 3];
    for rep in 0..reps {
        let f = fit_default(&walk(rep));
        h[0] += f.kappa_ci_dbm.half_width() / reps as f64;
        h[1] += f.exponent_ci.half_width() / reps as f64;
        h[2] += f.sigma_ci_db.half_width() / reps as f64;
    }
    h
}

fn fit_default(samples: &[CalibrationSample]) -> RadioFit {
    fit(samples, &FitOptions::default()).expect("fit")
}

#[test]
fn five_hundred_samples_recover_the_model() {
    let f = fit_default(&synthetic_walk(500, 0));
    let (dk, dn, ds) = (
        f.path_loss.kappa_dbm - TRUTH.path_loss.kappa_dbm,
        f.path_loss.exponent - TRUTH.path_loss.exponent,
        f.sigma_db / TRUTH.sigma_db - 1.0,
    );
    eprintln!(
        "seed {SEED}, 500 samples: kappa {:.3} dBm ({dk:+.3}), n {:.4} ({dn:+.4}), sigma {:.3} dB \
         ({:+.1} %)",
        f.path_loss.kappa_dbm,
        f.path_loss.exponent,
        f.sigma_db,
        100.0 * ds
    );
    assert!(dk.abs() < 1.0, "kappa off by {dk} dB");
    assert!(dn.abs() < 0.1, "n off by {dn}");
    assert!(ds.abs() < 0.10, "sigma off by {:.1} %", 100.0 * ds);
    assert_eq!((f.used, f.flagged), (500, 0));
}

/// Coverage of the 95 % intervals over 100 seeded walks, at 500 samples and at 12 (where the
/// t and chi-square quantiles differ most from the normal ones).
#[test]
fn intervals_cover_the_truth() {
    for m in [500usize, 12] {
        let (mut kappa, mut n, mut sigma) = (0, 0, 0);
        for rep in 0..100 {
            let f = fit_default(&synthetic_walk(m, 1000 * m as u64 + rep));
            kappa += usize::from(f.kappa_ci_dbm.contains(TRUTH.path_loss.kappa_dbm));
            n += usize::from(f.exponent_ci.contains(TRUTH.path_loss.exponent));
            sigma += usize::from(f.sigma_ci_db.contains(TRUTH.sigma_db));
        }
        eprintln!(
            "seed {SEED}, {m} samples: 95 % intervals cover kappa {kappa}/100, n {n}/100, \
             sigma {sigma}/100"
        );
        assert!(kappa >= 90, "kappa covered {kappa}/100 at m = {m}");
        assert!(n >= 90, "n covered {n}/100 at m = {m}");
        assert!(sigma >= 90, "sigma covered {sigma}/100 at m = {m}");
    }
}

/// Mean 95 % half-widths over 100 walks at 100, 300 and 500 samples (the numbers in
/// docs/field.md), against the large-sample formulas for a log-uniform walk.
#[test]
fn interval_widths_shrink_as_one_over_root_m() {
    // Over log-uniform distances, x = -10 log10(d) is uniform with spread 10 log10(50) dB.
    let span_db = 10.0 * (WALK_M.1 / WALK_M.0).log10();
    let var_x = span_db * span_db / 12.0;
    let x_mean = -10.0 * (WALK_M.0 * WALK_M.1).sqrt().log10();
    eprintln!("samples  kappa +-dB  n +-     sigma +-dB  (mean 95 % half-widths over 100 walks)");
    for m in [100usize, 300, 500] {
        let [hk, hn, hs] =
            mean_half_widths(100, |rep| synthetic_walk(m, 7000 + 1000 * m as u64 + rep));
        eprintln!("{m:7}  {hk:10.2}  {hn:7.3}  {hs:10.2}");
        let mf = m as f64;
        let z = 1.96;
        let want_n = z * TRUTH.sigma_db / (mf * var_x).sqrt();
        let want_k = z * TRUTH.sigma_db * (1.0 / mf + x_mean * x_mean / (mf * var_x)).sqrt();
        let want_s = z * TRUTH.sigma_db / (2.0 * mf).sqrt();
        for (got, want, what) in [
            (hn, want_n, "n"),
            (hk, want_k, "kappa"),
            (hs, want_s, "sigma"),
        ] {
            assert!(
                (got / want - 1.0).abs() < 0.1,
                "{what} at m = {m}: half-width {got}, large-sample {want}"
            );
        }
    }
}

/// At 300 samples, the spread in log-distance sets the widths of kappa and n (sigma's depends
/// only on the count): a constant-speed walk over the same ranges, or a narrow one, is worse.
#[test]
fn the_spread_in_log_distance_sets_the_widths() {
    eprintln!("300 samples over          kappa +-dB  n +-   sigma +-dB  (mean over 100 walks)");
    let mut rows = Vec::new();
    for (range_m, log, what) in [
        ((1.0, 100.0), true, "1-100 m, log-uniform"),
        ((2.0, 100.0), true, "2-100 m, log-uniform"),
        ((2.0, 100.0), false, "2-100 m, uniform"),
        ((10.0, 50.0), true, "10-50 m, log-uniform"),
    ] {
        let h = mean_half_widths(100, |rep| walk_between(300, 30_000 + rep, range_m, log));
        eprintln!("{what:24}  {:10.2}  {:5.3}  {:10.2}", h[0], h[1], h[2]);
        rows.push(h);
    }
    for pair in rows.windows(2) {
        assert!(
            pair[0][0] < pair[1][0] && pair[0][1] < pair[1][1],
            "{rows:?}"
        );
        assert!((pair[0][2] / pair[1][2] - 1.0).abs() < 0.05, "{rows:?}");
    }
}

/// Samples cut at the noise floor are excluded, not censored: where the floor reaches into the
/// walk the survivors are the lucky (strong) ones and the exponent comes out low.
#[test]
fn a_floor_inside_the_walk_biases_the_exponent_low() {
    let floor = |f: f64| FitOptions {
        noise_floor_dbm: Some(f),
        ..FitOptions::default()
    };
    let (mut clear, mut cut) = (0.0, 0.0);
    for rep in 0..20 {
        let walk = synthetic_walk(500, 50_000 + rep);
        // -75 dBm is the mean at 100 m: -86 is 3 sigma below the weakest mean, -70 cuts in.
        clear += fit(&walk, &floor(-86.0)).unwrap().path_loss.exponent / 20.0;
        cut += fit(&walk, &floor(-70.0)).unwrap().path_loss.exponent / 20.0;
    }
    eprintln!("mean n over 20 walks of 500: floor -86 dBm {clear:.3}, floor -70 dBm {cut:.3}");
    assert!((clear - 2.0).abs() < 0.02, "{clear}");
    assert!(cut < 1.9, "{cut}");
}

// ---------------------------------------------------------------------------------------------
// The binary

fn calibrate(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_radiovis-sim"))
        .arg("calibrate")
        .args(args)
        .output()
        .expect("run radiovis-sim")
}

/// `radiovis-sim calibrate --rssi <rssi> <options> --out <out>`.
fn calibrate_into(rssi: &Path, options: &[&str], out: &Path) -> Output {
    let (rssi, out) = (rssi.to_str().unwrap(), out.to_str().unwrap());
    let args: Vec<&str> = [&["--rssi", rssi][..], options, &["--out", out]].concat();
    calibrate(&args)
}

fn stdout_of(out: &Output) -> String {
    assert!(
        out.status.success(),
        "radiovis-sim calibrate failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout.clone()).unwrap()
}

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// radio.toml parses as a service configuration, validates, and gives kappa, n, sigma.
fn read_radio_toml(dir: &Path) -> (f64, f64, f64, f64, String) {
    let text = std::fs::read_to_string(dir.join("radio.toml")).unwrap();
    let cfg: Config = toml::from_str(&text).expect("radio.toml is a valid configuration");
    cfg.validate("radio.toml").expect("and passes validation");
    let r = &cfg.radio;
    assert_eq!(r.beacon_id, None, "beacon_id stays commented out");
    (r.kappa_dbm, r.exponent, r.d0_m, r.sigma_db, text)
}

/// Ordinary least squares of z on x = -10 log10(d) from the normal equations (Cramer's rule):
/// `(kappa, n, sigma_mle)`, written without the library.
fn direct_least_squares(pairs: &[(f64, f64)]) -> (f64, f64, f64) {
    let m = pairs.len() as f64;
    let (mut sx, mut sxx, mut sz, mut sxz) = (0.0, 0.0, 0.0, 0.0);
    for &(d, z) in pairs {
        let x = -10.0 * d.log10();
        sx += x;
        sxx += x * x;
        sz += z;
        sxz += x * z;
    }
    let det = m * sxx - sx * sx;
    let kappa = (sz * sxx - sx * sxz) / det;
    let n = (m * sxz - sx * sz) / det;
    let rss: f64 = pairs
        .iter()
        .map(|&(d, z)| (z - kappa + 10.0 * n * d.log10()).powi(2))
        .sum();
    (kappa, n, (rss / m).sqrt())
}

fn assert_close(got: f64, want: f64, tol: f64, what: &str) {
    assert!(
        (got - want).abs() <= tol,
        "{what}: got {got}, want {want} (+-{tol})"
    );
}

#[test]
fn hand_made_walk_through_the_binary() {
    let csv = data("calibration-walk.csv");
    let text = std::fs::read_to_string(&csv).unwrap();
    // The expected fit, by hand: the 12 samples strictly between the floor and saturation.
    let (floor, saturation) = (-90.0, -25.0);
    let mut pairs = Vec::new();
    for line in text.lines().filter(|l| !l.starts_with('#')).skip(1) {
        let v: Vec<f64> = line.split(',').map(|f| f.parse().unwrap()).collect();
        let d = ((v[1] - v[4]).powi(2) + (v[2] - v[5]).powi(2) + (v[3] - v[6]).powi(2)).sqrt();
        if v[7] > floor && v[7] < saturation {
            pairs.push((d, v[7]));
        }
    }
    assert_eq!(pairs.len(), 12);
    let (kappa, n, sigma) = direct_least_squares(&pairs);

    let dir = TempDir::new("calibrate-csv");
    let out = stdout_of(&calibrate_into(
        &csv,
        &["--noise-floor", "-90", "--saturation", "-25"],
        &dir,
    ));
    eprintln!("{out}");
    assert!(
        out.contains("12 samples used, 2 flagged (noise-floor 1, saturated 1)"),
        "{out}"
    );
    for key in ["kappa_dbm =", "exponent  =", "sigma_db  =", "95 % ["] {
        assert!(out.contains(key), "{key} missing from:\n{out}");
    }
    let (k, e, d0, s, toml_text) = read_radio_toml(&dir);
    // radio.toml rounds kappa and sigma to 0.01 dB and n to 0.001.
    assert_close(k, kappa, 0.005 + 1e-9, "kappa_dbm");
    assert_close(e, n, 0.0005 + 1e-9, "exponent");
    assert_close(s, sigma, 0.005 + 1e-9, "sigma_db");
    assert_eq!(d0, 1.0);
    assert!(
        toml_text.contains("# 95 % intervals: kappa_dbm ["),
        "{toml_text}"
    );
    assert!(
        toml_text.contains("12 samples used, 2 flagged"),
        "{toml_text}"
    );

    let samples = std::fs::read_to_string(dir.join("samples.csv")).unwrap();
    let rows: Vec<&str> = samples.lines().collect();
    assert_eq!(
        rows[0],
        "line,distance_m,log_distance_db,rssi_dbm,predicted_dbm,residual_db,flag"
    );
    assert_eq!(rows.len(), 1 + 14);
    assert!(
        rows[2].starts_with("4,") && rows[2].ends_with(",saturated"),
        "{}",
        rows[2]
    );
    assert!(rows[14].starts_with("16,") && rows[14].ends_with(",noise-floor"));
    assert_eq!(rows.iter().filter(|r| r.ends_with(",used")).count(), 12);
    let svg = std::fs::read_to_string(dir.join("residuals.svg")).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("residual [dB]"));

    // The same walk with the beacon on the command line instead of in columns.
    let no_beacon: String = text
        .lines()
        .map(|l| {
            if l.starts_with('#') {
                l.to_string()
            } else {
                let f: Vec<&str> = l.split(',').collect();
                [&f[..4], &f[7..]].concat().join(",")
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let csv2 = dir.join("walk-positions.csv");
    std::fs::write(&csv2, no_beacon).unwrap();
    let dir2 = dir.join("fixed-beacon");
    stdout_of(&calibrate_into(
        &csv2,
        &[
            "--beacon",
            "10,5,0",
            "--noise-floor=-90",
            "--saturation",
            "-25",
        ],
        &dir2,
    ));
    assert_eq!(
        read_radio_toml(&dir2).4.lines().skip(1).collect::<Vec<_>>(),
        toml_text.lines().skip(1).collect::<Vec<_>>(),
        "the same fit (the first comment names the file)"
    );
}

#[test]
fn ranges_and_another_reference_distance() {
    let dir = TempDir::new("calibrate-range");
    let truth = PathLoss {
        kappa_dbm: -48.0,
        exponent: 2.6,
        d0_m: 5.0,
    };
    let mut csv = "# ranges measured with a tape\nrange_m,rssi_dbm,note\n".to_string();
    for (i, d) in [3.0, 5.0, 9.0, 20.0, 44.0, 80.0].iter().enumerate() {
        let noise = [0.5, -0.5, 0.25, -0.25, 0.5, -0.5][i];
        csv += &format!("{d},{},walk\n", truth.rssi_dbm(*d) + noise);
    }
    let path = dir.join("ranges.csv");
    std::fs::write(&path, csv).unwrap();
    let out_dir = dir.join("out");
    let out = stdout_of(&calibrate_into(
        &path,
        &["--d0", "5", "--level", "0.9"],
        &out_dir,
    ));
    assert!(out.contains("90 % ["), "{out}");
    let (k, e, d0, _, text) = read_radio_toml(&out_dir);
    assert_eq!(d0, 5.0);
    assert!(text.contains("# 90 % intervals"), "{text}");
    assert_close(k, -48.0, 0.5, "kappa at d0 = 5 m");
    assert_close(e, 2.6, 0.05, "exponent");
}

#[test]
fn bad_csv_lines_are_named() {
    let dir = TempDir::new("calibrate-bad");
    let cases = [
        (
            "rx_n,rx_e,rx_d,beacon_n,beacon_e,beacon_d,rssi_dbm\n# c\n1,2,0,0,0,0,-50\n\
             3,abc,0,0,0,0,-52\n",
            "line 4: column rx_e: `abc` is not a number",
        ),
        (
            "range_m,rssi_dbm\n2,-40\n\n5,-50,7\n",
            "line 4: 3 fields, the header has 2",
        ),
        (
            "range_m,rssi_dbm\n2,-40\n4,\n",
            "line 3: column rssi_dbm is empty",
        ),
        (
            "# walk\nrange_m,rssi\n2,-40\n",
            "line 2 (header): no `rssi_dbm` column",
        ),
        (
            "rx_n,rx_e,rssi_dbm\n1,2,-40\n",
            "line 1 (header): rx_n,rx_e,rx_d given without rx_d",
        ),
        (
            "rx_n,rx_e,rx_d,rssi_dbm\n1,2,0,-40\n",
            "need the beacon's position",
        ),
        (
            "range_m,rssi_dbm\n2,-40\n3,-45\n",
            "2 usable samples (0 flagged): at least 3",
        ),
        (
            "range_m,rssi_dbm\n7,-40\n7,-45\n7,-42\n",
            "all 3 usable samples are at the same distance (7 m)",
        ),
    ];
    for (i, (text, want)) in cases.iter().enumerate() {
        let path = dir.join(format!("bad-{i}.csv"));
        std::fs::write(&path, text).unwrap();
        let out = calibrate_into(&path, &[], &dir.join("out"));
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "case {i} succeeded");
        assert!(err.contains(want), "case {i}: want `{want}` in:\n{err}");
        assert!(
            err.contains(&format!("bad-{i}.csv")),
            "case {i}: no file name in {err}"
        );
    }
    // A tlog needs --beacon.
    let tlog = dir.join("empty.tlog");
    std::fs::write(&tlog, []).unwrap();
    let out = calibrate(&["--rssi", tlog.to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&out.stderr).contains("give --beacon N,E,D"));
}

// ---------------------------------------------------------------------------------------------
// tlog round trip

const AUTOPILOT: MavHeader = header(1, 1);
const RADIO: MavHeader = header(1, 25);

/// A walk away from a beacon logged as the service would: LOCAL_POSITION_NED at 10 Hz stamped
/// on arrival, RADIOVIS_RSSI at 4 Hz between the position samples, stamped by the receiver's
/// own clock and arriving 2..12 ms later; a second beacon and heartbeats on the side. The fit
/// of the tlog matches the fit of the true (distance, rssi) pairs.
#[test]
fn tlog_round_trip() {
    let dir = TempDir::new("calibrate-tlog");
    let path = dir.join("walk.tlog");
    let beacon = [25.0, -10.0, 0.0];
    let t0_us: u64 = 1_750_000_000_000_000; // UNIX epoch, like the service's records
    let receiver_clock_us: u64 = 7_000_000; // the receiver booted 7 s before the walk
    let (start_m, end_m, duration_s) = (2.0f64, 100.0f64, 160.0);
    let duration_us = (duration_s * 1e6) as u64;
    // Walk straight out to the north-east at 1.2 m height, slowly near the beacon (the
    // horizontal range grows exponentially: log-uniform in time), the advice of docs/field.md.
    let receiver = |t_us: u64| {
        let u = (t_us - t0_us) as f64 / duration_us as f64;
        let r = start_m * (end_m / start_m).powf(u);
        let h = r * std::f64::consts::FRAC_1_SQRT_2;
        [beacon[0] + h, beacon[1] + h, -1.2]
    };
    let distance = |p: [f64; 3]| {
        ((p[0] - beacon[0]).powi(2) + (p[1] - beacon[1]).powi(2) + (p[2] - beacon[2]).powi(2))
            .sqrt()
    };
    let mut rng = rng(900);
    let mut records: Vec<(u64, Msg, MavHeader)> = Vec::new();
    let mut t = t0_us;
    while t <= t0_us + duration_us {
        let p = receiver(t);
        let lp = messages::local_position(
            ((t - t0_us) / 1000) as u32,
            Vector3::from(p),
            Vector3::new(0.42, 0.42, 0.0),
        );
        records.push((t, lp, AUTOPILOT));
        if (t - t0_us) % 1_000_000 == 0 {
            let hb = apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::default());
            records.push((t + 1, hb.into(), AUTOPILOT));
        }
        t += 100_000;
    }
    let mut truth_pairs = Vec::new();
    let mut t = t0_us + 37_000;
    while t < t0_us + duration_us {
        let d = distance(receiver(t));
        let rssi = TRUTH.sample(d, &mut rng) as f32;
        truth_pairs.push(CalibrationSample {
            distance_m: d,
            rssi_dbm: f64::from(rssi),
        });
        let latency = 2_000 + rng.random_range(0..10_000);
        let stamp = t - t0_us + receiver_clock_us;
        let msg = |beacon_id, rssi_dbm| {
            rv::MavMessage::RADIOVIS_RSSI(rv::RADIOVIS_RSSI_DATA {
                time_usec: stamp,
                rssi_dbm,
                noise_dbm: f32::NAN,
                beacon_id,
                receiver_id: 0,
            })
        };
        records.push((t + latency, msg(3, rssi).into(), RADIO));
        records.push((t + latency + 500, msg(4, -20.0).into(), RADIO));
        t += 250_000;
    }
    records.sort_by_key(|r| r.0);
    let log = Tlog::create(&path).unwrap();
    for (seq, (t, msg, header)) in records.iter().enumerate() {
        let header = MavHeader {
            sequence: seq as u8,
            ..*header
        };
        log.record_at(*t, &to_frame(header, msg, None)).unwrap();
    }
    log.flush().unwrap();
    drop(log);

    let out_dir = dir.join("out");
    let out = stdout_of(&calibrate_into(&path, &["--beacon", "25,-10,0"], &out_dir));
    eprintln!("{out}");
    let m = truth_pairs.len();
    for line in [
        format!("{m} RADIOVIS_RSSI of beacon 3"),
        format!("{m} RSSI samples of other beacons"),
        format!("{m} samples used, 0 flagged"),
    ] {
        assert!(out.contains(&line), "{line} missing from:\n{out}");
    }
    let direct = fit_default(&truth_pairs);
    let (k, e, _, s, text) = read_radio_toml(&out_dir);
    eprintln!(
        "tlog fit kappa {k} n {e} sigma {s}; true-distance fit kappa {:.3} n {:.4} sigma {:.3}",
        direct.path_loss.kappa_dbm, direct.path_loss.exponent, direct.sigma_db
    );
    assert!(text.contains("# beacon_id = 3"), "{text}");
    // The tlog route loses only the rounding of radio.toml (and millimetres of position).
    assert_close(
        k,
        direct.path_loss.kappa_dbm,
        0.006,
        "kappa vs the true distances",
    );
    assert_close(
        e,
        direct.path_loss.exponent,
        0.0006,
        "n vs the true distances",
    );
    assert_close(s, direct.sigma_db, 0.006, "sigma vs the true distances");
    assert_close(k, TRUTH.path_loss.kappa_dbm, 1.0, "kappa vs the truth");
    assert_close(e, TRUTH.path_loss.exponent, 0.1, "n vs the truth");
    assert_close(s, TRUTH.sigma_db, 0.35, "sigma vs the truth");
    let samples = std::fs::read_to_string(out_dir.join("samples.csv")).unwrap();
    assert!(samples.starts_with("time_us,distance_m,"));

    // The other beacon on request: every sample saturated at -20 dBm.
    let out = calibrate_into(
        &path,
        &[
            "--beacon",
            "25,-10,0",
            "--beacon-id",
            "4",
            "--saturation",
            "-21",
        ],
        &out_dir,
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("0 usable samples ({m} flagged)")),
        "{err}"
    );
}
