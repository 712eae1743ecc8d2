//! Scripted peers for the service loopback tests: a fake autopilot (ArduPilot- or PX4-like,
//! with a gimbal device as component 154), fake sensors (radio receiver 1/25 and camera
//! detector 1/100), each recording every frame the service sends it ([`Recorder`]), and a
//! harness that runs `radiovis::service::run_with_status` against them on 127.0.0.1, set up
//! with [`Harness::builder`].
//!
//! The service is configured with `udpout:` endpoints pointing at sockets bound here; the fakes
//! learn the service's own socket from the first frame it sends (its 1 Hz HEARTBEAT goes out at
//! start) and reply to that address. Every wait is bounded by a timeout and waits for a
//! condition (a recorded frame, a status); none sleeps for a fixed time.

#![allow(dead_code)]

mod recorder;

pub use recorder::{Recorder, Stamped};

use std::collections::VecDeque;
use std::future::Future;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU8, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::{MavHeader, Message};
use nalgebra::UnitQuaternion;
use radiovis::config::Config;
use radiovis::mavlink::{
    apm, deframe, radiovis as rv, to_frame, DropReason, Msg, Received, Signing, SigningOptions,
};
use radiovis::service::counters::CounterSnapshot;
use radiovis::service::supervisor::Phase;
use radiovis::service::{run_with_status, RunOptions, Status};
use tokio::net::UdpSocket;
use tokio::sync::{oneshot, watch};
use tokio::task::JoinHandle;

/// Flight modes and command numbers, as the service names them.
pub use radiovis::mavlink::consts::{ardupilot, command, px4};

/// The service's own ids (defaults).
pub const SERVICE_SYS: u8 = 1;
pub const SERVICE_COMP: u8 = 191;

pub const KEY: [u8; 32] = *b"radiovis-loopback-test-key-32b!!";

/// Bound a future by `secs` of real time.
pub async fn within<F: Future>(secs: f64, what: &str, f: F) -> F::Output {
    match tokio::time::timeout(Duration::from_secs_f64(secs), f).await {
        Ok(v) => v,
        Err(_) => panic!("timed out after {secs} s: {what}"),
    }
}

/// Seconds from `a` to `b` (negative if `b` is earlier).
pub fn secs(a: Instant, b: Instant) -> f64 {
    if b >= a {
        (b - a).as_secs_f64()
    } else {
        -(a - b).as_secs_f64()
    }
}

/// When each of `stamped` arrived.
pub fn times_of<T>(stamped: &[(Instant, T)]) -> Vec<Instant> {
    stamped.iter().map(|(t, _)| *t).collect()
}

/// The seconds after `from` at which the items of `stamped` strictly between `from` and
/// `until` arrived.
pub fn offsets_between<T>(stamped: &[(Instant, T)], from: Instant, until: Instant) -> Vec<f64> {
    stamped
        .iter()
        .filter(|(t, _)| *t > from && *t < until)
        .map(|(t, _)| secs(from, *t))
        .collect()
}

/// The seconds from `from` to the first item of `stamped` after it, if one came.
pub fn first_offset_after<T>(stamped: &[(Instant, T)], from: Instant) -> Option<f64> {
    stamped
        .iter()
        .find(|(t, _)| *t > from)
        .map(|(t, _)| secs(from, *t))
}

/// The largest gap between consecutive `times`, in seconds (0 for fewer than two).
pub fn max_gap(times: &[Instant]) -> f64 {
    times
        .windows(2)
        .map(|w| secs(w[0], w[1]))
        .fold(0.0, f64::max)
}

/// Assert no gap between consecutive `times` is longer than `limit_s` (`what` names them).
pub fn assert_max_gap(times: &[Instant], limit_s: f64, what: &str) {
    let gap = max_gap(times);
    assert!(gap <= limit_s, "{what} gap {gap:.3} s (> {limit_s} s)");
}

/// A LOCAL_POSITION_NED at `ned_m`, still (zero velocity).
pub fn local_position_msg(time_boot_ms: u32, ned_m: [f32; 3]) -> Msg {
    Msg::Std(apm::MavMessage::LOCAL_POSITION_NED(
        apm::LOCAL_POSITION_NED_DATA {
            time_boot_ms,
            x: ned_m[0],
            y: ned_m[1],
            z: ned_m[2],
            vx: 0.0,
            vy: 0.0,
            vz: 0.0,
        },
    ))
}

/// An ArduPilot Copter HEARTBEAT in `custom_mode`, armed or not, saying `system_status`.
pub fn copter_heartbeat(custom_mode: u32, armed: bool, system_status: apm::MavState) -> Msg {
    let mut base_mode = apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    if armed {
        base_mode |= apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
    }
    Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode,
        system_status,
        mavlink_version: 3,
    }))
}

/// A header from `sys`/`comp`.
pub fn hdr(sys: u8, comp: u8) -> MavHeader {
    MavHeader {
        system_id: sys.into(),
        component_id: comp,
        sequence: 0,
    }
}

/// A unique path in the temp directory (the caller removes it).
pub fn temp_path(stem: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let n = N.fetch_add(1, Ordering::Relaxed);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    std::env::temp_dir().join(format!(
        "radiovis-it-{stem}-{}-{nanos}-{n}",
        std::process::id()
    ))
}

/// Removes a file or directory when dropped.
pub struct TempPath(pub PathBuf);

impl Drop for TempPath {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Signing options of a fake peer (its own link id), verifying with `require_signed`.
pub fn peer_signing(key: [u8; 32], link_id: u8) -> SigningOptions {
    SigningOptions {
        key,
        link_id,
        require_signed: true,
    }
}

/// A MAVLink 2 frame built by hand (any id, any payload) with the CRC of `crc_extra`.
pub fn raw_v2_frame(
    sys: u8,
    comp: u8,
    seq: u8,
    msgid: u32,
    payload: &[u8],
    crc_extra: u8,
) -> Vec<u8> {
    let id = msgid.to_le_bytes();
    let mut f = vec![
        0xFD,
        payload.len() as u8,
        0,
        0,
        seq,
        sys,
        comp,
        id[0],
        id[1],
        id[2],
    ];
    f.extend_from_slice(payload);
    let crc = mavlink::calculate_crc(&f[1..], crc_extra);
    f.extend_from_slice(&crc.to_le_bytes());
    f
}

/// Recompute the CRC of an (unsigned or signed) MAVLink 2 frame after its payload was edited.
pub fn fix_v2_crc(frame: &mut [u8], crc_extra: u8) {
    let len = frame[1] as usize;
    let crc_at = 10 + len;
    let crc = mavlink::calculate_crc(&frame[1..crc_at], crc_extra);
    frame[crc_at..crc_at + 2].copy_from_slice(&crc.to_le_bytes());
}

// ---------------------------------------------------------------------------------------------
// What the fakes record

/// One frame the service sent to a fake peer.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Sender header.
    pub header: MavHeader,
    /// The message.
    pub msg: Msg,
    /// Raw bytes.
    pub raw: Vec<u8>,
    /// The signature verified with the fake's key.
    pub signed: bool,
    /// The fake vehicle's NED position when the frame arrived (autopilot link only).
    pub vehicle_ned_m: [f64; 3],
}

