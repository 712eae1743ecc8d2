//! The whole service on loopback UDP against a scripted autopilot (ArduPilot- and PX4-like, with
//! a gimbal device) and scripted sensors (radio receiver, camera detector): the autopilot state
//! machine, mode yield, every failsafe, bad input of each class, signing, the tlog and clean
//! shutdown. Real time throughout (the service uses real sockets); every await is bounded, and
//! the tests wait for what they check (frames, statuses) rather than for fixed times: only the
//! windows in which something must not happen are observed for a set time
//! ([`Harness::observe`]).

mod common;

use std::time::{Duration, Instant};

use mavlink::Message;
use nalgebra::{Quaternion, UnitQuaternion};
use radiovis::mavlink::{
    apm, deframe, radiovis as rv, read_tlog, to_frame, DropReason, Msg, Received, Signing,
};
use radiovis::service::supervisor::Phase;
use radiovis::service::Status;

use common::*;

const POSITION_ONLY: u16 = 3576;

/// The rotation a MAVLink quaternion (w, x, y, z) stands for.
fn unit_q(q: [f32; 4]) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(Quaternion::new(
        f64::from(q[0]),
        f64::from(q[1]),
        f64::from(q[2]),
        f64::from(q[3]),
    ))
}

fn pitch_of(q: [f32; 4]) -> f64 {
    unit_q(q).euler_angles().1
}

/// How many samples a restarted clock takes to be believed (per stream).
const STRIKES: u64 = radiovis::service::gate::RESTART_STRIKES as u64;

/// Assert `stamped` resumed after `from`: its first item came less than `within_s` later.
fn assert_resumed<T>(stamped: &[(Instant, T)], from: Instant, within_s: f64, what: &str) {
    let resumed = first_offset_after(stamped, from);
    assert!(
        resumed.is_some_and(|d| d < within_s),
        "{what} resumed {resumed:?} s after the mark"
    );
}

/// The seconds after `from` at which the items of `stamped` arrived later than `quiet_s` after
/// it and before `until`.
fn late_offsets<T>(
    stamped: &[(Instant, T)],
    from: Instant,
    quiet_s: f64,
    until: Instant,
) -> Vec<f64> {
    offsets_between(stamped, from, until)
        .into_iter()
        .filter(|d| *d > quiet_s)
        .collect()
}

fn assert_setpoint_shape(d: &apm::SET_POSITION_TARGET_LOCAL_NED_DATA, altitude_m: f64) {
    assert_eq!(d.type_mask.bits(), POSITION_ONLY, "{d:?}");
    assert_eq!(
        d.coordinate_frame,
        apm::MavFrame::MAV_FRAME_LOCAL_NED,
        "{d:?}"
    );
    assert_eq!((d.target_system, d.target_component), (1, 1), "{d:?}");
    assert!(
        (d.z as f64 + altitude_m).abs() < 1e-4,
        "setpoint altitude: {d:?}"
    );
    assert!(d.x.is_finite() && d.y.is_finite(), "{d:?}");
}

/// Prints how long a test took when it is dropped (at the test's end).
struct Timer {
    what: &'static str,
    t0: Instant,
}

impl Drop for Timer {
    fn drop(&mut self) {
        eprintln!("{}: {:.2} s", self.what, self.t0.elapsed().as_secs_f64());
    }
}

/// A [`Timer`] for the test named `what`, started now.
fn timer(what: &'static str) -> Timer {
    Timer {
        what,
        t0: Instant::now(),
    }
}

// ---------------------------------------------------------------------------------------------
// State machine

/// ArduPilot, auto start: DO_SET_MODE(GUIDED) -> ARM (refused once, retried after the ack
/// timeout) -> NAV_TAKEOFF -> climb; only then setpoints (>= 2 Hz, position-only, at the search
/// altitude) and gimbal control (configure, then attitudes inside the manager's pitch limits).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ardupilot_auto_start_sets_guided_arms_takes_off_then_tracks() {
    let _timer = timer("ardupilot auto start");
    let mut h = Harness::builder()
        .auto_start()
        .autopilot(ApOptions {
            deny_arms: 1,
            gimbal_pitch_limits_rad: Some((-1.2, 0.3)),
            ..ApOptions::ardupilot_ground()
        })
        .start()
        .await;
    h.wait_phase(8.0, Phase::Engaged).await;
    let t_engaged = Instant::now();
    h.ap.rec.wait_setpoints(3.0, 4, t_engaged).await;
    h.ap.rec.wait_gimbal_sets(3.0, 5, t_engaged).await;
    h.ap.rec
        .wait_heartbeat_status(3.0, apm::MavState::MAV_STATE_ACTIVE, t_engaged)
        .await;
    assert_eq!(h.status().phase, Phase::Engaged);
    let (_, final_status) = h.stop().await;
    assert!(final_status.frames > 0);

    let rec = &h.ap.rec;
    let start: Vec<(Instant, apm::COMMAND_LONG_DATA)> = rec
        .commands()
        .into_iter()
        .filter(|(_, d)| {
            [
                command::DO_SET_MODE,
                command::COMPONENT_ARM_DISARM,
                command::NAV_TAKEOFF,
            ]
            .contains(&(d.command as u16))
        })
        .collect();
    let ids: Vec<u16> = start.iter().map(|(_, d)| d.command as u16).collect();
    assert_eq!(
        ids,
        [
            command::DO_SET_MODE,
            command::COMPONENT_ARM_DISARM,
            command::COMPONENT_ARM_DISARM,
            command::NAV_TAKEOFF
        ],
        "auto start sequence (ARM refused once, then retried)"
    );
    for (_, d) in &start {
        assert_eq!((d.target_system, d.target_component), (1, 1), "{d:?}");
    }
    let (_, mode) = &start[0];
    assert_eq!(
        (mode.param1, mode.param2),
        (1.0, ardupilot::GUIDED as f32),
        "{mode:?}"
    );
    assert_eq!(start[1].1.param1, 1.0);
    let retry = secs(start[1].0, start[2].0);
    assert!(
        retry >= 0.15,
        "ARM retried after {retry:.3} s (< command_timeout_s)"
    );
    assert_eq!(start[3].1.param7, 10.0, "takeoff altitude");

    let intervals = rec.commands_of(command::SET_MESSAGE_INTERVAL);
    assert!(
        intervals
            .iter()
            .any(|(_, d)| d.param1 == 32.0 && d.param2 == 50_000.0),
        "LOCAL_POSITION_NED interval requested: {intervals:?}"
    );

    let sps = rec.setpoints_with_vehicle();
    let (t_first, _, vehicle) = sps.first().expect("no setpoints");
    assert!(*t_first > start[3].0, "setpoint before the takeoff command");
    assert!(
        vehicle[2] <= -7.9,
        "setpoints started at altitude {:.2} m (< 80 % of 10 m)",
        -vehicle[2]
    );
    for (_, d) in rec.setpoints() {
        assert_setpoint_shape(&d, 10.0);
    }
    let after: Vec<Instant> = sps
        .iter()
        .map(|s| s.0)
        .filter(|t| *t >= t_engaged)
        .collect();
    assert!(after.len() >= 4, "{} setpoints once engaged", after.len());
    assert_max_gap(&after, 0.5, "setpoint");

    let configure = rec.commands_of(command::DO_GIMBAL_MANAGER_CONFIGURE);
    let (t_cfg, c) = configure.first().expect("no DO_GIMBAL_MANAGER_CONFIGURE");
    assert_eq!(
        (c.param1, c.param2),
        (SERVICE_SYS as f32, SERVICE_COMP as f32),
        "{c:?}"
    );
    let gimbal = rec.gimbal_sets();
    assert!(gimbal.len() >= 5, "{} gimbal attitudes", gimbal.len());
    for (t, g) in &gimbal {
        assert!(t >= t_cfg);
        assert!(g
            .flags
            .contains(apm::GimbalManagerFlags::GIMBAL_MANAGER_FLAGS_YAW_LOCK));
        assert!(
            g.angular_velocity_x.is_nan()
                && g.angular_velocity_y.is_nan()
                && g.angular_velocity_z.is_nan()
        );
        let pitch = pitch_of(g.q);
        assert!(
            (-1.2 - 1e-3..=0.3 + 1e-3).contains(&pitch),
            "gimbal pitch {pitch:.3} rad outside the manager's limits"
        );
    }

    let hbs = rec.heartbeats();
    for (_, hb) in &hbs {
        assert_eq!(hb.mavtype, apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER);
        assert_eq!(hb.autopilot, apm::MavAutopilot::MAV_AUTOPILOT_INVALID);
    }
    assert!(hbs
        .iter()
        .any(|(t, hb)| *t > t_engaged && hb.system_status == apm::MavState::MAV_STATE_ACTIVE));
    assert_max_gap(&times_of(&hbs), 1.3, "heartbeat");
    assert!(rec
        .all()
        .iter()
        .all(|r| (r.header.system_id, r.header.component_id) == (1, 191)));
    rec.assert_text_after("engaged", h.started);
}

