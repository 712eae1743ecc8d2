use super::*;
use crate::mavlink::types::{LandedState, Source};
use nalgebra::Vector3;

const AP: Source = Source::new(1, 1);
const S: u64 = 1_000_000;
/// `kind = "auto"`: the kind comes from HEARTBEAT.autopilot.
const AUTO: Option<AutopilotKind> = None;

fn cfg(kind: Option<AutopilotKind>, auto_start: bool) -> SupervisorConfig {
    SupervisorConfig {
        kind,
        auto_start,
        link_timeout_us: 2 * S,
        command_timeout_us: S,
        command_attempts: 3,
        altitude_m: 10.0,
        altitude_tolerance_m: 1.0,
        ready_timeout_us: 300 * S,
        on_energy_exhausted: EnergyAction::Hold,
    }
}

fn landed(state: LandedState) -> Event {
    Event::ExtendedState {
        src: AP,
        landed: state,
    }
}

fn prearm(ok: bool) -> Event {
    Event::SysStatus {
        src: AP,
        prearm_ok: Some(ok),
    }
}

fn hb(autopilot: impl Into<Option<AutopilotKind>>, custom_mode: u32, armed: bool) -> Event {
    Event::Heartbeat {
        src: AP,
        autopilot: autopilot.into(),
        mav_type: 2,
        custom_mode,
        armed,
        system_status: 4,
    }
}

/// An ArduPilot HEARTBEAT in GUIDED.
fn guided(armed: bool) -> Event {
    hb(AutopilotKind::ArduPilot, ardupilot::GUIDED, armed)
}

/// A supervisor (auto kind, no auto start) tracking an armed ArduPilot in GUIDED at 10 m.
fn tracking_ardupilot() -> Supervisor {
    let mut s = Supervisor::new(cfg(AUTO, false));
    s.on_event(&guided(true), 0, true);
    s.on_event(&pos(-10.0), 0, true);
    assert!(s.tracking());
    s
}

fn pos(z: f64) -> Event {
    Event::LocalPosition {
        src: AP,
        time_boot_ms: 0,
        position_ned_m: Vector3::new(0.0, 0.0, z),
        velocity_ned_mps: Vector3::zeros(),
    }
}

fn ack(command: u16, result: u8) -> Event {
    Event::CommandAck {
        src: AP,
        command,
        result,
    }
}

/// Second `k` with the link kept alive: a position at `k` s, then the tick just after it,
/// whose actions are returned.
fn tick_second_with_live_link(s: &mut Supervisor, k: u64) -> Vec<Action> {
    s.on_event(&pos(0.0), k * S, true);
    s.on_tick(k * S + 1)
}

fn sent(actions: &[Action]) -> Vec<Command> {
    actions
        .iter()
        .filter_map(|a| match a {
            Action::Send(c) => Some(c.clone()),
            _ => None,
        })
        .collect()
}

#[test]
fn engages_only_armed_in_guided_with_a_position() {
    let mut s = Supervisor::new(cfg(AUTO, false));
    assert_eq!(s.phase(), Phase::WaitingForAutopilot);
    s.on_event(&hb(AutopilotKind::ArduPilot, 5, true), 0, true); // LOITER, armed
    assert_eq!(s.phase(), Phase::Standby);
    s.on_event(&guided(true), 10, true);
    assert_eq!(s.phase(), Phase::Standby, "no position yet");
    s.on_event(&pos(-10.0), 20, true);
    assert!(s.tracking());
    // A pilot's mode change wins at once.
    let a = s.on_event(&hb(AutopilotKind::ArduPilot, 5, true), 30, true);
    assert!(!s.tracking());
    assert!(a.contains(&Action::PhaseChanged {
        from: Phase::Engaged,
        to: Phase::Standby
    }));
    // Back in GUIDED: resume.
    s.on_event(&guided(true), 40, true);
    assert!(s.tracking());
}

