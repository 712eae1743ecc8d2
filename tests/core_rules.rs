//! The service core's rules, deterministically: a scripted vehicle, camera and radio feed
//! [`Core`] with an injected clock (no sockets, no sleeps), and the tests read its outbox.
//!
//! The centrepiece is the attack test: the same flight with and without a stream of lying
//! senders interleaved must command bit-identical setpoints, gimbal attitudes and estimates,
//! and every lie must be counted by its reason.

use nalgebra::{UnitQuaternion, Vector3};
use radiovis::config::Config;
use radiovis::mavlink::consts::{command, result};
use radiovis::mavlink::types::{AutopilotKind, Command, DropReason, Event, LandedState, Source};
use radiovis::service::counters::Counters;
use radiovis::service::supervisor::Phase;
use radiovis::service::{Core, Inbound, LinkRole, Outgoing};

const AP: Source = Source::new(1, 1);
const CAMERA: Source = Source::new(1, 100);
const RADIO: Source = Source::new(1, 25);
/// ArduPilot Copter GUIDED.
const GUIDED: u32 = 4;
const LOITER: u32 = 5;
const TICK_US: u64 = 20_000;

fn config() -> Config {
    let mut cfg = Config::default();
    cfg.links.sensors = Some("udpin:127.0.0.1:0".parse().unwrap());
    cfg.links.gcs = Some("udpout:127.0.0.1:9".parse().unwrap());
    cfg.filter.particles = 400;
    cfg.sensors.frame_period_s = 0.5;
    cfg.sensors.data_timeout_s = 3.0;
    cfg.service.status_period_s = 1e6;
    cfg.validate("core test").expect("valid");
    cfg
}

/// What the scripted world sends, and when.
#[derive(Clone, Copy)]
struct Script {
    /// Camera frames and RSSI stop at this time (us), and come back at `sensors_back_us`.
    sensors_off_us: u64,
    sensors_back_us: u64,
    /// The pilot switches to LOITER at this time.
    loiter_at_us: u64,
    /// The autopilot link is silent in this window.
    autopilot_off_us: (u64, u64),
    /// Camera frames stop in this window (RSSI goes on).
    camera_off_us: (u64, u64),
    /// The autopilot reboots at this time: its boot clock restarts at 1 s.
    reboot_at_us: u64,
    /// The camera is a tracking camera (CAMERA_TRACKING_IMAGE_STATUS, idle).
    tracking_camera: bool,
}

impl Default for Script {
    fn default() -> Self {
        Self {
            sensors_off_us: u64::MAX,
            sensors_back_us: u64::MAX,
            loiter_at_us: u64::MAX,
            autopilot_off_us: (u64::MAX, u64::MAX),
            camera_off_us: (u64::MAX, u64::MAX),
            reboot_at_us: u64::MAX,
            tracking_camera: false,
        }
    }
}

/// A vehicle that flies at 5 m/s towards the last setpoint, a camera at 2 Hz that reports
/// misses, and a radio with the RSSI of a beacon at (20, 15) by the service's own path loss.
struct Flight {
    core: Core,
    counters: Counters,
    now_us: u64,
    position: Vector3<f64>,
    setpoint: Option<Vector3<f64>>,
    sent: Vec<(u64, Outgoing)>,
    frame_seq: u32,
    script: Script,
    /// Extra events to inject at given times (the attack), sorted by time.
    extra: Vec<(u64, Inbound)>,
}

const BOOT_US: u64 = 60_000_000;

impl Flight {
    fn new(script: Script) -> Self {
        Self::with_config(script, &config())
    }

    fn with_config(script: Script, cfg: &Config) -> Self {
        let counters = Counters::default();
        Self {
            core: Core::new(cfg, counters.clone()).expect("core"),
            counters,
            now_us: 0,
            position: Vector3::new(0.0, 0.0, -10.0),
            setpoint: None,
            sent: Vec::new(),
            frame_seq: 0,
            script,
            extra: Vec::new(),
        }
    }

    fn deliver(&mut self, role: LinkRole, event: Event) {
        let out = self.core.on_event(self.now_us, Inbound { role, event });
        self.absorb(out);
    }

