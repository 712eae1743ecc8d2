//! The autopilot state machine: when the service may command, and what it must say to get
//! there (auto start), with acks checked, retries, timeouts and failsafes. Pure: the caller
//! passes service time in microseconds and sends the [`Action`]s it returns.

use crate::config::{AutopilotChoice, EnergyAction};
use crate::mavlink::types::{AutopilotKind, Command, Event};

use crate::mavlink::consts::{ardupilot, command, px4, result};

/// Where the service stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// No HEARTBEAT from the autopilot yet.
    WaitingForAutopilot,
    /// The autopilot link is silent: nothing is commanded.
    LinkLost,
    /// The link is back; waiting for a fresh HEARTBEAT before commanding again.
    Recheck,
    /// Auto start in progress (mode, arm, takeoff).
    Starting,
    /// Not armed or not in the guided/offboard mode: nothing is commanded.
    Standby,
    /// Armed, in the guided/offboard mode, position known: tracking.
    Engaged,
    /// Energy budget spent: holding (or returning to launch).
    Exhausted,
}

impl Phase {
    /// Name for STATUSTEXT and logs.
    pub fn name(self) -> &'static str {
        match self {
            Phase::WaitingForAutopilot => "waiting for autopilot",
            Phase::LinkLost => "autopilot link lost",
            Phase::Recheck => "link back, rechecking mode",
            Phase::Starting => "auto start",
            Phase::Standby => "standby",
            Phase::Engaged => "engaged",
            Phase::Exhausted => "energy exhausted",
        }
    }

    /// MAV_STATE for our HEARTBEAT.
    pub fn mav_state(self) -> u8 {
        match self {
            Phase::Engaged => 4,  // ACTIVE
            Phase::LinkLost => 5, // CRITICAL
            _ => 3,               // STANDBY
        }
    }
}

/// What to do now.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Send this command to the autopilot.
    Send(Command),
    /// The phase changed: announce it (STATUSTEXT, log).
    PhaseChanged {
        /// From.
        from: Phase,
        /// To.
        to: Phase,
    },
    /// A command failed after every attempt.
    CommandFailed {
        /// MAV_CMD.
        command: u16,
        /// Last MAV_RESULT (None: timed out).
        result: Option<u8>,
    },
}

#[derive(Debug, Clone, PartialEq)]
struct Pending {
    command: Command,
    id: u16,
    sent_us: u64,
    attempts: u32,
    last_result: Option<u8>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum StartStep {
    Prime,
    SetMode,
    Arm,
    /// PX4: the ARM command was accepted; wait for a HEARTBEAT that says armed.
    ArmConfirm,
    Takeoff,
    Climb,
    Done,
}

/// Parameters of the state machine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupervisorConfig {
    /// Configured firmware (or auto).
    pub kind: AutopilotChoice,
    /// Run the auto start sequence.
    pub auto_start: bool,
    /// Link failsafe timeout, us.
    pub link_timeout_us: u64,
    /// Ack timeout, us.
    pub command_timeout_us: u64,
    /// Attempts per command.
    pub command_attempts: u32,
    /// Search altitude, metres.
    pub altitude_m: f64,
    /// Energy action.
    pub on_energy_exhausted: EnergyAction,
}

/// The state machine.
#[derive(Debug, Clone)]
pub struct Supervisor {
    cfg: SupervisorConfig,
    phase: Phase,
    kind: Option<AutopilotKind>,
    custom_mode: u32,
    armed: bool,
    last_autopilot_us: Option<u64>,
    link_lost: bool,
    heard_heartbeat_since_loss: bool,
    position_known: bool,
    altitude_up_m: f64,
    pending: Option<Pending>,
    start: StartStep,
    prime_since_us: Option<u64>,
    arm_confirm_since_us: Option<u64>,
    yielded: bool,
    was_engaged: bool,
    energy_exhausted: bool,
    rtl_sent: bool,
}

impl Supervisor {
    /// A supervisor that has heard nothing yet.
    pub fn new(cfg: SupervisorConfig) -> Self {
        Self {
            cfg,
            phase: Phase::WaitingForAutopilot,
            kind: None,
            custom_mode: 0,
            armed: false,
            last_autopilot_us: None,
            link_lost: false,
            heard_heartbeat_since_loss: false,
            position_known: false,
            altitude_up_m: 0.0,
            pending: None,
            start: StartStep::Prime,
            prime_since_us: None,
            arm_confirm_since_us: None,
            yielded: false,
            was_engaged: false,
            energy_exhausted: false,
            rtl_sent: false,
        }
    }

    /// The current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// The autopilot family, once known.
    pub fn autopilot(&self) -> Option<AutopilotKind> {
        self.kind
    }

    /// Whether the vehicle is armed (as last reported).
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// Whether position setpoints and gimbal commands should be streamed for tracking.
    pub fn tracking(&self) -> bool {
        self.phase == Phase::Engaged
    }

