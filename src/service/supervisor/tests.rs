use super::*;
use crate::mavlink::types::Source;
use nalgebra::Vector3;

const AP: Source = Source {
    system: 1,
    component: 1,
};
const S: u64 = 1_000_000;

fn cfg(kind: AutopilotChoice, auto_start: bool) -> SupervisorConfig {
    SupervisorConfig {
        kind,
        auto_start,
        link_timeout_us: 2 * S,
        command_timeout_us: S,
        command_attempts: 3,
        altitude_m: 10.0,
        on_energy_exhausted: EnergyAction::Hold,
    }
}

fn hb(autopilot: AutopilotKind, custom_mode: u32, armed: bool) -> Event {
    Event::Heartbeat {
        src: AP,
        autopilot,
        mav_type: 2,
        custom_mode,
        armed,
        system_status: 4,
    }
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
    let mut s = Supervisor::new(cfg(AutopilotChoice::Auto, false));
    assert_eq!(s.phase(), Phase::WaitingForAutopilot);
    s.on_event(&hb(AutopilotKind::ArduPilot, 5, true), 0, true); // LOITER, armed
    assert_eq!(s.phase(), Phase::Standby);
    s.on_event(
        &hb(AutopilotKind::ArduPilot, ardupilot::GUIDED, true),
        10,
        true,
    );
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
    s.on_event(
        &hb(AutopilotKind::ArduPilot, ardupilot::GUIDED, true),
        40,
        true,
    );
    assert!(s.tracking());
}

#[test]
fn ardupilot_auto_start_sets_guided_arms_retries_and_takes_off() {
    let mut s = Supervisor::new(cfg(AutopilotChoice::Auto, true));
    s.on_event(&hb(AutopilotKind::ArduPilot, 0, false), 0, true);
    s.on_event(&pos(0.0), 1, true);
    assert_eq!(s.phase(), Phase::Starting);
    let c = sent(&s.on_tick(2));
    assert_eq!(
        c,
        vec![Command::SetMode {
            autopilot: AutopilotKind::ArduPilot,
            custom_mode: 4
        }]
    );
    s.on_event(&ack(176, 0), 3, true);
    assert!(
        sent(&s.on_tick(3)).is_empty(),
        "arms only once the vehicle reports GUIDED"
    );
    s.on_event(
        &hb(AutopilotKind::ArduPilot, ardupilot::GUIDED, false),
        3,
        true,
    );
    assert_eq!(sent(&s.on_tick(4)), vec![Command::Arm { arm: true }]);
    // Denied ("Need Position Estimate"): retried after the timeout.
    s.on_event(&ack(400, 4), 5, true);
    assert!(sent(&s.on_tick(S / 2)).is_empty());
    assert_eq!(sent(&s.on_tick(4 + S)), vec![Command::Arm { arm: true }]);
    s.on_event(&ack(400, 0), 4 + S + 1, true);
    s.on_event(
        &hb(AutopilotKind::ArduPilot, ardupilot::GUIDED, true),
        4 + S + 2,
        true,
    );
    assert_eq!(
        sent(&s.on_tick(4 + S + 3)),
        vec![Command::Takeoff { altitude_m: 10.0 }]
    );
    s.on_event(&ack(22, 0), 4 + S + 4, true);
    s.on_event(&pos(-5.0), 4 + S + 5, true);
    s.on_tick(4 + S + 6);
    assert_eq!(s.phase(), Phase::Starting, "still climbing");
    s.on_event(&pos(-8.5), 4 + S + 7, true);
    s.on_tick(4 + S + 8);
    assert!(s.tracking());
}

#[test]
fn commands_give_up_after_the_configured_attempts() {
    let mut s = Supervisor::new(cfg(AutopilotChoice::Ardupilot, true));
    s.on_event(&hb(AutopilotKind::Other, 0, false), 0, true);
    s.on_event(&pos(0.0), 0, true);
    let mut sends = 0;
    let mut failed = false;
    for k in 0..10u64 {
        // Keep the link alive.
        s.on_event(&pos(0.0), k * S, true);
        for a in s.on_tick(k * S + 1) {
            match a {
                Action::Send(_) => sends += 1,
                Action::CommandFailed { command: 176, .. } => failed = true,
                _ => {}
            }
        }
    }
    assert_eq!(sends, 3);
    assert!(failed);
    assert_eq!(s.phase(), Phase::Standby);
}