/// A frame with its arrival time.
pub type Rec = Stamped<Frame>;

/// The message of a frame, if it is one of the standard dialect.
pub fn std_msg(r: &Rec) -> Option<&apm::MavMessage> {
    match &r.msg {
        Msg::Std(m) => Some(m),
        Msg::Rv(_) => None,
    }
}

impl Recorder<Frame> {
    /// Frames of message `name`.
    pub fn named(&self, name: &str) -> Vec<Rec> {
        self.all()
            .into_iter()
            .filter(|r| r.msg.message_name() == name)
            .collect()
    }

    /// SET_POSITION_TARGET_LOCAL_NED frames.
    pub fn setpoints(&self) -> Vec<(Instant, apm::SET_POSITION_TARGET_LOCAL_NED_DATA)> {
        self.select(as_setpoint)
    }

    /// SET_POSITION_TARGET_LOCAL_NED frames with the vehicle position at arrival.
    pub fn setpoints_with_vehicle(&self) -> Vec<(Instant, [f32; 3], [f64; 3])> {
        self.select(|r| as_setpoint(r).map(|d| ([d.x, d.y, d.z], r.vehicle_ned_m)))
            .into_iter()
            .map(|(t, (sp, v))| (t, sp, v))
            .collect()
    }

    /// COMMAND_LONG frames.
    pub fn commands(&self) -> Vec<(Instant, apm::COMMAND_LONG_DATA)> {
        self.select(|r| as_command(r, None))
    }

    /// COMMAND_LONG frames of one MAV_CMD.
    pub fn commands_of(&self, cmd: u16) -> Vec<(Instant, apm::COMMAND_LONG_DATA)> {
        self.select(|r| as_command(r, Some(cmd)))
    }

    /// GIMBAL_MANAGER_SET_ATTITUDE frames.
    pub fn gimbal_sets(&self) -> Vec<(Instant, apm::GIMBAL_MANAGER_SET_ATTITUDE_DATA)> {
        self.select(as_gimbal_set)
    }

    /// STATUSTEXT texts.
    pub fn texts(&self) -> Vec<(Instant, String)> {
        self.select(as_text)
    }

    /// The first STATUSTEXT containing `needle` at or after `after`.
    pub fn text_after(&self, needle: &str, after: Instant) -> Option<Instant> {
        self.texts()
            .into_iter()
            .find(|(t, s)| *t >= after && s.contains(needle))
            .map(|(t, _)| t)
    }

    /// Assert a STATUSTEXT containing `needle` arrived at or after `after`.
    pub fn assert_text_after(&self, needle: &str, after: Instant) {
        assert!(
            self.text_after(needle, after).is_some(),
            "no STATUSTEXT {needle:?}: {:?}",
            self.texts()
        );
    }

    /// HEARTBEAT frames from the service: (arrival, system_status).
    pub fn heartbeats(&self) -> Vec<(Instant, apm::HEARTBEAT_DATA)> {
        self.select(|r| match std_msg(r)? {
            apm::MavMessage::HEARTBEAT(d) => Some(d.clone()),
            _ => None,
        })
    }

    /// RADIOVIS_ESTIMATE frames.
    pub fn estimates(&self) -> Vec<(Instant, rv::RADIOVIS_ESTIMATE_DATA)> {
        self.select(as_estimate)
    }

    /// Wait at most `secs` for `n` frames that arrived after `after` and that `f` maps to
    /// `Some` (`what` names them); returns every such frame's value.
    pub async fn wait_after<R>(
        &self,
        secs: f64,
        what: &str,
        n: usize,
        after: Instant,
        f: impl Fn(&Rec) -> Option<R>,
    ) -> Vec<(Instant, R)> {
        let what = format!("{n} x {what}");
        self.wait_select(secs, &what, n, |r| f(r).filter(|_| r.at > after))
            .await
    }

    /// Wait at most `secs` for `n` setpoints that arrived after `after`; returns them.
    pub async fn wait_setpoints(
        &self,
        secs: f64,
        n: usize,
        after: Instant,
    ) -> Vec<(Instant, apm::SET_POSITION_TARGET_LOCAL_NED_DATA)> {
        self.wait_after(secs, "setpoint", n, after, as_setpoint)
            .await
    }

    /// Wait at most `secs` for `n` gimbal attitude commands that arrived after `after`.
    pub async fn wait_gimbal_sets(
        &self,
        secs: f64,
        n: usize,
        after: Instant,
    ) -> Vec<(Instant, apm::GIMBAL_MANAGER_SET_ATTITUDE_DATA)> {
        self.wait_after(secs, "gimbal attitude command", n, after, as_gimbal_set)
            .await
    }

    /// Wait at most `secs` for a HEARTBEAT from the service saying `status` that arrived after
    /// `after`.
    pub async fn wait_heartbeat_status(&self, secs: f64, status: apm::MavState, after: Instant) {
        let what = format!("a {status:?} HEARTBEAT");
        self.wait_after(secs, &what, 1, after, |r| match std_msg(r)? {
            apm::MavMessage::HEARTBEAT(d) if d.system_status == status => Some(()),
            _ => None,
        })
        .await;
    }

    /// Wait at most `secs` for a COMMAND_LONG of `cmd` that arrived after `after`.
    pub async fn wait_command(
        &self,
        secs: f64,
        cmd: u16,
        after: Instant,
    ) -> (Instant, apm::COMMAND_LONG_DATA) {
        let what = format!("MAV_CMD {cmd}");
        let found = self
            .wait_after(secs, &what, 1, after, |r| as_command(r, Some(cmd)))
            .await;
        found[0].clone()
    }

    /// Wait at most `secs` for a STATUSTEXT containing `needle` that arrived after `after`.
    pub async fn wait_text(&self, secs: f64, needle: &str, after: Instant) -> Instant {
        let what = format!("STATUSTEXT {needle:?}");
        let found = self
            .wait_after(secs, &what, 1, after, |r| {
                as_text(r).filter(|s| s.contains(needle))
            })
            .await;
        found[0].0
    }
}

/// The setpoint a frame carries, if it is a SET_POSITION_TARGET_LOCAL_NED.
pub fn as_setpoint(r: &Rec) -> Option<apm::SET_POSITION_TARGET_LOCAL_NED_DATA> {
    match std_msg(r)? {
        apm::MavMessage::SET_POSITION_TARGET_LOCAL_NED(d) => Some(d.clone()),
        _ => None,
    }
}

/// The COMMAND_LONG a frame carries (of `cmd`, if given).
pub fn as_command(r: &Rec, cmd: Option<u16>) -> Option<apm::COMMAND_LONG_DATA> {
    match std_msg(r)? {
        apm::MavMessage::COMMAND_LONG(d) if cmd.is_none_or(|c| d.command as u16 == c) => {
            Some(d.clone())
        }
        _ => None,
    }
}

/// The GIMBAL_MANAGER_SET_ATTITUDE a frame carries.
pub fn as_gimbal_set(r: &Rec) -> Option<apm::GIMBAL_MANAGER_SET_ATTITUDE_DATA> {
    match std_msg(r)? {
        apm::MavMessage::GIMBAL_MANAGER_SET_ATTITUDE(d) => Some(d.clone()),
        _ => None,
    }
}

