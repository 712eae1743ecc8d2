//! The autopilot state machine: when the service may command, and what it must say to get
//! there (auto start), with acks checked, retries, timeouts and failsafes. Pure: the caller
//! passes service time in microseconds and sends the [`Action`]s it returns.
//!
//! The rules, as the real autopilots need them:
//! - The search runs only while the vehicle is armed, in the guided mode (ArduPilot GUIDED, PX4
//!   OFFBOARD), **airborne** and at the search altitude. Airborne is EXTENDED_SYS_STATE's landed
//!   state (IN_AIR or TAKEOFF) when the autopilot reports it, else an altitude above
//!   [`AIRBORNE_M`]. ArduPilot replaces a NAV_TAKEOFF target with any setpoint that arrives while
//!   it is still on the ground (and then disarms), so nothing is streamed to a landed vehicle:
//!   armed in GUIDED on the ground is [`Phase::AwaitingTakeoff`]. Airborne but lower than the
//!   search altitude (less the tolerance) is [`Phase::Climbing`]: a setpoint straight up.
//! - Auto start first waits for the autopilot to say it is ready (HEARTBEAT past BOOT, SYS_STATUS
//!   pre-arm checks passed, EKF_STATUS_REPORT with an absolute position where sent); mode changes
//!   before that are the autopilot's own (ArduPilot switches to STABILIZE as it finishes
//!   booting), not a pilot's. Then ArduPilot: GUIDED, arm, NAV_TAKEOFF, wait for the altitude.
//!   PX4: AUTO.LOITER, arm, NAV_TAKEOFF (MIS_TAKEOFF_ALT), then one second of hold setpoints at
//!   the vehicle's pose and OFFBOARD, then the climb to the search altitude.

use crate::config::EnergyAction;
use crate::mavlink::types::{AutopilotKind, Command, Event, LandedState};

