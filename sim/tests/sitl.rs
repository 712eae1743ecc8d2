//! The SITL over loopback UDP: a scripted client (radiovis' own framing and message types)
//! plays the service/GCS (or, in external mode, the autopilot) and checks what the SITL says
//! and does; the last test runs the real service in-process beside it.
//!
//! Every await is under a timeout; every test stays well under 10 s of real time. Tests pace
//! themselves by the SITL's simulation time (the stamps of what it streams), not by sleeping.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use nalgebra::{UnitQuaternion, Vector3};
use radiovis::mavlink::dialect::{apm, radiovis as rv, Msg};
use radiovis::mavlink::link::{deframe, to_frame, Endpoint, Received};
use radiovis::mavlink::types::{Command, Source};
use radiovis::mavlink::{encode, MavHeader};
use radiovis_sim::sitl::{self, SitlAutopilot, SitlConfig, SitlReport};
use tokio::net::UdpSocket;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio::time::{timeout, Instant};

const T: Duration = Duration::from_secs(5);

/// One UDP socket of the scripted client, with the frames received but not yet consumed.
struct Peer {
    sock: UdpSocket,
    sitl: Option<SocketAddr>,
    queue: VecDeque<(MavHeader, Msg)>,
    seq: u8,
}

impl Peer {
    async fn bind() -> Self {
        Self {
            sock: UdpSocket::bind("127.0.0.1:0").await.unwrap(),
            sitl: None,
            queue: VecDeque::new(),
            seq: 0,
        }
    }

    /// A peer that talks first, to `sitl` (the SITL's udpin).
    async fn to(sitl: SocketAddr) -> Self {
        let mut p = Self::bind().await;
        p.sitl = Some(sitl);
        p
    }

    fn udpout(&self) -> Endpoint {
        Endpoint::UdpOut(self.sock.local_addr().unwrap())
    }

    /// The next frame, waiting at most until `deadline`.
    async fn next(&mut self, deadline: Instant) -> Option<(MavHeader, Msg)> {
        let mut buf = vec![0u8; 65_536];
        while self.queue.is_empty() {
            let left = deadline.saturating_duration_since(Instant::now());
            let (n, from) = timeout(left, self.sock.recv_from(&mut buf))
                .await
                .ok()?
                .ok()?;
            self.sitl = Some(from);
            for r in deframe(&buf[..n], None) {
                if let Received::Frame(f) = r {
                    self.queue.push_back((f.header, f.msg));
                }
            }
        }
        self.queue.pop_front()
    }

    /// Wait up to `within` for a frame that `f` maps to `Some`.
    async fn wait<R>(
        &mut self,
        within: Duration,
        what: &str,
        mut f: impl FnMut(&MavHeader, &Msg) -> Option<R>,
    ) -> R {
        let deadline = Instant::now() + within;
        while let Some((h, m)) = self.next(deadline).await {
            if let Some(r) = f(&h, &m) {
                return r;
            }
        }
        panic!("timed out waiting for {what}");
    }

    /// Forget every frame received so far, queued or still in the socket: what comes next
    /// was sent after this call.
    fn drain(&mut self) {
        self.queue.clear();
        let mut buf = vec![0u8; 65_536];
        while let Ok((_, from)) = self.sock.try_recv_from(&mut buf) {
            self.sitl = Some(from);
        }
    }

    /// The simulation time of the next LOCAL_POSITION_NED sent after this call, ms.
    async fn sim_time_ms(&mut self) -> u32 {
        self.drain();
        self.wait(T, "a LOCAL_POSITION_NED", |_, m| {
            local_position(m).map(|p| p.0)
        })
        .await
    }

    /// Wait until the SITL's LOCAL_POSITION_NED stamps show `ms` of simulation time passed.
    async fn wait_sim_ms(&mut self, ms: u32) {
        let from = self.sim_time_ms().await;
        self.wait(T, &format!("{ms} ms of simulation time"), |_, m| {
            local_position(m).filter(|p| p.0 >= from + ms).map(|_| ())
        })
        .await
    }

    /// Send `msg` as 1/191 `n` times, one per LOCAL_POSITION_NED the SITL streams (10 Hz of
    /// simulation time): a stream paced by the simulation's clock.
    async fn stream(&mut self, n: usize, msg: &Msg) {
        self.drain();
        self.stream_until(n, msg, |_| false).await;
    }

    /// [`Peer::stream`] until `done` holds for a position the SITL reports; whether it did.
    async fn stream_until(
        &mut self,
        n: usize,
        msg: &Msg,
        done: impl Fn(&Vector3<f64>) -> bool,
    ) -> bool {
        for _ in 0..n {
            self.send(191, msg.clone()).await;
            let p = self
                .wait(T, "the next LOCAL_POSITION_NED", |_, m| {
                    local_position(m).map(|p| p.1)
                })
                .await;
            if done(&p) {
                return true;
            }
        }
        false
    }

    async fn send_raw(&mut self, bytes: &[u8]) {
        let to = self.sitl.expect("heard the SITL first");
        timeout(T, self.sock.send_to(bytes, to))
            .await
            .unwrap()
            .unwrap();
    }

    /// Send `msg` as 1/`component` (the service is 1/191).
    async fn send(&mut self, component: u8, msg: Msg) {
        self.send_as(1, component, msg).await;
    }

    /// Send `msg` as `system`/`component` (a GCS is 255/190).
    async fn send_as(&mut self, system: u8, component: u8, msg: Msg) {
        let header = MavHeader {
            system_id: u32::from(system),
            component_id: component,
            sequence: self.seq,
        };
        self.seq = self.seq.wrapping_add(1);
        let bytes = to_frame(header, &msg, None);
        self.send_raw(&bytes).await;
    }

    /// Send a COMMAND_LONG to 1/`target` and return the COMMAND_ACK's result.
    async fn command(&mut self, target: u8, cmd: apm::MavCmd, p: [f32; 7]) -> apm::MavResult {
        self.send(191, command_long(target, cmd, p)).await;
        self.wait(T, &format!("ack of {cmd:?}"), |h, m| match m {
            Msg::Std(apm::MavMessage::COMMAND_ACK(a)) if a.command == cmd => {
                assert_eq!(h.component_id, target, "ack from the addressed component");
                assert_eq!((a.target_system, a.target_component), (1, 191));
                Some(a.result)
            }
            _ => None,
        })
        .await
    }

    /// Send a COMMAND_LONG to 1/`target` and assert it is accepted.
    async fn accept(&mut self, target: u8, cmd: apm::MavCmd, p: [f32; 7]) {
        let result = self.command(target, cmd, p).await;
        assert_eq!(result, apm::MavResult::MAV_RESULT_ACCEPTED, "{cmd:?}");
    }