/// PX4, auto start: AUTO.LOITER, ARM, NAV_TAKEOFF (NaN: MIS_TAKEOFF_ALT) with nothing streamed
/// while on the ground; once airborne, hold setpoints at the vehicle's own pose (>= 2 Hz, for
/// about a second) before DO_SET_MODE OFFBOARD (the fake refuses OFFBOARD without a stream), then
/// the climb to the search altitude. A pilot's switch to POSCTL stops tracking within 1 s (only
/// a constant hold setpoint keeps streaming, as PX4 needs it) and the service does not switch
/// back; back to OFFBOARD resumes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_auto_start_primes_setpoints_before_offboard_and_yields() {
    let _timer = timer("px4 auto start");
    let mut h = Harness::builder()
        .auto_start()
        .autopilot(ApOptions::px4_ground())
        .start()
        .await;
    h.wait_phase(15.0, Phase::Engaged).await;
    let engaged_at = Instant::now();
    h.ap.rec.wait_gimbal_sets(3.0, 1, engaged_at).await;
    h.ap.rec
        .wait_select(3.0, "the climb setpoint", 1, |r| {
            as_setpoint(r).filter(|d| (d.z + 10.0).abs() < 1e-4)
        })
        .await;
    let t_yield = Instant::now();
    h.ap.set_mode(px4::mode(px4::POSCTL, 0));
    h.wait_phase(1.0, Phase::Standby).await;
    // The hold stream in POSCTL, from 1 s after the switch on.
    h.ap.rec
        .wait_setpoints(4.0, 3, t_yield + Duration::from_secs(1))
        .await;
    let t_back = Instant::now();
    h.ap.set_mode(px4::OFFBOARD_MODE);
    h.wait_phase(1.5, Phase::Engaged).await;
    h.ap.rec.wait_gimbal_sets(3.0, 1, t_back).await;
    h.stop().await;

    let rec = &h.ap.rec;
    let modes = rec.commands_of(command::DO_SET_MODE);
    let wanted: Vec<(f32, f32, f32)> = modes
        .iter()
        .map(|(_, m)| (m.param1, m.param2, m.param3))
        .collect();
    assert_eq!(
        wanted,
        vec![(1.0, 4.0, 3.0), (1.0, 6.0, 0.0)],
        "AUTO.LOITER, then OFFBOARD, each accepted at once, never re-sent"
    );
    let t_mode = &modes[1].0;
    let arms = rec.commands_of(command::COMPONENT_ARM_DISARM);
    assert_eq!(arms.len(), 1);
    let takeoffs = rec.commands_of(command::NAV_TAKEOFF);
    assert_eq!(takeoffs.len(), 1);
    assert!(takeoffs[0].1.param7.is_nan(), "{:?}", takeoffs[0].1);
    assert!(arms[0].0 < takeoffs[0].0 && takeoffs[0].0 < *t_mode);
    let setpoints = rec.setpoints_with_vehicle();
    let first = setpoints.first().expect("setpoints");
    assert!(
        first.2[2] < -0.5,
        "first setpoint while the vehicle was on the ground: {first:?}"
    );
    let primes: Vec<(Instant, apm::SET_POSITION_TARGET_LOCAL_NED_DATA)> = rec
        .setpoints()
        .into_iter()
        .filter(|(t, _)| t < t_mode)
        .collect();
    assert!(
        primes.len() >= 3,
        "{} setpoints before OFFBOARD",
        primes.len()
    );
    let span = secs(primes[0].0, *t_mode);
    assert!(
        span >= 0.9,
        "setpoints streamed for {span:.2} s before OFFBOARD"
    );
    assert_max_gap(&times_of(&primes), 0.5, "priming");
    for (_, d) in &primes {
        assert!(
            d.x.abs() < 1e-3 && d.y.abs() < 1e-3 && (d.z + 2.5).abs() < 0.3,
            "hold at the vehicle's own pose (2.5 m after the take-off): {d:?}"
        );
    }
    // After OFFBOARD: the climb to the search altitude, straight up.
    let after: Vec<apm::SET_POSITION_TARGET_LOCAL_NED_DATA> = rec
        .setpoints()
        .into_iter()
        .filter(|(t, _)| t > t_mode)
        .map(|(_, d)| d)
        .collect();
    let climb = after
        .iter()
        .find(|d| (d.z + 10.0).abs() < 1e-4)
        .expect("a climb setpoint after OFFBOARD");
    assert_setpoint_shape(climb, 10.0);
    assert!(climb.x.abs() < 1e-3 && climb.y.abs() < 1e-3, "{climb:?}");

    // Yield: gimbal and tracking setpoints stop within 1 s; a constant hold remains.
    let gimbal = rec.gimbal_sets();
    assert!(gimbal.iter().any(|(t, _)| *t < t_yield));
    let late = offsets_between(&gimbal, t_yield, t_back);
    assert!(
        late.iter().all(|d| *d < 1.0),
        "gimbal commands {late:?} s after the pilot's switch"
    );
    let holds: Vec<[f32; 3]> = rec
        .setpoints()
        .into_iter()
        .filter(|(t, _)| secs(t_yield, *t) > 1.0 && *t < t_back)
        .map(|(_, d)| [d.x, d.y, d.z])
        .collect();
    assert!(holds.len() >= 2, "hold stream in POSCTL: {holds:?}");
    assert!(
        holds.iter().all(|p| p == &holds[0]),
        "hold setpoint moves while not in OFFBOARD: {holds:?}"
    );
    assert!(
        gimbal.iter().any(|(t, _)| *t > t_back),
        "gimbal commands resumed in OFFBOARD"
    );
}

/// ArduPilot: the pilot switches to LOITER; the last setpoint and gimbal command arrive < 1 s
/// later and none after; the service sends no mode or arm command (auto start never fights a
/// pilot); back in GUIDED the setpoints resume.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ardupilot_mode_change_yields_within_one_second() {
    let _timer = timer("mode yield");
    let mut h = Harness::builder().auto_start().start_engaged().await;
    h.ap.rec.wait_setpoints(3.0, 3, h.started).await;
    let t_switch = Instant::now();
    h.ap.set_mode(ardupilot::LOITER);
    h.wait_phase(1.5, Phase::Standby).await;
    h.observe_until(t_switch + Duration::from_millis(1500))
        .await;
    assert_eq!(h.status().phase, Phase::Standby);
    let t_back = Instant::now();
    h.ap.set_mode(ardupilot::GUIDED);
    h.wait_phase(1.5, Phase::Engaged).await;
    h.ap.rec.wait_setpoints(2.0, 1, t_back).await;
    h.stop().await;

    let rec = &h.ap.rec;
    let sps = rec.setpoints();
    assert!(sps.iter().filter(|(t, _)| *t < t_switch).count() >= 3);
    let after = offsets_between(&sps, t_switch, t_back);
    let last = after.last().copied().unwrap_or(0.0);
    eprintln!("last setpoint {last:.3} s after LOITER");
    assert!(
        last < 1.0,
        "setpoints {after:?} s after the switch to LOITER"
    );
    let g_after = offsets_between(&rec.gimbal_sets(), t_switch, t_back);
    assert!(
        g_after.iter().all(|d| *d < 1.0),
        "gimbal commands {g_after:?} s after LOITER"
    );
    for cmd in [
        command::DO_SET_MODE,
        command::COMPONENT_ARM_DISARM,
        command::NAV_TAKEOFF,
    ] {
        assert!(
            rec.commands_of(cmd).is_empty(),
            "auto start sent MAV_CMD {cmd} to an armed, flying vehicle in GUIDED"
        );
    }
    assert_resumed(&sps, t_back, 0.8, "setpoints (after GUIDED)");
}

/// ArduPilot auto start, the pilot takes over mid-sequence: after DO_SET_MODE(GUIDED) was
/// accepted (and reported in a HEARTBEAT) and while ARM is being retried (refused 4 times), the
/// pilot switches to LOITER. "A pilot's mode change
/// wins: auto start never fights it" - no more ARM / NAV_TAKEOFF / DO_SET_MODE once the service
/// has seen the new mode, and the vehicle is not armed by the service.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn auto_start_stops_when_the_pilot_changes_mode_mid_sequence() {
    let _timer = timer("auto start abort");
    let mut h = Harness::builder()
        .auto_start()
        .autopilot(ApOptions {
            deny_arms: 4,
            ..ApOptions::ardupilot_ground()
        })
        .start()
        .await;
    let (t_arm, _) =
        h.ap.rec
            .wait_command(5.0, command::COMPONENT_ARM_DISARM, h.started)
            .await;
    // The fake switched to GUIDED on the ack, before the ARM: its next HEARTBEAT shows it.
    h.ap.wait_sent(
        1.0,
        "a GUIDED HEARTBEAT from the fake",
        1,
        t_arm,
        |_, m| matches!(m, Msg::Std(apm::MavMessage::HEARTBEAT(d)) if d.custom_mode == ardupilot::GUIDED),
    )
    .await;
    let t_switch = Instant::now();
    h.ap.set_mode(ardupilot::LOITER);
    h.observe(1.2).await;
    let phase = h.status().phase;
    h.stop().await;
    // The fake reports the mode in its next HEARTBEAT (<= 0.2 s later).
    let late: Vec<(f64, u16)> =
        h.ap.rec
            .commands()
            .iter()
            .filter(|(_, d)| {
                [
                    command::COMPONENT_ARM_DISARM,
                    command::NAV_TAKEOFF,
                    command::DO_SET_MODE,
                ]
                .contains(&(d.command as u16))
            })
            .map(|(t, d)| (secs(t_switch, *t), d.command as u16))
            .filter(|(dt, _)| *dt > 0.25)
            .collect();
    assert!(
        late.is_empty(),
        "auto start kept commanding after the pilot switched to LOITER: (s after the switch, \
         MAV_CMD) {late:?}; phase {phase:?}"
    );
    assert!(
        !h.ap.snapshot().armed,
        "the service armed the vehicle in the pilot's LOITER"
    );
}

// ---------------------------------------------------------------------------------------------
// Failsafes

/// The autopilot goes silent: commanding stops once link_timeout_s has passed (HEARTBEAT says
/// CRITICAL); traffic without a HEARTBEAT is not enough; a fresh HEARTBEAT that shows the vehicle
/// disarmed keeps it in standby; armed and GUIDED again, setpoints resume.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn autopilot_link_loss_stops_commanding_and_rechecks_before_resuming() {
    let _timer = timer("link loss");
    let mut h = Harness::builder().start_tracking().await;
    let t0 = Instant::now();
    h.ap.set_silent(true);
    let lost = h.wait_phase(1.5, Phase::LinkLost).await;
    let t_lost = Instant::now();
    h.wait_status(3.0, "estimation while the autopilot is silent", |s| {
        s.frames > lost.frames
    })
    .await;
    h.ap.rec
        .wait_heartbeat_status(3.0, apm::MavState::MAV_STATE_CRITICAL, t_lost)
        .await;
    h.ap.set_heartbeats(false);
    let t1 = Instant::now();
    h.ap.set_silent(false);
    h.wait_phase(1.5, Phase::Recheck).await;
    h.observe(0.6).await;
    assert_eq!(
        h.status().phase,
        Phase::Recheck,
        "telemetry without HEARTBEAT must not resume commanding"
    );
    h.ap.set_armed(false);
    h.ap.set_heartbeats(true);
    h.wait_phase(1.5, Phase::Standby).await;
    h.observe(0.5).await;
    assert_eq!(h.status().phase, Phase::Standby, "disarmed: standby");
    let t3 = Instant::now();
    h.ap.set_armed(true);
    h.wait_phase(1.5, Phase::Engaged).await;
    h.ap.rec.wait_setpoints(2.0, 1, t3).await;
    h.stop().await;

    let detect = secs(t0, t_lost);
    assert!(
        (0.45..0.9).contains(&detect),
        "link loss detected after {detect:.2} s (timeout 0.5 s)"
    );
    let rec = &h.ap.rec;
    let quiet_from = 0.65;
    let bad = late_offsets(&rec.setpoints(), t0, quiet_from, t3);
    assert!(
        bad.is_empty(),
        "setpoints {bad:?} s after the autopilot went silent"
    );
    let g = late_offsets(&rec.gimbal_sets(), t0, quiet_from, t3);
    assert!(
        g.is_empty(),
        "gimbal commands {g:?} s after the autopilot went silent"
    );
    assert!(
        rec.heartbeats().iter().any(|(t, hb)| *t > t_lost
            && *t < t1
            && hb.system_status == apm::MavState::MAV_STATE_CRITICAL),
        "HEARTBEAT CRITICAL while the link is lost"
    );
    rec.assert_text_after("link lost", t0);
    rec.assert_text_after("rechecking", t1);
    assert_resumed(&rec.setpoints(), t3, 0.8, "setpoints (after re-arming)");
}