#[test]
fn ardupilot_auto_start_waits_for_readiness_then_guided_arm_takeoff_climb() {
    let mut c = cfg(AUTO, true);
    c.link_timeout_us = 100 * S; // this test sends only what matters
    let mut s = Supervisor::new(c);
    s.on_event(&hb(AutopilotKind::ArduPilot, 0, false), 0, true);
    s.on_event(&pos(0.0), 1, true);
    s.on_event(&landed(LandedState::OnGround), 1, true);
    s.on_event(&prearm(false), 2, true);
    assert_eq!(s.phase(), Phase::Starting);
    assert!(sent(&s.on_tick(10 * S)).is_empty(), "pre-arm checks fail");
    s.on_event(&prearm(true), 10 * S + 1, true);
    let t = 10 * S + 2;
    let c = sent(&s.on_tick(t));
    assert_eq!(
        c,
        vec![Command::SetMode {
            autopilot: AutopilotKind::ArduPilot,
            custom_mode: 4
        }]
    );
    s.on_event(&ack(176, 0), t + 1, true);
    assert!(
        sent(&s.on_tick(t + 1)).is_empty(),
        "arms only once the vehicle reports GUIDED"
    );
    s.on_event(&guided(false), t + 2, true);
    assert_eq!(sent(&s.on_tick(t + 3)), vec![Command::Arm { arm: true }]);
    // Denied ("Need Position Estimate"): retried after the timeout.
    s.on_event(&ack(400, 4), t + 4, true);
    assert!(sent(&s.on_tick(t + S / 2)).is_empty());
    assert_eq!(
        sent(&s.on_tick(t + 3 + S)),
        vec![Command::Arm { arm: true }]
    );
    let t = t + 3 + S;
    s.on_event(&ack(400, 0), t + 1, true);
    s.on_event(&guided(true), t + 2, true);
    assert!(
        !s.holding() && !s.climbing() && !s.tracking(),
        "armed on the ground"
    );
    assert_eq!(
        sent(&s.on_tick(t + 3)),
        vec![Command::Takeoff { altitude_m: 10.0 }]
    );
    s.on_event(&ack(22, 0), t + 4, true);
    s.on_event(&landed(LandedState::Takeoff), t + 5, true);
    s.on_event(&pos(-5.0), t + 5, true);
    s.on_tick(t + 6);
    assert_eq!(s.phase(), Phase::Starting, "still climbing");
    assert!(
        !s.climbing(),
        "ArduPilot's own take-off climbs: nothing streamed"
    );
    s.on_event(&pos(-8.5), t + 7, true);
    s.on_tick(t + 8);
    assert_eq!(s.phase(), Phase::Starting, "below the tolerance");
    s.on_event(&pos(-9.2), t + 9, true);
    s.on_tick(t + 10);
    assert!(s.tracking());
    assert!(s.search_started());
}

#[test]
fn arming_refused_after_readiness_keeps_trying_until_the_ready_timeout() {
    let mut c = cfg(AUTO, true);
    c.ready_timeout_us = 60 * S;
    let mut s = Supervisor::new(c);
    s.on_event(&guided(false), 0, true);
    s.on_event(&pos(0.0), 0, true);
    s.on_event(&prearm(true), 0, true);
    let mut arms = 0;
    let mut failed = false;
    for k in 0..80u64 {
        for a in tick_second_with_live_link(&mut s, k) {
            match a {
                Action::Send(Command::Arm { .. }) => {
                    arms += 1;
                    s.on_event(&ack(400, 4), k * S + 2, true);
                }
                Action::CommandFailed { command: 400, .. } => failed = true,
                _ => {}
            }
        }
    }
    // One attempt a second until the timeout, then the configured 3 more, then give up.
    assert!((55..=66).contains(&arms), "{arms}");
    assert!(failed);
}

#[test]
fn auto_start_ignores_mode_changes_while_the_autopilot_boots() {
    // ArduPilot switches to STABILIZE as it finishes booting; auto start has not set a mode
    // yet (waiting for readiness), so the change is not a pilot's.
    let mut s = Supervisor::new(cfg(AUTO, true));
    let booting = Event::Heartbeat {
        src: AP,
        autopilot: Some(AutopilotKind::ArduPilot),
        mav_type: 2,
        custom_mode: ardupilot::GUIDED,
        armed: false,
        system_status: 1, // MAV_STATE_BOOT
    };
    s.on_event(&booting, 0, true);
    s.on_event(&pos(0.0), 0, true);
    s.on_event(&prearm(true), 0, true);
    assert!(sent(&s.on_tick(S)).is_empty(), "booting");
    s.on_event(
        &hb(AutopilotKind::ArduPilot, ardupilot::STABILIZE, false),
        2 * S,
        true,
    );
    assert_eq!(
        s.phase(),
        Phase::Starting,
        "the boot-time STABILIZE is not an override"
    );
    let c = sent(&s.on_tick(2 * S + 1));
    assert_eq!(
        c,
        vec![Command::SetMode {
            autopilot: AutopilotKind::ArduPilot,
            custom_mode: ardupilot::GUIDED
        }]
    );
}