/// The RADIOVIS_ESTIMATE a frame carries.
pub fn as_estimate(r: &Rec) -> Option<rv::RADIOVIS_ESTIMATE_DATA> {
    match &r.msg {
        Msg::Rv(rv::MavMessage::RADIOVIS_ESTIMATE(d)) => Some(d.clone()),
        _ => None,
    }
}

/// The text of a STATUSTEXT frame.
pub fn as_text(r: &Rec) -> Option<String> {
    match std_msg(r)? {
        apm::MavMessage::STATUSTEXT(d) => Some(
            String::from_utf8_lossy(&d.text[..])
                .trim_end_matches('\0')
                .to_string(),
        ),
        _ => None,
    }
}

// ---------------------------------------------------------------------------------------------
// Peer socket

/// A bound UDP socket that replies to the service's address, with a sequence counter and
/// optional signing; it records what the service sends it and what it sends.
pub struct Peer {
    socket: Arc<UdpSocket>,
    service: watch::Sender<Option<SocketAddr>>,
    signing: Option<Arc<Signing>>,
    seq: AtomicU8,
    /// Every frame the service sent here.
    pub frames: Recorder<Frame>,
    /// Byte runs / frames from the service that did not deframe (or did not verify).
    pub drops: Recorder<DropReason>,
    /// Markers of [`Peer::sync`] received back.
    synced: Recorder<()>,
}

impl Peer {
    async fn bind(signing: Option<&SigningOptions>) -> Arc<Self> {
        let socket = within(2.0, "bind", UdpSocket::bind("127.0.0.1:0"))
            .await
            .unwrap();
        Arc::new(Self {
            socket: Arc::new(socket),
            service: watch::channel(None).0,
            signing: signing.map(|o| Arc::new(Signing::new(o))),
            seq: AtomicU8::new(0),
            frames: Recorder::default(),
            drops: Recorder::default(),
            synced: Recorder::default(),
        })
    }

    /// The port the service sends to.
    pub fn port(&self) -> u16 {
        self.socket.local_addr().unwrap().port()
    }

    /// The service's socket, once heard.
    pub fn service_addr(&self) -> Option<SocketAddr> {
        *self.service.borrow()
    }

    /// `msg` from `sys`/`comp` as a frame, signed if the peer signs.
    pub fn frame(&self, sys: u8, comp: u8, msg: &Msg) -> Vec<u8> {
        let header = MavHeader {
            sequence: self.seq.fetch_add(1, Ordering::Relaxed),
            ..hdr(sys, comp)
        };
        to_frame(header, msg, self.signing.as_deref())
    }

    /// `msg` from `sys`/`comp` as an unsigned frame.
    pub fn unsigned_frame(&self, sys: u8, comp: u8, msg: &Msg) -> Vec<u8> {
        let header = MavHeader {
            sequence: self.seq.fetch_add(1, Ordering::Relaxed),
            ..hdr(sys, comp)
        };
        to_frame(header, msg, None)
    }

    /// Send raw bytes as one datagram to the service (panics if it was never heard).
    pub async fn send_raw(&self, bytes: &[u8]) {
        let to = self.service_addr().expect("service address not known yet");
        within(1.0, "send_to", self.socket.send_to(bytes, to))
            .await
            .unwrap();
    }

    /// Send `msg` from `sys`/`comp` (signed if the peer signs).
    pub async fn send(&self, sys: u8, comp: u8, msg: Msg) {
        let f = self.frame(sys, comp, &msg);
        self.send_raw(&f).await;
    }

    /// Wait until this peer has recorded every datagram that reached its socket before now: a
    /// marker it sends itself queues behind them.
    pub async fn sync(&self) {
        let n = self.synced.len();
        let own = self.socket.local_addr().unwrap();
        within(1.0, "sync marker", self.socket.send_to(b"sync", own))
            .await
            .unwrap();
        self.synced
            .wait_for(3.0, "the sync marker back", |m| m.len() > n)
            .await;
    }

    /// Wait until the service has been heard.
    pub async fn wait_service(&self) {
        let mut heard = self.service.subscribe();
        within(
            3.0,
            "first frame from the service",
            heard.wait_for(Option::is_some),
        )
        .await
        .expect("the peer outlives its waits");
    }

    /// Receive loop: records every frame; `on_frame` sees each accepted one.
    fn spawn_recv(
        self: &Arc<Self>,
        vehicle: impl Fn() -> [f64; 3] + Send + 'static,
        mut on_frame: impl FnMut(&Rec) + Send + 'static,
    ) -> JoinHandle<()> {
        let me = self.clone();
        tokio::spawn(async move {
            let mut buf = vec![0u8; 65536];
            loop {
                // A receive error (an ICMP report of an earlier send) loses nothing: go on.
                let Ok((n, from)) = me.socket.recv_from(&mut buf).await else {
                    tokio::task::yield_now().await;
                    continue;
                };
                if Some(from) == me.socket.local_addr().ok() {
                    me.synced.push(());
                    continue;
                }
                me.service.send_replace(Some(from));
                let at = Instant::now();
                for r in deframe(&buf[..n], me.signing.as_deref()) {
                    match r {
                        Received::Frame(f) => {
                            let frame = Rec {
                                at,
                                item: Frame {
                                    header: f.header,
                                    msg: f.msg,
                                    raw: f.raw,
                                    signed: f.signed,
                                    vehicle_ned_m: vehicle(),
                                },
                            };
                            on_frame(&frame);
                            me.frames.push_at(at, frame.item);
                        }
                        Received::Dropped(reason) => me.drops.push_at(at, reason),
                    }
                }
            }
        })
    }
}

// ---------------------------------------------------------------------------------------------
// Fake autopilot

/// What the fake autopilot imitates.
pub use radiovis::mavlink::AutopilotKind;

/// How the fake autopilot starts.
#[derive(Debug, Clone)]
pub struct ApOptions {
    pub firmware: AutopilotKind,
    pub custom_mode: u32,
    pub armed: bool,
    pub position_ned_m: [f64; 3],
    /// time_boot_ms at start.
    pub boot_ms: u32,
    /// Horizontal speed toward the setpoint, m/s.
    pub speed_mps: f64,
    /// Vertical speed, m/s.
    pub climb_mps: f64,
    /// Wind drift while airborne, north/east m/s.
    pub drift_mps: [f64; 2],
    /// Simulate the gimbal device (1/154).
    pub gimbal: bool,
    /// Send GIMBAL_MANAGER_INFORMATION with these pitch limits (radians) at 1 Hz.
    pub gimbal_pitch_limits_rad: Option<(f32, f32)>,
    /// Reject this many ARM commands (MAV_RESULT_TEMPORARILY_REJECTED) before accepting.
    pub deny_arms: u32,
    /// PX4: refuse OFFBOARD unless >= 2 setpoints arrived in the last second.
    pub px4_needs_setpoint_stream: bool,
    /// Sign outgoing frames and verify the service's.
    pub signing: Option<SigningOptions>,
    /// Answer PARAM_REQUEST_READ of WPNAV_SPEED with this value (cm/s, REAL32).
    pub wpnav_speed_cms: Option<f32>,
    /// Send GIMBAL_MANAGER_STATUS (primary control = `ApState::gimbal_owner`) at 1 Hz.
    pub manager_status: bool,
}