/// When the sensors received each RADIOVIS_ESTIMATE after `after`.
fn estimates_after(h: &Harness, after: Instant) -> Vec<Instant> {
    times_of(&h.sensors.rec.estimates())
        .into_iter()
        .filter(|t| *t > after)
        .collect()
}

/// Camera frames stop: after camera_timeout_s the filter steps RF-only at the configured frame
/// period (one RADIOVIS_ESTIMATE per step), tracking goes on; frames back, RF-only stops.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_silence_runs_rf_only_steps_at_the_frame_period() {
    let _timer = timer("camera failsafe");
    let mut h = Harness::builder().start().await;
    let s = h.wait_engaged_frames(5).await;
    assert_eq!(s.rf_only_steps, 0);
    let t0 = Instant::now();
    h.sensors.set_detections(false);
    let first = h
        .wait_status(1.5, "first RF-only step", |s| s.rf_only_steps >= 1)
        .await;
    let t_first = Instant::now();
    let frames_paused = first.frames;
    // RF-only steps (one estimate each) and tracking setpoints, from 0.7 s after the last frame.
    let steady = t0 + Duration::from_millis(700);
    h.sensors
        .rec
        .wait_after(5.0, "RF-only estimate", 12, steady, as_estimate)
        .await;
    h.ap.rec.wait_setpoints(3.0, 3, steady).await;
    let paused = h.status();
    let t1 = Instant::now();
    h.sensors.set_detections(true);
    let back = h
        .wait_status(1.0, "camera frames again", |s| s.frames > frames_paused)
        .await;
    // Three frames on, RF-only steps have stopped: none in the next five frames.
    let rf_a = h
        .wait_status(2.0, "3 camera frames", |s| s.frames >= back.frames + 3)
        .await
        .rf_only_steps;
    let rf_b = h
        .wait_status(2.0, "5 more camera frames", |s| s.frames >= back.frames + 8)
        .await
        .rf_only_steps;
    h.stop().await;

    let onset = secs(t0, t_first);
    assert!(
        (0.45..1.0).contains(&onset),
        "RF-only steps began {onset:.2} s after the last frame"
    );
    assert_eq!(paused.frames, frames_paused, "no camera frames were sent");
    let est: Vec<Instant> = estimates_after(&h, steady)
        .into_iter()
        .filter(|t| *t < t1)
        .collect();
    let window = secs(t0, t1) - 0.7;
    let mut gaps: Vec<f64> = est.windows(2).map(|w| secs(w[0], w[1])).collect();
    gaps.sort_by(|a, b| a.total_cmp(b));
    let median = gaps[gaps.len() / 2];
    eprintln!(
        "RF-only: {} steps in {window:.2} s, median period {median:.3} s",
        est.len()
    );
    assert!(
        (0.085..=0.14).contains(&median),
        "RF-only period {median:.3} s (frame_period_s 0.1)"
    );
    let expected = window / 0.1;
    assert!(
        (est.len() as f64) >= 0.7 * expected && (est.len() as f64) <= expected + 2.0,
        "{} RF-only steps in {window:.2} s",
        est.len()
    );
    assert!(
        paused.rf_only_steps as usize >= est.len(),
        "{} < {}",
        paused.rf_only_steps,
        est.len()
    );
    let sps =
        h.ap.rec
            .setpoints()
            .iter()
            .filter(|(t, _)| secs(t0, *t) > 0.7 && *t < t1)
            .count();
    assert!(sps >= 3, "tracking continues RF-only: {sps} setpoints");
    assert_eq!(
        rf_a, rf_b,
        "RF-only steps continue after the camera came back"
    );
    h.ap.rec.assert_text_after("camera silent", t0);
    h.ap.rec.assert_text_after("camera frames back", t1);
}

/// Camera silent for a few seconds: the RF-only steps come at the configured frame period on
/// average (not at the frame period rounded up to the next 20 ms tick).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rf_only_steps_keep_the_configured_frame_period_on_average() {
    let _timer = timer("rf-only rate");
    let mut h = Harness::builder().start().await;
    h.wait_engaged_frames(3).await;
    let t0 = Instant::now();
    h.sensors.set_detections(false);
    let steady = t0 + Duration::from_millis(800);
    h.sensors
        .rec
        .wait_after(8.0, "RF-only estimate", 22, steady, as_estimate)
        .await;
    h.stop().await;
    let est = estimates_after(&h, steady);
    assert!(est.len() >= 10, "{} RF-only steps", est.len());
    let mean = secs(est[0], *est.last().unwrap()) / (est.len() - 1) as f64;
    eprintln!("RF-only mean period {mean:.4} s over {} steps", est.len());
    assert!(
        (mean - 0.1).abs() <= 0.005,
        "RF-only steps every {mean:.4} s on average; sensors.frame_period_s is 0.1 s"
    );
}

/// A flight that spends an energy budget of `budget_m`: the target believed far away (the
/// search flies toward it) and a wind drift.
fn energy_flight(budget_m: f64) -> HarnessBuilder {
    Harness::builder()
        .config(|c| {
            c.mission.energy_budget_m = Some(budget_m);
            c.filter.prior_mean_m = [60.0, 0.0];
            c.filter.prior_cov_m2 = [[25.0, 0.0], [0.0, 25.0]];
        })
        .autopilot(ApOptions {
            drift_mps: [0.0, 0.2],
            ..ApOptions::ardupilot_flying()
        })
}

/// Energy budget spent: tracking stops, the service holds position (constant setpoint where the
/// vehicle was, still streamed) and sends no gimbal commands; the budget is not spent further.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn energy_exhausted_holds_position() {
    let _timer = timer("energy hold");
    let mut h = energy_flight(4.0).start_engaged().await;
    let ex = h.wait_phase(6.0, Phase::Exhausted).await;
    let t_ex = Instant::now();
    let p_ex = h.ap.position();
    assert!(ex.energy_used_m >= 4.0 - 1e-6, "{ex:?}");
    h.ap.rec
        .wait_setpoints(4.0, 5, t_ex + Duration::from_millis(150))
        .await;
    let (_, fin) = h.stop().await;

    let rec = &h.ap.rec;
    let holds: Vec<(Instant, apm::SET_POSITION_TARGET_LOCAL_NED_DATA)> = rec
        .setpoints()
        .into_iter()
        .filter(|(t, _)| secs(t_ex, *t) > 0.15)
        .collect();
    assert!(holds.len() >= 4, "hold setpoints streamed: {}", holds.len());
    assert_max_gap(&times_of(&holds), 0.5, "hold stream");
    let h0 = holds[0].1.clone();
    for (_, d) in &holds {
        assert_setpoint_shape(d, 10.0);
        assert!(
            (d.x - h0.x).abs() < 1e-4 && (d.y - h0.y).abs() < 1e-4,
            "hold moved: {d:?} vs {h0:?}"
        );
    }
    let dist = (h0.x as f64 - p_ex[0]).hypot(h0.y as f64 - p_ex[1]);
    assert!(
        dist < 1.0,
        "hold {:?} is {dist:.2} m from the vehicle at exhaustion {p_ex:?}",
        [h0.x, h0.y]
    );
    let g: Vec<f64> = rec
        .gimbal_sets()
        .iter()
        .map(|(t, _)| secs(t_ex, *t))
        .filter(|d| *d > 0.15)
        .collect();
    assert!(g.is_empty(), "gimbal commands {g:?} s after exhaustion");
    rec.assert_text_after("energy exhausted", h.started);
    assert!(
        fin.energy_used_m - ex.energy_used_m < 0.3,
        "energy still spent after exhaustion: {} -> {}",
        ex.energy_used_m,
        fin.energy_used_m
    );
    assert_eq!(fin.phase, Phase::Exhausted);
}

/// Energy budget spent with on_energy_exhausted = rtl: one MAV_CMD_NAV_RETURN_TO_LAUNCH, no more
/// setpoints or gimbal commands.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn energy_exhausted_rtl_commands_return_to_launch() {
    let _timer = timer("energy rtl");
    let mut h = energy_flight(3.0)
        .config(|c| c.autopilot.on_energy_exhausted = radiovis::config::EnergyAction::Rtl)
        .start()
        .await;
    h.wait_phase(6.0, Phase::Exhausted).await;
    let t_ex = Instant::now();
    h.ap.rec
        .wait_command(1.0, command::NAV_RETURN_TO_LAUNCH, h.started)
        .await;
    h.observe(0.8).await;
    h.stop().await;
    let rec = &h.ap.rec;
    assert_eq!(rec.commands_of(command::NAV_RETURN_TO_LAUNCH).len(), 1);
    assert_eq!(h.ap.snapshot().custom_mode, ardupilot::RTL);
    let (sps, gimbal) = (rec.setpoints(), rec.gimbal_sets());
    // Everything recorded so far arrived before this instant.
    let end = Instant::now();
    let late = late_offsets(&sps, t_ex, 0.15, end);
    assert_eq!(late, [], "setpoints (s after exhaustion) after RTL");
    let late = late_offsets(&gimbal, t_ex, 0.15, end);
    assert_eq!(late, [], "gimbal commands (s after exhaustion) after RTL");
}