    fn absorb(&mut self, out: Vec<Outgoing>) {
        for o in out {
            match &o.command {
                Command::PositionTarget { position_ned_m, .. } => {
                    self.setpoint = Some(*position_ned_m)
                }
                Command::GimbalConfigure { take: true, .. } => {
                    // The autopilot's gimbal manager accepts at once.
                    let ack = Event::CommandAck {
                        src: AP,
                        command: command::DO_GIMBAL_MANAGER_CONFIGURE,
                        result: result::ACCEPTED,
                    };
                    self.sent.push((self.now_us, o.clone()));
                    let more = self.core.on_event(
                        self.now_us,
                        Inbound {
                            role: LinkRole::Autopilot,
                            event: ack,
                        },
                    );
                    self.absorb(more);
                    continue;
                }
                _ => {}
            }
            self.sent.push((self.now_us, o));
        }
    }

    fn boot_ms(&self) -> u32 {
        let t = self.now_us;
        let since_boot = if t >= self.script.reboot_at_us {
            1_000_000 + t - self.script.reboot_at_us
        } else {
            BOOT_US + t
        };
        (since_boot / 1000) as u32
    }

    fn autopilot_on(&self) -> bool {
        let (a, b) = self.script.autopilot_off_us;
        !(a..b).contains(&self.now_us)
    }

    fn camera_on(&self) -> bool {
        let (a, b) = self.script.camera_off_us;
        !(a..b).contains(&self.now_us)
    }

    fn sensors_on(&self) -> bool {
        !(self.script.sensors_off_us..self.script.sensors_back_us).contains(&self.now_us)
    }

    /// Run the world until `end_us`, one tick (20 ms) at a time.
    fn run_until(&mut self, end_us: u64) {
        while self.now_us < end_us {
            self.now_us += TICK_US;
            let t = self.now_us;
            // The vehicle flies towards its setpoint.
            if let Some(sp) = self.setpoint {
                let d = sp - self.position;
                let step = 5.0 * TICK_US as f64 * 1e-6;
                self.position += if d.norm() > step {
                    d * (step / d.norm())
                } else {
                    d
                };
            }
            let extra: Vec<Inbound> = {
                let (due, later): (Vec<_>, Vec<_>) =
                    self.extra.drain(..).partition(|(at, _)| *at <= t);
                self.extra = later;
                due.into_iter().map(|(_, e)| e).collect()
            };
            for e in extra {
                let out = self.core.on_event(t, e);
                self.absorb(out);
            }
            if t % 1_000_000 == 0 && self.autopilot_on() {
                let mode = if t >= self.script.loiter_at_us {
                    LOITER
                } else {
                    GUIDED
                };
                self.deliver(
                    LinkRole::Autopilot,
                    Event::Heartbeat {
                        src: AP,
                        autopilot: Some(AutopilotKind::ArduPilot),
                        mav_type: 2,
                        custom_mode: mode,
                        armed: true,
                        system_status: 4,
                    },
                );
                self.deliver(
                    LinkRole::Autopilot,
                    Event::ExtendedState {
                        src: AP,
                        landed: LandedState::InAir,
                    },
                );
            }
            if t % 60_000 == 0 && self.autopilot_on() {
                let boot = self.boot_ms();
                self.deliver(
                    LinkRole::Autopilot,
                    Event::LocalPosition {
                        src: AP,
                        time_boot_ms: boot,
                        position_ned_m: self.position,
                        velocity_ned_mps: Vector3::zeros(),
                    },
                );
                self.deliver(
                    LinkRole::Autopilot,
                    Event::Attitude {
                        src: AP,
                        time_boot_ms: boot,
                        rpy_rad: Vector3::zeros(),
                    },
                );
            }
            if t % 500_000 == 0 && self.sensors_on() {
                self.frame_seq += 1;
                let target = Vector3::new(20.0, 15.0, 0.0);
                if self.camera_on() && self.script.tracking_camera {
                    self.deliver(
                        LinkRole::Sensors,
                        Event::TrackingImage {
                            src: CAMERA,
                            detection: None,
                        },
                    );
                } else if self.camera_on() {
                    self.deliver(
                        LinkRole::Sensors,
                        Event::Detection {
                            src: CAMERA,
                            time_usec: 5_000_000 + t,
                            frame_seq: self.frame_seq,
                            detection: None,
                            confidence: 0.9,
                            class_id: 0,
                        },
                    );
                }
                let d = (target - self.position).norm().max(1.0);
                self.deliver(
                    LinkRole::Sensors,
                    Event::Rssi {
                        src: RADIO,
                        time_usec: 7_000_000 + t,
                        rssi_dbm: -35.0 - 20.0 * d.log10(),
                        noise_dbm: None,
                        beacon_id: 1,
                        receiver_id: 0,
                    },
                );
            }
            let out = self.core.on_tick(t);
            self.absorb(out);
        }
    }

