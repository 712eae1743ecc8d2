//! `radiovis-sim demo`: one end-to-end episode ([`crate::e2e`]) told as it happens — a
//! progress line per second, a final summary, and a map of the flight (SVG).

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;
use serde::Serialize;

use crate::e2e::{E2eEpisode, FrameEstimate, Progress};
use crate::experiment::EstimateKind;
use crate::report::{chart_builder, draw_legend, legend_line, rgb, svg_figure};
use radiovis::models::{Camera, CameraView};

/// One progress line: simulation time, frame, phase, belief spread, estimate error, energy.
pub fn progress_line(p: &Progress) -> String {
    let mut s = format!("[{:5.1} s]", p.wall_s);
    match &p.truth {
        None => {
            let _ = write!(s, " {:<12} taking off", p.phase.name());
        }
        Some(t) => {
            let _ = write!(
                s,
                " {:<8} frame {:>3}  sim {:6.1} s  uav N{:7.1} E{:7.1}",
                p.phase.name(),
                t.frame_seq,
                t.sim_time_s,
                t.uav_ned_m[0],
                t.uav_ned_m[1],
            );
        }
    }
    if let Some(e) = &p.estimate {
        let _ = write!(s, "  spread {:6.1} m", e.spread_m());
    }
    if let Some(err) = p.error_m {
        let _ = write!(s, "  error {:6.1} m", err);
    }
    if p.residual_energy_m.is_finite() {
        let _ = write!(s, "  energy left {:6.0} m", p.residual_energy_m);
    } else if let Some(e) = &p.estimate {
        let _ = write!(s, "  energy used {:6.0} m", e.energy_used_m);
    }
    s
}

/// The end-of-run numbers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DemoSummary {
    /// Master seed of the world.
    pub seed: u64,
    /// Camera frames flown.
    pub frames: u32,
    /// Frame of the first detection.
    pub t_d: Option<u32>,
    /// Simulation time of the first detection, seconds after frame 0 (take-off excluded).
    pub t_d_sim_s: Option<f64>,
    /// Detections in all.
    pub detections: usize,
    /// Localisation error at the last frame, metres.
    pub final_error_m: f64,
    /// RMSE of the followed estimate over the frames after the first detection, metres.
    pub rmse_after_detection_m: Option<f64>,
    /// Energy (planar path under control) used, metres.
    pub energy_used_m: f64,
    /// The Monte Carlo's detection frame in the same world.
    pub mc_t_d: Option<u32>,
    /// Inputs the service dropped, by reason.
    pub service_drops: String,
    /// Inputs the SITL dropped, by reason.
    pub sitl_drops: String,
    /// Wall-clock seconds.
    pub wall_s: f64,
}

impl DemoSummary {
    /// Summarise `ep`; `mc_t_d` is the Monte Carlo's result for the same world.
    pub fn new(seed: u64, ep: &E2eEpisode, mc_t_d: Option<u32>) -> Self {
        let r = &ep.result;
        let after: Vec<f64> = r
            .t_d
            .map(|t| r.error_m[(t as usize + 1).min(r.error_m.len())..].to_vec())
            .unwrap_or_default();
        let t0 = ep.truth.first().map_or(0.0, |t| t.sim_time_s);
        Self {
            seed,
            frames: r.frames,
            t_d: r.t_d,
            t_d_sim_s: r
                .t_d
                .and_then(|t| ep.truth.get(t as usize))
                .map(|row| row.sim_time_s - t0),
            detections: ep.truth.iter().filter(|t| t.detected).count(),
            final_error_m: r.error_m.last().copied().unwrap_or(f64::NAN),
            rmse_after_detection_m: (!after.is_empty())
                .then(|| (after.iter().map(|e| e * e).sum::<f64>() / after.len() as f64).sqrt()),
            energy_used_m: r.energy_used_m,
            mc_t_d,
            service_drops: ep.status.counters.drops_line(),
            sitl_drops: ep.sitl.drops.to_string(),
            wall_s: ep.wall_s,
        }
    }

    /// Printable lines.
    pub fn text(&self) -> String {
        let mut s = String::new();
        let _ = match self.t_d {
            Some(t) => writeln!(
                s,
                "detected: yes, first at frame {t} ({:.0} s into the search; the Monte Carlo in \
                 this world: {}); {} detections in {} frames",
                self.t_d_sim_s.unwrap_or(f64::NAN),
                self.mc_t_d
                    .map_or_else(|| "not detected".to_string(), |t| format!("frame {t}")),
                self.detections,
                self.frames
            ),
            None => writeln!(
                s,
                "detected: no, in {} frames (the Monte Carlo in this world: {})",
                self.frames,
                self.mc_t_d
                    .map_or_else(|| "not detected".to_string(), |t| format!("frame {t}"))
            ),
        };
        let _ = writeln!(
            s,
            "localisation error: {:.1} m at the last frame{}",
            self.final_error_m,
            self.rmse_after_detection_m
                .map_or(String::new(), |r| format!(
                    ", RMSE {r:.1} m after the first detection"
                ))
        );
        let _ = writeln!(s, "energy used: {:.0} m of flight", self.energy_used_m);
        let _ = writeln!(
            s,
            "dropped inputs: service {}, SITL {}; {:.1} s wall",
            self.service_drops, self.sitl_drops, self.wall_s
        );
        s
    }
}