/// A vehicle outside a small geofence and a target belief far outside it: every setpoint
/// (including the shutdown hold) is inside the fence, at the search altitude.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn setpoints_always_inside_the_geofence() {
    let _timer = timer("geofence");
    let mut h = Harness::builder()
        .config(|c| {
            c.mission.geofence_north_m = [-3.0, 3.0];
            c.mission.geofence_east_m = [-3.0, 3.0];
            c.filter.prior_mean_m = [40.0, -40.0];
            c.filter.prior_cov_m2 = [[25.0, 0.0], [0.0, 25.0]];
        })
        .autopilot(ApOptions {
            position_ned_m: [8.0, -8.0, -10.0],
            ..ApOptions::ardupilot_flying()
        })
        .start_engaged()
        .await;
    let clamped = |d: &apm::SET_POSITION_TARGET_LOCAL_NED_DATA| {
        (d.x - 3.0).abs() < 1e-3 || (d.y + 3.0).abs() < 1e-3
    };
    h.ap.rec
        .wait_for(6.0, "10 setpoints, one clamped by the fence", |f| {
            let sps: Vec<_> = f.iter().filter_map(as_setpoint).collect();
            sps.len() >= 10 && sps.iter().any(clamped)
        })
        .await;
    h.stop().await;
    let sps = h.ap.rec.setpoints();
    assert!(sps.len() >= 10, "{} setpoints", sps.len());
    let eps = 1e-4;
    for (_, d) in &sps {
        assert_setpoint_shape(d, 10.0);
        assert!(
            (-3.0 - eps..=3.0 + eps).contains(&d.x) && (-3.0 - eps..=3.0 + eps).contains(&d.y),
            "setpoint outside the geofence: {d:?}"
        );
    }
    assert!(
        sps.iter().any(|(_, d)| clamped(d)),
        "the fence never clamped (test is not exercising it)"
    );
}

/// The autopilot reboots (time_boot_ms goes back): the service resets what it knows about the
/// vehicle (STATUSTEXT, message intervals requested again, no commanding until armed and GUIDED
/// again, gimbal control taken again) and the post-reboot telemetry is not dropped as reordered.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn autopilot_reboot_resets_vehicle_state() {
    let _timer = timer("reboot");
    let mut h = Harness::builder().start_tracking().await;
    let before = h.status().counters;
    let t0 = Instant::now();
    h.ap.reboot(800, [0.0, 0.0, 0.0], false);
    h.ap.rec.wait_text(1.0, "reboot", t0).await;
    h.wait_phase(1.0, Phase::Standby).await;
    h.observe(0.5).await;
    h.ap.with(|s| {
        s.position_ned_m = [2.0, 1.0, -10.0];
        s.custom_mode = ardupilot::GUIDED;
        s.armed = true;
    });
    let t1 = Instant::now();
    h.wait_phase(1.5, Phase::Engaged).await;
    h.ap.rec
        .wait_command(3.0, command::DO_GIMBAL_MANAGER_CONFIGURE, t1)
        .await;
    h.ap.rec
        .wait_setpoints(3.0, 1, t1 + Duration::from_millis(300))
        .await;
    let (_, fin) = h.stop().await;

    let rec = &h.ap.rec;
    let notice = rec.text_after("reboot", t0).map(|t| secs(t0, t));
    assert!(
        notice.is_some_and(|d| d < 0.5),
        "reboot noticed after {notice:?} s"
    );
    // A reboot is believed after RESTART_STRIKES consecutive samples of the new clock: the
    // ones before (at most that many per autopilot stream: position, attitude, global
    // position) are dropped as reordered, and nothing after.
    let reordered =
        fin.counters.dropped(DropReason::Reordered) - before.dropped(DropReason::Reordered);
    assert!(
        reordered <= 3 * STRIKES,
        "{reordered} post-reboot samples dropped as reordered"
    );
    for r in [DropReason::FutureTimestamp, DropReason::Duplicate] {
        assert_eq!(
            fin.counters.dropped(r),
            before.dropped(r),
            "post-reboot telemetry dropped as {r:?}"
        );
    }
    let re_requested = rec
        .commands_of(command::SET_MESSAGE_INTERVAL)
        .iter()
        .any(|(t, d)| *t > t0 && d.param1 == 32.0);
    assert!(
        re_requested,
        "message intervals not requested again after the reboot"
    );
    let bad = late_offsets(&rec.setpoints(), t0, 0.3, t1);
    assert!(
        bad.is_empty(),
        "setpoints {bad:?} s after the reboot, while disarmed"
    );
    let regained = rec
        .commands_of(command::DO_GIMBAL_MANAGER_CONFIGURE)
        .iter()
        .any(|(t, d)| *t > t1 && d.param1 >= 0.0);
    assert!(regained, "gimbal control not taken again after the reboot");
    let after: Vec<apm::SET_POSITION_TARGET_LOCAL_NED_DATA> = rec
        .setpoints()
        .into_iter()
        .filter(|(t, _)| secs(t1, *t) > 0.3)
        .map(|(_, d)| d)
        .collect();
    assert!(!after.is_empty(), "no setpoints after re-engaging");
    // The first setpoint after re-engaging starts from the post-reboot vehicle, not from a
    // pre-reboot pose (later ones move on with the search, so only the first is checked).
    let d = &after[0];
    let dist = (d.x as f64 - 2.0).hypot(d.y as f64 - 1.0);
    assert!(
        dist < 3.0,
        "setpoint {d:?} far from the post-reboot vehicle at (2, 1)"
    );
}

/// A vehicle power cycle reboots the gimbal device with the autopilot: its boot clock restarts
/// too. Its attitude must be accepted again (the service projects every detection with it, and
/// ramps its first gimbal command after an engage from it), not dropped as "reordered" until
/// the new clock passes the old one. After the power cycle the gimbal looks where the service
/// never pointed it; the first command after re-engaging must start from there.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn power_cycle_gimbal_clock_reset_is_accepted() {
    let _timer = timer("gimbal power cycle");
    let rate_rps = 0.5;
    let mut h = Harness::builder()
        .config(|c| c.mission.max_gimbal_rate_rps = rate_rps)
        .start_engaged()
        .await;
    h.ap.rec.wait_gimbal_sets(3.0, 3, h.started).await;
    let before = h.status().counters.dropped(DropReason::Reordered);
    let t0 = Instant::now();
    h.ap.reboot(800, [0.0, 0.0, -10.0], true);
    // The reboot notice follows the last gimbal command on the link; disarmed, the service
    // sends no more: the gimbal now looks where the service never pointed it, and keeps
    // looking there.
    h.ap.rec.wait_text(1.5, "reboot", t0).await;
    h.wait_phase(1.5, Phase::Standby).await;
    let look_pitch = -0.2;
    let look = UnitQuaternion::from_euler_angles(0.0, look_pitch, 0.0);
    let t_look = Instant::now();
    h.ap.with(|s| s.gimbal_q = [look.w as f32, look.i as f32, look.j as f32, look.k as f32]);
    // Ten attitudes on the gimbal's new clock (RESTART_STRIKES of them re-anchor it).
    h.ap.wait_sent(
        3.0,
        "10 gimbal attitudes after the power cycle",
        10,
        t_look,
        |comp, m| {
            comp == 154
                && matches!(
                    m,
                    Msg::Std(apm::MavMessage::GIMBAL_DEVICE_ATTITUDE_STATUS(_))
                )
        },
    )
    .await;
    let t1 = Instant::now();
    h.ap.with(|s| {
        s.custom_mode = ardupilot::GUIDED;
        s.armed = true;
    });
    h.wait_phase(1.5, Phase::Engaged).await;
    let (_, first) = h.ap.rec.wait_gimbal_sets(3.0, 1, t1).await[0].clone();
    let pointed = offsets_between(&h.ap.rec.gimbal_sets(), t_look, t1);
    assert!(
        pointed.is_empty(),
        "gimbal commands {pointed:?} s after the attitude was set (the test needs none)"
    );
    let after = h.status().counters.dropped(DropReason::Reordered);
    h.stop().await;
    // The first command ramps from the gimbal's reported attitude: one rate-limited step
    // (max_gimbal_rate_rps / gimbal_rate_hz) from its pitch at most.
    let step = rate_rps / h.cfg.mission.gimbal_rate_hz;
    let pitch = pitch_of(first.q);
    assert!(
        (pitch - look_pitch).abs() <= step + 1e-3,
        "first gimbal command after the power cycle at pitch {pitch:.3} rad, not within \
         {step:.3} rad of the attitude {look_pitch} rad the gimbal reported on its new clock"
    );
    // The new clocks are believed after RESTART_STRIKES samples each (gimbal and the
    // autopilot's position, attitude and global position streams); no more are dropped.
    assert!(
        after - before <= 4 * STRIKES,
        "{} samples dropped as reordered after a power cycle (the gimbal device's clock \
         restarted with the autopilot's)",
        after - before
    );
}

/// The camera restarts and its boot clock (time_usec) starts again from a small value: its frames
/// must be used again (as the autopilot's are after a reboot), not dropped as "reordered" until
/// the new clock passes the old one.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn camera_restart_with_clock_reset_is_accepted() {
    let _timer = timer("camera restart");
    let mut h = Harness::builder().start().await;
    let before = h.wait_engaged_frames(5).await;
    // The sensors' clock is at more than 5 s; it restarts at 1 s: dropped until it passed the
    // old one, its frames would be unused for 4 s and more.
    h.sensors.restart(1_000_000);
    let after = h
        .wait_status(3.0, "5 camera frames after the restart", |s| {
            s.frames >= before.frames + 5
        })
        .await;
    h.stop().await;
    let reordered = after.counters.dropped(DropReason::Reordered)
        - before.counters.dropped(DropReason::Reordered);
    assert!(
        reordered <= 2 * STRIKES,
        "{reordered} camera and RSSI samples dropped as reordered after the restart"
    );
}

// ---------------------------------------------------------------------------------------------
// Bad input

const T_PROBE_US: u64 = 1_000_000;
const T0_US: u64 = 2_000_000;

fn good_rssi_time(k: u32) -> u64 {
    T0_US + u64::from(k) * 100_000
}

fn good_det_time(k: u32) -> u64 {
    good_rssi_time(k) + 1_000
}

fn good_seq(k: u32) -> u32 {
    1000 + k
}

fn good_rssi(k: u32) -> f32 {
    -60.0 - (k % 5) as f32 * 3.0
}

fn good_det(k: u32) -> Option<(f32, f32)> {
    (k % 4 == 3).then_some((0.4, 0.6))
}

#[derive(Clone, Copy, Debug)]
enum Via {
    Sensors,
    Autopilot,
}

/// Send `bytes` to the service as they are, over the link `via`.
async fn inject(h: &Harness, via: Via, bytes: &[u8]) {
    match via {
        Via::Sensors => h.sensors.peer.send_raw(bytes).await,
        Via::Autopilot => h.ap.peer.send_raw(bytes).await,
    }
}