    /// What the core sent to the vehicle and the GCS that steers or reports: setpoints, gimbal
    /// attitudes and estimates, with their times.
    fn commanded(&self) -> Vec<(u64, Command)> {
        self.sent
            .iter()
            .filter(|(_, o)| {
                matches!(
                    o.command,
                    Command::PositionTarget { .. }
                        | Command::GimbalAttitude { .. }
                        | Command::Estimate(_)
                )
            })
            .map(|(t, o)| (*t, o.command.clone()))
            .collect()
    }

    fn setpoints_between(&self, from_us: u64, to_us: u64) -> Vec<Vector3<f64>> {
        self.sent
            .iter()
            .filter(|(t, _)| (from_us..to_us).contains(t))
            .filter_map(|(_, o)| match o.command {
                Command::PositionTarget { position_ned_m, .. } => Some(position_ned_m),
                _ => None,
            })
            .collect()
    }

    fn texts(&self) -> Vec<(u64, String)> {
        self.sent
            .iter()
            .filter_map(|(t, o)| match &o.command {
                Command::StatusText { text, .. } => Some((*t, text.clone())),
                _ => None,
            })
            .collect()
    }
}

#[test]
fn the_scripted_flight_engages_and_searches() {
    let mut f = Flight::new(Script::default());
    f.run_until(40_000_000);
    let s = f.core.status();
    assert_eq!(s.phase, Phase::Engaged);
    // A frame and an RSSI sample every 0.5 s from the first second on.
    assert!(s.frames >= 77, "{} frames", s.frames);
    assert!(s.rssi_fused >= 77, "{} RSSI fused", s.rssi_fused);
    assert!(s.map_ne_m.is_some());
    let moved = f.setpoints_between(0, u64::MAX);
    assert!(
        moved.windows(2).any(|w| w[0] != w[1]),
        "the planner moves the vehicle"
    );
    assert_eq!(f.counters.snapshot().rejected(), 0);
}

/// A tracking camera's CAMERA_TRACKING_IMAGE_STATUS frames are fused as frames with
/// `camera_source = "tracking-status"`, and dropped as unused with the default source (and the
/// default source's RADIOVIS_DETECTION with the tracking source).
#[test]
fn the_camera_source_selects_the_detection_message() {
    let tracking = Script {
        tracking_camera: true,
        ..Script::default()
    };
    let mut cfg = config();
    cfg.sensors.camera_source = radiovis::config::CameraSource::TrackingStatus;
    let mut f = Flight::with_config(tracking, &cfg);
    f.run_until(40_000_000);
    let s = f.core.status();
    assert!(s.frames >= 77, "{} tracking frames fused", s.frames);
    assert_eq!(f.counters.snapshot().dropped(DropReason::Unused), 0);

    let mut f = Flight::new(tracking);
    f.run_until(40_000_000);
    let s = f.core.status();
    assert_eq!(s.frames, 0, "tracking frames are not the default source");
    assert!(f.counters.snapshot().dropped(DropReason::Unused) >= 77);

    let mut f = Flight::with_config(Script::default(), &cfg);
    f.run_until(40_000_000);
    let s = f.core.status();
    assert_eq!(s.frames, 0, "RADIOVIS_DETECTION is not the tracking source");
    assert!(f.counters.snapshot().dropped(DropReason::Unused) >= 77);
}