/// `frame,sim_time_s,target_n,target_e,uav_n,uav_e,pan,tilt,detected,map_n,map_e,mean_n,mean_e,spread_m,error_m`
pub fn frames_csv(ep: &E2eEpisode) -> String {
    let mut s = String::from(
        "frame,sim_time_s,target_n,target_e,uav_n,uav_e,pan_rad,tilt_rad,detected,map_n,map_e,\
         mean_n,mean_e,spread_m,error_m\n",
    );
    for ((t, e), err) in ep.truth.iter().zip(&ep.estimates).zip(&ep.result.error_m) {
        let est = e.as_ref().map_or(",,,,".to_string(), |e| {
            format!(
                "{:.3},{:.3},{:.3},{:.3},{:.3}",
                e.map_ne_m[0],
                e.map_ne_m[1],
                e.mean_ne_m[0],
                e.mean_ne_m[1],
                e.spread_m()
            )
        });
        let _ = writeln!(
            s,
            "{},{:.3},{:.3},{:.3},{:.3},{:.3},{:.5},{:.5},{},{est},{:.3}",
            t.frame_seq,
            t.sim_time_s,
            t.target_ne_m[0],
            t.target_ne_m[1],
            t.uav_ned_m[0],
            t.uav_ned_m[1],
            t.pan_rad,
            t.tilt_rad,
            u8::from(t.detected),
            err
        );
    }
    s
}

/// Frames whose particle clouds the map shows: `n` evenly spaced from the first to the last,
/// plus the first detection (at most `n + 1` in all).
fn cloud_frames(frames: usize, t_d: Option<u32>, n: usize) -> Vec<usize> {
    if frames == 0 {
        return Vec::new();
    }
    let mut v: Vec<usize> = (0..n.saturating_sub(1))
        .map(|k| k * (frames - 1) / (n - 1).max(1))
        .collect();
    v.push(frames - 1);
    if let Some(t) = t_d {
        v.push(t as usize);
    }
    v.sort_unstable();
    v.dedup();
    v
}

/// One camera frame as [`plot_frames`] draws it.
#[derive(Debug, Clone)]
pub struct MapFrame {
    /// The target's true position, north/east metres (`None` when unknown, as in a replay).
    pub target_ne_m: Option<[f64; 2]>,
    /// The UAV's position, NED metres.
    pub uav_ned_m: [f64; 3],
    /// Gimbal pitch (negative down), radians, earth frame.
    pub gimbal_pitch_rad: f64,
    /// Gimbal yaw relative to north, radians.
    pub gimbal_yaw_rad: f64,
    /// The camera detected the target.
    pub detected: bool,
    /// The service's belief after the frame.
    pub estimate: Option<FrameEstimate>,
}

/// The map of an end-to-end episode ([`plot_frames`] of its truth and beliefs).
pub fn plot_map(
    path: &Path,
    title: &str,
    ep: &E2eEpisode,
    camera: Camera,
    kind: EstimateKind,
) -> anyhow::Result<()> {
    let frames: Vec<MapFrame> = ep
        .truth
        .iter()
        .zip(&ep.estimates)
        .map(|(t, e)| MapFrame {
            target_ne_m: Some(t.target_ne_m),
            uav_ned_m: t.uav_ned_m,
            gimbal_pitch_rad: t.gimbal_pitch_rad,
            gimbal_yaw_rad: t.gimbal_yaw_rad,
            detected: t.detected,
            estimate: e.clone(),
        })
        .collect();
    plot_frames(path, title, &frames, ep.result.t_d, camera, kind)
}