    /// Whether hold setpoints should be streamed: PX4 needs a setpoint stream before it accepts
    /// OFFBOARD (auto start priming, or an operator about to switch), and an exhausted budget
    /// holds position in the guided mode.
    pub fn holding(&self) -> bool {
        match self.phase {
            Phase::Exhausted => {
                self.cfg.on_energy_exhausted == EnergyAction::Hold && self.in_guided_mode()
            }
            Phase::Standby | Phase::Starting => {
                self.kind == Some(AutopilotKind::Px4) && self.position_known
            }
            _ => false,
        }
    }

    fn guided_mode(&self) -> Option<u32> {
        match self.kind? {
            AutopilotKind::ArduPilot => Some(ardupilot::GUIDED),
            AutopilotKind::Px4 => Some(px4::OFFBOARD_MODE),
            AutopilotKind::Other => None,
        }
    }

    fn in_guided_mode(&self) -> bool {
        match self.kind {
            // PX4: compare the main mode byte only.
            Some(AutopilotKind::Px4) => self.custom_mode & 0x00ff_0000 == px4::OFFBOARD_MODE,
            Some(AutopilotKind::ArduPilot) => self.custom_mode == ardupilot::GUIDED,
            _ => false,
        }
    }

    /// The autopilot rebooted: forget its state (it must arm and enter the guided mode again).
    pub fn autopilot_rebooted(&mut self) {
        self.armed = false;
        self.position_known = false;
        self.pending = None;
    }

    /// The energy budget is spent.
    pub fn energy_exhausted(&mut self) {
        self.energy_exhausted = true;
    }

    /// Feed an accepted event from any sender; returns what to do.
    pub fn on_event(&mut self, event: &Event, now_us: u64, from_autopilot: bool) -> Vec<Action> {
        let mut out = Vec::new();
        if from_autopilot {
            self.last_autopilot_us = Some(now_us);
        }
        match event {
            Event::Heartbeat {
                autopilot,
                custom_mode,
                armed,
                ..
            } if from_autopilot => {
                let kind = match self.cfg.kind {
                    AutopilotChoice::Ardupilot => AutopilotKind::ArduPilot,
                    AutopilotChoice::Px4 => AutopilotKind::Px4,
                    AutopilotChoice::Auto => *autopilot,
                };
                self.kind = Some(kind);
                let was_guided = self.in_guided_mode();
                self.custom_mode = *custom_mode;
                self.armed = *armed;
                if self.start == StartStep::ArmConfirm && self.armed {
                    self.start = StartStep::Done;
                }
                if self.link_lost {
                    self.heard_heartbeat_since_loss = true;
                }
                // A pilot's or GCS's mode change wins: auto start never fights it, whether we
                // were tracking or still arming and taking off.
                let starting = matches!(
                    self.start,
                    StartStep::Arm | StartStep::ArmConfirm | StartStep::Takeoff | StartStep::Climb
                );
                if was_guided && !self.in_guided_mode() && (self.was_engaged || starting) {
                    self.yielded = true;
                    if starting {
                        self.start = StartStep::Done;
                        self.pending = None;
                    }
                }
            }
            Event::LocalPosition { position_ned_m, .. } if from_autopilot => {
                self.position_known = true;
                self.altitude_up_m = -position_ned_m.z;
            }
            Event::CommandAck {
                command, result, ..
            } if from_autopilot => {
                if let Some(p) = &mut self.pending {
                    if p.id == *command {
                        if *result == result::ACCEPTED {
                            self.pending = None;
                            self.advance_start_on_ack(*command);
                        } else if *result != result::IN_PROGRESS {
                            // Denied or temporarily rejected: retry after the timeout.
                            p.last_result = Some(*result);
                        }
                    }
                }
            }
            _ => {}
        }
        self.update_phase(now_us, &mut out);
        out
    }

    fn advance_start_on_ack(&mut self, command: u16) {
        self.start = match (self.start, command) {
            (StartStep::SetMode, command::DO_SET_MODE) => StartStep::Arm,
            (StartStep::Arm, command::COMPONENT_ARM_DISARM) => match self.kind {
                Some(AutopilotKind::Px4) => StartStep::ArmConfirm,
                _ => StartStep::Takeoff,
            },
            (StartStep::Takeoff, command::NAV_TAKEOFF) => StartStep::Climb,
            (s, _) => s,
        };
    }

    /// Periodic tick: timeouts, retries, the auto start sequence.
    pub fn on_tick(&mut self, now_us: u64) -> Vec<Action> {
        let mut out = Vec::new();
        // Retries and timeouts of the pending command.
        if let Some(p) = &mut self.pending {
            if now_us.saturating_sub(p.sent_us) >= self.cfg.command_timeout_us {
                if p.attempts >= self.cfg.command_attempts {
                    out.push(Action::CommandFailed {
                        command: p.id,
                        result: p.last_result,
                    });
                    self.pending = None;
                    // Give up on auto start; wait for the operator.
                    self.start = StartStep::Done;
                } else if !self.link_lost && !self.yielded {
                    p.attempts += 1;
                    p.sent_us = now_us;
                    out.push(Action::Send(p.command.clone()));
                }
            }
        }
        self.update_phase(now_us, &mut out);
        if self.phase == Phase::Starting && self.pending.is_none() {
            self.drive_start(now_us, &mut out);
            self.update_phase(now_us, &mut out);
        }
        if self.phase == Phase::Exhausted
            && self.cfg.on_energy_exhausted == EnergyAction::Rtl
            && !self.rtl_sent
            && self.in_guided_mode()
        {
            self.rtl_sent = true;
            self.issue(
                Command::ReturnToLaunch,
                command::NAV_RETURN_TO_LAUNCH,
                now_us,
                &mut out,
            );
        }
        out
    }