    /// Wait for the first HEARTBEAT of any component.
    async fn first_heartbeat(&mut self) {
        self.wait(T, "first heartbeat", |_, m| heartbeat(m).map(|_| ()))
            .await
    }

    /// Wait for a HEARTBEAT of the autopilot (component 1); `what` names it.
    async fn autopilot_heartbeat(&mut self, what: &str) -> apm::HEARTBEAT_DATA {
        self.wait(T, what, |h, m| {
            heartbeat(m).filter(|_| h.component_id == 1).cloned()
        })
        .await
    }
}

/// DO_SET_MODE GUIDED (ArduPilot Copter mode 4).
const GUIDED: [f32; 7] = [1.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0];

/// COMPONENT_ARM_DISARM: arm.
const ARM: [f32; 7] = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];

/// NAV_TAKEOFF to `alt` m (no pitch, yaw or position given).
fn takeoff_to(alt: f32) -> [f32; 7] {
    [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, alt]
}

/// REQUEST_MESSAGE of message `id`.
fn request_message(id: f32) -> [f32; 7] {
    [id, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
}

/// The payload of `$msg` if it is the standard message `$name`.
macro_rules! std_payload {
    ($msg:expr, $name:ident) => {
        match $msg {
            Msg::Std(apm::MavMessage::$name(d)) => Some(d),
            _ => None,
        }
    };
}

/// COMMAND_LONG for component `target` of system 1.
fn command_long(target: u8, command: apm::MavCmd, p: [f32; 7]) -> Msg {
    radiovis::mavlink::encode::command_long(
        Source {
            system: 1,
            component: target,
        },
        command,
        p,
    )
}

/// The service's own setpoint message (position only, local NED) for the autopilot 1/1.
fn position_target(x: f32, y: f32, z: f32) -> Msg {
    let cmd = Command::PositionTarget {
        time_ms: 0,
        position_ned_m: Vector3::new(f64::from(x), f64::from(y), f64::from(z)),
    };
    encode(
        &cmd,
        Source {
            system: 1,
            component: 1,
        },
    )
}

/// GIMBAL_MANAGER_SET_ATTITUDE to 1/1: attitude `q` (w, x, y, z) with yaw locked to north, no
/// rates.
fn gimbal_manager_set(q: [f32; 4]) -> Msg {
    apm::MavMessage::GIMBAL_MANAGER_SET_ATTITUDE(apm::GIMBAL_MANAGER_SET_ATTITUDE_DATA {
        flags: apm::GimbalManagerFlags::GIMBAL_MANAGER_FLAGS_YAW_LOCK,
        q,
        angular_velocity_x: f32::NAN,
        angular_velocity_y: f32::NAN,
        angular_velocity_z: f32::NAN,
        target_system: 1,
        target_component: 1,
        gimbal_device_id: 0,
    })
    .into()
}

fn local_position(m: &Msg) -> Option<(u32, Vector3<f64>, Vector3<f64>)> {
    match m {
        Msg::Std(apm::MavMessage::LOCAL_POSITION_NED(d)) => Some((
            d.time_boot_ms,
            Vector3::new(d.x, d.y, d.z).cast(),
            Vector3::new(d.vx, d.vy, d.vz).cast(),
        )),
        _ => None,
    }
}

fn heartbeat(m: &Msg) -> Option<&apm::HEARTBEAT_DATA> {
    match m {
        Msg::Std(apm::MavMessage::HEARTBEAT(d)) => Some(d),
        _ => None,
    }
}

fn gimbal_q(d: &apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA) -> UnitQuaternion<f64> {
    UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        f64::from(d.q[0]),
        f64::from(d.q[1]),
        f64::from(d.q[2]),
        f64::from(d.q[3]),
    ))
}

fn pitch_of(q: &UnitQuaternion<f64>) -> f64 {
    (-(q * Vector3::x()).z).clamp(-1.0, 1.0).asin()
}

/// A SITL config sending to `ap` (autopilot link) and `sensors`, no GCS link; booted and
/// ready to arm at once, frames from simulation time 0.
fn config(ap: &Peer, sensors: Option<&Peer>, speedup: f64) -> SitlConfig {
    let mut cfg = SitlConfig {
        speedup,
        ..SitlConfig::default()
    };
    cfg.links.autopilot_link = ap.udpout();
    cfg.links.sensors_link = sensors.map(Peer::udpout);
    cfg.links.gcs_link = None;
    cfg.vehicle.arm_delay_s = Some(0.0);
    cfg.vehicle.boot_mode_change_s = 0.0;
    cfg.world.start_altitude_m = None;
    cfg
}

/// [`config`] for a simulated PX4 sending to `ap`, no sensors link, at speed-up 2.
fn px4_config(ap: &Peer) -> SitlConfig {
    let mut cfg = config(ap, None, 2.0);
    cfg.autopilot = SitlAutopilot::Simulated(radiovis::mavlink::AutopilotKind::Px4);
    cfg
}

struct Running {
    stop: oneshot::Sender<()>,
    task: JoinHandle<anyhow::Result<SitlReport>>,
}

/// A shutdown signal for a run: it resolves once the sender is used or dropped.
fn stop_signal() -> (oneshot::Sender<()>, impl std::future::Future<Output = ()>) {
    let (stop, rx) = oneshot::channel::<()>();
    (stop, async move {
        let _ = rx.await;
    })
}

fn start(cfg: SitlConfig) -> Running {
    let (stop, signal) = stop_signal();
    let task = tokio::spawn(sitl::run(cfg, signal));
    Running { stop, task }
}

impl Running {
    async fn stop(self) -> SitlReport {
        let _ = self.stop.send(());
        timeout(T, self.task)
            .await
            .expect("SITL stops on shutdown")
            .unwrap()
            .unwrap()
    }
}

/// GUIDED, arm and take off to `alt`, each command accepted.
async fn guided_arm_takeoff(ap: &mut Peer, alt: f32) {
    use apm::MavCmd as C;
    ap.accept(1, C::MAV_CMD_DO_SET_MODE, GUIDED).await;
    ap.accept(1, C::MAV_CMD_COMPONENT_ARM_DISARM, ARM).await;
    ap.accept(1, C::MAV_CMD_NAV_TAKEOFF, takeoff_to(alt)).await;
}

/// GUIDED, arm, take off to `alt`; returns when LOCAL_POSITION_NED shows the altitude.
async fn take_off(ap: &mut Peer, alt: f32) {
    guided_arm_takeoff(ap, alt).await;
    ap.wait(T, "climb to the takeoff altitude", |_, m| {
        local_position(m).filter(|(_, p, _)| p.z <= -(f64::from(alt) - 0.15))
    })
    .await;
}

