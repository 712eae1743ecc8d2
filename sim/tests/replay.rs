//! Replaying a recorded flight offline (`radiovis-sim replay`, `docs/replay.md`).
//!
//! - A hand-built tlog: directions, links, times, ticks, out-of-order and stepped stamps, a
//!   truncated tail, the service's own estimates ([`tlog_steps`], [`flight_estimates`]).
//! - A short end-to-end episode of the demo's world (SITL + service over loopback UDP, 20
//!   frames at speed-up 20) recorded with a tlog and its core log: replayed with the flight's
//!   own configuration and seed, every frame's MAP and mean estimate is the flight's to within
//!   1e-9 m (they are equal), and so is the final status; with another radio model and particle
//!   count it runs and differs; from the tlog alone (approximate) it runs.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::TempDir;
use nalgebra::Vector3;
use radiovis::mavlink::{apm, radiovis as rv, to_frame, MavHeader, Msg, TlogRecord};
use radiovis::service::LinkRole;
use radiovis_sim::e2e;
use radiovis_sim::experiment::{ExperimentConfig, Strategy};
use radiovis_sim::replay::{
    compare_with_flight, flight_estimates, replay, resolve_config, tlog_steps, write_outputs,
    Flight, NotFed, ReplaySummary, Step, MAX_GAP_US,
};
use radiovis_sim::sitl::messages;
use radiovis_sim::world::World;

fn frame(system_id: u8, component_id: u8, msg: Msg) -> Vec<u8> {
    let header = MavHeader {
        system_id: system_id.into(),
        component_id,
        sequence: 0,
    };
    to_frame(header, &msg, None)
}

fn heartbeat(mav_type: apm::MavType) -> Msg {
    Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        mavtype: mav_type,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        ..apm::HEARTBEAT_DATA::DEFAULT
    }))
}

#[test]
fn a_hand_built_tlog_becomes_events_on_their_links_between_ticks() {
    let cfg = radiovis::config::Config::default();
    // Everything in system 1: the autopilot (1, 1), the camera (1, 100), the service (1, 191).
    let (own, ap, cam) = ((1, 191), (1, 1), (1, 100));
    let t = 1_700_000_000_000_000u64;
    let quad = heartbeat(apm::MavType::MAV_TYPE_QUADROTOR);
    let position = messages::local_position(47, Vector3::new(0.0, 0.0, -1.0), Vector3::zeros());
    let attitude = messages::attitude(46, Vector3::zeros(), 0.0);
    let detection = messages::detection(3_000_000, 0, None, 0.0, 0);
    let setpoint = Msg::Std(apm::MavMessage::SET_POSITION_TARGET_LOCAL_NED(
        apm::SET_POSITION_TARGET_LOCAL_NED_DATA {
            time_boot_ms: 100,
            ..apm::SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT
        },
    ));
    let estimate = Msg::Rv(rv::MavMessage::RADIOVIS_ESTIMATE(
        rv::RADIOVIS_ESTIMATE_DATA {
            time_usec: 60_000,
            map_n_m: 1.0,
            map_e_m: 2.0,
            mean_n_m: 3.0,
            mean_e_m: 4.0,
            ..Default::default()
        },
    ));
    let records: Vec<(u64, Vec<u8>)> = vec![
        (t - 1_000, frame(ap.0, ap.1, quad.clone())), // before the service started
        (
            t,
            frame(
                own.0,
                own.1,
                heartbeat(apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER),
            ),
        ),
        (t + 5_000, frame(ap.0, ap.1, quad.clone())),
        (t + 47_000, frame(ap.0, ap.1, position)),
        (t + 46_000, frame(ap.0, ap.1, attitude)), // out of order
        (t + 60_000, frame(cam.0, cam.1, detection)),
        (
            t + 70_000,
            frame(255, 190, heartbeat(apm::MavType::MAV_TYPE_GCS)),
        ), // no GCS link
        (t + 100_000, frame(own.0, own.1, setpoint)), // service time 100 ms: start at t
        (t + 110_000, frame(own.0, own.1, estimate.clone())),
        (t + 111_000, frame(own.0, own.1, estimate)), // its copy on another link
        (t + 120_001 + MAX_GAP_US, frame(ap.0, ap.1, quad)), // the clock stepped forward
    ];
    let mut bytes = Vec::new();
    for (stamp, f) in &records {
        bytes.extend_from_slice(&stamp.to_be_bytes());
        bytes.extend_from_slice(f);
    }
    // A record cut short (the recorder was killed).
    bytes.extend_from_slice(&(t + 999_999_999_999).to_be_bytes());
    bytes.extend_from_slice(&[0xFD, 9, 0]);

    let flight = Flight::from_tlog_bytes(&bytes);
    assert_eq!(flight.tlog_records.len(), records.len());
    assert_eq!(flight.notes.len(), 1, "{:?}", flight.notes);
    assert!(!flight.exact());
    assert_eq!(flight.recorded_config(), None);
    let recs: &[TlogRecord] = &flight.tlog_records;
    let (steps, not_fed) = tlog_steps(recs, &cfg);
    let event = |now_us, role, i: usize| Step::Event {
        now_us,
        role,
        frame: &records[i].1,
    };
    let tick = |now_us| Step::Tick { now_us };
    assert_eq!(
        steps,
        [
            tick(0),
            event(5_000, LinkRole::Autopilot, 2),
            tick(20_000),
            tick(40_000),
            event(47_000, LinkRole::Autopilot, 3),
            event(47_000, LinkRole::Autopilot, 4),
            tick(60_000),
            event(60_000, LinkRole::Sensors, 5),
            tick(80_000),
            event(90_000, LinkRole::Autopilot, 10),
        ]
    );
    assert_eq!(
        not_fed,
        NotFed {
            outgoing: 4,
            before_start: 1,
            no_link: 1,
            unreadable: 0,
            out_of_order: 1,
            clock_steps: 1,
        }
    );
    let est = flight_estimates(recs, &cfg);
    assert_eq!(est.len(), 1, "copies are one estimate");
    assert_eq!(est[0].time_usec, 60_000);
    assert_eq!(
        (est[0].map_ne_m, est[0].mean_ne_m),
        ([1.0, 2.0], [3.0, 4.0])
    );

    // Through the core: every frame used (the detection came before any search: not fused).
    let r = replay(&flight, &cfg).unwrap();
    assert!(!r.exact);
    assert_eq!(r.ticks, 5);
    assert!(r.steps.is_empty());
    let used = |name: &str| r.inputs.get(name).map(|c| (c.used, c.dropped));
    assert_eq!(used("HEARTBEAT"), Some((2, 0)));
    assert_eq!(used("LOCAL_POSITION_NED"), Some((1, 0)));
    assert_eq!(used("ATTITUDE"), Some((1, 0)));
    assert_eq!(used("RADIOVIS_DETECTION"), Some((1, 0)));
    assert_eq!(r.status.frames_before_search, 1);
    assert_eq!(r.end_us, 90_000);
}