#[test]
fn px4_primes_setpoints_before_offboard() {
    let mut s = Supervisor::new(cfg(AutopilotChoice::Auto, true));
    s.on_event(&hb(AutopilotKind::Px4, 1 << 16, false), 0, true);
    s.on_event(&pos(0.0), 0, true);
    assert!(s.holding(), "stream setpoints while priming");
    assert!(sent(&s.on_tick(1)).is_empty(), "priming starts");
    assert!(sent(&s.on_tick(S / 2)).is_empty());
    assert_eq!(
        sent(&s.on_tick(S + 1)),
        vec![Command::SetMode {
            autopilot: AutopilotKind::Px4,
            custom_mode: px4::OFFBOARD_MODE
        }]
    );
    s.on_event(&ack(176, 0), S + 2, true);
    s.on_event(
        &hb(AutopilotKind::Px4, px4::OFFBOARD_MODE, false),
        S + 3,
        true,
    );
    assert_eq!(sent(&s.on_tick(S + 4)), vec![Command::Arm { arm: true }]);
    s.on_event(&ack(400, 0), S + 5, true);
    // Accepted, not yet armed: still starting (no "standby" in between); no armed HEARTBEAT
    // within a command timeout: ARM again.
    assert!(sent(&s.on_tick(S + 5)).is_empty());
    assert_eq!(s.phase(), Phase::Starting);
    assert_eq!(
        sent(&s.on_tick(S + 5 + 2 * S)),
        vec![Command::Arm { arm: true }]
    );
    s.on_event(&ack(400, 0), 3 * S + 6, true);
    s.on_event(
        &hb(AutopilotKind::Px4, px4::OFFBOARD_MODE, true),
        3 * S + 7,
        true,
    );
    assert!(s.tracking(), "PX4 climbs by setpoints");
}

#[test]
fn link_loss_stops_commanding_until_a_fresh_heartbeat() {
    let mut s = Supervisor::new(cfg(AutopilotChoice::Auto, false));
    s.on_event(
        &hb(AutopilotKind::ArduPilot, ardupilot::GUIDED, true),
        0,
        true,
    );
    s.on_event(&pos(-10.0), 0, true);
    assert!(s.tracking());
    s.on_tick(2 * S + 1);
    assert_eq!(s.phase(), Phase::LinkLost);
    assert!(!s.tracking());
    s.on_event(&pos(-10.0), 3 * S, true);
    assert_eq!(s.phase(), Phase::Recheck, "telemetry alone does not resume");
    // The heartbeat says the pilot switched to LOITER meanwhile: stay out.
    s.on_event(&hb(AutopilotKind::ArduPilot, 5, true), 3 * S + 1, true);
    assert_eq!(s.phase(), Phase::Standby);
    s.on_event(
        &hb(AutopilotKind::ArduPilot, ardupilot::GUIDED, true),
        3 * S + 2,
        true,
    );
    assert!(s.tracking());
}

#[test]
fn reboot_and_energy() {
    let mut s = Supervisor::new(cfg(AutopilotChoice::Auto, false));
    s.on_event(
        &hb(AutopilotKind::ArduPilot, ardupilot::GUIDED, true),
        0,
        true,
    );
    s.on_event(&pos(-10.0), 0, true);
    assert!(s.tracking());
    s.energy_exhausted();
    s.on_tick(1);
    assert_eq!(s.phase(), Phase::Exhausted);
    assert!(s.holding() && !s.tracking());
    let mut r = Supervisor::new(cfg(AutopilotChoice::Auto, false));
    r.on_event(
        &hb(AutopilotKind::ArduPilot, ardupilot::GUIDED, true),
        0,
        true,
    );
    r.on_event(&pos(-10.0), 0, true);
    r.autopilot_rebooted();
    r.on_tick(1);
    assert!(!r.tracking());
}