struct Bad {
    what: &'static str,
    reason: DropReason,
    via: Via,
    bytes: Vec<u8>,
}

/// The bad frames injected after good frame `k`.
fn bad_frames(h: &Harness, k: u32) -> Vec<Bad> {
    let s = &h.sensors.peer;
    let a = &h.ap.peer;
    let (tk, rk, seqk) = (good_det_time(k), good_rssi_time(k), good_seq(k));
    let fresh = tk + 30_000;
    let hit = |t: u64, seq: u32| detection_msg(t, seq, Some((0.9, 0.1)));
    let pos = |time_boot_ms: u32, x: f32| local_position_msg(time_boot_ms, [x, 0.0, -10.0]);
    let last_ms = h.ap.last_position_ms();
    let sens = |what, reason, bytes| Bad {
        what,
        reason,
        via: Via::Sensors,
        bytes,
    };
    let ap = |what, reason, bytes| Bad {
        what,
        reason,
        via: Via::Autopilot,
        bytes,
    };
    use DropReason::*;
    match k {
        0 => {
            let good = s.frame(1, 100, &hit(fresh, 9000));
            let mut bad_crc = good.clone();
            *bad_crc.last_mut().unwrap() ^= 0xff;
            let mut unknown_id = good.clone();
            unknown_id[7..10].copy_from_slice(&61503u32.to_le_bytes()[..3]);
            let mut flags = good.clone();
            flags[2] = 0x04;
            // HEARTBEAT with MAV_TYPE 250 (no such enum value): CRC fine, payload unparsable.
            let unparsable = raw_v2_frame(1, 100, 0, 0, &[0, 0, 0, 0, 250, 3, 0, 4, 3], 50);
            vec![
                sens(
                    "garbage bytes",
                    Malformed,
                    b"\x00\x11garbage bytes, not MAVLink\x7f".to_vec(),
                ),
                sens("truncated frame", Malformed, good[..14].to_vec()),
                sens("bad CRC", Malformed, bad_crc),
                sens("unknown message id", Malformed, unknown_id),
                sens("unknown incompat flag", Malformed, flags),
                sens("unparsable payload", Malformed, unparsable),
                ap(
                    "garbage on the autopilot link",
                    Malformed,
                    vec![0xFD, 0x05, 0x00, 0x00, 0x01, 0xAA, 0xBB],
                ),
            ]
        }
        1 => vec![
            sens(
                "RSSI NaN",
                NotFinite,
                s.frame(1, 25, &rssi_msg(rk + 10_000, f32::NAN)),
            ),
            sens(
                "RSSI -inf",
                NotFinite,
                s.frame(1, 25, &rssi_msg(rk + 11_000, f32::NEG_INFINITY)),
            ),
            sens(
                "u = +inf",
                NotFinite,
                s.frame(
                    1,
                    100,
                    &detection_raw(fresh, 9001, 1, f32::INFINITY, 0.5, 0.9),
                ),
            ),
            sens(
                "v = NaN",
                NotFinite,
                s.frame(1, 100, &detection_raw(fresh, 9002, 1, 0.5, f32::NAN, 0.9)),
            ),
            sens(
                "confidence NaN",
                NotFinite,
                s.frame(
                    1,
                    100,
                    &detection_raw(fresh, 9003, 0, f32::NAN, f32::NAN, f32::NAN),
                ),
            ),
            ap(
                "position NaN",
                NotFinite,
                a.frame(1, 1, &pos(last_ms + 10, f32::NAN)),
            ),
        ],
        2 => {
            let noise = Msg::Rv(rv::MavMessage::RADIOVIS_RSSI(rv::RADIOVIS_RSSI_DATA {
                time_usec: rk + 12_000,
                rssi_dbm: -60.0,
                noise_dbm: 5.0,
                beacon_id: 1,
                receiver_id: 0,
            }));
            let zero_q = Msg::Std(apm::MavMessage::GIMBAL_DEVICE_ATTITUDE_STATUS(
                apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA {
                    time_boot_ms: last_ms + 10,
                    q: [0.0; 4],
                    ..apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA::DEFAULT
                },
            ));
            let battery = Msg::Std(apm::MavMessage::BATTERY_STATUS(apm::BATTERY_STATUS_DATA {
                battery_remaining: 120,
                ..apm::BATTERY_STATUS_DATA::DEFAULT
            }));
            vec![
                sens(
                    "RSSI +3 dBm",
                    OutOfRange,
                    s.frame(1, 25, &rssi_msg(rk + 10_000, 3.0)),
                ),
                sens(
                    "RSSI -151 dBm",
                    OutOfRange,
                    s.frame(1, 25, &rssi_msg(rk + 11_000, -151.0)),
                ),
                sens("noise floor +5 dBm", OutOfRange, s.frame(1, 25, &noise)),
                sens(
                    "u = 1.2",
                    OutOfRange,
                    s.frame(1, 100, &detection_raw(fresh, 9004, 1, 1.2, 0.5, 0.9)),
                ),
                sens(
                    "v = -0.05",
                    OutOfRange,
                    s.frame(1, 100, &detection_raw(fresh, 9005, 1, 0.5, -0.05, 0.9)),
                ),
                sens(
                    "detected = 2",
                    OutOfRange,
                    s.frame(1, 100, &detection_raw(fresh, 9006, 2, 0.5, 0.5, 0.9)),
                ),
                sens(
                    "confidence 1.5",
                    OutOfRange,
                    s.frame(1, 100, &detection_raw(fresh, 9007, 1, 0.5, 0.5, 1.5)),
                ),
                ap(
                    "gimbal quaternion of norm 0",
                    OutOfRange,
                    a.frame(1, 154, &zero_q),
                ),
                ap("battery 120 %", OutOfRange, a.frame(1, 1, &battery)),
            ]
        }
        3 => {
            let guided_hb =
                copter_heartbeat(ardupilot::GUIDED, true, apm::MavState::MAV_STATE_ACTIVE);
            let ack = Msg::Std(apm::MavMessage::COMMAND_ACK(apm::COMMAND_ACK_DATA {
                command: apm::MavCmd::MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE,
                result: apm::MavResult::MAV_RESULT_ACCEPTED,
                ..apm::COMMAND_ACK_DATA::DEFAULT
            }));
            vec![
                sens(
                    "detection from system 2",
                    UnknownSource,
                    s.frame(2, 100, &hit(fresh, 9010)),
                ),
                sens(
                    "detection from component 99",
                    UnknownSource,
                    s.frame(1, 99, &hit(fresh, 9011)),
                ),
                sens(
                    "RSSI from component 26",
                    UnknownSource,
                    s.frame(1, 26, &rssi_msg(rk + 10_000, -30.0)),
                ),
                sens(
                    "RSSI from system 3",
                    UnknownSource,
                    s.frame(3, 25, &rssi_msg(rk + 11_000, -30.0)),
                ),
                ap(
                    "position from component 2",
                    UnknownSource,
                    a.frame(1, 2, &pos(last_ms + 10, 50.0)),
                ),
                ap(
                    "GUIDED armed HEARTBEAT from system 9",
                    UnknownSource,
                    a.frame(9, 1, &guided_hb),
                ),
                ap(
                    "COMMAND_ACK from the gimbal device",
                    UnknownSource,
                    a.frame(1, 154, &ack),
                ),
            ]
        }
        4 => vec![
            sens(
                "duplicate detection (time and seq)",
                Duplicate,
                s.frame(1, 100, &hit(tk, seqk)),
            ),
            sens(
                "duplicate frame_seq",
                Duplicate,
                s.frame(1, 100, &hit(tk + 500, seqk)),
            ),
            sens(
                "duplicate RSSI time",
                Duplicate,
                s.frame(1, 25, &rssi_msg(rk, -30.0)),
            ),
        ],
        5 => vec![
            sens(
                "reordered detection",
                Reordered,
                s.frame(1, 100, &hit(tk - 50_000, 9020)),
            ),
            sens(
                "reordered RSSI",
                Reordered,
                s.frame(1, 25, &rssi_msg(rk - 20_000, -30.0)),
            ),
            ap(
                "reordered position",
                Reordered,
                a.frame(1, 1, &pos(last_ms - 300, 50.0)),
            ),
        ],
        6 => vec![
            sens(
                "detection 100 s ahead",
                FutureTimestamp,
                s.frame(1, 100, &hit(tk + 100_000_000, 9030)),
            ),
            sens(
                "RSSI 100 s ahead",
                FutureTimestamp,
                s.frame(1, 25, &rssi_msg(rk + 100_000_000, -30.0)),
            ),
            ap(
                "position 100 s ahead",
                FutureTimestamp,
                a.frame(1, 1, &pos(last_ms + 100_000, 50.0)),
            ),
        ],
        _ => Vec::new(),
    }
}

async fn bad_input_harness() -> Harness {
    Harness::builder()
        // Frames are sent by hand: no camera failsafe, no link failsafe, a status every tick.
        .config(|c| {
            c.sensors.camera_timeout_s = 60.0;
            c.autopilot.link_timeout_s = 10.0;
            c.service.status_period_s = 0.02;
        })
        // Armed in LOITER, hovering still: no commanding, so the estimate depends only on
        // inputs.
        .autopilot(ApOptions {
            custom_mode: ardupilot::LOITER,
            gimbal: false,
            ..ApOptions::ardupilot_flying()
        })
        .sensors(|s| s.periodic = false)
        .start()
        .await
}

type Estimate = ([f64; 2], [f64; 2]);