/// The map: target path (when known), UAV path, field-of-view footprints, particle clouds at a
/// few frames and the estimate path, north up, east right, equal scales. `t_d` is the index of
/// the first detection in `frames`.
pub fn plot_frames(
    path: &Path,
    title: &str,
    frames: &[MapFrame],
    t_d: Option<u32>,
    camera: Camera,
    kind: EstimateKind,
) -> anyhow::Result<()> {
    let truth = frames;
    anyhow::ensure!(!truth.is_empty(), "no camera frames to plot");
    let clouds = cloud_frames(truth.len(), t_d, 4);
    let footprint = |t: &MapFrame| -> Option<Vec<(f64, f64)>> {
        let q =
            nalgebra::UnitQuaternion::from_euler_angles(0.0, t.gimbal_pitch_rad, t.gimbal_yaw_rad);
        let view =
            CameraView::from_gimbal_attitude(camera, nalgebra::Vector3::from(t.uav_ned_m), &q);
        view.footprint()
            .map(|c| c.iter().map(|p| (p.y, p.x)).collect())
    };
    // Plot coordinates are (east, north).
    let targets: Vec<(f64, f64)> = truth
        .iter()
        .filter_map(|t| t.target_ne_m)
        .map(|p| (p[1], p[0]))
        .collect();
    let mut pts: Vec<(f64, f64)> = targets.clone();
    pts.extend(truth.iter().map(|t| (t.uav_ned_m[1], t.uav_ned_m[0])));
    let estimates: Vec<(f64, f64)> = truth
        .iter()
        .filter_map(|t| t.estimate.as_ref())
        .map(|e: &FrameEstimate| {
            let p = e.followed(kind);
            (p.y, p.x)
        })
        .collect();
    pts.extend(&estimates);
    let (mut lo_e, mut hi_e, mut lo_n, mut hi_n) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for &(e, n) in &pts {
        lo_e = lo_e.min(e);
        hi_e = hi_e.max(e);
        lo_n = lo_n.min(n);
        hi_n = hi_n.max(n);
    }
    let half = 0.5 * (hi_e - lo_e).max(hi_n - lo_n).max(20.0) * 1.1;
    let (ce, cn) = (0.5 * (lo_e + hi_e), 0.5 * (lo_n + hi_n));
    let (x_range, y_range) = (ce - half..ce + half, cn - half..cn + half);

    let root = svg_figure(path, (860, 860))?;
    let mut chart =
        chart_builder(&root, title, 14, (40, 56)).build_cartesian_2d(x_range, y_range)?;
    chart
        .configure_mesh()
        .x_desc("east [m]")
        .y_desc("north [m]")
        .light_line_style(WHITE.mix(0.0))
        .draw()?;

    // Particle clouds, early to late in purple to orange, each labelled with its frame.
    let palette = [0x7570b3, 0x984ea3, 0xe7298a, 0xd95f02, 0xa6761d, 0x666666].map(rgb);
    for (i, &k) in clouds.iter().enumerate() {
        let Some(e) = truth.get(k).and_then(|t| t.estimate.as_ref()) else {
            continue;
        };
        let colour = palette[i % palette.len()];
        let series = chart.draw_series(
            e.particles_ne_m
                .iter()
                .map(|p| Circle::new((p[1], p[0]), 2, colour.mix(0.5).filled())),
        )?;
        if i == 0 {
            series
                .label("particles at the labelled frames")
                .legend(move |(x, y)| Circle::new((x + 9, y), 3, colour.filled()));
        }
        let m = e.mean_ne_m;
        chart.draw_series(std::iter::once(Text::new(
            format!("t={k}"),
            (m[1], m[0]),
            ("sans-serif", 13).into_font().color(&colour),
        )))?;
    }
    // Footprints every 10th frame and at the first detection (bold when detecting).
    let fov_colour = RGBColor(44, 160, 44);
    let mut labelled = false;
    for (k, t) in truth.iter().enumerate() {
        if !(k % 10 == 0 || Some(k as u32) == t_d) {
            continue;
        }
        let Some(mut poly) = footprint(t) else {
            continue;
        };
        poly.push(poly[0]);
        let style = if t.detected {
            fov_colour.stroke_width(2)
        } else {
            fov_colour.mix(0.5).stroke_width(1)
        };
        let s = chart.draw_series(std::iter::once(PathElement::new(poly, style)))?;
        if !labelled {
            labelled = true;
            s.label("field of view, every 10th frame (bold: target detected)")
                .legend(legend_line(fov_colour.stroke_width(2)));
        }
    }
    if !targets.is_empty() {
        let style = BLACK.stroke_width(2);
        chart
            .draw_series(LineSeries::new(targets.iter().copied(), style))?
            .label("target (truth)")
            .legend(legend_line(style));
    }
    let uav_colour = RGBColor(31, 119, 180);
    let uav_path = truth.iter().map(|t| (t.uav_ned_m[1], t.uav_ned_m[0]));
    chart
        .draw_series(LineSeries::new(uav_path, uav_colour.stroke_width(2)))?
        .label("UAV")
        .legend(legend_line(uav_colour.stroke_width(2)));
    let est_colour = RGBColor(214, 39, 40);
    chart
        .draw_series(LineSeries::new(
            estimates.iter().copied(),
            est_colour.stroke_width(1),
        ))?
        .label(match kind {
            EstimateKind::Map => "estimate (MAP)",
            EstimateKind::Mean => "estimate (mean)",
        })
        .legend(legend_line(est_colour.stroke_width(1)));
    chart.draw_series(
        truth
            .iter()
            .filter(|t| t.detected)
            .filter_map(|t| t.target_ne_m)
            .map(|p| Cross::new((p[1], p[0]), 5, est_colour.stroke_width(2))),
    )?;
    let first = &truth[0];
    let mut marks = vec![Circle::new(
        (first.uav_ned_m[1], first.uav_ned_m[0]),
        5,
        uav_colour.filled(),
    )];
    if let (Some(&(e0, n0)), Some(&(e1, n1))) = (targets.first(), targets.last()) {
        marks.push(Circle::new((e0, n0), 5, BLACK.filled()));
        marks.push(Circle::new((e1, n1), 5, WHITE.filled()));
    }
    chart.draw_series(marks)?;
    draw_legend(&mut chart, 0.85, SeriesLabelPosition::UpperLeft)?;
    root.present()
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