#[test]
fn nothing_is_streamed_to_a_landed_vehicle_and_the_search_starts_at_altitude() {
    let mut s = Supervisor::new(cfg(AUTO, false));
    s.on_event(&guided(true), 0, true);
    s.on_event(&landed(LandedState::OnGround), 0, true);
    s.on_event(&pos(-0.05), 0, true);
    assert_eq!(s.phase(), Phase::AwaitingTakeoff);
    assert!(!s.tracking() && !s.holding() && !s.climbing());
    // Lifting off in the operator's take-off: airborne, below the search altitude.
    s.on_event(&landed(LandedState::Takeoff), S, true);
    s.on_event(&pos(-2.0), S, true);
    assert_eq!(s.phase(), Phase::Climbing);
    assert!(s.climbing() && !s.tracking() && !s.search_started());
    s.on_event(&landed(LandedState::InAir), 5 * S, true);
    s.on_event(&pos(-9.5), 5 * S, true);
    assert!(s.tracking() && s.search_started());
    // A dip below the tolerance in flight does not stop the search.
    s.on_event(&pos(-8.0), 6 * S, true);
    assert!(s.tracking());
    // Landed again: nothing.
    s.on_event(&landed(LandedState::OnGround), 7 * S, true);
    s.on_event(&pos(0.0), 7 * S, true);
    assert_eq!(s.phase(), Phase::AwaitingTakeoff);
    // Without EXTENDED_SYS_STATE the altitude decides.
    let mut u = Supervisor::new(cfg(AUTO, false));
    u.on_event(&guided(true), 0, true);
    u.on_event(&pos(-0.5), 0, true);
    assert_eq!(u.phase(), Phase::AwaitingTakeoff);
    u.on_event(&pos(-3.0), 1, true);
    assert_eq!(u.phase(), Phase::Climbing);
}

#[test]
fn commands_give_up_after_the_configured_attempts() {
    let mut s = Supervisor::new(cfg(Some(AutopilotKind::ArduPilot), true));
    s.on_event(&hb(None, 0, false), 0, true);
    s.on_event(&pos(0.0), 0, true);
    let mut sends = 0;
    let mut failed = false;
    for k in 0..12u64 {
        for a in tick_second_with_live_link(&mut s, k) {
            match a {
                Action::Send(_) => sends += 1,
                Action::CommandFailed { command: 176, .. } => failed = true,
                _ => {}
            }
        }
    }
    assert_eq!(sends, 3, "no SYS_STATUS: ready after 5 s, then 3 attempts");
    assert!(failed);
    assert_eq!(s.phase(), Phase::Standby);
}

#[test]
fn px4_auto_start_takes_off_then_primes_setpoints_and_switches_to_offboard() {
    let loiter = px4::mode(px4::AUTO, px4::SUB_LOITER);
    let takeoff = px4::mode(px4::AUTO, px4::SUB_TAKEOFF);
    let mut c = cfg(AUTO, true);
    c.link_timeout_us = 100 * S; // this test sends only what matters
    let mut s = Supervisor::new(c);
    s.on_event(&hb(AutopilotKind::Px4, 1 << 16, false), 0, true);
    s.on_event(&pos(0.0), 0, true);
    s.on_event(&landed(LandedState::OnGround), 0, true);
    s.on_event(&prearm(true), 0, true);
    assert!(!s.holding(), "no setpoints for a landed, disarmed vehicle");
    assert_eq!(
        sent(&s.on_tick(1)),
        vec![Command::SetMode {
            autopilot: AutopilotKind::Px4,
            custom_mode: loiter
        }]
    );
    s.on_event(&ack(176, 0), 2, true);
    s.on_event(&hb(AutopilotKind::Px4, loiter, false), 3, true);
    assert_eq!(sent(&s.on_tick(4)), vec![Command::Arm { arm: true }]);
    s.on_event(&ack(400, 0), 5, true);
    // Accepted, not yet armed: still starting; no armed HEARTBEAT within a command timeout:
    // ARM again.
    assert!(sent(&s.on_tick(5)).is_empty());
    assert_eq!(s.phase(), Phase::Starting);
    assert_eq!(
        sent(&s.on_tick(5 + 2 * S)),
        vec![Command::Arm { arm: true }]
    );
    s.on_event(&ack(400, 0), 2 * S + 6, true);
    s.on_event(&hb(AutopilotKind::Px4, loiter, true), 2 * S + 7, true);
    assert!(!s.holding(), "armed on the ground: still nothing");
    let c = sent(&s.on_tick(2 * S + 8));
    assert!(
        matches!(&c[..], [Command::Takeoff { altitude_m }] if altitude_m.is_nan()),
        "{c:?}"
    );
    s.on_event(&ack(22, 0), 2 * S + 9, true);
    s.on_event(&hb(AutopilotKind::Px4, takeoff, true), 2 * S + 10, true);
    s.on_event(&landed(LandedState::Takeoff), 3 * S, true);
    s.on_event(&pos(-1.5), 3 * S, true);
    s.on_tick(3 * S + 1);
    assert!(!s.holding(), "PX4 climbs by itself in AUTO.TAKEOFF");
    // Take-off done (MIS_TAKEOFF_ALT 2.5 m), AUTO.LOITER: prime, then OFFBOARD.
    s.on_event(&landed(LandedState::InAir), 6 * S, true);
    s.on_event(&pos(-2.5), 6 * S, true);
    s.on_event(&hb(AutopilotKind::Px4, loiter, true), 6 * S, true);
    assert!(sent(&s.on_tick(6 * S + 1)).is_empty(), "priming starts");
    assert!(s.holding());
    assert_eq!(
        sent(&s.on_tick(7 * S + 2)),
        vec![Command::SetMode {
            autopilot: AutopilotKind::Px4,
            custom_mode: px4::OFFBOARD_MODE
        }]
    );
    let a = s.on_event(&ack(176, 0), 7 * S + 3, true);
    assert!(
        a.is_empty(),
        "accepted, not yet reported: no phase change ({a:?})"
    );
    assert_eq!(s.phase(), Phase::Starting);
    s.on_event(
        &hb(AutopilotKind::Px4, px4::OFFBOARD_MODE, true),
        7 * S + 4,
        true,
    );
    assert!(s.climbing(), "OFFBOARD below the search altitude: climb");
    s.on_event(&pos(-9.5), 12 * S, true);
    assert!(s.tracking());
}