/// Lies of every class, each from a sender the trust rules exclude, interleaved with the
/// flight: the commands are bit-identical to the flight without them, and each lie is counted.
#[test]
fn lying_senders_cannot_steer_the_vehicle() {
    let mut clean = Flight::new(Script::default());
    clean.run_until(30_000_000);

    let mut attacked = Flight::new(Script::default());
    let stranger = Source {
        system: 42,
        component: 1,
    };
    let mut lies: Vec<(u64, LinkRole, Event, DropReason)> = Vec::new();
    for k in 0..200u64 {
        let t = 1_000_000 + k * 140_000 + 7_000;
        let boot = ((BOOT_US + t) / 1000) as u32;
        let corner = Vector3::new(500.0, 500.0, -10.0);
        let pos = |p: Vector3<f64>, boot: u32| Event::LocalPosition {
            src: AP,
            time_boot_ms: boot,
            position_ned_m: p,
            velocity_ned_mps: Vector3::zeros(),
        };
        // A confident detection, with the camera's ids.
        let det = |time_usec: u64, frame_seq: u32| Event::Detection {
            src: CAMERA,
            time_usec,
            frame_seq,
            detection: Some((0.1, 0.1)),
            confidence: 1.0,
            class_id: 0,
        };
        let lie = match k % 10 {
            // The autopilot's position, on the sensors link.
            0 => (LinkRole::Sensors, pos(corner, boot), DropReason::WrongLink),
            // ... on the GCS link.
            1 => (LinkRole::Gcs, pos(corner, boot), DropReason::WrongLink),
            // From another system.
            2 => (
                LinkRole::Autopilot,
                Event::LocalPosition {
                    src: stranger,
                    time_boot_ms: boot,
                    position_ned_m: corner,
                    velocity_ned_mps: Vector3::zeros(),
                },
                DropReason::UnknownSource,
            ),
            // 1e20 m away.
            3 => (
                LinkRole::Autopilot,
                pos(Vector3::new(1e20, 0.0, -10.0), boot),
                DropReason::Implausible,
            ),
            // A detection from the camera's ids on the autopilot link.
            4 => (
                LinkRole::Autopilot,
                det(5_000_000 + t, 90_000 + k as u32),
                DropReason::WrongLink,
            ),
            // A far-future detection on the right link.
            5 => (
                LinkRole::Sensors,
                det(5_000_000 + t + 3_600_000_000, 90_000 + k as u32),
                DropReason::FutureTimestamp,
            ),
            // A stale one (a "restart" claim that no run of samples backs up).
            6 => (LinkRole::Sensors, det(1_000, 0), DropReason::Reordered),
            // Another beacon.
            7 => (
                LinkRole::Sensors,
                Event::Rssi {
                    src: RADIO,
                    time_usec: 7_000_000 + t,
                    rssi_dbm: -20.0,
                    noise_dbm: None,
                    beacon_id: 99,
                    receiver_id: 0,
                },
                DropReason::OtherBeacon,
            ),
            // A gimbal attitude from the autopilot's ids (not the device's).
            8 => (
                LinkRole::Autopilot,
                Event::GimbalAttitude {
                    src: AP,
                    time_boot_ms: boot,
                    q: UnitQuaternion::from_euler_angles(0.0, -0.5, 1.0),
                    earth_frame: true,
                },
                DropReason::UnknownSource,
            ),
            // A mode change to LOITER from another system on the autopilot link.
            _ => (
                LinkRole::Autopilot,
                Event::Heartbeat {
                    src: stranger,
                    autopilot: Some(AutopilotKind::ArduPilot),
                    mav_type: 2,
                    custom_mode: LOITER,
                    armed: false,
                    system_status: 4,
                },
                DropReason::UnknownSource,
            ),
        };
        lies.push((t, lie.0, lie.1, lie.2));
    }
    attacked.extra = lies
        .iter()
        .map(|(t, role, event, _)| {
            (
                *t,
                Inbound {
                    role: *role,
                    event: event.clone(),
                },
            )
        })
        .collect();
    attacked.run_until(30_000_000);

    let (a, b) = (clean.commanded(), attacked.commanded());
    assert!(a.len() > 500, "{} commands", a.len());
    assert_eq!(a.len(), b.len());
    assert!(a == b, "the attack changed what the vehicle was told");
    assert_eq!(
        clean.core.status().map_ne_m,
        attacked.core.status().map_ne_m
    );
    let counted = attacked.counters.snapshot();
    for reason in DropReason::ALL {
        let expected = lies.iter().filter(|l| l.3 == reason).count() as u64;
        assert_eq!(
            counted.dropped(reason),
            expected,
            "{}: counted {}, sent {expected}",
            reason.name(),
            counted.dropped(reason)
        );
    }
}