#[test]
fn config_file_is_the_defaults() {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../config/sitl.toml");
    let cfg = SitlConfig::load(&path).unwrap();
    assert_eq!(cfg, SitlConfig::default());
}

#[tokio::test]
async fn heartbeats_of_autopilot_gimbal_radio_and_camera() {
    let mut ap = Peer::bind().await;
    let mut sensors = Peer::bind().await;
    let sitl = start(config(&ap, Some(&sensors), 2.0));
    let mut seen = [false; 2];
    ap.wait(T, "autopilot and gimbal heartbeats", |h, m| {
        let hb = heartbeat(m)?;
        match h.component_id {
            1 => {
                assert_eq!(hb.autopilot, apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
                assert_eq!(hb.mavtype, apm::MavType::MAV_TYPE_QUADROTOR);
                assert_eq!(hb.custom_mode, 0, "STABILIZE at boot");
                assert!(!hb
                    .base_mode
                    .contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
                seen[0] = true;
            }
            154 => {
                assert_eq!(hb.autopilot, apm::MavAutopilot::MAV_AUTOPILOT_INVALID);
                assert_eq!(hb.mavtype, apm::MavType::MAV_TYPE_GIMBAL);
                seen[1] = true;
            }
            _ => {}
        }
        (seen == [true; 2]).then_some(())
    })
    .await;
    let mut seen = [false; 2];
    sensors
        .wait(T, "radio and camera heartbeats", |h, m| {
            let hb = heartbeat(m)?;
            match h.component_id {
                25 => {
                    assert_eq!(hb.mavtype, apm::MavType::MAV_TYPE_GENERIC);
                    seen[0] = true;
                }
                100 => {
                    assert_eq!(hb.mavtype, apm::MavType::MAV_TYPE_CAMERA);
                    seen[1] = true;
                }
                c => panic!("unexpected heartbeat from component {c} on the sensors link"),
            }
            (seen == [true; 2]).then_some(())
        })
        .await;
    let report = sitl.stop().await;
    assert_eq!(report.drops.total(), 0, "{}", report.drops);
}

#[tokio::test]
async fn guided_takeoff_then_a_setpoint_is_followed_within_the_speed_limit() {
    let mut ap = Peer::bind().await;
    let sitl = start(config(&ap, None, 5.0));
    ap.first_heartbeat().await;
    take_off(&mut ap, 10.0).await;
    let hb = ap.autopilot_heartbeat("heartbeat").await;
    assert_eq!(hb.custom_mode, 4, "GUIDED");
    assert!(hb
        .base_mode
        .contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));

    let t0 = ap
        .wait(T, "LOCAL_POSITION_NED", |_, m| {
            local_position(m).map(|(ms, _, _)| ms)
        })
        .await;
    ap.send(191, position_target(100.0, 0.0, -10.0)).await;
    let mut max_speed: f64 = 0.0;
    let mut last_ms = 0;
    let (t_end, p_end) = ap
        .wait(Duration::from_secs(8), "arrival at N 100", |_, m| {
            let (ms, p, v) = local_position(m)?;
            assert!(ms >= last_ms, "time_boot_ms runs forward");
            last_ms = ms;
            max_speed = max_speed.max(v.xy().norm());
            (p.x > 99.9).then_some((ms, p))
        })
        .await;
    // ArduPilot's WPNAV_SPEED 1000 cm/s.
    assert!(max_speed <= 10.0 + 1e-3, "speed limit: {max_speed} m/s");
    assert!(max_speed > 9.5, "reached cruise speed: {max_speed} m/s");
    assert!(
        (p_end.z + 10.0).abs() < 0.1 && p_end.y.abs() < 0.1,
        "{p_end}"
    );
    // 100 m at 10 m/s with 2.5 m/s^2 ramps, braking and the gain-0.77 approach: 13.6 s.
    assert!(
        t_end - t0 > 13_000,
        "arrived after {} ms of sim time",
        t_end - t0
    );
    // GLOBAL_POSITION_INT around home: 100 m north is 9e-4 deg of latitude, 10 m up.
    let cfg = SitlConfig::default();
    let (lat, rel_alt) = ap
        .wait(T, "GLOBAL_POSITION_INT", |_, m| {
            std_payload!(m, GLOBAL_POSITION_INT).map(|d| (f64::from(d.lat) * 1e-7, d.relative_alt))
        })
        .await;
    assert!((lat - cfg.home.lat_deg - (100.0 / 6_378_137f64).to_degrees()).abs() < 2e-6);
    assert!((rel_alt - 10_000).abs() < 100, "{rel_alt} mm");
    let pct = ap
        .wait(T, "BATTERY_STATUS", |_, m| {
            std_payload!(m, BATTERY_STATUS).map(|d| d.battery_remaining)
        })
        .await;
    assert!((95..=100).contains(&pct), "{pct} %");
    let report = sitl.stop().await;
    let v = report.vehicle.unwrap();
    assert!(v.armed && !v.landed && v.custom_mode == 4);
}

#[tokio::test]
async fn gimbal_command_moves_at_the_rate_limit() {
    use apm::MavCmd as C;
    let mut ap = Peer::bind().await;
    let sitl = start(config(&ap, None, 2.0));
    ap.first_heartbeat().await;
    // Take primary control as the service does (1/191).
    let configure = [1.0, 191.0, -1.0, -1.0, 0.0, 0.0, 0.0];
    ap.accept(1, C::MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE, configure)
        .await;
    let status = ap
        .wait(T, "GIMBAL_MANAGER_STATUS", |_, m| {
            std_payload!(m, GIMBAL_MANAGER_STATUS).cloned()
        })
        .await;
    assert_eq!(
        (status.primary_control_sysid, status.primary_control_compid),
        (1, 191)
    );
    let info = ap
        .wait(T, "GIMBAL_MANAGER_INFORMATION", |_, m| {
            std_payload!(m, GIMBAL_MANAGER_INFORMATION).cloned()
        })
        .await;
    assert!((f64::from(info.pitch_min) + std::f64::consts::FRAC_PI_2).abs() < 1e-6);

    // From nadir to pitch -30 deg, yaw 0 relative to north.
    let target = UnitQuaternion::from_euler_angles(0.0, (-30f64).to_radians(), 0.0);
    let set = |q: &UnitQuaternion<f64>| {
        gimbal_manager_set([q.w as f32, q.i as f32, q.j as f32, q.k as f32])
    };
    // Someone without control is ignored.
    ap.send(42, set(&UnitQuaternion::from_euler_angles(0.0, 0.2, 1.0)))
        .await;
    ap.send(191, set(&target)).await;
    let mut samples: Vec<(f64, f64)> = Vec::new();
    ap.wait(T, "gimbal at -30 deg", |h, m| match m {
        Msg::Std(apm::MavMessage::GIMBAL_DEVICE_ATTITUDE_STATUS(d)) => {
            assert_eq!(h.component_id, 154, "from the gimbal device");
            assert!(d
                .flags
                .contains(apm::GimbalDeviceFlags::GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME));
            assert!(d.failure_flags.is_empty());
            let pitch = pitch_of(&gimbal_q(d));
            samples.push((f64::from(d.time_boot_ms) * 1e-3, pitch));
            ((pitch - (-30f64).to_radians()).abs() < 1e-3).then_some(())
        }
        _ => None,
    })
    .await;
    // The rate between any two reports is at most 1 rad/s; in mid-move it is 1 rad/s.
    let moving: Vec<_> = samples
        .windows(2)
        .filter(|w| w[1].0 > w[0].0)
        .map(|w| ((w[1].1 - w[0].1) / (w[1].0 - w[0].0), w[0].1, w[1].1))
        .collect();
    for (rate, _, _) in &moving {
        assert!(*rate <= 1.0 + 0.03, "rate {rate} rad/s");
    }
    let mid: Vec<f64> = moving
        .iter()
        .filter(|(_, a, b)| *a > -1.4 && *b < -0.6)
        .map(|(r, _, _)| *r)
        .collect();
    assert!(!mid.is_empty(), "{samples:?}");
    for r in &mid {
        assert!((r - 1.0).abs() < 0.03, "mid-move rate {r} rad/s");
    }
    let report = sitl.stop().await;
    assert_eq!(
        report.drops.get(sitl::DROP_NOT_IN_CONTROL),
        1,
        "{}",
        report.drops
    );
}

#[tokio::test]
async fn detections_every_frame_and_rssi_every_t_rf_frames_in_sim_time() {
    let mut ap = Peer::bind().await;
    let mut sensors = Peer::bind().await;
    let mut cfg = config(&ap, Some(&sensors), 10.0);
    // The target stays right below the vehicle's takeoff point.
    cfg.world.target_start_ne_m = [0.0, 0.0];
    cfg.world.target_drift_m = [0.0, 0.0];
    cfg.world.target_step_cov_m2 = [[1e-6, 0.0], [0.0, 1e-6]];
    let sitl = start(cfg);
    ap.first_heartbeat().await;
    take_off(&mut ap, 10.0).await;

    let mut detections: Vec<rv::RADIOVIS_DETECTION_DATA> = Vec::new();
    let mut rssi: Vec<rv::RADIOVIS_RSSI_DATA> = Vec::new();
    sensors
        .wait(T, "60 camera frames", |h, m| {
            match m {
                Msg::Rv(rv::MavMessage::RADIOVIS_DETECTION(d)) => {
                    assert_eq!(h.component_id, 100);
                    detections.push(d.clone());
                }
                Msg::Rv(rv::MavMessage::RADIOVIS_RSSI(d)) => {
                    assert_eq!(h.component_id, 25);
                    rssi.push(d.clone());
                }
                _ => {}
            }
            (detections.len() >= 60).then_some(())
        })
        .await;
    let report = sitl.stop().await;

    // One detection message per frame, at the frame period, stamped in simulation time.
    for (k, d) in detections.iter().enumerate() {
        assert_eq!(d.frame_seq as usize, k, "consecutive frames from 0");
        assert_eq!(
            d.time_usec,
            k as u64 * 500_000,
            "frame {k} at k x 0.5 s of sim time"
        );
        match d.detected {
            1 => assert!((0.0..=1.0).contains(&d.u) && (0.0..=1.0).contains(&d.v)),
            0 => assert!(d.u.is_nan() && d.v.is_nan()),
            x => panic!("detected = {x}"),
        }
    }
    // RSSI with frames 0, 10, 20, ... and only those.
    let rf_frames: Vec<u64> = rssi.iter().map(|r| r.time_usec / 500_000).collect();
    let expected: Vec<u64> = (0..60).filter(|k| k % 10 == 0).collect();
    assert_eq!(rf_frames, expected);
    assert!(rssi.iter().all(|r| r.time_usec % 5_000_000 == 0));
    // Airborne above the target: detected in most frames (Upsilon(10 m) = 0.93).
    let late: Vec<_> = report
        .frames
        .iter()
        .filter(|r| r.uav_ned_m[2] < -9.5)
        .collect();
    assert!(late.len() > 20);
    assert!(late.iter().all(|r| r.in_fov));
    let hits = late.iter().filter(|r| r.detected).count();
    assert!(hits * 10 >= late.len() * 7, "{hits} of {}", late.len());
    // The messages say what the truth says.
    for d in &detections {
        let row = &report.frames[d.frame_seq as usize];
        assert_eq!(row.detected, d.detected == 1);
        assert_eq!(row.rssi_dbm.is_some(), d.frame_seq % 10 == 0);
    }
    for r in &rssi {
        let row = &report.frames[(r.time_usec / 500_000) as usize];
        assert!((row.rssi_dbm.unwrap() - f64::from(r.rssi_dbm)).abs() < 1e-3);
    }
    assert_eq!(
        report.first_detection_frame,
        report
            .frames
            .iter()
            .find(|r| r.detected)
            .map(|r| r.frame_seq)
    );
}

/// DO_SET_MODE OFFBOARD (PX4 main mode 6).
const OFFBOARD: [f32; 7] = [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0];

/// PX4 on the ground: a setpoint stream 5 m up (10 Hz of simulation time), OFFBOARD and ARM
/// accepted, and the climb to the setpoint while the stream goes on (10 s of simulation time
/// at most).
async fn offboard_climb(ap: &mut Peer) {
    use apm::MavCmd as C;
    let target = position_target(0.0, 0.0, -5.0);
    ap.stream(12, &target).await;
    ap.accept(1, C::MAV_CMD_DO_SET_MODE, OFFBOARD).await;
    ap.accept(1, C::MAV_CMD_COMPONENT_ARM_DISARM, ARM).await;
    assert!(
        ap.stream_until(100, &target, |p| p.z < -4.8).await,
        "climbed to 5 m in OFFBOARD"
    );
}

#[tokio::test]
async fn px4_offboard_needs_a_setpoint_stream() {
    use apm::{MavCmd as C, MavResult as R};
    let mut ap = Peer::bind().await;
    let sitl = start(px4_config(&ap));
    let hb = ap.autopilot_heartbeat("PX4 heartbeat").await;
    assert_eq!(hb.autopilot, apm::MavAutopilot::MAV_AUTOPILOT_PX4);
    assert_eq!(hb.custom_mode, 1 << 16, "MANUAL");
    assert_eq!(
        ap.command(1, C::MAV_CMD_DO_SET_MODE, OFFBOARD).await,
        R::MAV_RESULT_DENIED
    );

    offboard_climb(&mut ap).await;
    // Stop streaming: after COM_OF_LOSS_T (1 s) PX4 without RC returns (AUTO.RTL) and climbs
    // towards RTL_RETURN_ALT (30 m), as measured on PX4 SIH.
    let rtl = (5u32 << 24) | (4 << 16);
    ap.wait(T, "AUTO.RTL after the setpoints stop", |h, m| {
        heartbeat(m)
            .filter(|hb| h.component_id == 1 && hb.custom_mode == rtl)
            .map(|_| ())
    })
    .await;
    ap.wait(T, "the RTL climb above 6 m", |_, m| {
        local_position(m).filter(|(_, p, _)| p.z < -6.0).map(|_| ())
    })
    .await;
    let report = sitl.stop().await;
    let v = report.vehicle.unwrap();
    assert!(v.armed && !v.landed, "{v:?}");
}

#[tokio::test]
async fn px4_hold_before_the_stream_stops_keeps_holding() {
    use apm::MavCmd as C;
    let mut ap = Peer::bind().await;
    let sitl = start(px4_config(&ap));
    ap.autopilot_heartbeat("PX4 heartbeat").await;
    offboard_climb(&mut ap).await;
    // The companion hands over to Hold, then stops: AUTO.LOITER stays, no RTL.
    let loiter = [1.0, 4.0, 3.0, 0.0, 0.0, 0.0, 0.0];
    ap.accept(1, C::MAV_CMD_DO_SET_MODE, loiter).await;
    // Past COM_OF_LOSS_T (1 s) with no setpoints: 3 s of simulation time.
    ap.wait_sim_ms(3000).await;
    let report = sitl.stop().await;
    let v = report.vehicle.unwrap();
    assert_eq!(v.custom_mode, (3u32 << 24) | (4 << 16), "AUTO.LOITER");
    assert!(
        v.armed && !v.landed && (v.position_ned_m[2] + 5.0).abs() < 0.3,
        "{v:?}"
    );
}

#[tokio::test]
async fn external_mode_without_a_vehicle_pose_stops_with_the_cause() {
    let ap = Peer::bind().await; // a PX4 `-m gimbal` instance: it never sends its pose
    let sensors = Peer::bind().await;
    let mut cfg = config(&ap, Some(&sensors), 10.0);
    cfg.autopilot = SitlAutopilot::External;
    cfg.external_pose_timeout_s = 2.0;
    let started = Instant::now();
    let (_stop, signal) = stop_signal();
    let result = timeout(T, sitl::run(cfg, signal))
        .await
        .expect("the episode stops by itself");
    let err = result.expect_err("no pose is an error").to_string();
    assert!(err.contains("LOCAL_POSITION_NED"), "{err}");
    assert!(err.contains("onboard"), "{err}");
    assert!(err.contains("-m gimbal"), "{err}");
    // 2 s of simulation time at speed-up 10.
    assert!(
        started.elapsed() < Duration::from_secs(3),
        "{:?}",
        started.elapsed()
    );
}

#[tokio::test]
async fn garbage_is_counted_not_fatal() {
    use apm::MavCmd as C;
    let mut ap = Peer::bind().await;
    let sitl = start(config(&ap, None, 2.0));
    ap.first_heartbeat().await;
    // Not MAVLink at all.
    ap.send_raw(b"\x00\x01garbage\xfe\x09").await;
    // A frame with a broken CRC.
    let mut bad = to_frame(
        MavHeader {
            system_id: 1,
            component_id: 191,
            sequence: 0,
        },
        &position_target(1.0, 2.0, -3.0),
        None,
    );
    *bad.last_mut().unwrap() ^= 0x5a;
    ap.send_raw(&bad).await;
    // A setpoint with a NaN coordinate, a command for system 7, an empty datagram.
    ap.send(191, position_target(f32::NAN, 0.0, -10.0)).await;
    let other = radiovis::mavlink::encode::command_long(
        Source {
            system: 7,
            component: 1,
        },
        C::MAV_CMD_COMPONENT_ARM_DISARM,
        [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    ap.send(191, other).await;
    ap.send_raw(&[]).await;
    // A non-unit quaternion for the gimbal.
    ap.send(191, gimbal_manager_set([3.0, 0.0, 0.0, 0.0])).await;
    // Still alive: a valid command is answered.
    ap.accept(1, C::MAV_CMD_DO_SET_MODE, GUIDED).await;
    let hb = ap
        .wait(T, "GUIDED heartbeat", |h, m| {
            heartbeat(m)
                .filter(|hb| h.component_id == 1 && hb.custom_mode == 4)
                .cloned()
        })
        .await;
    assert!(
        !hb.base_mode
            .contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
        "the command for system 7 was not obeyed"
    );
    let report = sitl.stop().await;
    let d = &report.drops;
    assert!(d.get("malformed") >= 2, "{d}");
    assert_eq!(d.get("not_finite"), 1, "{d}");
    assert_eq!(d.get("out_of_range"), 1, "{d}");
    assert_eq!(d.get(sitl::DROP_NOT_FOR_US), 1, "{d}");
}

#[tokio::test]
async fn truth_csv_is_written_and_max_sim_s_stops_the_run() {
    let ap = Peer::bind().await;
    let dir = std::env::temp_dir().join(format!("radiovis-sitl-{}", std::process::id()));
    let path = dir.join("truth.csv");
    let mut cfg = config(&ap, None, 20.0);
    cfg.truth_path = Some(path.clone());
    cfg.max_sim_s = Some(5.0);
    let report = timeout(T, sitl::run(cfg, std::future::pending::<()>()))
        .await
        .expect("stops by itself at max_sim_s")
        .unwrap();
    assert!(
        (report.sim_time_s - 5.0).abs() < 0.05,
        "{}",
        report.sim_time_s
    );
    assert_eq!(report.frames.len(), 11, "frames at 0, 0.5, ..., 5 s");
    let text = std::fs::read_to_string(&path).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap();
    assert_eq!(header, radiovis_sim::sitl::TruthRow::CSV_HEADER);
    let columns = header.split(',').count();
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), report.frames.len());
    for (line, row) in rows.iter().zip(&report.frames) {
        let cells: Vec<&str> = line.split(',').collect();
        assert_eq!(cells.len(), columns, "{line}");
        assert_eq!(cells[1].parse::<u32>().unwrap(), row.frame_seq);
        assert!((cells[0].parse::<f64>().unwrap() - row.sim_time_s).abs() < 1e-6);
        assert!((cells[2].parse::<f64>().unwrap() - row.target_ne_m[0]).abs() < 1e-3);
        // rssi_dbm is empty except on RF frames.
        assert_eq!(cells[14].is_empty(), row.frame_seq % 10 != 0, "{line}");
    }
    assert_eq!(report.truth_path.as_deref(), Some(path.as_path()));
    let _ = std::fs::remove_dir_all(&dir);
}

#[tokio::test]
async fn external_autopilot_gimbal_device() {
    use apm::MavCmd as C;
    let mut ap = Peer::bind().await; // plays a real ArduPilot
    let mut sensors = Peer::bind().await; // radiovis messages never travel through ArduPilot
    let mut cfg = config(&ap, Some(&sensors), 2.0);
    cfg.autopilot = SitlAutopilot::External;
    let sitl = start(cfg);
    // The device asks the autopilot for its pose streams and says it is a gimbal.
    let mut asked = Vec::new();
    ap.wait(T, "pose stream requests", |h, m| {
        if let Msg::Std(apm::MavMessage::COMMAND_LONG(d)) = m {
            assert_eq!(h.component_id, 154);
            assert_eq!(d.command, C::MAV_CMD_SET_MESSAGE_INTERVAL);
            assert_eq!((d.target_system, d.target_component), (1, 1));
            asked.push(d.param1 as u32);
        }
        if let Some(hb) = heartbeat(m) {
            assert_eq!(
                h.component_id, 154,
                "only the gimbal device has a heartbeat here"
            );
            assert_eq!(hb.mavtype, apm::MavType::MAV_TYPE_GIMBAL);
        }
        (asked.contains(&32) && asked.contains(&30)).then_some(())
    })
    .await;
    // ArduPilot: MAV_CMD_REQUEST_MESSAGE(283) until GIMBAL_DEVICE_INFORMATION arrives.
    ap.accept(154, C::MAV_CMD_REQUEST_MESSAGE, request_message(283.0))
        .await;
    let info = ap
        .wait(T, "GIMBAL_DEVICE_INFORMATION", |h, m| match m {
            Msg::Std(apm::MavMessage::GIMBAL_DEVICE_INFORMATION(d)) => {
                assert_eq!(h.component_id, 154);
                Some(d.clone())
            }
            _ => None,
        })
        .await;
    assert!((f64::from(info.pitch_min) + std::f64::consts::FRAC_PI_2).abs() < 1e-6);
    assert!((f64::from(info.pitch_max) - 30f64.to_radians()).abs() < 1e-6);

    // The autopilot's pose, then a device attitude command with yaw relative to the vehicle.
    let pose = |ms: u32| -> [Msg; 2] {
        [
            apm::MavMessage::LOCAL_POSITION_NED(apm::LOCAL_POSITION_NED_DATA {
                time_boot_ms: ms,
                x: 3.0,
                y: 4.0,
                z: -10.0,
                vx: 0.0,
                vy: 0.0,
                vz: 0.0,
            })
            .into(),
            apm::MavMessage::ATTITUDE(apm::ATTITUDE_DATA {
                time_boot_ms: ms,
                roll: 0.0,
                pitch: 0.0,
                yaw: 0.5,
                rollspeed: 0.0,
                pitchspeed: 0.0,
                yawspeed: 0.0,
            })
            .into(),
        ]
    };
    for m in pose(1000) {
        ap.send(1, m).await;
    }
    let q = UnitQuaternion::from_euler_angles(0.0, (-45f64).to_radians(), 0.2);
    let set: Msg =
        apm::MavMessage::GIMBAL_DEVICE_SET_ATTITUDE(apm::GIMBAL_DEVICE_SET_ATTITUDE_DATA {
            q: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
            angular_velocity_x: f32::NAN,
            angular_velocity_y: f32::NAN,
            angular_velocity_z: f32::NAN,
            flags: apm::GimbalDeviceFlags::GIMBAL_DEVICE_FLAGS_ROLL_LOCK
                | apm::GimbalDeviceFlags::GIMBAL_DEVICE_FLAGS_PITCH_LOCK,
            target_system: 1,
            target_component: 154,
        })
        .into();
    ap.send(1, set).await;
    let mut stamps = Vec::new();
    ap.wait(T, "the device at the commanded attitude", |_, m| match m {
        Msg::Std(apm::MavMessage::GIMBAL_DEVICE_ATTITUDE_STATUS(d)) => {
            assert!(d
                .flags
                .contains(apm::GimbalDeviceFlags::GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME));
            assert!(d.failure_flags.is_empty());
            stamps.push(d.time_boot_ms);
            let got = gimbal_q(d);
            let axis = got * Vector3::x();
            let want = q * Vector3::x();
            ((axis - want).norm() < 1e-3).then_some(())
        }
        _ => None,
    })
    .await;
    // At >= 1 Hz (10 Hz here) of simulation time.
    assert!(stamps.windows(2).all(|w| w[1] - w[0] <= 1000), "{stamps:?}");
    for m in pose(2000) {
        ap.send(1, m).await;
    }
    // Two camera frames on (the second made after the pose arrived), in simulation time.
    sensors.drain();
    for k in 0..2 {
        sensors
            .wait(
                T,
                &format!("camera frame {k} after the pose"),
                |_, m| match m {
                    Msg::Rv(rv::MavMessage::RADIOVIS_DETECTION(_)) => Some(()),
                    _ => None,
                },
            )
            .await;
    }
    let report = sitl.stop().await;
    assert!(report.vehicle.is_none());
    let last = report.frames.last().unwrap();
    assert_eq!(last.uav_ned_m, [3.0, 4.0, -10.0]);
    // Earth-frame yaw of the camera = vehicle yaw + relative yaw.
    assert!((last.gimbal_yaw_rad - 0.7).abs() < 1e-3, "{last:?}");
    assert!((last.gimbal_pitch_rad + 45f64.to_radians()).abs() < 1e-3);
}

#[tokio::test]
async fn message_intervals_are_per_link() {
    use apm::MavCmd as C;
    let mut ap = Peer::bind().await;
    let mut cfg = config(&ap, None, 5.0);
    cfg.stream_defaults = false;
    let (sitl, gcs_addr) = with_gcs(cfg).await;
    let count_lpn = |frames: &[(MavHeader, Msg)]| {
        frames
            .iter()
            .filter_map(|(_, m)| local_position(m))
            .collect::<Vec<_>>()
    };
    async fn collect(p: &mut Peer, for_: Duration) -> Vec<(MavHeader, Msg)> {
        let deadline = Instant::now() + for_;
        let mut out = Vec::new();
        while let Some(f) = p.next(deadline).await {
            out.push(f);
        }
        out
    }
    // Like a real ArduPilot: no telemetry stream before SET_MESSAGE_INTERVAL.
    let quiet = collect(&mut ap, Duration::from_millis(600)).await;
    assert!(quiet.iter().any(|(_, m)| heartbeat(m).is_some()));
    assert!(count_lpn(&quiet).is_empty());
    let interval = [32.0, 100_000.0, 0.0, 0.0, 0.0, 0.0, 0.0];
    ap.accept(1, C::MAV_CMD_SET_MESSAGE_INTERVAL, interval)
        .await;
    let streamed = count_lpn(&collect(&mut ap, Duration::from_secs(1)).await);
    // 1 s of real time = 5 s of simulation time at 10 Hz.
    assert!(
        (40..=60).contains(&streamed.len()),
        "{} messages",
        streamed.len()
    );
    assert!(
        streamed.windows(2).all(|w| w[1].0 - w[0].0 == 100),
        "100 ms of sim time apart"
    );

    // The GCS link has its own intervals: nothing streams there.
    let mut gcs = Peer::to(gcs_addr).await;
    gcs.send(190, gcs_heartbeat()).await;
    gcs.autopilot_heartbeat("autopilot heartbeat on the GCS link")
        .await;
    assert!(count_lpn(&collect(&mut gcs, Duration::from_millis(500)).await).is_empty());
    // REQUEST_MESSAGE answers once, on the link it came from.
    gcs.accept(1, C::MAV_CMD_REQUEST_MESSAGE, request_message(33.0))
        .await;
    gcs.wait(T, "GLOBAL_POSITION_INT on the GCS link", |_, m| {
        std_payload!(m, GLOBAL_POSITION_INT).map(|_| ())
    })
    .await;
    let report = sitl.stop().await;
    assert_eq!(report.drops.total(), 0, "{}", report.drops);
}

/// An OS-chosen free UDP address on loopback (bound, read, released).
fn free_addr() -> SocketAddr {
    let s = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
    s.local_addr().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn end_to_end_with_the_service() {
    use radiovis::service::supervisor::Phase;
    let (ap, sensors) = (free_addr(), free_addr());
    let mut service_cfg = radiovis::config::Config::default();
    service_cfg.links.autopilot = Endpoint::UdpIn(ap);
    service_cfg.links.sensors = Some(Endpoint::UdpIn(sensors));
    service_cfg.autopilot.auto_start = true;
    service_cfg.autopilot.kind = Some(radiovis::mavlink::AutopilotKind::ArduPilot);
    service_cfg.filter.particles = 1000;
    service_cfg.service.status_period_s = 1.0;
    service_cfg.validate("test").unwrap();

    let mut sitl_cfg = SitlConfig {
        speedup: 3.0,
        ..SitlConfig::default()
    };
    sitl_cfg.links.autopilot_link = Endpoint::UdpOut(ap);
    sitl_cfg.links.sensors_link = Some(Endpoint::UdpOut(sensors));
    sitl_cfg.links.gcs_link = None;
    // ArduPilot's boot (the mode switch at 2 s) and EKF wait (arming at 6 s), shortened.
    sitl_cfg.vehicle.boot_mode_change_s = 2.0;
    sitl_cfg.vehicle.arm_delay_s = Some(6.0);

    let (svc_stop, svc_rx) = oneshot::channel::<()>();
    let (service_status_tx, mut service_status_rx) =
        tokio::sync::watch::channel(radiovis::service::Status::initial());
    let service = tokio::spawn(radiovis::service::run_with_status(
        service_cfg,
        radiovis::service::RunOptions::default(),
        async move {
            let _ = svc_rx.await;
        },
        service_status_tx,
    ));
    let sitl = start(sitl_cfg);

    // The service waits for the boot and the EKF, flies GUIDED, arms, takes off and engages.
    timeout(Duration::from_secs(15), async {
        loop {
            if service_status_rx.borrow().phase == Phase::Engaged {
                break;
            }
            service_status_rx.changed().await.unwrap();
        }
    })
    .await
    .expect("the service engages");
    // Camera frames fused and the vehicle moved under the service's setpoints (the distance
    // flown while engaged is the status's energy).
    timeout(Duration::from_secs(10), async {
        loop {
            let s = service_status_rx.borrow().clone();
            if s.frames > 5 && s.energy_used_m > 0.6 {
                break;
            }
            service_status_rx.changed().await.unwrap();
        }
    })
    .await
    .expect("the service fuses frames and flies");
    let report = sitl.stop().await;
    let _ = svc_stop.send(());
    let status = timeout(T, service).await.unwrap().unwrap().unwrap();

    eprintln!(
        "service: {} frames, drops {}; SITL: {} frames in, drops {}",
        status.frames,
        status.counters.drops_line(),
        report.frames_in,
        report.drops
    );
    assert!(
        status.frames > 5,
        "the service processed camera frames: {status:?}"
    );
    use radiovis::mavlink::DropReason as D;
    for reason in [
        D::Malformed,
        D::UnknownSource,
        D::FutureTimestamp,
        D::Reordered,
        D::OutOfRange,
        D::NotFinite,
    ] {
        assert_eq!(
            status.counters.dropped(reason),
            0,
            "service dropped {reason:?}: {}",
            status.counters.drops_line()
        );
    }
    for reason in [
        "malformed",
        "not_finite",
        "out_of_range",
        "not_for_us",
        "not_in_control",
    ] {
        assert_eq!(
            report.drops.get(reason),
            0,
            "SITL dropped {reason}: {}",
            report.drops
        );
    }
    let v = report.vehicle.unwrap();
    assert!(v.armed && v.custom_mode == 4, "{v:?}");
    let last = report.frames.last().unwrap();
    assert!(
        last.uav_ned_m[2] < -8.0,
        "airborne at the search altitude: {last:?}"
    );
    let moved = (last.uav_ned_m[0].powi(2) + last.uav_ned_m[1].powi(2)).sqrt();
    assert!(
        moved > 0.5,
        "the vehicle moved under the service's setpoints: {last:?}"
    );
}

fn gcs_heartbeat() -> Msg {
    apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: apm::MavType::MAV_TYPE_GCS,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: apm::MavModeFlag::empty(),
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
    .into()
}

/// A SITL with a GCS link on an OS-chosen port; returns it running and the GCS's address.
async fn with_gcs(mut cfg: SitlConfig) -> (Running, SocketAddr) {
    cfg.links.gcs_link = Some(Endpoint::UdpIn(SocketAddr::from(([127, 0, 0, 1], 0))));
    let sitl = sitl::Sitl::bind(cfg).await.unwrap();
    let gcs_addr = sitl.local_addrs().gcs.unwrap();
    let (stop, signal) = stop_signal();
    let task = tokio::spawn(sitl.run(signal));
    (Running { stop, task }, gcs_addr)
}

#[tokio::test]
async fn a_gcs_gets_autopilot_version_parameters_and_gap_free_sequences_per_component() {
    use apm::MavCmd as C;
    let ap = Peer::bind().await;
    let (sitl, gcs_addr) = with_gcs(config(&ap, None, 5.0)).await;
    let mut gcs = Peer::to(gcs_addr).await;
    gcs.send_as(255, 190, gcs_heartbeat()).await;
    // Every sender's sequence numbers run without gaps on the shared link (a ground station
    // counts loss per component).
    let mut last: std::collections::HashMap<u8, u8> = Default::default();
    let mut counted = 0;
    let deadline = Instant::now() + Duration::from_secs(1);
    while let Some((h, _)) = gcs.next(deadline).await {
        if let Some(prev) = last.insert(h.component_id, h.sequence) {
            assert_eq!(
                h.sequence,
                prev.wrapping_add(1),
                "component {}",
                h.component_id
            );
            counted += 1;
        }
    }
    assert!(last.contains_key(&1) && last.contains_key(&154), "{last:?}");
    assert!(counted > 50, "{counted}");
    // MAVSDK's info: AUTOPILOT_VERSION on request.
    // (accept() sends as 1/191: the ack comes back to it on this link.)
    gcs.accept(1, C::MAV_CMD_REQUEST_MESSAGE, request_message(148.0))
        .await;
    let caps = gcs
        .wait(T, "AUTOPILOT_VERSION", |h, m| match m {
            Msg::Std(apm::MavMessage::AUTOPILOT_VERSION(d)) if h.component_id == 1 => {
                Some(d.capabilities)
            }
            _ => None,
        })
        .await;
    assert!(caps.contains(apm::MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2));
    // A parameter by name, on this link: WPNAV_SPEED in cm/s.
    let read = apm::MavMessage::PARAM_REQUEST_READ(apm::PARAM_REQUEST_READ_DATA {
        param_index: -1,
        target_system: 1,
        target_component: 1,
        param_id: "WPNAV_SPEED".into(),
    });
    gcs.send_as(255, 190, read.into()).await;
    let value = gcs
        .wait(T, "PARAM_VALUE", |_, m| {
            std_payload!(m, PARAM_VALUE).map(|d| d.param_value)
        })
        .await;
    assert_eq!(value, 1000.0);
    let report = sitl.stop().await;
    assert_eq!(report.drops.total(), 0, "{}", report.drops);
}

#[tokio::test]
async fn the_companion_and_the_gcs_reach_each_other_through_the_autopilot() {
    let mut ap = Peer::bind().await;
    let (sitl, gcs_addr) = with_gcs(config(&ap, None, 2.0)).await;
    let mut gcs = Peer::to(gcs_addr).await;
    gcs.send_as(255, 190, gcs_heartbeat()).await;
    ap.first_heartbeat().await;
    // The service's HEARTBEAT and STATUSTEXT (1/191) reach the GCS.
    let service_hb = encode(
        &Command::Heartbeat { system_status: 4 },
        Source {
            system: 0,
            component: 0,
        },
    );
    ap.send(191, service_hb).await;
    let text = encode(
        &Command::StatusText {
            severity: 6,
            text: "radiovis: engaged".into(),
        },
        Source {
            system: 0,
            component: 0,
        },
    );
    ap.send(191, text).await;
    let got = gcs
        .wait(T, "the service's STATUSTEXT", |h, m| match m {
            Msg::Std(apm::MavMessage::STATUSTEXT(d)) if h.component_id == 191 => {
                Some(d.text.to_str().unwrap_or("").to_string())
            }
            _ => None,
        })
        .await;
    assert_eq!(got, "radiovis: engaged");
    // A GCS command for the companion reaches it, not answered by the SITL.
    let cmd = radiovis::mavlink::encode::command_long(
        Source {
            system: 1,
            component: 191,
        },
        apm::MavCmd::MAV_CMD_DO_SET_MODE,
        [1.0, 4.0, 0.0, 0.0, 0.0, 0.0, 0.0],
    );
    gcs.send_as(255, 190, cmd).await;
    ap.wait(T, "the GCS command for 1/191", |h, m| match m {
        Msg::Std(apm::MavMessage::COMMAND_LONG(d)) if h.system_id == 255 => {
            assert_eq!(d.target_component, 191);
            Some(())
        }
        _ => None,
    })
    .await;
    // radiovis messages do not cross the autopilot.
    ap.send(100, sitl::messages::detection(1, 0, None, 0.0, 0))
        .await;
    let deadline = Instant::now() + Duration::from_millis(300);
    while let Some((_, m)) = gcs.next(deadline).await {
        assert!(!matches!(m, Msg::Rv(_)), "{m:?}");
    }
    let report = sitl.stop().await;
    assert!(report.forwarded >= 2, "{}", report.forwarded);
}

/// The documented failure: setpoints streamed to a landed ArduPilot in GUIDED; NAV_TAKEOFF is
/// accepted, the next setpoint replaces it, the copter never leaves the ground and disarms.
#[tokio::test]
async fn setpoints_on_the_ground_leave_an_ardupilot_landed_and_it_disarms() {
    let mut ap = Peer::bind().await;
    let sitl = start(config(&ap, None, 10.0));
    ap.first_heartbeat().await;
    guided_arm_takeoff(&mut ap, 10.0).await;
    // 4 Hz of simulation time (every 25 ms at speed-up 10) for 15 s of simulation time.
    let start_real = Instant::now();
    let mut highest: f64 = 0.0;
    let mut disarmed = false;
    while start_real.elapsed() < Duration::from_millis(1500) {
        ap.send(191, position_target(0.0, 0.0, -10.0)).await;
        let deadline = Instant::now() + Duration::from_millis(25);
        while let Some((h, m)) = ap.next(deadline).await {
            if let Some((_, p, _)) = local_position(&m) {
                highest = highest.max(-p.z);
            }
            if let Some(hb) = heartbeat(&m).filter(|_| h.component_id == 1) {
                disarmed |= !hb
                    .base_mode
                    .contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            }
        }
    }
    assert!(highest < 0.01, "it climbed to {highest} m");
    assert!(disarmed, "disarmed on the ground (DISARM_DELAY)");
    let report = sitl.stop().await;
    let v = report.vehicle.unwrap();
    assert!(v.landed && !v.armed, "{v:?}");
}