/// Without EXTENDED_SYS_STATE, a vehicle this high above the local origin counts as airborne,
/// metres.
pub const AIRBORNE_M: f64 = 1.0;
/// Auto start waits at least this long after the first HEARTBEAT for SYS_STATUS to say whether
/// the pre-arm checks pass, us.
const READY_REPORT_WAIT_US: u64 = 5_000_000;
/// MAV_STATE values of a booting autopilot (UNINIT, BOOT, CALIBRATING).
const BOOTING_STATES: [u8; 3] = [0, 1, 2];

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
    /// Armed in the guided mode but still on the ground: nothing is streamed (a setpoint would
    /// replace ArduPilot's take-off); waiting for the operator's (or auto start's) take-off.
    AwaitingTakeoff,
    /// Airborne in the guided mode below the search altitude: a setpoint straight up.
    Climbing,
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
            Phase::AwaitingTakeoff => "armed on the ground, awaiting take-off",
            Phase::Climbing => "climbing to the search altitude",
            Phase::Engaged => "engaged",
            Phase::Exhausted => "energy exhausted",
        }
    }

    /// MAV_STATE for our HEARTBEAT.
    pub fn mav_state(self) -> u8 {
        match self {
            Phase::Engaged | Phase::Climbing => 4, // ACTIVE
            Phase::LinkLost => 5,                  // CRITICAL
            _ => 3,                                // STANDBY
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
    /// Wait until the autopilot reports itself ready to arm.
    WaitReady,
    /// ArduPilot: GUIDED; PX4: AUTO.LOITER (arming and take-off happen there).
    SetMode,
    Arm,
    /// PX4: the ARM command was accepted; wait for a HEARTBEAT that says armed.
    ArmConfirm,
    Takeoff,
    Climb,
    /// PX4: stream hold setpoints at the vehicle's pose before OFFBOARD (>= 2 Hz for 1 s).
    Prime,
    /// PX4: switch to OFFBOARD.
    Offboard,
    /// PX4: OFFBOARD was accepted; wait for a HEARTBEAT that says so (no false "standby").
    OffboardConfirm,
    Done,
}

/// Parameters of the state machine.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupervisorConfig {
    /// Configured firmware; `None`: detect it from HEARTBEAT.autopilot.
    pub kind: Option<AutopilotKind>,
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
    /// The search starts within this of the search altitude, metres.
    pub altitude_tolerance_m: f64,
    /// Auto start tries to arm after this long even if the autopilot never said it is ready,
    /// us.
    pub ready_timeout_us: u64,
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
    system_status: u8,
    landed: Option<LandedState>,
    prearm_ok: Option<bool>,
    ekf_ok: Option<bool>,
    first_heartbeat_us: Option<u64>,
    at_altitude: bool,
    search_started: bool,
    pending: Option<Pending>,
    start: StartStep,
    prime_since_us: Option<u64>,
    arm_confirm_since_us: Option<u64>,
    offboard_confirm_since_us: Option<u64>,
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
            system_status: 0,
            landed: None,
            prearm_ok: None,
            ekf_ok: None,
            first_heartbeat_us: None,
            at_altitude: false,
            search_started: false,
            pending: None,
            start: StartStep::WaitReady,
            prime_since_us: None,
            arm_confirm_since_us: None,
            offboard_confirm_since_us: None,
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

    /// The autopilot family, once a HEARTBEAT came (the configured one, else the one it names;
    /// `None` for another or a generic autopilot, which the service commands no mode of).
    pub fn autopilot(&self) -> Option<AutopilotKind> {
        self.kind
    }

    /// Whether the autopilot sent a HEARTBEAT yet.
    pub fn heard_autopilot(&self) -> bool {
        self.first_heartbeat_us.is_some()
    }

    /// The custom mode of the last HEARTBEAT.
    pub fn custom_mode(&self) -> u32 {
        self.custom_mode
    }

    /// The autopilot's hold mode for a stop: ArduPilot BRAKE (it holds without pilot input;
    /// LOITER would follow a GCS's minimum throttle down), PX4 AUTO.LOITER (Hold).
    pub fn hold_mode(&self) -> Option<u32> {
        match self.kind? {
            AutopilotKind::ArduPilot => Some(ardupilot::BRAKE),
            AutopilotKind::Px4 => Some(px4::mode(px4::AUTO, px4::SUB_LOITER)),
        }
    }

    /// Whether the vehicle is armed (as last reported).
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// Whether position setpoints and gimbal commands should be streamed for tracking.
    pub fn tracking(&self) -> bool {
        self.phase == Phase::Engaged
    }

    /// Whether the search has started: the vehicle has been armed and airborne at the search
    /// altitude at least once (camera frames before that, e.g. on the ground or in the climb,
    /// are not fused: frame 0 is the first at the search altitude).
    pub fn search_started(&self) -> bool {
        self.search_started
    }

    /// Whether the climb setpoint (straight up to the search altitude) should be streamed.
    pub fn climbing(&self) -> bool {
        self.phase == Phase::Climbing
    }

    /// Whether hold setpoints should be streamed: PX4 needs a setpoint stream before it accepts
    /// OFFBOARD (auto start priming, or an operator about to switch), and an exhausted budget
    /// holds position in the guided mode. Never to a vehicle that is disarmed or on the ground:
    /// such a stream would fly whoever arms it next.
    pub fn holding(&self) -> bool {
        match self.phase {
            Phase::Exhausted => {
                self.cfg.on_energy_exhausted == EnergyAction::Hold && self.in_guided_mode()
            }
            Phase::Standby | Phase::Starting => {
                let priming = self.phase == Phase::Standby
                    || matches!(
                        self.start,
                        StartStep::Prime | StartStep::Offboard | StartStep::OffboardConfirm
                    );
                priming
                    && self.kind == Some(AutopilotKind::Px4)
                    && self.position_known
                    && self.armed
                    && self.airborne()
            }
            _ => false,
        }
    }

    /// Whether the vehicle is in the air: EXTENDED_SYS_STATE when reported, else altitude.
    pub fn airborne(&self) -> bool {
        match self.landed {
            Some(LandedState::InAir | LandedState::Takeoff | LandedState::Landing) => true,
            Some(LandedState::OnGround) => false,
            Some(LandedState::Undefined) | None => self.altitude_up_m > AIRBORNE_M,
        }
    }

    /// Whether the vehicle is airborne within the tolerance of the search altitude.
    fn reached_altitude(&self) -> bool {
        self.airborne() && self.altitude_up_m >= self.cfg.altitude_m - self.cfg.altitude_tolerance_m
    }

    /// Whether the autopilot says it is ready to arm (see the module docs); `None` while auto
    /// start should keep waiting.
    fn ready(&self, now_us: u64) -> bool {
        let Some(first) = self.first_heartbeat_us else {
            return false;
        };
        let waited = now_us.saturating_sub(first);
        if waited >= self.cfg.ready_timeout_us {
            return true;
        }
        let booting = BOOTING_STATES.contains(&self.system_status);
        let reported = self.prearm_ok.is_some() || waited >= READY_REPORT_WAIT_US;
        !booting
            && reported
            && self.prearm_ok.unwrap_or(true)
            && self.ekf_ok.unwrap_or(true)
            && self.position_known
    }

    /// The mode auto start puts the vehicle in before arming.
    fn start_mode(&self) -> Option<u32> {
        match self.kind? {
            AutopilotKind::ArduPilot => Some(ardupilot::GUIDED),
            AutopilotKind::Px4 => Some(px4::mode(px4::AUTO, px4::SUB_LOITER)),
        }
    }

    /// Whether the current mode is one auto start put the vehicle in, or one the autopilot
    /// passes through by itself on the way (PX4's AUTO.TAKEOFF and AUTO.LOITER).
    fn in_start_mode(&self) -> bool {
        match self.kind {
            Some(AutopilotKind::Px4) => {
                let m = self.custom_mode;
                m == px4::mode(px4::AUTO, px4::SUB_LOITER)
                    || m == px4::mode(px4::AUTO, px4::SUB_TAKEOFF)
                    || px4::main_mode(m) == px4::OFFBOARD
            }
            Some(AutopilotKind::ArduPilot) => self.custom_mode == ardupilot::GUIDED,
            _ => false,
        }
    }

    fn guided_mode(&self) -> Option<u32> {
        match self.kind? {
            AutopilotKind::ArduPilot => Some(ardupilot::GUIDED),
            AutopilotKind::Px4 => Some(px4::OFFBOARD_MODE),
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
        self.landed = None;
        self.prearm_ok = None;
        self.ekf_ok = None;
        self.at_altitude = false;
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
                system_status,
                ..
            } if from_autopilot => {
                self.first_heartbeat_us.get_or_insert(now_us);
                self.system_status = *system_status;
                self.kind = self.cfg.kind.or(*autopilot);
                let was_guided = self.in_guided_mode();
                let was_start_mode = self.in_start_mode();
                self.custom_mode = *custom_mode;
                self.armed = *armed;
                if self.start == StartStep::ArmConfirm && self.armed {
                    self.arm_confirm_since_us = None;
                    self.start = StartStep::Takeoff;
                }
                if self.start == StartStep::OffboardConfirm && self.in_guided_mode() {
                    self.offboard_confirm_since_us = None;
                    self.start = StartStep::Done;
                }
                if self.link_lost {
                    self.heard_heartbeat_since_loss = true;
                }
                // A pilot's or GCS's mode change wins: auto start never fights it, whether we
                // were tracking or still arming and taking off. Before auto start set a mode
                // (waiting for readiness) a change is the autopilot's own, e.g. at boot.
                let starting = matches!(
                    self.start,
                    StartStep::Arm
                        | StartStep::ArmConfirm
                        | StartStep::Takeoff
                        | StartStep::Climb
                        | StartStep::Prime
                        | StartStep::Offboard
                        | StartStep::OffboardConfirm
                );
                let left_start = starting && was_start_mode && !self.in_start_mode();
                if (was_guided && !self.in_guided_mode() && self.was_engaged) || left_start {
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
            Event::ExtendedState { landed, .. } if from_autopilot => {
                self.landed = Some(*landed);
            }
            Event::SysStatus { prearm_ok, .. } if from_autopilot => {
                self.prearm_ok = *prearm_ok;
            }
            Event::EkfStatus {
                horizontal_position_ok,
                ..
            } if from_autopilot => {
                self.ekf_ok = Some(*horizontal_position_ok);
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
            (StartStep::Offboard, command::DO_SET_MODE) => StartStep::OffboardConfirm,
            (s, _) => s,
        };
    }

    /// Periodic tick: timeouts, retries, the auto start sequence.
    pub fn on_tick(&mut self, now_us: u64) -> Vec<Action> {
        let mut out = Vec::new();
        // Retries and timeouts of the pending command.
        if let Some(p) = &mut self.pending {
            if now_us.saturating_sub(p.sent_us) >= self.cfg.command_timeout_us {
                let waiting_for_ready = p.id == command::COMPONENT_ARM_DISARM
                    && self.start == StartStep::Arm
                    && self
                        .first_heartbeat_us
                        .is_some_and(|t| now_us.saturating_sub(t) < self.cfg.ready_timeout_us);
                if p.attempts >= self.cfg.command_attempts && waiting_for_ready {
                    // Arming refused although the autopilot looked ready (e.g. ArduPilot's
                    // "Need Position Estimate" is an arming-time check): wait and try again
                    // until the readiness timeout.
                    self.pending = None;
                    self.start = StartStep::WaitReady;
                } else if p.attempts >= self.cfg.command_attempts {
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
        let (Some(start_mode), Some(guided)) = (self.start_mode(), self.guided_mode()) else {
            return;
        };
        let px4 = kind == AutopilotKind::Px4;
        match self.start {
            StartStep::WaitReady => {
                if self.armed {
                    // Armed already (by an operator): take over from where the vehicle is.
                    self.start = StartStep::Arm;
                    return self.drive_start(now_us, out);
                }
                if self.ready(now_us) {
                    self.start = StartStep::SetMode;
                    self.drive_start(now_us, out);
                }
            }
            StartStep::SetMode => {
                if self.custom_mode == start_mode {
                    self.start = StartStep::Arm;
                    return self.drive_start(now_us, out);
                }
                let cmd = Command::SetMode {
                    autopilot: kind,
                    custom_mode: start_mode,
                };
                self.issue(cmd, command::DO_SET_MODE, now_us, out);
            }
            StartStep::Arm => {
                if self.armed {
                    // Armed already (by us or an operator): skip the take-off if airborne.
                    self.advance_start_on_ack(command::COMPONENT_ARM_DISARM);
                    if self.airborne() {
                        self.start = if px4 {
                            StartStep::Climb
                        } else {
                            StartStep::Done
                        };
                    }
                    return self.drive_start(now_us, out);
                }
                // Arm only in the start mode (as reported by the vehicle).
                if self.in_start_mode() {
                    self.issue(
                        Command::Arm { arm: true },
                        command::COMPONENT_ARM_DISARM,
                        now_us,
                        out,
                    );
                }
            }
            StartStep::ArmConfirm => {
                // Accepted but no armed HEARTBEAT within a command timeout (e.g. disarmed
                // again at once): arm again, within the command's attempts.
                let since = *self.arm_confirm_since_us.get_or_insert(now_us);
                if self.armed {
                    self.arm_confirm_since_us = None;
                    self.start = StartStep::Takeoff;
                    self.drive_start(now_us, out);
                } else if now_us.saturating_sub(since) > self.cfg.command_timeout_us {
                    self.arm_confirm_since_us = None;
                    self.start = StartStep::Arm;
                    self.drive_start(now_us, out);
                }
            }
            StartStep::Takeoff => {
                if !self.armed || !self.in_start_mode() {
                    return;
                }
                // PX4: param7 is AMSL; NaN takes off to MIS_TAKEOFF_ALT and OFFBOARD climbs on.
                let altitude_m = if px4 { f64::NAN } else { self.cfg.altitude_m };
                self.issue(
                    Command::Takeoff { altitude_m },
                    command::NAV_TAKEOFF,
                    now_us,
                    out,
                );
            }
            StartStep::Climb => {
                let done = if px4 {
                    // AUTO.TAKEOFF ends in AUTO.LOITER at MIS_TAKEOFF_ALT.
                    self.airborne()
                        && self.custom_mode != px4::mode(px4::AUTO, px4::SUB_TAKEOFF)
                        && self.landed != Some(LandedState::Takeoff)
                } else {
                    self.reached_altitude()
                };
                if done {
                    self.start = if px4 {
                        StartStep::Prime
                    } else {
                        StartStep::Done
                    };
                    self.drive_start(now_us, out);
                }
            }
            StartStep::Prime => {
                // PX4 accepts OFFBOARD only after a setpoint stream (>= 2 Hz): hold for 1 s.
                let since = *self.prime_since_us.get_or_insert(now_us);
                if now_us.saturating_sub(since) >= 1_000_000 {
                    self.start = StartStep::Offboard;
                    self.drive_start(now_us, out);
                }
            }
            StartStep::Offboard => {
                if self.in_guided_mode() {
                    self.start = StartStep::Done;
                    return;
                }
                let cmd = Command::SetMode {
                    autopilot: kind,
                    custom_mode: guided,
                };
                self.issue(cmd, command::DO_SET_MODE, now_us, out);
            }
            StartStep::OffboardConfirm => {
                let since = *self.offboard_confirm_since_us.get_or_insert(now_us);
                if self.in_guided_mode() {
                    self.offboard_confirm_since_us = None;
                    self.start = StartStep::Done;
                } else if now_us.saturating_sub(since) > self.cfg.command_timeout_us {
                    self.offboard_confirm_since_us = None;
                    self.start = StartStep::Offboard;
                    self.drive_start(now_us, out);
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
        let next = if !self.heard_autopilot() {
            Phase::WaitingForAutopilot
        } else if self.link_lost && traffic_back {
            Phase::Recheck
        } else if self.link_lost {
            Phase::LinkLost
        } else if self.energy_exhausted && (self.was_engaged || self.armed) {
            Phase::Exhausted
        } else if self.armed && self.in_guided_mode() && self.position_known && self.start_done() {
            if !self.airborne() {
                Phase::AwaitingTakeoff
            } else if self.at_altitude || self.reached_altitude() {
                Phase::Engaged
            } else {
                Phase::Climbing
            }
        } else if self.cfg.auto_start && !self.yielded && self.start != StartStep::Done {
            Phase::Starting
        } else {
            Phase::Standby
        };
        if next == Phase::Engaged {
            self.was_engaged = true;
            self.at_altitude = true;
        }
        if next == Phase::Engaged || (self.armed && self.position_known && self.reached_altitude())
        {
            self.search_started = true;
        }
        if !self.armed || (self.position_known && !self.airborne()) {
            self.at_altitude = false;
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