/// Sensor failsafe: with neither frames nor RSSI for `data_timeout_s` (3 s) the vehicle holds
/// where it is, the GCS is told, no filter step runs, and the search resumes when data returns.
#[test]
fn sensor_silence_holds_then_resumes() {
    let script = Script {
        sensors_off_us: 20_000_000,
        sensors_back_us: 30_000_000,
        ..Script::default()
    };
    let mut f = Flight::new(script);
    f.run_until(20_000_000);
    let before = f.core.status();
    assert!(!before.sensor_hold);
    // The last frame and RSSI came at 19.5 s.
    f.run_until(22_400_000);
    assert!(!f.core.status().sensor_hold, "not before data_timeout_s");
    f.run_until(22_700_000);
    let held = f.core.status();
    assert!(held.sensor_hold, "holding 3 s after the last data");
    f.run_until(29_900_000);
    let still = f.core.status();
    // The RSSI that came after the last frame is fused by one RF-only step (camera failsafe);
    // nothing else is stepped on, and nothing at all while holding.
    assert_eq!(held.frames, before.frames);
    assert_eq!(held.rf_only_steps, before.rf_only_steps + 1);
    assert_eq!(
        (still.frames, still.rf_only_steps),
        (held.frames, held.rf_only_steps),
        "no filter steps without data"
    );
    let during = f.setpoints_between(22_800_000, 29_900_000);
    assert!(during.len() > 20, "the hold setpoint is streamed");
    assert!(
        during.windows(2).all(|w| w[0] == w[1]),
        "the hold stays put"
    );
    f.run_until(32_000_000);
    let back = f.core.status();
    assert!(!back.sensor_hold);
    assert!(back.frames > before.frames);
    let texts = f.texts();
    let said =
        |needle: &str, after: u64| texts.iter().any(|(t, s)| *t >= after && s.contains(needle));
    assert!(said("no sensor data, holding", 22_400_000));
    assert!(said("sensor data back", 30_000_000));
}

/// The pilot's mode change stops every stream at once, deterministically.
#[test]
fn a_mode_change_stops_the_streams() {
    let script = Script {
        loiter_at_us: 20_000_000,
        ..Script::default()
    };
    let mut f = Flight::new(script);
    f.run_until(19_900_000);
    assert_eq!(f.core.status().phase, Phase::Engaged);
    f.run_until(25_000_000);
    assert_ne!(f.core.status().phase, Phase::Engaged);
    let after: Vec<&(u64, Outgoing)> = f
        .sent
        .iter()
        .filter(|(t, o)| {
            *t > 20_000_000
                && matches!(
                    o.command,
                    Command::PositionTarget { .. } | Command::GimbalAttitude { .. }
                )
        })
        .collect();
    assert!(after.is_empty(), "{} commands after LOITER", after.len());
}

/// Autopilot link lost for 3 s: nothing is commanded while it is gone; when traffic returns
/// the service waits for a fresh HEARTBEAT, then resumes.
#[test]
fn a_lost_autopilot_link_stops_commanding_until_a_fresh_heartbeat() {
    let script = Script {
        autopilot_off_us: (20_000_000, 23_000_000),
        ..Script::default()
    };
    let mut f = Flight::new(script);
    f.run_until(20_000_000);
    assert_eq!(f.core.status().phase, Phase::Engaged);
    f.run_until(22_900_000);
    assert_eq!(f.core.status().phase, Phase::LinkLost);
    // Link timeout 2 s after the last message (19.98 s); a setpoint period's slack.
    let lost = f.setpoints_between(22_300_000, 23_000_000);
    assert!(
        lost.is_empty(),
        "{} setpoints with the link lost",
        lost.len()
    );
    f.run_until(26_000_000);
    assert_eq!(f.core.status().phase, Phase::Engaged);
    assert!(!f.setpoints_between(24_100_000, 26_000_000).is_empty());
}

