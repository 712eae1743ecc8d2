//! Outputs of a Monte Carlo run: `summary.json`, `tests.csv`, the ECDF plots of the paper's
//! Fig. 3 (SVG) and a printed table like its Table I.

use std::fmt::Write as _;
use std::fs;
use std::path::Path;

use anyhow::Context;
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::episode::EpisodeResult;
use crate::mc::{McRun, RowResult, Summary};

/// Write `summary.json`, `tests.csv` and the plots into `dir` (created if needed).
pub fn write_all(run: &McRun, summary: &Summary, dir: &Path) -> anyhow::Result<Vec<String>> {
    fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut written = Vec::new();
    let json = serde_json::to_string_pretty(summary)? + "\n";
    write(dir, "summary.json", &json, &mut written)?;
    write(dir, "tests.csv", &tests_csv(run), &mut written)?;
    for (i, scenario) in run.config.scenarios.iter().enumerate() {
        let rows: Vec<_> = run.rows.iter().filter(|r| r.row.scenario == i).collect();
        // One ECDF figure of the scenario: a series per row, over the tests, from 0 to `x_max`.
        let ecdf = |stem: &str, what: &str, x_label: &str, series: Series, x_max: f64| {
            let name = format!("{stem}_{}.svg", scenario.name);
            let title = format!("{}: {what} ECDF ({})", run.config.name, scenario.name);
            let n = run.config.tests;
            ecdf_plot(&dir.join(&name), &title, x_label, &series, n, (0.0, x_max)).map(|()| name)
        };
        let t_d = row_series(&rows, |e| e.t_d.map(|t| t as f64));
        let frames = run.config.frames as f64;
        written.push(ecdf(
            "ecdf_t_d",
            "detection time",
            "t_D [frames]",
            t_d,
            frames,
        )?);
        if let Some(total) = scenario.energy_m {
            let energy = row_series(&rows, |e| Some(e.residual_energy_m));
            written.push(ecdf(
                "ecdf_energy",
                "residual energy",
                "E_T [m]",
                energy,
                total,
            )?);
        }
        let rmse: Vec<(String, Vec<f64>)> = summary
            .rows
            .iter()
            .filter(|r| r.scenario == scenario.name)
            .filter_map(|r| r.rmse_by_frame_m.clone().map(|v| (r.strategy.clone(), v)))
            .collect();
        if !rmse.is_empty() {
            let name = format!("rmse_{}.svg", scenario.name);
            line_plot(
                &dir.join(&name),
                &format!("{}: localisation RMSE ({})", run.config.name, scenario.name),
                &rmse,
            )?;
            written.push(name);
        }
    }
    Ok(written)
}

/// Labelled series of values, one per row or run: `(label, values)`.
type Series = Vec<(String, Vec<f64>)>;

/// One `(label, values)` series per row: `value` of each episode, skipping `None`s.
fn row_series(rows: &[&RowResult], value: impl Fn(&EpisodeResult) -> Option<f64>) -> Series {
    rows.iter()
        .map(|r| {
            (
                r.row.label.clone(),
                r.episodes.iter().filter_map(&value).collect(),
            )
        })
        .collect()
}

fn write(dir: &Path, name: &str, text: &str, written: &mut Vec<String>) -> anyhow::Result<()> {
    let path = dir.join(name);
    fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))?;
    written.push(name.to_string());
    Ok(())
}

/// One line per test and row.
pub fn tests_csv(run: &McRun) -> String {
    let mut s = String::from(
        "scenario,strategy,test,detected,t_d,out_of_energy,energy_used_m,residual_energy_m,rmse_m,frames,focal_m,frames_after_detection,detections_after_detection\n",
    );
    for r in &run.rows {
        let scenario = &run.config.scenarios[r.row.scenario].name;
        for (test, e) in r.episodes.iter().enumerate() {
            let _ = writeln!(
                s,
                "{scenario},{},{test},{},{},{},{:.6},{},{:.6},{},{:.6},{},{}",
                r.row.label,
                e.t_d.is_some() as u8,
                e.t_d.map_or(String::new(), |t| t.to_string()),
                e.out_of_energy as u8,
                e.energy_used_m,
                if e.residual_energy_m.is_finite() {
                    format!("{:.6}", e.residual_energy_m)
                } else {
                    String::new()
                },
                e.rmse_m(),
                e.frames,
                e.focal_m,
                e.frames_after_detection,
                e.detections_after_detection,
            );
        }
    }
    s
}

