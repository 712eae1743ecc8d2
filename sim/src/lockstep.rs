//! The service's pure core ([`radiovis::service::Core`]) flown in lockstep with a Monte Carlo
//! world: no SITL, no sockets, no clock. A scripted ArduPilot keeps the core engaged, the
//! vehicle and the gimbal reach every command at once (as the Monte Carlo's UAV does), and the
//! camera and the radio are the world's own draws, delivered as the SITL's sensors deliver
//! them (RSSI first, then the frame's detection).
//!
//! With the Monte Carlo's filter stream ([`crate::world::estimator_rngs`]) and a pan-tilt
//! gimbal this reproduces the Monte Carlo's episode world by world; with the service's own
//! seed ([`crate::e2e::service_seed`]) it is what `sitl-batch` flies, minus the SITL. That
//! separates what the service's logic does from what the wire, the SITL and the timing do.

use nalgebra::{UnitQuaternion, Vector3};
use radiovis::mavlink::consts::{command, result};
use radiovis::mavlink::link::Endpoint;
use radiovis::mavlink::types::{AutopilotKind, Command, Event, LandedState, Source};
use radiovis::models::camera::{pan_tilt_rotation, R_GIMBAL_CAM};
use radiovis::models::gimbal::gimbal_q_to_pan_tilt;
use radiovis::models::{CameraView, Mount};
use radiovis::service::counters::Counters;
use radiovis::service::supervisor::Phase;
use radiovis::service::{Core, Inbound, LinkRole, Outgoing};
use rand_chacha::ChaCha8Rng;

use crate::e2e;
use crate::experiment::{EpisodeEnd, ExperimentConfig, Scenario, Strategy};
use crate::world::World;

/// The core's tick, microseconds (the service's run loop ticks every 20 ms).
const TICK_US: u64 = 20_000;
/// Telemetry period of the scripted autopilot and gimbal, microseconds.
const TELEMETRY_US: u64 = 60_000;
/// The search starts this long after the core engaged, microseconds.
const SETTLE_US: u64 = 2_000_000;
/// Give up on engaging after this long, microseconds.
const ENGAGE_LIMIT_US: u64 = 120_000_000;
/// ArduPilot Copter GUIDED.
const GUIDED: u32 = 4;

/// One lockstep episode.
#[derive(Debug, Clone, PartialEq)]
pub struct LockstepRun {
    /// First frame with a detection.
    pub t_d: Option<u32>,
    /// Frames exposed.
    pub frames: u32,
    /// Camera frames the core fused.
    pub frames_fused: u64,
    /// RSSI samples the core fused.
    pub rssi_fused: u64,
}