/// Feed the good frames (and, if `dirty`, the bad ones between them); returns the estimate
/// after each good frame and the number of drops expected per reason.
async fn drive(h: &mut Harness, dirty: bool) -> (Vec<Estimate>, Vec<(DropReason, u64)>) {
    // Wait for a vehicle position: a miss frame is processed only once one is known.
    let mut p = 0;
    loop {
        assert!(p < 20, "the service never processed a frame");
        h.sensors
            .send(1, 100, detection_msg(T_PROBE_US + p * 1000, p as u32, None))
            .await;
        let got = tokio::time::timeout(
            std::time::Duration::from_millis(200),
            h.status.wait_for(|s| s.frames >= 1),
        )
        .await;
        if got.is_ok() {
            break;
        }
        p += 1;
    }
    let mut estimates = Vec::new();
    let mut expected: Vec<(DropReason, u64)> = DropReason::ALL.iter().map(|r| (*r, 0)).collect();
    for k in 0..10u32 {
        let before = h.status().frames;
        h.sensors
            .send(1, 25, rssi_msg(good_rssi_time(k), good_rssi(k)))
            .await;
        h.sensors
            .send(
                1,
                100,
                detection_msg(good_det_time(k), good_seq(k), good_det(k)),
            )
            .await;
        let s = h
            .wait_status(2.0, "good frame", |s| s.frames == before + 1)
            .await;
        estimates.push((s.map_ne_m.unwrap(), s.mean_ne_m.unwrap()));
        if !dirty {
            continue;
        }
        for bad in bad_frames(h, k) {
            // A status published after everything so far was counted.
            let s0 = h.next_statuses(1.0, 1).await;
            inject(h, bad.via, &bad.bytes).await;
            let n0 = s0.counters.dropped(bad.reason);
            let what = format!("drop counted for {}", bad.what);
            let s = h
                .wait_status(1.0, &what, |s| s.counters.dropped(bad.reason) > n0)
                .await;
            // Two more statuses (two core ticks): a second count would show by then.
            let s = Status {
                counters: h.next_statuses(1.0, 2).await.counters,
                ..s
            };
            assert_eq!(
                s.counters.dropped(bad.reason),
                n0 + 1,
                "{}: counted once as {:?}",
                bad.what,
                bad.reason
            );
            for (r, n) in drops_of(&s0.counters) {
                if r != bad.reason {
                    assert_eq!(
                        s.counters.dropped(r),
                        n,
                        "{}: also counted as {r:?}",
                        bad.what
                    );
                }
            }
            assert_eq!(s.frames, s0.frames, "{}: changed the frame count", bad.what);
            assert_eq!(s.rf_only_steps, s0.rf_only_steps, "{}", bad.what);
            assert_eq!(
                s.map_ne_m, s0.map_ne_m,
                "{}: changed the MAP estimate",
                bad.what
            );
            assert_eq!(
                s.mean_ne_m, s0.mean_ne_m,
                "{}: changed the mean estimate",
                bad.what
            );
            assert_eq!(s.phase, s0.phase, "{}: changed the phase", bad.what);
            expected
                .iter_mut()
                .find(|(r, _)| *r == bad.reason)
                .unwrap()
                .1 += 1;
            assert!(h.running(), "service stopped after {}", bad.what);
        }
    }
    (estimates, expected)
}

/// Every class of bad input, between good frames: dropped, counted once under its reason, the
/// estimate and frame count unchanged, the service still running and sending HEARTBEATs; and the
/// estimates after each good frame are bit-identical to a run that got only the good frames.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_input_is_dropped_counted_and_leaves_the_estimate_unchanged() {
    let _timer = timer("bad input");
    let mut clean = bad_input_harness().await;
    let mut dirty = bad_input_harness().await;
    let ((clean_est, _), (dirty_est, expected)) = within(20.0, "driving both services", async {
        tokio::join!(drive(&mut clean, false), drive(&mut dirty, true))
    })
    .await;
    let s = dirty
        .wait_status(2.0, "every drop counted", |s| {
            expected
                .iter()
                .all(|(r, n)| *r == DropReason::Unused || s.counters.dropped(*r) >= *n)
        })
        .await;
    for (r, n) in &expected {
        if *r != DropReason::Unused {
            assert_eq!(s.counters.dropped(*r), *n, "total drops for {r:?}");
        }
    }
    assert_eq!(
        clean.status().counters.rejected(),
        0,
        "the clean run dropped something"
    );
    assert_eq!(s.frames, clean.status().frames);
    assert_eq!(dirty_est.len(), clean_est.len());
    for (k, (d, c)) in dirty_est.iter().zip(&clean_est).enumerate() {
        assert_eq!(
            d, c,
            "estimate after good frame {k} differs from the clean run"
        );
    }
    assert!(dirty.running());
    let t_end = Instant::now();
    for rec in [&dirty.ap.rec, &dirty.sensors.rec] {
        let hbs = times_of(&rec.heartbeats());
        assert!(hbs.len() >= 2, "{} heartbeats", hbs.len());
        assert_max_gap(&hbs, 1.3, "heartbeat");
        assert!(
            secs(*hbs.last().unwrap(), t_end) <= 1.3,
            "heartbeats stopped"
        );
    }
    dirty.stop().await;
    clean.stop().await;
}

// ---------------------------------------------------------------------------------------------
// Signing

/// MAVLink 2 signing with a 32-byte key file and require_signed: signed frames from the autopilot
/// and the sensors are used; unsigned, MAVLink 1, wrong-key, tampered and replayed frames are
/// rejected and counted as unsigned (an unsigned LOITER HEARTBEAT does not stop tracking); every
/// frame the service sends is signed with the key.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn signing_accepts_signed_and_rejects_everything_else() {
    let _timer = timer("signing");
    let mut h = Harness::builder().signed(7).start().await;
    let s0 = h
        .wait_status(5.0, "engaged on signed frames", |s| {
            s.phase == Phase::Engaged && s.frames >= 3
        })
        .await;
    assert_eq!(s0.counters.dropped(DropReason::Unsigned), 0);

    let wrong = Signing::new(&peer_signing([9; 32], 2));
    let now = h.sensors.now_us();
    let det = detection_msg(now, 90_000, Some((0.5, 0.5)));
    let mut tampered = h
        .sensors
        .peer
        .frame(1, 100, &detection_msg(now + 1, 90_001, None));
    tampered[10] ^= 0x01; // time_usec low byte
    let extra =
        Msg::checked_extra_crc(rv::MavMessage::RADIOVIS_DETECTION(Default::default()).message_id())
            .unwrap();
    fix_v2_crc(&mut tampered, extra);
    let mut v1 = Vec::new();
    let hb = apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::DEFAULT);
    mavlink::write_v1_msg(&mut v1, hdr(1, 100), &Msg::Std(hb)).unwrap();
    let replay = h
        .sensors
        .state
        .lock()
        .unwrap()
        .last_detection
        .clone()
        .unwrap();
    let loiter = copter_heartbeat(ardupilot::LOITER, false, apm::MavState::MAV_STATE_STANDBY);
    let far = local_position_msg(h.ap.last_position_ms() + 20, [100.0, 0.0, -10.0]);
    let injections: Vec<(&str, Via, Vec<u8>)> = vec![
        (
            "unsigned detection",
            Via::Sensors,
            h.sensors.peer.unsigned_frame(1, 100, &det),
        ),
        ("MAVLink 1 frame", Via::Sensors, v1),
        (
            "wrong key",
            Via::Sensors,
            to_frame(hdr(1, 100), &det, Some(&wrong)),
        ),
        ("tampered payload", Via::Sensors, tampered),
        ("replayed frame", Via::Sensors, replay),
        (
            "unsigned LOITER HEARTBEAT",
            Via::Autopilot,
            h.ap.peer.unsigned_frame(1, 1, &loiter),
        ),
        (
            "wrong-key position",
            Via::Autopilot,
            to_frame(hdr(1, 1), &far, Some(&wrong)),
        ),
    ];
    let t_inject = Instant::now();
    for (i, (what, via, bytes)) in injections.iter().enumerate() {
        inject(&h, *via, bytes).await;
        let want = i as u64 + 1;
        let s = h
            .wait_status(1.0, what, |s| {
                s.counters.dropped(DropReason::Unsigned) >= want
            })
            .await;
        assert_eq!(s.counters.dropped(DropReason::Unsigned), want, "{what}");
        assert_eq!(s.phase, Phase::Engaged, "{what}");
    }
    let injected = h.status().frames;
    let s = h
        .wait_status(3.0, "3 more signed camera frames", |s| {
            s.frames >= injected + 3
        })
        .await;
    assert_eq!(
        s.counters.dropped(DropReason::Unsigned),
        injections.len() as u64
    );
    assert_eq!(s.counters.dropped(DropReason::Malformed), 0);
    assert_eq!(
        s.phase,
        Phase::Engaged,
        "an unsigned HEARTBEAT changed the phase"
    );
    assert!(s.frames >= s0.frames + 3, "signed camera frames still used");
    let (_, fin) = h.stop().await;
    assert_eq!(
        fin.counters.dropped(DropReason::Unsigned),
        injections.len() as u64
    );

    let sps = h.ap.rec.setpoints();
    assert!(
        sps.iter().filter(|(t, _)| *t > t_inject).count() >= 3,
        "tracking went on"
    );
    for (t, d) in &sps {
        assert!(
            d.x < 50.0,
            "a wrong-key position moved the setpoints at {:?}: {d:?}",
            secs(h.started, *t)
        );
    }
    for peer in [&h.ap.peer, &h.sensors.peer] {
        let frames = peer.frames.all();
        assert!(frames.len() > 5);
        assert!(
            peer.drops.all().is_empty(),
            "service frames that failed verification: {:?}",
            peer.drops.all()
        );
        for f in &frames {
            assert!(
                f.signed && f.raw[2] & 0x01 == 0x01,
                "unsigned frame from the service: {:?}",
                f.msg
            );
            let link_id = f.raw[f.raw.len() - 13];
            assert_eq!(link_id, 7, "signature link id");
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Tlog and shutdown

/// Microseconds since the Unix epoch (the tlog's timestamps).
fn wall_clock_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_micros() as u64
}

/// With a tlog, every frame in (accepted) and out is recorded; pymavlink's layout reads back.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tlog_records_both_directions_and_reads_back() {
    let _timer = timer("tlog");
    let wall0 = wall_clock_us();
    let dir = TempPath(temp_path("tlog"));
    let path = dir.0.join("flight.tlog");
    let mut h = Harness::builder().tlog(path.clone()).start_engaged().await;
    // Every message the check below names has been sent both ways once the gimbal (configured
    // and acknowledged) and the estimates stream.
    h.ap.rec.wait_gimbal_sets(3.0, 1, h.started).await;
    h.ap.rec.wait_setpoints(3.0, 1, h.started).await;
    h.sensors
        .rec
        .wait_select(3.0, "an estimate", 1, as_estimate)
        .await;
    let (_, fin) = h.stop().await;
    h.sync().await;
    let wall1 = wall_clock_us();

    let records = read_tlog(&read(&path)).expect("tlog reads back");
    let mut out_names = Vec::new();
    let mut in_names = Vec::new();
    for r in &records {
        assert!(
            (wall0..=wall1).contains(&r.time_us),
            "timestamp {} outside the run",
            r.time_us
        );
        let got = deframe(&r.frame, None);
        assert_eq!(got.len(), 1, "one frame per record");
        let Received::Frame(f) = &got[0] else {
            panic!("record does not parse: {got:?}")
        };
        let name = f.msg.message_name();
        if (f.header.system_id, f.header.component_id) == (1, 191) {
            out_names.push(name);
        } else {
            in_names.push(name);
        }
    }
    for name in [
        "HEARTBEAT",
        "SET_POSITION_TARGET_LOCAL_NED",
        "COMMAND_LONG",
        "RADIOVIS_ESTIMATE",
        "GIMBAL_MANAGER_SET_ATTITUDE",
    ] {
        assert!(out_names.contains(&name), "no outgoing {name} in the tlog");
    }
    for name in [
        "HEARTBEAT",
        "LOCAL_POSITION_NED",
        "RADIOVIS_DETECTION",
        "RADIOVIS_RSSI",
        "COMMAND_ACK",
        "GIMBAL_DEVICE_ATTITUDE_STATUS",
    ] {
        assert!(in_names.contains(&name), "no incoming {name} in the tlog");
    }
    let sent = h.ap.rec.len() + h.sensors.rec.len();
    assert_eq!(
        out_names.len(),
        sent,
        "outgoing frames in the tlog vs frames the peers received"
    );
    assert_eq!(
        in_names.len() as u64,
        fin.counters.frames_in,
        "incoming frames in the tlog vs frames_in"
    );
}