/// Camera silent, radio on: RF-only steps, at most one per frame period and each on new RSSI.
#[test]
fn camera_silence_runs_rf_only_steps_on_new_rssi() {
    let script = Script {
        camera_off_us: (20_000_000, 30_000_000),
        ..Script::default()
    };
    let mut f = Flight::new(script);
    f.run_until(20_000_000);
    let before = f.core.status();
    assert_eq!(before.rf_only_steps, 0);
    f.run_until(29_980_000);
    let after = f.core.status();
    assert_eq!(after.frames, before.frames, "no camera frames");
    assert!(!after.sensor_hold, "RSSI keeps the sensor failsafe off");
    // The last frame came at 19.5 s; the camera failsafe starts 2 s (camera_timeout_s) later,
    // at 22 s, and then steps at most every 0.5 s (frame_period_s), each on new RSSI: 16 or 17
    // steps by 29.98 s, depending on where the step's period falls against the samples'.
    let steps = after.rf_only_steps - before.rf_only_steps;
    assert!((16..=17).contains(&steps), "{steps} RF-only steps");
    // Every sample since the last frame is fused exactly once (the first step takes the six
    // that came from 19.5 s to 22 s), and no step runs without one.
    let fused = after.rssi_fused - before.rssi_fused;
    assert!(
        fused >= steps && fused <= 22,
        "{fused} RSSI samples fused in {steps} steps"
    );
    let texts = f.texts();
    assert!(texts
        .iter()
        .any(|(t, s)| *t > 20_000_000 && s.contains("camera silent")));
}

/// Another component takes primary gimbal control: the service stops its gimbal commands at
/// once and says so; when control is released to nobody it takes it again.
#[test]
fn gimbal_control_taken_away_stops_gimbal_commands() {
    let gcs = Source {
        system: 255,
        component: 190,
    };
    let status = |primary: Source| Event::GimbalManagerStatus {
        src: AP,
        gimbal_device_id: 154,
        primary,
    };
    let mut f = Flight::new(Script::default());
    f.run_until(10_000_000);
    let own = Source {
        system: 1,
        component: 191,
    };
    f.extra = vec![
        (
            10_010_000,
            Inbound {
                role: LinkRole::Autopilot,
                event: status(own),
            },
        ),
        (
            12_010_000,
            Inbound {
                role: LinkRole::Autopilot,
                event: status(gcs),
            },
        ),
        (
            16_010_000,
            Inbound {
                role: LinkRole::Autopilot,
                event: status(Source {
                    system: 0,
                    component: 0,
                }),
            },
        ),
    ];
    f.run_until(15_000_000);
    assert_eq!(
        f.core.status().gimbal_control,
        radiovis::service::GimbalControl::TakenBy(gcs)
    );
    let gimbal_between = |f: &Flight, a: u64, b: u64| {
        f.sent
            .iter()
            .filter(|(t, o)| {
                (a..b).contains(t) && matches!(o.command, Command::GimbalAttitude { .. })
            })
            .count()
    };
    assert!(gimbal_between(&f, 11_000_000, 12_000_000) > 0);
    assert_eq!(
        gimbal_between(&f, 12_020_000, 16_000_000),
        0,
        "gimbal commands while taken"
    );
    assert!(f
        .texts()
        .iter()
        .any(|(_, s)| s.contains("gimbal taken by 255/190")));
    // Released to nobody: taken again after the grace period (1.5 s), commands resume.
    f.run_until(20_000_000);
    assert_eq!(
        f.core.status().gimbal_control,
        radiovis::service::GimbalControl::InControl
    );
    assert!(gimbal_between(&f, 17_600_000, 20_000_000) > 0);
}

/// The autopilot reboots (its boot clock restarts): believed after three samples of the new
/// clock, vehicle state reset, and the operator must arm and enter GUIDED again (the script's
/// HEARTBEAT says armed and GUIDED, so it re-engages).
#[test]
fn an_autopilot_reboot_is_believed_after_three_samples_and_resets_the_vehicle() {
    let script = Script {
        reboot_at_us: 20_000_000,
        ..Script::default()
    };
    let mut f = Flight::new(script);
    f.run_until(19_990_000);
    let before = f.counters.snapshot().dropped(DropReason::Reordered);
    f.run_until(22_000_000);
    let texts = f.texts();
    let noticed = texts
        .iter()
        .find(|(_, s)| s.contains("reboot"))
        .map(|(t, _)| *t)
        .expect("reboot noticed");
    // Positions and attitudes every 60 ms: the third position sample of the new clock.
    assert!(
        (20_100_000..20_300_000).contains(&noticed),
        "noticed at {noticed} us"
    );
    let reordered = f.counters.snapshot().dropped(DropReason::Reordered) - before;
    assert!(
        reordered <= 4,
        "{reordered} samples dropped before the reboot was believed"
    );
    f.run_until(25_000_000);
    assert_eq!(f.core.status().phase, Phase::Engaged);
}