#[test]
fn px4_operator_flow_holds_only_in_the_air() {
    let mut s = Supervisor::new(cfg(AUTO, false));
    s.on_event(&hb(AutopilotKind::Px4, px4::OFFBOARD_MODE, false), 0, true);
    s.on_event(&landed(LandedState::OnGround), 0, true);
    s.on_event(&pos(0.0), 0, true);
    assert!(
        !s.holding(),
        "OFFBOARD while disarmed after landing: nothing streamed"
    );
    let posctl = px4::mode(px4::POSCTL, 0);
    s.on_event(&hb(AutopilotKind::Px4, posctl, true), S, true);
    assert!(!s.holding(), "armed on the ground");
    s.on_event(&landed(LandedState::InAir), 2 * S, true);
    s.on_event(&pos(-10.0), 2 * S, true);
    assert!(
        s.holding(),
        "in the air: a hold stream lets the operator pick OFFBOARD"
    );
    s.on_event(
        &hb(AutopilotKind::Px4, px4::OFFBOARD_MODE, true),
        3 * S,
        true,
    );
    assert!(s.tracking());
}

#[test]
fn link_loss_stops_commanding_until_a_fresh_heartbeat() {
    let mut s = tracking_ardupilot();
    s.on_tick(2 * S + 1);
    assert_eq!(s.phase(), Phase::LinkLost);
    assert!(!s.tracking());
    s.on_event(&pos(-10.0), 3 * S, true);
    assert_eq!(s.phase(), Phase::Recheck, "telemetry alone does not resume");
    // The heartbeat says the pilot switched to LOITER meanwhile: stay out.
    s.on_event(&hb(AutopilotKind::ArduPilot, 5, true), 3 * S + 1, true);
    assert_eq!(s.phase(), Phase::Standby);
    s.on_event(&guided(true), 3 * S + 2, true);
    assert!(s.tracking());
}

#[test]
fn reboot_and_energy() {
    let mut s = tracking_ardupilot();
    s.energy_exhausted();
    s.on_tick(1);
    assert_eq!(s.phase(), Phase::Exhausted);
    assert!(s.holding() && !s.tracking());
    let mut r = tracking_ardupilot();
    r.autopilot_rebooted();
    r.on_tick(1);
    assert!(!r.tracking());
}

#[test]
fn every_phase_notice_fits_in_one_statustext() {
    for phase in [
        Phase::WaitingForAutopilot,
        Phase::LinkLost,
        Phase::Recheck,
        Phase::Starting,
        Phase::Standby,
        Phase::AwaitingTakeoff,
        Phase::Climbing,
        Phase::Engaged,
        Phase::Exhausted,
    ] {
        let text = format!("radiovis: {}", phase.name());
        assert!(text.len() <= 50, "{text:?} is cut at 50 bytes");
    }
}
