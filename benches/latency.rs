//! Latency of the service from a RADIOVIS_DETECTION frame's arrival to the setpoint and gimbal
//! messages leaving, over loopback UDP, at N = 300 and N = 10 000 particles, with the search
//! planner (the default) and with the gradient controller; and the service's
//! resident memory. Runs the real `radiovis` binary (release) beside a scripted autopilot.
//!
//! `cargo bench --bench latency` (add `-- --frames 2000` for more samples, `-- --only search:10000`
//! for one configuration).

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use radiovis::mavlink::link::{deframe, to_frame};
use radiovis::mavlink::{apm, header, radiovis as rv, MavHeader, Msg, Received};
use tokio::net::UdpSocket;

const AUTOPILOT: MavHeader = header(1, 1);
const CAMERA: MavHeader = header(1, 100);
const GIMBAL: MavHeader = header(1, 154);

struct Service(Child);

impl Drop for Service {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn heartbeat() -> Msg {
    Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode: 4,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED
            | apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    }))
}

fn position(t_ms: u32) -> Msg {
    Msg::Std(apm::MavMessage::LOCAL_POSITION_NED(
        apm::LOCAL_POSITION_NED_DATA {
            time_boot_ms: t_ms,
            x: 0.0,
            y: 0.0,
            z: -10.0,
            vx: 0.0,
            vy: 0.0,
            vz: 0.0,
        },
    ))
}

fn gimbal_status(t_ms: u32) -> Msg {
    let q = nalgebra::UnitQuaternion::from_euler_angles(0.0, -std::f64::consts::FRAC_PI_2, 0.0);
    Msg::Std(apm::MavMessage::GIMBAL_DEVICE_ATTITUDE_STATUS(
        apm::GIMBAL_DEVICE_ATTITUDE_STATUS_DATA {
            time_boot_ms: t_ms,
            q: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
            flags: apm::GimbalDeviceFlags::GIMBAL_DEVICE_FLAGS_YAW_LOCK,
            ..Default::default()
        },
    ))
}

fn ack(command: apm::MavCmd) -> Msg {
    Msg::Std(apm::MavMessage::COMMAND_ACK(apm::COMMAND_ACK_DATA {
        command,
        result: apm::MavResult::MAV_RESULT_ACCEPTED,
        ..Default::default()
    }))
}

fn detection(seq: u32, t_us: u64) -> Msg {
    Msg::Rv(rv::MavMessage::RADIOVIS_DETECTION(
        rv::RADIOVIS_DETECTION_DATA {
            time_usec: t_us,
            frame_seq: seq,
            detected: 0,
            u: f32::NAN,
            v: f32::NAN,
            confidence: 0.0,
            class_id: 0,
        },
    ))
}

async fn send(
    sock: &UdpSocket,
    peer: std::net::SocketAddr,
    h: MavHeader,
    m: &Msg,
) -> std::io::Result<usize> {
    sock.send_to(&to_frame(h, m, None), peer).await
}

fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    let k = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[k.min(sorted.len() - 1)]
}