/// The line colours (0xRRGGBB), in order: the first eight of Tableau's palette.
const COLOURS: [u32; 8] = [
    0x1f77b4, 0xff7f0e, 0x2ca02c, 0xd62728, 0x9467bd, 0x8c564b, 0xe377c2, 0x7f7f7f,
];

/// The colour 0xRRGGBB.
pub(crate) const fn rgb(hex: u32) -> RGBColor {
    RGBColor((hex >> 16) as u8, (hex >> 8) as u8, hex as u8)
}

/// One run's detection times for [`compare_ecdf`]: `(label, t_D of the detected tests, tests)`
/// from the text of a `summary.json`.
pub fn ecdf_series(
    label: &str,
    summary_json: &str,
    scenario: &str,
    strategy: &str,
) -> anyhow::Result<(String, Vec<f64>, usize)> {
    let v: serde_json::Value = serde_json::from_str(summary_json)?;
    let row = v["rows"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|r| r["scenario"] == scenario && r["strategy"] == strategy)
        .ok_or_else(|| anyhow::anyhow!("{label}: no row {scenario} / {strategy}"))?;
    let t_d = row["t_d"]
        .as_array()
        .ok_or_else(|| anyhow::anyhow!("{label}: the row has no t_d list"))?;
    let times = t_d.iter().filter_map(|t| t.as_f64()).collect();
    Ok((label.to_string(), times, t_d.len()))
}

/// Detection-time ECDFs of several runs on one figure (each over its own test count).
pub fn compare_ecdf(
    path: &Path,
    title: &str,
    series: &[(String, Vec<f64>, usize)],
) -> anyhow::Result<()> {
    let frames = series
        .iter()
        .flat_map(|s| s.1.iter().copied())
        .fold(1.0f64, f64::max)
        .max(100.0);
    let n = series.iter().map(|s| s.2).max().unwrap_or(1);
    anyhow::ensure!(
        series.iter().all(|s| s.2 == n),
        "every run needs the same number of tests"
    );
    let plain: Vec<(String, Vec<f64>)> =
        series.iter().map(|s| (s.0.clone(), s.1.clone())).collect();
    ecdf_plot(path, title, "t_D (frames)", &plain, n, (0.0, frames))
}

/// Step ECDF of each series over `n` tests (a series may hold fewer values: the rest never
/// happened, so the curve tops out below 1).
fn ecdf_plot(
    path: &Path,
    title: &str,
    x_label: &str,
    series: &[(String, Vec<f64>)],
    n: usize,
    x_range: (f64, f64),
) -> anyhow::Result<()> {
    let root = svg_figure(path, (720, 480))?;
    let mut chart = chart_builder(&root, title, 12, (36, 48))
        .build_cartesian_2d(x_range.0..x_range.1, 0.0..1.0)?;
    chart
        .configure_mesh()
        .x_desc(x_label)
        .y_desc("ECDF")
        .draw()?;
    let steps = series.iter().map(|(label, xs)| {
        let mut xs = xs.clone();
        xs.sort_by(f64::total_cmp);
        let mut pts = vec![(x_range.0, 0.0)];
        for (k, x) in xs.iter().enumerate() {
            pts.push((*x, k as f64 / n as f64));
            pts.push((*x, (k + 1) as f64 / n as f64));
        }
        pts.push((x_range.1, xs.len() as f64 / n as f64));
        (label.as_str(), pts)
    });
    draw_lines(&mut chart, steps)?;
    draw_legend(&mut chart, 0.8, SeriesLabelPosition::LowerRight)?;
    root.present()?;
    Ok(())
}