impl ApOptions {
    /// ArduPilot Copter hovering at 10 m, armed, in GUIDED.
    pub fn ardupilot_flying() -> Self {
        Self {
            firmware: AutopilotKind::ArduPilot,
            custom_mode: ardupilot::GUIDED,
            armed: true,
            position_ned_m: [0.0, 0.0, -10.0],
            boot_ms: 60_000,
            speed_mps: 5.0,
            climb_mps: 8.0,
            drift_mps: [0.0, 0.0],
            gimbal: true,
            gimbal_pitch_limits_rad: None,
            deny_arms: 0,
            px4_needs_setpoint_stream: true,
            signing: None,
            wpnav_speed_cms: None,
            manager_status: false,
        }
    }

    /// ArduPilot Copter on the ground, disarmed, in STABILIZE.
    pub fn ardupilot_ground() -> Self {
        Self {
            custom_mode: ardupilot::STABILIZE,
            armed: false,
            position_ned_m: [0.0, 0.0, 0.0],
            ..Self::ardupilot_flying()
        }
    }

    /// PX4 on the ground, disarmed, in POSCTL.
    pub fn px4_ground() -> Self {
        Self {
            firmware: AutopilotKind::Px4,
            custom_mode: px4::mode(px4::POSCTL, 0),
            ..Self::ardupilot_ground()
        }
    }
}

/// The fake autopilot's mutable state.
#[derive(Debug, Clone)]
pub struct ApState {
    pub firmware: AutopilotKind,
    pub custom_mode: u32,
    pub armed: bool,
    pub position_ned_m: [f64; 3],
    pub target_ned_m: Option<[f64; 3]>,
    pub boot_at: Instant,
    pub boot_ms0: u32,
    /// Sends nothing at all (link failsafe).
    pub silent: bool,
    /// Sends HEARTBEATs.
    pub heartbeats: bool,
    /// Sends LOCAL_POSITION_NED.
    pub telemetry: bool,
    pub gimbal: bool,
    pub gimbal_boot_at: Instant,
    pub gimbal_boot_ms0: u32,
    /// Gimbal attitude, wxyz, earth frame.
    pub gimbal_q: [f32; 4],
    /// Who has primary gimbal control.
    pub gimbal_owner: Option<(i32, i32)>,
    pub deny_arms: u32,
    pub px4_needs_setpoint_stream: bool,
    pub setpoint_times: VecDeque<Instant>,
    pub last_position_ms: u32,
    pub speed_mps: f64,
    pub climb_mps: f64,
    pub drift_mps: [f64; 2],
    pub gimbal_pitch_limits_rad: Option<(f32, f32)>,
    pub wpnav_speed_cms: Option<f32>,
    pub manager_status: bool,
    /// PARAM_REQUEST_READ names received.
    pub param_requests: Vec<String>,
}

impl ApState {
    fn time_boot_ms(&self) -> u32 {
        self.boot_ms0 + self.boot_at.elapsed().as_millis() as u32
    }

    fn gimbal_time_boot_ms(&self) -> u32 {
        self.gimbal_boot_ms0 + self.gimbal_boot_at.elapsed().as_millis() as u32
    }

    fn in_guided(&self) -> bool {
        match self.firmware {
            AutopilotKind::ArduPilot => self.custom_mode == ardupilot::GUIDED,
            AutopilotKind::Px4 => self.custom_mode & 0x00ff_0000 == px4::OFFBOARD_MODE,
        }
    }
}

fn nadir_q() -> [f32; 4] {
    let q = UnitQuaternion::from_euler_angles(0.0, -std::f64::consts::FRAC_PI_2, 0.0);
    [q.w as f32, q.i as f32, q.j as f32, q.k as f32]
}

/// A scripted autopilot (system 1, component 1) with a gimbal device (1/154).
pub struct FakeAutopilot {
    pub peer: Arc<Peer>,
    /// Every frame the service sent to the autopilot link (the peer's recorder).
    pub rec: Recorder<Frame>,
    /// The telemetry it sent (not the acks): (component, message).
    pub sent: Recorder<(u8, Msg)>,
    pub state: Arc<Mutex<ApState>>,
    _tasks: Tasks,
}

/// A fake's tasks, aborted when it is dropped.
struct Tasks(Vec<JoinHandle<()>>);

impl Drop for Tasks {
    fn drop(&mut self) {
        for t in &self.0 {
            t.abort();
        }
    }
}

impl FakeAutopilot {
    /// Bind a socket and start the scripted behaviour.
    pub async fn start(opts: ApOptions) -> Self {
        let peer = Peer::bind(opts.signing.as_ref()).await;
        let now = Instant::now();
        let state = Arc::new(Mutex::new(ApState {
            firmware: opts.firmware,
            custom_mode: opts.custom_mode,
            armed: opts.armed,
            position_ned_m: opts.position_ned_m,
            target_ned_m: None,
            boot_at: now,
            boot_ms0: opts.boot_ms,
            silent: false,
            heartbeats: true,
            telemetry: true,
            gimbal: opts.gimbal,
            gimbal_boot_at: now,
            gimbal_boot_ms0: opts.boot_ms,
            gimbal_q: nadir_q(),
            gimbal_owner: None,
            deny_arms: opts.deny_arms,
            px4_needs_setpoint_stream: opts.px4_needs_setpoint_stream,
            setpoint_times: VecDeque::new(),
            last_position_ms: 0,
            speed_mps: opts.speed_mps,
            climb_mps: opts.climb_mps,
            drift_mps: opts.drift_mps,
            gimbal_pitch_limits_rad: opts.gimbal_pitch_limits_rad,
            wpnav_speed_cms: opts.wpnav_speed_cms,
            manager_status: opts.manager_status,
            param_requests: Vec::new(),
        }));
        let rec = peer.frames.clone();
        // Replies (COMMAND_ACK) go through this channel to a sender task.
        let (ack_tx, mut ack_rx) = tokio::sync::mpsc::unbounded_channel::<Msg>();
        let st = state.clone();
        let st2 = state.clone();
        let recv = peer.spawn_recv(
            move || st2.lock().unwrap().position_ned_m,
            move |r| {
                let mut s = st.lock().unwrap();
                if let Some(ack) = handle_incoming(&mut s, r) {
                    if !s.silent {
                        let _ = ack_tx.send(ack);
                    }
                }
            },
        );
        let p = peer.clone();
        let acks = tokio::spawn(async move {
            while let Some(m) = ack_rx.recv().await {
                if p.service_addr().is_some() {
                    p.send(1, 1, m).await;
                }
            }
        });
        let p = peer.clone();
        let st = state.clone();
        let sent = Recorder::default();
        let record = sent.clone();
        let sim = tokio::spawn(async move {
            let dt = 0.05;
            let mut tick = tokio::time::interval(Duration::from_secs_f64(dt));
            // After a stall, no burst of ticks: their positions would share a time_boot_ms
            // (and be dropped as duplicates).
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            let mut n: u64 = 0;
            loop {
                tick.tick().await;
                let msgs = {
                    let mut s = st.lock().unwrap();
                    step_vehicle(&mut s, dt);
                    if p.service_addr().is_none() || s.silent {
                        Vec::new()
                    } else {
                        telemetry(&mut s, n)
                    }
                };
                for (comp, m) in msgs {
                    p.send(1, comp, m.clone()).await;
                    record.push((comp, m));
                }
                n += 1;
            }
        });
        Self {
            peer,
            rec,
            sent,
            state,
            _tasks: Tasks(vec![recv, acks, sim]),
        }
    }