async fn run(particles: usize, controller: &str, frames: u32) -> anyhow::Result<()> {
    let ap = UdpSocket::bind("127.0.0.1:0").await?;
    let sensors = UdpSocket::bind("127.0.0.1:0").await?;
    let dir = std::env::temp_dir().join(format!(
        "radiovis-latency-{}-{particles}-{controller}",
        std::process::id()
    ));
    std::fs::create_dir_all(&dir)?;
    let cfg = dir.join("latency.toml");
    std::fs::write(
        &cfg,
        format!(
            "[service]\nlog_level = \"warn\"\nstatus_period_s = 1000.0\n\
             [links]\nautopilot = \"udpout:{}\"\nsensors = \"udpout:{}\"\n\
             [sensors]\nframe_period_s = 0.05\ncamera_timeout_s = 5.0\n\
             [mission]\nsetpoint_rate_hz = 2.0\ngimbal_rate_hz = 5.0\n\
             [filter]\nparticles = {particles}\nprior_cov_m2 = [[400.0, 0.0], [0.0, 400.0]]\n\
             [controller]\nkind = \"{controller}\"\n",
            ap.local_addr()?,
            sensors.local_addr()?
        ),
    )?;
    let child = Command::new(env!("CARGO_BIN_EXE_radiovis"))
        .arg("--config")
        .arg(&cfg)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()?;
    let service = Service(child);
    let mut buf = vec![0u8; 4096];
    // Learn the service's addresses from its heartbeats.
    let (_, ap_peer) =
        tokio::time::timeout(Duration::from_secs(10), ap.recv_from(&mut buf)).await??;
    let (_, sensors_peer) =
        tokio::time::timeout(Duration::from_secs(10), sensors.recv_from(&mut buf)).await??;
    let t0 = Instant::now();
    let boot_ms = || t0.elapsed().as_millis() as u32;
    // Engage: armed in GUIDED, a position, a gimbal attitude, and acks for every command.
    for _ in 0..20 {
        send(&ap, ap_peer, AUTOPILOT, &heartbeat()).await?;
        send(&ap, ap_peer, AUTOPILOT, &position(boot_ms())).await?;
        send(&ap, ap_peer, GIMBAL, &gimbal_status(boot_ms())).await?;
        send(
            &ap,
            ap_peer,
            AUTOPILOT,
            &ack(apm::MavCmd::MAV_CMD_DO_GIMBAL_MANAGER_CONFIGURE),
        )
        .await?;
        tokio::time::sleep(Duration::from_millis(25)).await;
        while let Ok(Ok(_)) =
            tokio::time::timeout(Duration::from_millis(1), ap.recv_from(&mut buf)).await
        {}
    }
    let mut setpoint_us = Vec::new();
    let mut gimbal_us = Vec::new();
    let mut last_keepalive = Instant::now();
    for seq in 0..frames {
        if last_keepalive.elapsed() > Duration::from_millis(200) {
            last_keepalive = Instant::now();
            send(&ap, ap_peer, AUTOPILOT, &heartbeat()).await?;
            send(&ap, ap_peer, AUTOPILOT, &position(boot_ms())).await?;
            send(&ap, ap_peer, GIMBAL, &gimbal_status(boot_ms())).await?;
        }
        // Drain anything pending, then time one frame.
        while let Ok(Ok(_)) =
            tokio::time::timeout(Duration::from_micros(200), ap.recv_from(&mut buf)).await
        {}
        let sent = Instant::now();
        send(
            &sensors,
            sensors_peer,
            CAMERA,
            &detection(seq, 1_000 + seq as u64 * 50_000),
        )
        .await?;
        let (mut got_sp, mut got_g) = (None, None);
        let deadline = sent + Duration::from_millis(200);
        while (got_sp.is_none() || got_g.is_none()) && Instant::now() < deadline {
            let Ok(Ok((n, _))) =
                tokio::time::timeout(deadline - Instant::now(), ap.recv_from(&mut buf)).await
            else {
                break;
            };
            let at = sent.elapsed().as_secs_f64() * 1e6;
            for r in deframe(&buf[..n], None) {
                if let Received::Frame(f) = r {
                    match f.msg {
                        Msg::Std(apm::MavMessage::SET_POSITION_TARGET_LOCAL_NED(_)) => {
                            got_sp.get_or_insert(at);
                        }
                        Msg::Std(apm::MavMessage::GIMBAL_MANAGER_SET_ATTITUDE(_)) => {
                            got_g.get_or_insert(at);
                        }
                        _ => {}
                    }
                }
            }
        }
        if let (Some(s), Some(g)) = (got_sp, got_g) {
            setpoint_us.push(s);
            gimbal_us.push(g);
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let rss = rss_kib(service.0.id());
    drop(service);
    let _ = std::fs::remove_dir_all(&dir);
    anyhow::ensure!(!setpoint_us.is_empty(), "no responses measured");
    for v in [&mut setpoint_us, &mut gimbal_us] {
        v.sort_by(f64::total_cmp);
    }
    println!(
        "N = {particles:>6}, {controller:>8}: {} of {frames} frames answered; detection -> setpoint p50 {:.0} us p99 {:.0} us max {:.0} us; -> gimbal p50 {:.0} us p99 {:.0} us; service RSS {} KiB",
        setpoint_us.len(),
        percentile(&setpoint_us, 0.5),
        percentile(&setpoint_us, 0.99),
        setpoint_us.last().unwrap(),
        percentile(&gimbal_us, 0.5),
        percentile(&gimbal_us, 0.99),
        rss.map_or("?".into(), |k| k.to_string()),
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let frames = args
        .iter()
        .position(|a| a == "--frames")
        .and_then(|i| args.get(i + 1))
        .and_then(|s| s.parse().ok())
        .unwrap_or(500);
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    println!(
        "cores: {}",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    // `--only search:10000` (controller:particles) times one configuration.
    let only = args
        .iter()
        .position(|a| a == "--only")
        .and_then(|i| args.get(i + 1))
        .cloned();
    for controller in ["search", "gradient"] {
        for n in [300, 10_000] {
            if only
                .as_ref()
                .is_none_or(|o| *o == format!("{controller}:{n}"))
            {
                rt.block_on(run(n, controller, frames))?;
            }
        }
    }
    Ok(())
}