fn experiment(name: &str) -> ExperimentConfig {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config/experiments")
        .join(name);
    ExperimentConfig::load(&path).unwrap()
}

#[test]
fn a_recorded_episode_replays_to_the_flights_estimates() {
    let mut cfg = experiment("demo.toml");
    cfg.frames = 20;
    let exp = radiovis_sim::batch::single_row(&cfg, None, "RF+V", 1).unwrap();
    let (scenario, strategy) = (&exp.scenarios[0], Strategy::parse("RF+V").unwrap());
    let world = World::generate(&exp, 0);
    let speedup = 20.0;
    let mut setup = e2e::setup(&exp, scenario, &strategy, &world, speedup).unwrap();
    let dir = TempDir::new("replay-episode");
    let tlog = dir.join("flight.tlog");
    setup.run_options.tlog = Some(tlog.clone());
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let t_fly = Instant::now();
    let flown = runtime
        .block_on(e2e::run(
            setup,
            e2e::wall_limit(&exp, speedup),
            Duration::from_secs(3600),
            |_| {},
        ))
        .unwrap();
    let fly_s = t_fly.elapsed().as_secs_f64();
    // What the service estimated in flight: (frame_seq, map, mean) of each frame it showed.
    let estimates: Vec<(u32, [f64; 2], [f64; 2])> = flown
        .estimates
        .iter()
        .flatten()
        .map(|e| (e.frame_seq, e.map_ne_m, e.mean_ne_m))
        .collect();
    assert!(flown.truth.len() >= 20, "{} frames sent", flown.truth.len());
    assert!(
        estimates.len() >= 15,
        "{} frames seen in flight",
        estimates.len()
    );

    // Exact: the core log beside the tlog, the flight's own configuration and seed.
    let flight = Flight::load(&tlog).unwrap();
    assert!(
        flight.exact(),
        "the core log is read: {:?}",
        flight.core_log
    );
    assert!(flight.notes.is_empty(), "{:?}", flight.notes);
    let (own, origin) = resolve_config(&flight, None, None).unwrap();
    assert_eq!(
        own, flown.config,
        "the recorded configuration is the flight's"
    );
    let t_replay = Instant::now();
    let r = replay(&flight, &own).unwrap();
    let replay_s = t_replay.elapsed().as_secs_f64();
    let mut max_diff_m = 0.0f64;
    for (seq, map, mean) in &estimates {
        let step = r
            .steps
            .iter()
            .find(|s| s.frame_seq == Some(*seq))
            .unwrap_or_else(|| panic!("frame {seq} not replayed"));
        for (a, b) in [
            (step.estimate.map_ne_m, *map),
            (step.estimate.mean_ne_m, *mean),
        ] {
            max_diff_m = max_diff_m.max((a[0] - b[0]).hypot(a[1] - b[1]));
        }
    }
    let (f, s) = (&flown.status, &r.status);
    assert_eq!(
        (
            f.frames,
            f.rf_only_steps,
            f.frames_before_search,
            f.rssi_fused
        ),
        (
            s.frames,
            s.rf_only_steps,
            s.frames_before_search,
            s.rssi_fused
        )
    );
    assert_eq!(f.first_detection_seq, s.first_detection_seq);
    assert_eq!(
        (f.map_ne_m, f.mean_ne_m, f.cov_m2),
        (s.map_ne_m, s.mean_ne_m, s.cov_m2)
    );
    assert_eq!(f.energy_used_m, s.energy_used_m);
    let sent = flight_estimates(&flight.tlog_records, &own);
    let c = compare_with_flight(&r, &sent).expect("the tlog holds the service's estimates");
    eprintln!(
        "flight {fly_s:.1} s wall, {} frames fused ({} seen in flight); exact replay {replay_s:.3} s \
         wall: largest difference {max_diff_m:e} m over {} frames; against the tlog's \
         RADIOVIS_ESTIMATE (f32) {:e} m over {}/{} by {}",
        s.frames,
        estimates.len(),
        estimates.len(),
        c.max_difference_m,
        c.compared,
        c.flight_estimates,
        c.paired_by
    );
    assert!(max_diff_m <= 1e-9, "largest difference {max_diff_m} m");
    assert_eq!(c.paired_by, "time");
    assert_eq!(c.compared, c.flight_estimates);
    assert_eq!(c.max_difference_m, 0.0);

    // The outputs.
    let summary = ReplaySummary::new(&flight, &r, &own, &origin);
    assert!(summary.exact);
    assert_eq!(summary.frames as u64, s.frames);
    assert!(summary.inputs["RADIOVIS_DETECTION"].used >= 20);
    let out = dir.join("out");
    let files = write_outputs(&r, &summary, &own, &out, "replay test").unwrap();
    assert_eq!(
        files,
        ["map.svg", "frames.csv", "summary.json", "config.toml"]
    );
    let written = radiovis::config::Config::load(&out.join("config.toml")).unwrap();
    assert_eq!(written, own, "config.toml is the configuration replayed");
    let csv = std::fs::read_to_string(out.join("frames.csv")).unwrap();
    assert_eq!(csv.lines().count(), 1 + r.steps.len());
    assert!(csv.starts_with("frame,time_s,uav_n,uav_e,pan_rad,tilt_rad,detected,map_n"));
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(json["exact"], true);
    assert_eq!(json["frames"].as_u64(), Some(s.frames));

    // Another radio model and particle count on the same data: it runs, and estimates
    // otherwise.
    let mut other = own.clone();
    other.radio.sigma_db += 4.0;
    other.filter.particles /= 2;
    other.validate("other").unwrap();
    let o = replay(&flight, &other).unwrap();
    assert_eq!(o.status.frames, s.frames, "the same frames are fused");
    let differs = r
        .steps
        .iter()
        .zip(&o.steps)
        .map(|(a, b)| {
            let (p, q) = (a.estimate.mean_ne_m, b.estimate.mean_ne_m);
            (p[0] - q[0]).hypot(p[1] - q[1])
        })
        .fold(0.0, f64::max);
    assert!(
        differs > 1e-3,
        "another model, the same estimates ({differs} m)"
    );

    // From the tlog alone: approximate (arrival stamps, inferred links and ticks).
    let approx = Flight::load_tlog(&tlog).unwrap();
    let a = replay(&approx, &own).unwrap();
    assert!(!a.exact);
    let a_diff = r
        .steps
        .iter()
        .filter_map(|s| {
            let t = a.steps.iter().find(|t| t.frame_seq == s.frame_seq)?;
            let d = |p: [f64; 2], q: [f64; 2]| (p[0] - q[0]).hypot(p[1] - q[1]);
            let (e, f) = (&s.estimate, &t.estimate);
            Some(d(e.map_ne_m, f.map_ne_m).max(d(e.mean_ne_m, f.mean_ne_m)))
        })
        .fold(0.0, f64::max);
    eprintln!(
        "approximate replay from the tlog alone: {} frames fused, largest MAP or mean \
         difference from the flight {a_diff:e} m; another model: largest mean difference \
         {differs:.2} m",
        a.status.frames
    );
    assert!(a.status.frames > 0);
}