/// One line per series over the frames, on a log scale from 0.1 (the RMSE by frame).
fn line_plot(path: &Path, title: &str, series: &[(String, Vec<f64>)]) -> anyhow::Result<()> {
    let root = svg_figure(path, (720, 480))?;
    let frames = series.iter().map(|s| s.1.len()).max().unwrap_or(1) as f64;
    let y_max = series
        .iter()
        .flat_map(|s| s.1.iter().copied())
        .fold(1.0f64, f64::max)
        * 1.05;
    let mut chart = chart_builder(&root, title, 12, (36, 56))
        .build_cartesian_2d(0.0..frames, (0.1f64..y_max).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("frame")
        .y_desc("RMSE [m]")
        .draw()?;
    let lines = series.iter().map(|(label, ys)| {
        let pts = ys.iter().enumerate().map(|(t, y)| (t as f64, y.max(0.1)));
        (label.as_str(), pts.collect())
    });
    draw_lines(&mut chart, lines)?;
    draw_legend(&mut chart, 0.8, SeriesLabelPosition::MiddleRight)?;
    root.present()?;
    Ok(())
}

/// A white SVG figure of `size` pixels, written to `path` when presented.
pub fn svg_figure(
    path: &Path,
    size: (u32, u32),
) -> anyhow::Result<DrawingArea<SVGBackend<'_>, Shift>> {
    let root = SVGBackend::new(path, size).into_drawing_area();
    root.fill(&WHITE)?;
    Ok(root)
}

/// A chart on `root` captioned `title`, with `margin` and the `(x, y)` axis label areas, in
/// pixels.
pub(crate) fn chart_builder<'a, 'b>(
    root: &'a DrawingArea<SVGBackend<'b>, Shift>,
    title: &str,
    margin: u32,
    label_areas: (u32, u32),
) -> ChartBuilder<'a, 'b, SVGBackend<'b>> {
    let mut builder = ChartBuilder::on(root);
    builder
        .caption(title, ("sans-serif", 18))
        .margin(margin)
        .x_label_area_size(label_areas.0)
        .y_label_area_size(label_areas.1);
    builder
}

/// Draw each `(label, points)` as a labelled line in the next of [`COLOURS`].
fn draw_lines<'a, 'b: 'a, 'l, CT: CoordTranslate<From = (f64, f64)>>(
    chart: &mut ChartContext<'a, SVGBackend<'b>, CT>,
    lines: impl Iterator<Item = (&'l str, Vec<(f64, f64)>)>,
) -> anyhow::Result<()> {
    for (i, (label, pts)) in lines.enumerate() {
        let style = rgb(COLOURS[i % COLOURS.len()]).stroke_width(2);
        chart
            .draw_series(LineSeries::new(pts, style))?
            .label(label)
            .legend(legend_line(style));
    }
    Ok(())
}

/// The legend mark of a line drawn in `style`: a short stroke.
pub fn legend_line(style: ShapeStyle) -> impl Fn((i32, i32)) -> PathElement<(i32, i32)> {
    move |(x, y)| PathElement::new([(x, y), (x + 18, y)], style)
}

/// Draw the legend of `chart`'s labelled series at `position`: a black frame on white at
/// `opacity`.
pub fn draw_legend<'a, 'b: 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, SVGBackend<'b>, CT>,
    opacity: f64,
    position: SeriesLabelPosition,
) -> anyhow::Result<()> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(opacity))
        .border_style(BLACK)
        .position(position)
        .draw()?;
    Ok(())
}

/// A table like the paper's Table I, with Wilson intervals and the authors' figures.
pub fn table(summary: &Summary) -> String {
    let pct = |x: f64| format!("{:5.1}", 100.0 * x);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{:<16} {:<14} {:>6} {:>15} {:>6} {:>8} {:>7} {:>8} {:>7}",
        "scenario",
        "strategy",
        "succ%",
        "wilson95 %",
        "paper",
        "med t_D",
        "OoE %",
        "paperOoE",
        "RMSE m"
    );
    for r in &summary.rows {
        let _ = writeln!(
            s,
            "{:<16} {:<14} {:>6} {:>15} {:>6} {:>8} {:>7} {:>8} {:>7.1} {:>8}",
            r.scenario,
            r.strategy,
            pct(r.success_rate),
            format!(
                "[{}, {}]",
                pct(r.wilson95[0]).trim(),
                pct(r.wilson95[1]).trim()
            ),
            r.reference_success.map_or("-".into(), pct),
            r.median_t_d.map_or("-".into(), |m| format!("{m:.1}")),
            pct(r.out_of_energy_rate),
            r.reference_out_of_energy.map_or("-".into(), pct),
            r.rmse_m,
            r.rmse_after_detection_m
                .map_or("-".into(), |m| format!("{m:.2}")),
        );
    }
    s
}