    fn issue(&mut self, command: Command, id: u16, now_us: u64, out: &mut Vec<Action>) {
        out.push(Action::Send(command.clone()));
        self.pending = Some(Pending {
            command,
            id,
            sent_us: now_us,
            attempts: 1,
            last_result: None,
        });
    }

    fn drive_start(&mut self, now_us: u64, out: &mut Vec<Action>) {
        let Some(kind) = self.kind else { return };
        let Some(guided) = self.guided_mode() else {
            return;
        };
        match self.start {
            StartStep::Prime => {
                // PX4 accepts OFFBOARD only after a setpoint stream (>= 2 Hz): prime for 1 s.
                if kind == AutopilotKind::Px4 {
                    let since = *self.prime_since_us.get_or_insert(now_us);
                    if !self.position_known || now_us - since < 1_000_000 {
                        return;
                    }
                }
                self.start = StartStep::SetMode;
                self.drive_start(now_us, out);
            }
            StartStep::SetMode => {
                if self.in_guided_mode() {
                    self.start = StartStep::Arm;
                    return self.drive_start(now_us, out);
                }
                let cmd = Command::SetMode {
                    autopilot: kind,
                    custom_mode: guided,
                };
                self.issue(cmd, command::DO_SET_MODE, now_us, out);
            }
            StartStep::Arm => {
                if self.armed {
                    // Armed already (by us or an operator): skip the takeoff if airborne.
                    self.advance_start_on_ack(command::COMPONENT_ARM_DISARM);
                    if self.altitude_up_m >= 0.8 * self.cfg.altitude_m {
                        self.start = StartStep::Done;
                    }
                    return self.drive_start(now_us, out);
                }
                // Arm only in the guided mode (as reported by the vehicle).
                if self.in_guided_mode() {
                    self.issue(
                        Command::Arm { arm: true },
                        command::COMPONENT_ARM_DISARM,
                        now_us,
                        out,
                    );
                }
            }
            StartStep::Takeoff => {
                if !self.in_guided_mode() || !self.armed {
                    return;
                }
                let altitude_m = self.cfg.altitude_m;
                self.issue(
                    Command::Takeoff { altitude_m },
                    command::NAV_TAKEOFF,
                    now_us,
                    out,
                );
            }
            StartStep::ArmConfirm => {
                // Accepted but no armed HEARTBEAT within a command timeout (e.g. disarmed
                // again at once): arm again, within the command's attempts.
                let since = *self.arm_confirm_since_us.get_or_insert(now_us);
                if self.armed {
                    self.start = StartStep::Done;
                } else if now_us.saturating_sub(since) > self.cfg.command_timeout_us {
                    self.arm_confirm_since_us = None;
                    self.start = StartStep::Arm;
                    self.drive_start(now_us, out);
                }
            }
            StartStep::Climb => {
                if self.altitude_up_m >= 0.8 * self.cfg.altitude_m {
                    self.start = StartStep::Done;
                }
            }
            StartStep::Done => {}
        }
    }

    fn update_phase(&mut self, now_us: u64, out: &mut Vec<Action>) {
        if let Some(last) = self.last_autopilot_us {
            if now_us.saturating_sub(last) > self.cfg.link_timeout_us && !self.link_lost {
                self.link_lost = true;
                self.heard_heartbeat_since_loss = false;
            }
            if self.link_lost && now_us.saturating_sub(last) <= self.cfg.link_timeout_us {
                // Traffic again; commanding waits for a fresh HEARTBEAT.
                if self.heard_heartbeat_since_loss {
                    self.link_lost = false;
                }
            }
        }
        let traffic_back = self.link_lost
            && self
                .last_autopilot_us
                .is_some_and(|l| now_us.saturating_sub(l) <= self.cfg.link_timeout_us);
        let next = if self.kind.is_none() {
            Phase::WaitingForAutopilot
        } else if self.link_lost && traffic_back {
            Phase::Recheck
        } else if self.link_lost {
            Phase::LinkLost
        } else if self.energy_exhausted && (self.was_engaged || self.armed) {
            Phase::Exhausted
        } else if self.armed && self.in_guided_mode() && self.position_known && self.start_done() {
            Phase::Engaged
        } else if self.cfg.auto_start && !self.yielded && self.start != StartStep::Done {
            Phase::Starting
        } else {
            Phase::Standby
        };
        if next == Phase::Engaged {
            self.was_engaged = true;
        }
        if next != self.phase {
            out.push(Action::PhaseChanged {
                from: self.phase,
                to: next,
            });
            self.phase = next;
        }
    }

    fn start_done(&self) -> bool {
        !self.cfg.auto_start || self.yielded || matches!(self.start, StartStep::Done)
    }
}

#[cfg(test)]
mod tests;