/// Shutdown while engaged: a hold setpoint where the vehicle is, ArduPilot switched to BRAKE
/// (`on_stop = hold-mode`) and `run` waits until its HEARTBEAT says so, gimbal control released
/// (DO_GIMBAL_MANAGER_CONFIGURE -3/-3), a STATUSTEXT; `run` returns promptly, nothing after.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn clean_shutdown_holds_and_releases_the_gimbal() {
    let _timer = timer("shutdown");
    let mut h = Harness::builder()
        .config(|c| c.autopilot.on_stop = radiovis::config::StopAction::HoldMode)
        .start_engaged()
        .await;
    h.ap.rec.wait_gimbal_sets(2.0, 3, h.started).await;
    assert_eq!(
        h.ap.snapshot().gimbal_owner,
        Some((1, 191)),
        "gimbal control taken"
    );
    h.ap.rec.wait_setpoints(2.0, 1, Instant::now()).await;
    let p = h.ap.position();
    let (t_stop, fin) = h.stop().await;
    let t_ret = Instant::now();
    let took = secs(t_stop, t_ret);
    assert!(
        took < 1.0,
        "run returned {took:.2} s after the shutdown signal"
    );
    assert!(fin.frames > 0);
    assert_eq!(h.ap.snapshot().custom_mode, 17, "BRAKE");
    let brake: Vec<f32> =
        h.ap.rec
            .commands_of(command::DO_SET_MODE)
            .iter()
            .filter(|(t, _)| *t >= t_stop)
            .map(|(_, d)| d.param2)
            .collect();
    assert_eq!(brake, vec![17.0], "one DO_SET_MODE BRAKE on the stop");
    // Nothing to wait for: a link task left behind would still be sending in this window.
    tokio::time::sleep(Duration::from_millis(400)).await;
    h.sync().await;

    let rec = &h.ap.rec;
    let frames = rec.all();
    assert!(
        frames.iter().all(|r| secs(t_ret, r.at) < 0.05)
            && h.sensors.rec.all().iter().all(|r| secs(t_ret, r.at) < 0.05),
        "frames arrived after run returned"
    );
    let last_sp = frames
        .iter()
        .rposition(|r| r.msg.message_name() == "SET_POSITION_TARGET_LOCAL_NED")
        .unwrap();
    let release = frames
        .iter()
        .rposition(|r| matches!(&r.msg, Msg::Std(apm::MavMessage::COMMAND_LONG(d)) if d.command as u16 == command::DO_GIMBAL_MANAGER_CONFIGURE))
        .unwrap();
    let Msg::Std(apm::MavMessage::SET_POSITION_TARGET_LOCAL_NED(hold)) = &frames[last_sp].msg
    else {
        unreachable!()
    };
    let Msg::Std(apm::MavMessage::COMMAND_LONG(rel)) = &frames[release].msg else {
        unreachable!()
    };
    assert!(
        frames[last_sp].at >= t_stop,
        "no setpoint after the shutdown signal"
    );
    assert_setpoint_shape(hold, 10.0);
    let d = (hold.x as f64 - p[0]).hypot(hold.y as f64 - p[1]);
    assert!(
        d < 0.6,
        "hold {:?} is {d:.2} m from the vehicle {p:?}",
        [hold.x, hold.y]
    );
    assert!(frames[release].at >= t_stop);
    assert_eq!((rel.param1, rel.param2), (-3.0, -3.0), "release: {rel:?}");
    assert!(
        release > last_sp,
        "gimbal released before the hold setpoint"
    );
    assert!(
        frames[release..]
            .iter()
            .all(|r| r.msg.message_name() != "GIMBAL_MANAGER_SET_ATTITUDE"),
        "gimbal attitude after the release"
    );
    assert_eq!(
        h.ap.snapshot().gimbal_owner,
        None,
        "gimbal control not released"
    );
    rec.assert_text_after("shutting down", t_stop);
}

// ---------------------------------------------------------------------------------------------
// What a real autopilot adds: its speed limit, gimbal control taken by others, rate-limited
// gimbal commands

/// The autopilot's WPNAV_SPEED (here 2.5 m/s, below the configured 5 m/s) caps the per-frame
/// step at speed x frame period; the service reads it once at connect by name, and never asks
/// for the autopilot's copy of GIMBAL_DEVICE_ATTITUDE_STATUS (it takes the device's own).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_vehicles_speed_parameter_caps_the_per_frame_step() {
    let _timer = timer("speed parameter");
    let frame_period_s = 0.5;
    let mut h = Harness::builder()
        .frame_period_s(frame_period_s)
        .config(|c| c.sensors.camera_timeout_s = 2.0)
        .autopilot(ApOptions {
            wpnav_speed_cms: Some(250.0),
            ..ApOptions::ardupilot_flying()
        })
        .start()
        .await;
    h.wait_status(5.0, "speed limit read", |s| {
        (s.speed_limit_mps - 2.5).abs() < 1e-9
    })
    .await;
    h.wait_phase(5.0, Phase::Engaged).await;
    // A dozen setpoints (3 s at 4 Hz), one of them a full step ahead of the vehicle.
    let step_of = |r: &Rec| {
        as_setpoint(r).map(|d| {
            (f64::from(d.x) - r.vehicle_ned_m[0]).hypot(f64::from(d.y) - r.vehicle_ned_m[1])
        })
    };
    h.ap.rec
        .wait_for(8.0, "12 setpoints, one a full step ahead", |f| {
            let steps: Vec<f64> = f.iter().filter_map(step_of).collect();
            steps.len() >= 12 && steps.iter().any(|d| *d > 0.8)
        })
        .await;
    h.stop().await;
    let requests = h.ap.snapshot().param_requests;
    assert_eq!(
        requests,
        vec!["WPNAV_SPEED".to_string()],
        "asked once, answered"
    );
    let steps: Vec<f64> =
        h.ap.rec
            .setpoints_with_vehicle()
            .iter()
            .map(|(_, sp, vehicle)| {
                (f64::from(sp[0]) - vehicle[0]).hypot(f64::from(sp[1]) - vehicle[1])
            })
            .collect();
    assert!(steps.len() >= 5, "{steps:?}");
    let max = steps.iter().cloned().fold(0.0, f64::max);
    // Capped: 2.5 m/s x 0.5 s = 1.25 m (uncapped it would be 5 m/s x 0.5 s = 2.5 m); the
    // position the step starts from is up to one telemetry period (50 ms at 5 m/s) old.
    eprintln!("largest step {max:.2} m");
    assert!(
        max > 0.8 && max <= 2.5 * frame_period_s + 0.3,
        "a setpoint {max:.2} m from the vehicle with a 2.5 m/s limit"
    );
    let intervals: Vec<f32> =
        h.ap.rec
            .commands_of(command::SET_MESSAGE_INTERVAL)
            .iter()
            .map(|(_, d)| d.param1)
            .collect();
    assert!(!intervals.contains(&285.0), "{intervals:?}");
    for id in [1.0, 245.0, 281.0] {
        assert!(
            intervals.contains(&id),
            "no interval for {id}: {intervals:?}"
        );
    }
}

/// A GCS takes primary gimbal control (GIMBAL_MANAGER_STATUS names it): the service stops its
/// gimbal commands at once, says so in its status and a STATUSTEXT, and keeps searching; when
/// the GCS releases control (primary back to nobody) the service takes it again and resumes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gimbal_control_taken_by_a_gcs_is_noticed_yielded_and_retaken_when_released() {
    use radiovis::mavlink::types::Source;
    use radiovis::service::GimbalControl;
    let _timer = timer("gimbal control");
    let ap = ApOptions {
        manager_status: true,
        ..ApOptions::ardupilot_flying()
    };
    let mut h = Harness::builder().autopilot(ap).start().await;
    h.wait_status(6.0, "gimbal control ours", |s| {
        s.gimbal_control == GimbalControl::InControl
    })
    .await;
    h.ap.rec.wait_gimbal_sets(3.0, 3, Instant::now()).await;
    let t_taken = Instant::now();
    h.ap.with(|s| s.gimbal_owner = Some((255, 190)));
    h.wait_status(2.5, "gimbal control taken", |s| {
        s.gimbal_control
            == GimbalControl::TakenBy(Source {
                system: 255,
                component: 190,
            })
    })
    .await;
    let t_noticed = Instant::now();
    h.observe(1.0).await;
    let frames_while_taken = h.status().frames;
    h.wait_status(3.0, "the search goes on", |s| {
        s.frames > frames_while_taken + 5
    })
    .await;
    assert_eq!(h.status().phase, Phase::Engaged);
    let t_released = Instant::now();
    h.ap.with(|s| s.gimbal_owner = None);
    h.wait_status(4.0, "gimbal control retaken", |s| {
        s.gimbal_control == GimbalControl::InControl
    })
    .await;
    h.ap.rec.wait_gimbal_sets(3.0, 1, t_released).await;
    h.stop().await;
    let rec = &h.ap.rec;
    let during = offsets_between(&rec.gimbal_sets(), t_noticed, t_released);
    assert!(
        during.iter().all(|d| *d < 0.05),
        "gimbal commands while another component held control: {during:?}"
    );
    rec.assert_text_after("radiovis: gimbal taken by 255/190", t_taken);
    let retakes = rec
        .commands_of(command::DO_GIMBAL_MANAGER_CONFIGURE)
        .iter()
        .filter(|(t, d)| *t > t_released && d.param1 == 1.0 && d.param2 == 191.0)
        .count();
    assert!(
        retakes >= 1,
        "no DO_GIMBAL_MANAGER_CONFIGURE after the release"
    );
    assert!(
        rec.gimbal_sets().iter().any(|(t, _)| *t > t_released),
        "gimbal commands resumed"
    );
}