    /// Wait at most `secs` until the fake has sent `n` messages after `after` that `pred`
    /// accepts (by component and message; `what` names them).
    pub async fn wait_sent(
        &self,
        secs: f64,
        what: &str,
        n: usize,
        after: Instant,
        pred: impl Fn(u8, &Msg) -> bool,
    ) {
        self.sent
            .wait_for(secs, what, |sent| {
                sent.iter()
                    .filter(|s| s.at > after && pred(s.0, &s.1))
                    .count()
                    >= n
            })
            .await
    }

    /// A copy of the state.
    pub fn snapshot(&self) -> ApState {
        self.state.lock().unwrap().clone()
    }

    /// Edit the state.
    pub fn with<R>(&self, f: impl FnOnce(&mut ApState) -> R) -> R {
        f(&mut self.state.lock().unwrap())
    }

    /// Pilot/GCS mode change.
    pub fn set_mode(&self, custom_mode: u32) {
        self.with(|s| {
            s.custom_mode = custom_mode;
            if !s.in_guided() {
                s.target_ned_m = None;
            }
        });
    }

    pub fn set_armed(&self, armed: bool) {
        self.with(|s| s.armed = armed);
    }

    /// Stop (or resume) sending anything.
    pub fn set_silent(&self, silent: bool) {
        self.with(|s| s.silent = silent);
    }

    pub fn set_heartbeats(&self, on: bool) {
        self.with(|s| s.heartbeats = on);
    }

    /// The vehicle position, NED.
    pub fn position(&self) -> [f64; 3] {
        self.with(|s| s.position_ned_m)
    }

    /// time_boot_ms of the last LOCAL_POSITION_NED sent.
    pub fn last_position_ms(&self) -> u32 {
        self.with(|s| s.last_position_ms)
    }

    /// Reboot: boot clock restarts at `boot_ms`, disarmed, STABILIZE/POSCTL, at `position`.
    /// `with_gimbal`: the gimbal device power-cycles too (its boot clock restarts).
    pub fn reboot(&self, boot_ms: u32, position_ned_m: [f64; 3], with_gimbal: bool) {
        self.with(|s| {
            s.boot_at = Instant::now();
            s.boot_ms0 = boot_ms;
            s.armed = false;
            s.custom_mode = match s.firmware {
                AutopilotKind::ArduPilot => ardupilot::STABILIZE,
                AutopilotKind::Px4 => px4::mode(px4::POSCTL, 0),
            };
            s.target_ned_m = None;
            s.position_ned_m = position_ned_m;
            s.gimbal_owner = None;
            if with_gimbal {
                s.gimbal_boot_at = Instant::now();
                s.gimbal_boot_ms0 = boot_ms;
                s.gimbal_q = nadir_q();
            }
        });
    }

    /// Send `msg` from `sys`/`comp` on the autopilot link.
    pub async fn send(&self, sys: u8, comp: u8, msg: Msg) {
        self.peer.send(sys, comp, msg).await;
    }
}

fn step_vehicle(s: &mut ApState, dt: f64) {
    let p = &mut s.position_ned_m;
    if s.armed {
        if let Some(t) = s.target_ned_m {
            let (dn, de) = (t[0] - p[0], t[1] - p[1]);
            let d = dn.hypot(de);
            let step = s.speed_mps * dt;
            if d <= step {
                p[0] = t[0];
                p[1] = t[1];
            } else {
                p[0] += dn / d * step;
                p[1] += de / d * step;
            }
            let dz = t[2] - p[2];
            let step = s.climb_mps * dt;
            p[2] = if dz.abs() <= step {
                t[2]
            } else {
                p[2] + dz.signum() * step
            };
        }
    }
    if p[2] < -0.5 {
        p[0] += s.drift_mps[0] * dt;
        p[1] += s.drift_mps[1] * dt;
    }
}

/// What the autopilot (1/1) and the gimbal device (1/154) send on tick `n` (50 ms).
fn telemetry(s: &mut ApState, n: u64) -> Vec<(u8, Msg)> {
    let mut out = Vec::new();
    if s.heartbeats && n % 4 == 0 {
        let mut base = apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if s.armed {
            base |= apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        out.push((
            1,
            Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
                custom_mode: s.custom_mode,
                mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
                autopilot: s.firmware.mav(),
                base_mode: base,
                system_status: if s.armed {
                    apm::MavState::MAV_STATE_ACTIVE
                } else {
                    apm::MavState::MAV_STATE_STANDBY
                },
                mavlink_version: 3,
            })),
        ));
    }
    if s.heartbeats && n % 10 == 0 {
        // Ready: pre-arm checks pass (as ArduPilot and PX4 report them), and the landed state.
        let prearm = apm::MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
        out.push((
            1,
            Msg::Std(apm::MavMessage::SYS_STATUS(apm::SYS_STATUS_DATA {
                onboard_control_sensors_present: prearm,
                onboard_control_sensors_enabled: prearm,
                onboard_control_sensors_health: prearm,
                ..apm::SYS_STATUS_DATA::DEFAULT
            })),
        ));
        out.push((
            1,
            Msg::Std(apm::MavMessage::EXTENDED_SYS_STATE(
                apm::EXTENDED_SYS_STATE_DATA {
                    landed_state: if s.position_ned_m[2] < -0.5
                        && s.target_ned_m
                            .is_some_and(|t| t[2] < s.position_ned_m[2] - 0.1)
                    {
                        apm::MavLandedState::MAV_LANDED_STATE_TAKEOFF
                    } else if s.position_ned_m[2] < -0.5 {
                        apm::MavLandedState::MAV_LANDED_STATE_IN_AIR
                    } else {
                        apm::MavLandedState::MAV_LANDED_STATE_ON_GROUND
                    },
                    ..apm::EXTENDED_SYS_STATE_DATA::DEFAULT
                },
            )),
        ));
    }
    if s.telemetry {
        let t = s.time_boot_ms();
        s.last_position_ms = t;
        let p = s.position_ned_m;
        out.push((
            1,
            local_position_msg(t, [p[0] as f32, p[1] as f32, p[2] as f32]),
        ));
    }
    if let Some((lo, hi)) = s.gimbal_pitch_limits_rad {
        if n % 20 == 0 {
            out.push((
                1,
                Msg::Std(apm::MavMessage::GIMBAL_MANAGER_INFORMATION(
                    apm::GIMBAL_MANAGER_INFORMATION_DATA {
                        time_boot_ms: s.time_boot_ms(),
                        pitch_min: lo,
                        pitch_max: hi,
                        yaw_min: -3.1,
                        yaw_max: 3.1,
                        gimbal_device_id: 1,
                        ..apm::GIMBAL_MANAGER_INFORMATION_DATA::DEFAULT
                    },
                )),
            ));
        }
    }
    if s.manager_status && n % 20 == 0 {
        let (sys, comp) = s.gimbal_owner.unwrap_or((0, 0));
        out.push((
            1,
            Msg::Std(apm::MavMessage::GIMBAL_MANAGER_STATUS(
                apm::GIMBAL_MANAGER_STATUS_DATA {
                    time_boot_ms: s.time_boot_ms(),
                    gimbal_device_id: 154,
                    primary_control_sysid: sys as u8,
                    primary_control_compid: comp as u8,
                    ..apm::GIMBAL_MANAGER_STATUS_DATA::DEFAULT
                },
            )),
        ));
    }
    if s.gimbal {
        if n % 20 == 0 {
            out.push((
                154,
                Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
                    custom_mode: 0,
                    mavtype: apm::MavType::MAV_TYPE_GIMBAL,
                    autopilot: apm::MavAutopilot::MAV_AUTOPILOT_INVALID,
                    base_mode: apm::MavModeFlag::empty(),
                    system_status: apm::MavState::MAV_STATE_ACTIVE,
                    mavlink_version: 3,
                })),
            ));
        }
        out.push((
            154,
            Msg::Std(apm::MavMessage::GIMBAL_DEVICE_ATTITUDE_STATUS(
                apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA {
                    time_boot_ms: s.gimbal_time_boot_ms(),
                    q: s.gimbal_q,
                    angular_velocity_x: f32::NAN,
                    angular_velocity_y: f32::NAN,
                    angular_velocity_z: f32::NAN,
                    flags: apm::GimbalDeviceFlags::GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME
                        | apm::GimbalDeviceFlags::GIMBAL_DEVICE_FLAGS_YAW_LOCK,
                    ..apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA::DEFAULT
                },
            )),
        ));
    }
    out
}