/// Fly `world` of `exp` (scenario `scenario`, strategy `strategy`) with the core, its filter
/// drawing from `rng`, the camera turned as the experiment's mount turns it (`[camera] mount`:
/// a pan-tilt camera's attitude is taken along the commanded optical axis, a yaw/pitch
/// gimbal's is the commanded one, as the SITL's gimbal holds it).
pub fn fly(
    exp: &ExperimentConfig,
    scenario: &Scenario,
    strategy: &Strategy,
    world: &World,
    rng: ChaCha8Rng,
) -> anyhow::Result<LockstepRun> {
    let setup = e2e::setup(exp, scenario, strategy, world, 1.0)?;
    // This loop stands in for the SITL: its radio's beacon.
    let beacon_id = setup.sitl.beacon_id();
    let mut cfg = setup.service;
    // The core needs only to know that a sensors link exists; nothing is opened.
    cfg.links.sensors = Some(Endpoint::UdpIn(([127, 0, 0, 1], 0).into()));
    let frame_us = radiovis::config::micros(exp.e2e.frame_period_s);
    let mut core = Core::with_rng(&cfg, Counters::default(), rng)?;
    let ids = |component| Source {
        system: cfg.sensors.system_id,
        component,
    };
    let ap_src = Source {
        system: cfg.autopilot.system_id,
        component: cfg.autopilot.component_id,
    };
    let (camera_src, radio_src, gimbal_src) = (
        ids(cfg.sensors.camera_component_id),
        ids(cfg.sensors.radio_component_id),
        ids(cfg.sensors.gimbal_component_id),
    );
    let camera = cfg.camera;
    let truth = exp.radio.truth();
    let h = cfg.mission.altitude_m;
    let mut position = Vector3::new(world.uav_start_ne_m.x, world.uav_start_ne_m.y, -h);
    let mut attitude = UnitQuaternion::from_euler_angles(0.0, -std::f64::consts::FRAC_PI_2, 0.0);
    let boot_ms = |t: u64| ((60_000_000 + t) / 1000) as u32;
    let mut now = 0u64;
    let mut next_frame: Option<(u64, u32)> = None;
    let mut run = LockstepRun {
        t_d: None,
        frames: 0,
        frames_fused: 0,
        rssi_fused: 0,
    };
    loop {
        now += TICK_US;
        let mut inbound = Vec::new();
        let autopilot = |event| Inbound {
            role: LinkRole::Autopilot,
            event,
        };
        let sensors = |event| Inbound {
            role: LinkRole::Sensors,
            event,
        };
        if now % 1_000_000 == 0 {
            inbound.push(autopilot(Event::Heartbeat {
                src: ap_src,
                autopilot: Some(AutopilotKind::ArduPilot),
                mav_type: 2,
                custom_mode: GUIDED,
                armed: true,
                system_status: 4,
            }));
            inbound.push(autopilot(Event::ExtendedState {
                src: ap_src,
                landed: LandedState::InAir,
            }));
        }
        if now % TELEMETRY_US == 0 {
            let time_boot_ms = boot_ms(now);
            inbound.push(autopilot(Event::LocalPosition {
                src: ap_src,
                time_boot_ms,
                position_ned_m: position,
                velocity_ned_mps: Vector3::zeros(),
            }));
            inbound.push(autopilot(Event::Attitude {
                src: ap_src,
                time_boot_ms,
                rpy_rad: Vector3::zeros(),
            }));
            inbound.push(autopilot(Event::GimbalAttitude {
                src: gimbal_src,
                time_boot_ms,
                q: attitude,
                earth_frame: true,
            }));
        }
        if next_frame.is_none() && core.status().phase == Phase::Engaged {
            next_frame = Some((now + SETTLE_US, 0));
        }
        if next_frame.is_none() && now > ENGAGE_LIMIT_US {
            anyhow::bail!("the core did not engage within {ENGAGE_LIMIT_US} us");
        }
        let mut detected_now = false;
        if let Some((at, k)) = next_frame.filter(|(at, _)| *at <= now) {
            let ti = k as usize;
            let target = world.target_ne_m[ti];
            let view = CameraView::from_gimbal_attitude(camera, position, &attitude);
            if k % exp.radio.period_frames == 0 {
                let d = (Vector3::new(target.x, target.y, 0.0) - position).norm();
                inbound.push(sensors(Event::Rssi {
                    src: radio_src,
                    time_usec: 1_000_000 + now,
                    rssi_dbm: truth.rssi_with_noise(d, world.radio_noise_at(ti)[0]),
                    noise_dbm: None,
                    beacon_id,
                    receiver_id: 0,
                }));
            }
            let detection = view.project_ground(&target).and_then(|px| {
                let p_d = exp
                    .detection
                    .probability(view.distance_to_ground_m(&target), camera.focal_m);
                (camera.contains_px(px.x, px.y) && world.detect_u[ti] < p_d).then(|| {
                    let noisy = px + exp.camera.pixel_sigma_px * world.pixel_noise[ti];
                    (
                        (noisy.x / camera.width_px).clamp(0.0, 1.0),
                        (noisy.y / camera.height_px).clamp(0.0, 1.0),
                    )
                })
            });
            inbound.push(sensors(Event::Detection {
                src: camera_src,
                time_usec: 2_000_000 + now,
                frame_seq: k,
                detection,
                confidence: 0.9,
                class_id: 0,
            }));
            if detection.is_some() && run.t_d.is_none() {
                run.t_d = Some(k);
                detected_now = true;
            }
            run.frames = k + 1;
            next_frame = Some((at + frame_us, k + 1));
        }
        let mut out: Vec<Outgoing> = Vec::new();
        for event in inbound {
            out.extend(core.on_event(now, event));
        }
        out.extend(core.on_tick(now));
        while let Some(o) = out.pop() {
            match o.command {
                Command::PositionTarget { position_ned_m, .. } => position = position_ned_m,
                Command::GimbalAttitude { q, .. } => {
                    attitude = match exp.camera.mount {
                        Mount::YawPitch => q,
                        Mount::PanTilt => pan_tilt_attitude(&q),
                    }
                }
                // The autopilot's gimbal manager accepts at once.
                Command::GimbalConfigure { take: true, .. } => out.extend(core.on_event(
                    now,
                    autopilot(Event::CommandAck {
                        src: ap_src,
                        command: command::DO_GIMBAL_MANAGER_CONFIGURE,
                        result: result::ACCEPTED,
                    }),
                )),
                _ => {}
            }
        }
        let stop = scenario.episode == EpisodeEnd::Stop && detected_now;
        if stop || run.frames >= exp.frames {
            let status = core.status();
            run.frames_fused = status.frames;
            run.rssi_fused = status.rssi_fused;
            return Ok(run);
        }
    }
}