/// Consecutive GIMBAL_MANAGER_SET_ATTITUDE commands never differ by more than the gimbal rate
/// limit allows between them (mission.max_gimbal_rate_rps / gimbal_rate_hz, plus timing
/// jitter), even when the controller's pose jumps at a frame.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gimbal_commands_ramp_at_the_rate_limit() {
    let _timer = timer("gimbal ramp");
    let mut h = Harness::builder()
        .config(|c| c.mission.max_gimbal_rate_rps = 0.5)
        .start_engaged()
        .await;
    // 4 s of commands at gimbal_rate_hz (10 Hz).
    h.ap.rec.wait_gimbal_sets(8.0, 40, h.started).await;
    h.stop().await;
    let sets = h.ap.rec.gimbal_sets();
    assert!(sets.len() >= 20, "{} gimbal commands", sets.len());
    // Per axis of the pitch/yaw gimbal (yaw only where the axis is off nadir).
    let yaw_pitch = |q: [f32; 4]| {
        let axis = unit_q(q) * nalgebra::Vector3::x();
        let yaw = (axis.x.hypot(axis.y) > 1e-3).then(|| axis.y.atan2(axis.x));
        (yaw, -axis.z.clamp(-1.0, 1.0).asin())
    };
    // The service limits each step by the time between its commands in its own clock; the
    // fake sees arrival times, which delivery jitter stretches or squeezes. Over every run of
    // WINDOW steps (about half a second), the gimbal may turn by the limit times the time
    // between the run's first and last arrival, plus JITTER_S for the delays at its ends.
    const WINDOW: usize = 5;
    const JITTER_S: f64 = 0.2;
    let rate = 0.5;
    let steps: Vec<(f64, f64, f64)> = sets
        .windows(2)
        .map(|w| {
            let ((t0, a), (t1, b)) = (&w[0], &w[1]);
            let ((ya, pa), (yb, pb)) = (yaw_pitch(a.q), yaw_pitch(b.q));
            let yaw = match (ya, yb) {
                (Some(ya), Some(yb)) => ((yb - ya + std::f64::consts::PI)
                    .rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI)
                    .abs(),
                _ => 0.0,
            };
            (secs(*t0, *t1), (pb - pa).abs(), yaw)
        })
        .collect();
    let moved: f64 = steps.iter().map(|s| s.1).sum();
    let mut worst: (f64, f64) = (0.0, 0.0);
    for w in steps.windows(WINDOW) {
        let span: f64 = w.iter().map(|s| s.0).sum();
        let allowed = rate * (span + JITTER_S) + 1e-3;
        let pitch: f64 = w.iter().map(|s| s.1).sum();
        let yaw: f64 = w.iter().map(|s| s.2).sum();
        worst = (worst.0.max(pitch / allowed), worst.1.max(yaw / allowed));
    }
    eprintln!(
        "gimbal: turns up to {:.2} (pitch) and {:.2} (yaw) of the allowed, moved {moved:.3} rad",
        worst.0, worst.1
    );
    assert!(moved > 0.05, "the gimbal was never moved");
    assert!(
        worst.0 <= 1.0 && worst.1 <= 1.0,
        "gimbal turns up to {:.2} (pitch) and {:.2} (yaw) times what a 0.5 rad/s limit allows",
        worst.0,
        worst.1
    );
}

/// PX4, stopping while engaged in OFFBOARD: the service streams the hold setpoint (PX4 would
/// fail over from OFFBOARD without it) and asks for AUTO.LOITER until the HEARTBEAT reports
/// it; with `on_stop = setpoint` it sends one hold setpoint and no mode change.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn px4_stop_hands_over_to_hold_or_leaves_a_setpoint_as_configured() {
    use radiovis::config::StopAction;
    let _timer = timer("px4 stop");
    for action in [StopAction::HoldMode, StopAction::Setpoint] {
        let mut h = Harness::builder()
            .config(|c| c.autopilot.on_stop = action)
            .autopilot(ApOptions {
                firmware: AutopilotKind::Px4,
                custom_mode: px4::OFFBOARD_MODE,
                ..ApOptions::ardupilot_flying()
            })
            .start_tracking()
            .await;
        let (t_stop, _) = h.stop().await;
        h.sync().await;
        let modes: Vec<(f32, f32, f32)> =
            h.ap.rec
                .commands_of(command::DO_SET_MODE)
                .iter()
                .filter(|(t, _)| *t >= t_stop)
                .map(|(_, d)| (d.param1, d.param2, d.param3))
                .collect();
        let holds =
            h.ap.rec
                .setpoints()
                .iter()
                .filter(|(t, _)| *t >= t_stop)
                .count();
        match action {
            StopAction::HoldMode => {
                assert_eq!(modes, vec![(1.0, 4.0, 3.0)], "AUTO.LOITER");
                assert_eq!(h.ap.snapshot().custom_mode, (4 << 16) | (3 << 24));
                assert!(holds >= 1, "hold setpoints while switching");
            }
            StopAction::Setpoint => {
                assert!(modes.is_empty(), "{modes:?}");
                // The hold, and at most one stream setpoint already on its way.
                assert!((1..=2).contains(&holds), "{holds} setpoints after the stop");
            }
        }
    }
}

/// Re-engaging after the pilot flew the vehicle elsewhere (LOITER, 40 m away, back to GUIDED):
/// the first setpoint is where the vehicle is now, not the controller's pose from before.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn re_engaging_starts_from_the_vehicles_pose_not_a_stale_one() {
    let _timer = timer("re-engage pose");
    let mut h = Harness::builder()
        .frame_period_s(0.5)
        .config(|c| c.sensors.camera_timeout_s = 5.0)
        .start_engaged()
        .await;
    // The controller has a pose of its own to go stale.
    let engaged = h.status().frames;
    h.wait_status(3.0, "two frames stepped", |s| s.frames >= engaged + 2)
        .await;
    h.ap.set_mode(ardupilot::LOITER);
    h.wait_phase(1.5, Phase::Standby).await;
    let t_moved = Instant::now();
    h.ap.with(|s| {
        s.position_ned_m = [40.0, -30.0, -10.0];
        s.target_ned_m = None;
    });
    // The service has the new position before the pilot switches back: a jump is believed
    // after RESTART_STRIKES consistent samples; twice as many are sent.
    let samples = 2 * STRIKES as usize;
    h.ap.wait_sent(
        2.0,
        "the new position sent",
        samples,
        t_moved,
        |_, m| matches!(m, Msg::Std(apm::MavMessage::LOCAL_POSITION_NED(d)) if d.x == 40.0),
    )
    .await;
    let t_back = Instant::now();
    h.ap.set_mode(ardupilot::GUIDED);
    h.wait_phase(1.5, Phase::Engaged).await;
    h.ap.rec.wait_setpoints(2.0, 1, t_back).await;
    h.stop().await;
    let first =
        h.ap.rec
            .setpoints()
            .into_iter()
            .find(|(t, _)| *t > t_back)
            .map(|(_, d)| d)
            .expect("a setpoint after the re-engage");
    let d = (f64::from(first.x) - 40.0).hypot(f64::from(first.y) + 30.0);
    assert!(
        d < 3.0,
        "first setpoint after the re-engage {:?} is {d:.1} m from the vehicle",
        [first.x, first.y]
    );
}

/// Sensor failsafe: with neither camera frames nor RSSI for `data_timeout_s` the service stops
/// stepping (no RF-only steps without new RF data), holds the vehicle where it is, tells the
/// GCS, and resumes when data returns.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sensor_silence_holds_position_and_resumes_when_data_returns() {
    let _timer = timer("sensor failsafe");
    let mut h = Harness::builder()
        .config(|c| c.sensors.data_timeout_s = 1.0)
        .start()
        .await;
    h.wait_engaged_frames(3).await;
    let t0 = Instant::now();
    h.sensors.set_detections(false);
    h.sensors.set_rssi(false);
    let silent = h.status();
    let held = h.wait_status(3.0, "sensor hold", |s| s.sensor_hold).await;
    let t_hold = Instant::now();
    // Holding: the hold setpoint streams (4 Hz), and no step is run meanwhile.
    h.ap.rec.wait_setpoints(3.0, 4, t_hold).await;
    let still = h.status();
    let t_resume = Instant::now();
    h.sensors.set_detections(true);
    h.sensors.set_rssi(true);
    h.wait_status(2.0, "resumed", |s| {
        !s.sensor_hold && s.frames > still.frames
    })
    .await;
    // The status says "resumed" as the core queues the notice; the STATUSTEXT itself may
    // still be on its way through the link task and the socket.
    h.ap.rec.wait_text(2.0, "sensor data back", t_hold).await;
    h.stop().await;

    let onset = secs(t0, t_hold);
    assert!(
        (0.9..2.5).contains(&onset),
        "hold began {onset:.2} s after the sensors went silent"
    );
    // At most the RSSI already in flight when the sensors went silent is stepped on.
    assert!(
        held.rf_only_steps <= silent.rf_only_steps + 1,
        "{} RF-only steps without new RSSI",
        held.rf_only_steps - silent.rf_only_steps
    );
    assert_eq!(
        (still.frames, still.rf_only_steps),
        (held.frames, held.rf_only_steps),
        "no steps while holding"
    );
    let during: Vec<(f32, f32)> =
        h.ap.rec
            .setpoints()
            .iter()
            .filter(|(t, _)| *t > t_hold && *t < t_resume)
            .map(|(_, d)| (d.x, d.y))
            .collect();
    assert!(during.len() >= 2, "setpoints kept streaming while holding");
    assert!(
        during.windows(2).all(|w| w[0] == w[1]),
        "the hold setpoint moved: {during:?}"
    );
    h.ap.rec.assert_text_after("no sensor data", t0);
}