/// React to a frame from the service; returns the COMMAND_ACK to send, if any.
fn handle_incoming(s: &mut ApState, r: &Rec) -> Option<Msg> {
    use apm::MavMessage as M;
    match &r.msg {
        Msg::Std(M::SET_POSITION_TARGET_LOCAL_NED(d)) => {
            s.setpoint_times.push_back(r.at);
            while s.setpoint_times.len() > 64 {
                s.setpoint_times.pop_front();
            }
            if s.in_guided() {
                s.target_ned_m = Some([d.x as f64, d.y as f64, d.z as f64]);
            }
            None
        }
        Msg::Std(M::GIMBAL_MANAGER_SET_ATTITUDE(d)) => {
            s.gimbal_q = d.q;
            None
        }
        Msg::Std(M::PARAM_REQUEST_READ(d)) => {
            let name = d.param_id.to_str().unwrap_or("").to_string();
            s.param_requests.push(name.clone());
            match (name.as_str(), s.wpnav_speed_cms) {
                ("WPNAV_SPEED", Some(v)) => Some(Msg::Std(M::PARAM_VALUE(apm::PARAM_VALUE_DATA {
                    param_value: v,
                    param_count: 1,
                    param_index: 0,
                    param_id: d.param_id,
                    param_type: apm::MavParamType::MAV_PARAM_TYPE_REAL32,
                }))),
                _ => None,
            }
        }
        Msg::Std(M::COMMAND_LONG(d)) => {
            let id = d.command as u16;
            let mut result = apm::MavResult::MAV_RESULT_ACCEPTED;
            match id {
                command::DO_SET_MODE => {
                    let mode = match s.firmware {
                        AutopilotKind::ArduPilot => d.param2 as u32,
                        AutopilotKind::Px4 => ((d.param2 as u32) << 16) | ((d.param3 as u32) << 24),
                    };
                    let recent = s
                        .setpoint_times
                        .iter()
                        .filter(|t| t.elapsed() < Duration::from_secs(1))
                        .count();
                    if s.firmware == AutopilotKind::Px4
                        && mode & 0x00ff_0000 == px4::OFFBOARD_MODE
                        && s.px4_needs_setpoint_stream
                        && recent < 2
                    {
                        result = apm::MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
                    } else {
                        s.custom_mode = mode;
                        if !s.in_guided() {
                            s.target_ned_m = None;
                        }
                    }
                }
                command::COMPONENT_ARM_DISARM => {
                    if d.param1 == 1.0 && s.deny_arms > 0 {
                        s.deny_arms -= 1;
                        result = apm::MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
                    } else {
                        s.armed = d.param1 == 1.0;
                    }
                }
                command::NAV_TAKEOFF => {
                    if s.armed {
                        let p = s.position_ned_m;
                        // PX4: NaN takes off to MIS_TAKEOFF_ALT (2.5 m).
                        let alt = if d.param7.is_nan() {
                            2.5
                        } else {
                            d.param7 as f64
                        };
                        s.target_ned_m = Some([p[0], p[1], -alt]);
                    } else {
                        result = apm::MavResult::MAV_RESULT_DENIED;
                    }
                }
                command::NAV_RETURN_TO_LAUNCH => {
                    s.custom_mode = match s.firmware {
                        AutopilotKind::ArduPilot => ardupilot::RTL,
                        AutopilotKind::Px4 => (4 << 16) | (5 << 24),
                    };
                    s.target_ned_m = None;
                }
                command::DO_GIMBAL_MANAGER_CONFIGURE => {
                    if d.param1 >= 0.0 {
                        s.gimbal_owner = Some((d.param1 as i32, d.param2 as i32));
                    } else if d.param1 == -3.0 {
                        s.gimbal_owner = None;
                    }
                }
                _ => {}
            }
            Some(Msg::Std(M::COMMAND_ACK(apm::COMMAND_ACK_DATA {
                command: d.command,
                result,
                progress: 0,
                result_param2: 0,
                target_system: r.header.system_id as u8,
                target_component: r.header.component_id,
            })))
        }
        _ => None,
    }
}

// ---------------------------------------------------------------------------------------------
// Fake sensors

/// How the fake sensors run.
#[derive(Clone)]
pub struct SensorOptions {
    /// Send a detection (and an RSSI sample) every `period_s`; false: the test sends by hand.
    pub periodic: bool,
    pub period_s: f64,
    /// Detection of frame `seq`: `Some((u, v))` or a miss.
    pub detect: fn(u32) -> Option<(f32, f32)>,
    /// RSSI of sample `seq`, dBm.
    pub rssi: fn(u32) -> f32,
    pub signing: Option<SigningOptions>,
}

impl Default for SensorOptions {
    fn default() -> Self {
        Self {
            periodic: true,
            period_s: 0.1,
            detect: |seq| (seq % 5 == 4).then_some((0.45, 0.55)),
            rssi: |seq| -70.0 + (seq % 7) as f32,
            signing: None,
        }
    }
}

/// State of the fake sensors.
#[derive(Debug, Clone)]
pub struct SensorState {
    pub detections: bool,
    pub rssi: bool,
    pub seq: u32,
    pub last_detection: Option<Vec<u8>>,
    /// The sensors' clock reads `clock_us0` at `clock_at`.
    pub clock_at: Instant,
    pub clock_us0: u64,
}

impl SensorState {
    fn now_us(&self) -> u64 {
        self.clock_us0 + self.clock_at.elapsed().as_micros() as u64
    }
}