/// The attitude of a pan-tilt camera pointing along the optical axis of `q` (a gimbal body
/// attitude): the view [`CameraView::from_gimbal_attitude`] builds from it is the Monte
/// Carlo's [`CameraView::from_pose`] at the same pan and tilt.
fn pan_tilt_attitude(q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    let (pan, tilt) = gimbal_q_to_pan_tilt(q);
    // The camera axes in the gimbal body frame, as `CameraView::from_gimbal_attitude` has them;
    // the transpose takes them back.
    UnitQuaternion::from_matrix(&(pan_tilt_rotation(pan, tilt) * R_GIMBAL_CAM.transpose()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use radiovis::models::{Camera, Pose};

    #[test]
    fn a_pan_tilt_attitude_gives_the_monte_carlo_view() {
        let camera = Camera {
            width_px: 300.0,
            height_px: 200.0,
            pixel_pitch_m: 0.25e-3,
            focal_m: 0.05,
        };
        let c = Vector3::new(3.0, -4.0, -10.0);
        // Pitch/yaw gimbal attitudes (roll 0), from nadir to 40 degrees off it.
        for (pitch, yaw) in [
            (-std::f64::consts::FRAC_PI_2, 0.0),
            (-1.2, 0.4),
            (-0.9, -2.0),
            (-1.4, 3.0),
        ] {
            let q = UnitQuaternion::from_euler_angles(0.0, pitch, yaw);
            let (pan, tilt) = gimbal_q_to_pan_tilt(&q);
            let pt = pan_tilt_attitude(&q);
            // The same optical axis...
            assert_relative_eq!(pt * Vector3::x(), q * Vector3::x(), epsilon = 1e-9);
            // ... and the Monte Carlo's image.
            let view = CameraView::from_gimbal_attitude(camera, c, &pt);
            let want = CameraView::from_pose(
                camera,
                &Pose {
                    c_ne_m: c.xy(),
                    pan_rad: pan,
                    tilt_rad: tilt,
                },
                10.0,
            );
            for (u, v) in [(0.0, 0.0), (300.0, 0.0), (150.0, 100.0), (0.0, 200.0)] {
                let (a, b) = (
                    view.ground_of_pixel(u, v).unwrap(),
                    want.ground_of_pixel(u, v).unwrap(),
                );
                assert_relative_eq!(a, b, epsilon = 1e-9);
            }
        }
    }
}