/// The radio receiver (1/25) and camera detector (1/100) on their own link.
pub struct FakeSensors {
    pub peer: Arc<Peer>,
    /// Every frame the service sent to the sensors link (the peer's recorder).
    pub rec: Recorder<Frame>,
    pub state: Arc<Mutex<SensorState>>,
    _tasks: Tasks,
}

/// Sensor clock origin, us (the sensors stamp with their own boot clock).
pub const SENSOR_CLOCK0_US: u64 = 5_000_000;

/// A RADIOVIS_DETECTION of class 1: a hit at image point `det` (confidence 0.9) or a miss.
pub fn detection_msg(time_usec: u64, frame_seq: u32, det: Option<(f32, f32)>) -> Msg {
    let (detected, u, v, confidence) = match det {
        Some((u, v)) => (1, u, v, 0.9),
        None => (0, f32::NAN, f32::NAN, 0.0),
    };
    detection_raw(time_usec, frame_seq, detected, u, v, confidence)
}

/// A RADIOVIS_DETECTION of class 1 with every field given (valid or not).
pub fn detection_raw(
    time_usec: u64,
    frame_seq: u32,
    detected: u8,
    u: f32,
    v: f32,
    confidence: f32,
) -> Msg {
    Msg::Rv(rv::MavMessage::RADIOVIS_DETECTION(
        rv::RADIOVIS_DETECTION_DATA {
            time_usec,
            frame_seq,
            detected,
            u,
            v,
            confidence,
            class_id: 1,
        },
    ))
}

pub fn rssi_msg(time_usec: u64, rssi_dbm: f32) -> Msg {
    Msg::Rv(rv::MavMessage::RADIOVIS_RSSI(rv::RADIOVIS_RSSI_DATA {
        time_usec,
        rssi_dbm,
        noise_dbm: f32::NAN,
        beacon_id: 1,
        receiver_id: 0,
    }))
}

impl FakeSensors {
    pub async fn start(opts: SensorOptions) -> Self {
        let peer = Peer::bind(opts.signing.as_ref()).await;
        let rec = peer.frames.clone();
        let recv = peer.spawn_recv(|| [0.0; 3], |_| {});
        let state = Arc::new(Mutex::new(SensorState {
            detections: true,
            rssi: true,
            seq: 0,
            last_detection: None,
            clock_at: Instant::now(),
            clock_us0: SENSOR_CLOCK0_US,
        }));
        let mut tasks = vec![recv];
        if opts.periodic {
            let p = peer.clone();
            let st = state.clone();
            tasks.push(tokio::spawn(async move {
                let mut tick = tokio::time::interval(Duration::from_secs_f64(opts.period_s));
                loop {
                    tick.tick().await;
                    if p.service_addr().is_none() {
                        continue;
                    }
                    let (t, seq, det, rssi) = {
                        let s = st.lock().unwrap();
                        (s.now_us(), s.seq, s.detections, s.rssi)
                    };
                    if rssi {
                        p.send(1, 25, rssi_msg(t, (opts.rssi)(seq))).await;
                    }
                    if det {
                        let f = p.frame(1, 100, &detection_msg(t, seq, (opts.detect)(seq)));
                        p.send_raw(&f).await;
                        let mut s = st.lock().unwrap();
                        s.last_detection = Some(f);
                        s.seq += 1;
                    }
                }
            }));
        }
        Self {
            peer,
            rec,
            state,
            _tasks: Tasks(tasks),
        }
    }

    /// The sensors' clock now, us.
    pub fn now_us(&self) -> u64 {
        self.state.lock().unwrap().now_us()
    }

    /// The sensors restart: their boot clock starts again at `clock_us0`, frame_seq at 0.
    pub fn restart(&self, clock_us0: u64) {
        let mut s = self.state.lock().unwrap();
        s.clock_at = Instant::now();
        s.clock_us0 = clock_us0;
        s.seq = 0;
    }

    /// Pause or resume camera frames.
    pub fn set_detections(&self, on: bool) {
        self.state.lock().unwrap().detections = on;
    }

    pub fn set_rssi(&self, on: bool) {
        self.state.lock().unwrap().rssi = on;
    }

    pub async fn send(&self, sys: u8, comp: u8, msg: Msg) {
        self.peer.send(sys, comp, msg).await;
    }
}

// ---------------------------------------------------------------------------------------------
// Harness

/// A config for loopback tests: short timeouts, few particles, a quiet status line.
pub fn base_config() -> Config {
    let mut cfg = Config::default();
    cfg.autopilot.link_timeout_s = 0.5;
    cfg.autopilot.command_timeout_s = 0.2;
    cfg.autopilot.command_attempts = 5;
    cfg.sensors.camera_timeout_s = 0.5;
    cfg.sensors.frame_period_s = 0.1;
    cfg.filter.particles = 500;
    cfg.service.status_period_s = 1000.0;
    // A stop leaves a hold setpoint only; the stop tests ask for the hold mode themselves.
    cfg.autopilot.on_stop = radiovis::config::StopAction::Setpoint;
    cfg
}

/// The initial status.
pub fn initial_status() -> Status {
    Status::initial()
}

/// The service running in this process (`run_with_status` on its own task), with its status.
pub struct Service {
    pub status: watch::Receiver<Status>,
    /// When `run` was spawned.
    pub started: Instant,
    /// The configuration it runs with.
    pub cfg: Config,
    shutdown: Option<oneshot::Sender<()>>,
    handle: Option<JoinHandle<Result<Status, radiovis::service::ServiceError>>>,
}

impl Service {
    /// Validate `cfg` and spawn the service.
    fn spawn(cfg: Config, opts: RunOptions) -> Self {
        cfg.validate("loopback test").expect("valid test config");
        let (status_tx, status) = watch::channel(initial_status());
        let (tx, rx) = oneshot::channel::<()>();
        let started = Instant::now();
        let c = cfg.clone();
        let handle = tokio::spawn(async move {
            run_with_status(
                c,
                opts,
                async {
                    let _ = rx.await;
                },
                status_tx,
            )
            .await
        });
        Self {
            status,
            started,
            cfg,
            shutdown: Some(tx),
            handle: Some(handle),
        }
    }

    /// The latest status.
    pub fn status(&self) -> Status {
        self.status.borrow().clone()
    }

    /// Wait until the status satisfies `pred`.
    pub async fn wait_status(
        &mut self,
        secs: f64,
        what: &str,
        pred: impl Fn(&Status) -> bool,
    ) -> Status {
        let rx = &mut self.status;
        let last = within(secs, what, async {
            let s = rx
                .wait_for(|s| pred(s))
                .await
                .expect("service status channel closed");
            s.clone()
        });
        last.await
    }

    /// Wait at most `secs` for the next `n` statuses the service publishes (it publishes
    /// every `service.status_period_s`): everything counted before this call is in the last.
    pub async fn next_statuses(&mut self, secs: f64, n: usize) -> Status {
        let rx = &mut self.status;
        rx.borrow_and_update();
        within(secs, "the next statuses", async {
            for _ in 0..n {
                rx.changed().await.expect("service status channel closed");
            }
        })
        .await;
        self.status()
    }

    /// Wait at most 5 s for the service to be engaged with at least `frames` camera frames.
    pub async fn wait_engaged_frames(&mut self, frames: u64) -> Status {
        self.wait_status(5.0, "engaged with frames", |s| {
            s.phase == Phase::Engaged && s.frames >= frames
        })
        .await
    }

    /// Wait for a phase.
    pub async fn wait_phase(&mut self, secs: f64, phase: Phase) -> Status {
        let what = format!("phase {phase:?}");
        self.wait_status(secs, &what, |s| s.phase == phase).await
    }

    /// Trigger shutdown and wait for `run` to return.
    pub async fn stop(&mut self) -> (Instant, Status) {
        let t = Instant::now();
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        let h = self.handle.take().expect("stopped twice");
        let st = within(5.0, "service shutdown", h)
            .await
            .expect("service task panicked")
            .expect("service returned an error");
        (t, st)
    }

    /// The service is still running.
    pub fn running(&self) -> bool {
        self.handle.as_ref().is_some_and(|h| !h.is_finished())
    }
}

impl Drop for Service {
    fn drop(&mut self) {
        if let Some(h) = &self.handle {
            h.abort();
        }
    }
}

/// The service running against a fake autopilot and fake sensors; the service's own
/// methods and fields ([`Service`]) are reached through it.
pub struct Harness {
    pub ap: FakeAutopilot,
    pub sensors: FakeSensors,
    pub service: Service,
    /// The signing key file, removed with the harness.
    _key_file: Option<TempPath>,
}

impl std::ops::Deref for Harness {
    type Target = Service;

    fn deref(&self) -> &Service {
        &self.service
    }
}

impl std::ops::DerefMut for Harness {
    fn deref_mut(&mut self) -> &mut Service {
        &mut self.service
    }
}

impl Harness {
    /// A harness with [`base_config`], an ArduPilot flying in GUIDED, periodic sensors and no
    /// tlog, each changed by the builder's methods.
    pub fn builder() -> HarnessBuilder {
        HarnessBuilder {
            cfg: base_config(),
            ap: ApOptions::ardupilot_flying(),
            sensors: SensorOptions::default(),
            opts: RunOptions::default(),
            signing_link_id: None,
        }
    }

    /// Wait until both fakes have recorded every frame that reached them before now.
    pub async fn sync(&self) {
        self.ap.peer.sync().await;
        self.sensors.peer.sync().await;
    }

    /// Let the service run for `secs` while the fakes record: returns once a fake has
    /// received a frame the service sent after that (so the window was really served, even
    /// on a loaded machine), at most 5 s later.
    pub async fn observe(&self, secs: f64) {
        self.observe_until(Instant::now() + Duration::from_secs_f64(secs))
            .await
    }

    /// [`Harness::observe`] until `end`.
    pub async fn observe_until(&self, end: Instant) {
        let secs = secs(Instant::now(), end).max(0.0) + 5.0;
        let what = "the service's frames past the observed window";
        tokio::select! {
            _ = self.ap.rec.wait_past(end, secs, what) => {}
            _ = self.sensors.rec.wait_past(end, secs, what) => {}
        }
    }
}

/// How a [`Harness`] starts: every option a test varies.
pub struct HarnessBuilder {
    cfg: Config,
    ap: ApOptions,
    sensors: SensorOptions,
    opts: RunOptions,
    signing_link_id: Option<u8>,
}

impl HarnessBuilder {
    /// Change the service's configuration (the links are filled in at the start).
    pub fn config(mut self, edit: impl FnOnce(&mut Config)) -> Self {
        edit(&mut self.cfg);
        self
    }

    /// The service starts the vehicle itself (`autopilot.auto_start`).
    pub fn auto_start(self) -> Self {
        self.config(|c| c.autopilot.auto_start = true)
    }

    /// The fake autopilot's options.
    pub fn autopilot(mut self, ap: ApOptions) -> Self {
        self.ap = ap;
        self
    }

    /// Change the fake sensors' options.
    pub fn sensors(mut self, edit: impl FnOnce(&mut SensorOptions)) -> Self {
        edit(&mut self.sensors);
        self
    }

    /// Camera frames every `secs`: the sensors send at that period and the service expects it.
    pub fn frame_period_s(self, secs: f64) -> Self {
        self.config(|c| c.sensors.frame_period_s = secs)
            .sensors(|s| s.period_s = secs)
    }

    /// Record a tlog (and its core log) at `path`.
    pub fn tlog(mut self, path: PathBuf) -> Self {
        self.opts.tlog = Some(path);
        self
    }

    /// MAVLink 2 signing with [`KEY`] (from a key file) and `require_signed`: the service
    /// signs as link `link_id`, the fake autopilot as link 1, the fake sensors as link 2.
    pub fn signed(mut self, link_id: u8) -> Self {
        self.signing_link_id = Some(link_id);
        self
    }

    /// Start the service alone, with the links as configured (no fakes).
    pub fn start_service(self) -> Service {
        Service::spawn(self.cfg, self.opts)
    }

    /// [`HarnessBuilder::start`], then wait at most 5 s for the engaged phase.
    pub async fn start_engaged(self) -> Harness {
        let mut h = self.start().await;
        h.wait_phase(5.0, Phase::Engaged).await;
        h
    }

    /// [`HarnessBuilder::start_engaged`], then wait at most 2 s for two setpoints.
    pub async fn start_tracking(self) -> Harness {
        let h = self.start_engaged().await;
        h.ap.rec.wait_setpoints(2.0, 2, h.started).await;
        h
    }

    /// Start the fakes, then the service with its links pointed at them; returns once both
    /// fakes have heard the service.
    pub async fn start(mut self) -> Harness {
        let key_file = self.signing_link_id.map(|link_id| {
            let key_file = TempPath(temp_path("key"));
            std::fs::write(&key_file.0, KEY).unwrap();
            self.cfg.signing.key_file = Some(key_file.0.clone());
            self.cfg.signing.require_signed = true;
            self.cfg.signing.link_id = link_id;
            self.ap.signing = Some(peer_signing(KEY, 1));
            self.sensors.signing = Some(peer_signing(KEY, 2));
            key_file
        });
        let ap = FakeAutopilot::start(self.ap).await;
        let sensors = FakeSensors::start(self.sensors).await;
        self.cfg.links.autopilot = format!("udpout:127.0.0.1:{}", ap.peer.port())
            .parse()
            .unwrap();
        self.cfg.links.sensors = Some(
            format!("udpout:127.0.0.1:{}", sensors.peer.port())
                .parse()
                .unwrap(),
        );
        let service = Service::spawn(self.cfg, self.opts);
        ap.peer.wait_service().await;
        sensors.peer.wait_service().await;
        Harness {
            ap,
            sensors,
            service,
            _key_file: key_file,
        }
    }
}

/// Dropped counters except `Unused`.
pub fn drops_of(c: &CounterSnapshot) -> Vec<(DropReason, u64)> {
    DropReason::ALL
        .iter()
        .filter(|r| **r != DropReason::Unused)
        .map(|r| (*r, c.dropped(*r)))
        .collect()
}

/// Read a file fully.
pub fn read(path: &Path) -> Vec<u8> {
    std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}
