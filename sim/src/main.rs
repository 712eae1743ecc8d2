//! `radiovis-sim`: the Monte Carlo runner, the SITL, the end-to-end demo and batches.

mod calibrate;

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use radiovis_sim::episode::run_episode;
use radiovis_sim::experiment::{ExperimentConfig, Strategy};
use radiovis_sim::world::World;
use radiovis_sim::{mc, report};

#[derive(Parser)]
#[command(
    name = "radiovis-sim",
    version,
    about = "radiovis simulator and Monte Carlo runner"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a Monte Carlo experiment (the paper's Table I and Fig. 3) and write its results.
    Mc {
        /// Experiment file, e.g. config/experiments/paper.toml.
        #[arg(long)]
        config: PathBuf,
        /// Paired tests per row (overrides the file).
        #[arg(long)]
        tests: Option<usize>,
        /// Master seed (overrides the file).
        #[arg(long)]
        seed: Option<u64>,
        /// Output directory for summary.json, tests.csv and the plots.
        #[arg(long, default_value = "out/mc")]
        out: PathBuf,
        /// Worker threads (default: one per core).
        #[arg(long)]
        threads: Option<usize>,
    },
    /// Run the software-in-the-loop simulator over UDP (autopilot, gimbal, radio, camera and
    /// the hidden target) until Ctrl-C or `max_sim_s`.
    Sitl {
        /// SITL configuration, e.g. config/sitl.toml.
        #[arg(long, default_value = "config/sitl.toml")]
        config: PathBuf,
        /// Simulated time runs this many times faster than real time.
        #[arg(long)]
        speedup: Option<f64>,
        /// Seed of the world (target path, radio noise, detections).
        #[arg(long)]
        seed: Option<u64>,
        /// Write the ground truth (one row per camera frame) to this CSV file.
        #[arg(long, value_name = "FILE")]
        truth: Option<PathBuf>,
        /// Which autopilot to play: ardupilot, px4, or external (only the sensors and the
        /// gimbal device, beside a real autopilot).
        #[arg(long, value_parser = ["ardupilot", "px4", "external"])]
        autopilot: Option<String>,
        /// Override `links.autopilot_link` (e.g. udpout:127.0.0.1:14550).
        #[arg(long, value_name = "ENDPOINT")]
        autopilot_link: Option<String>,
        /// Override `links.sensors_link` ("" = on the autopilot link).
        #[arg(long, value_name = "ENDPOINT")]
        sensors_link: Option<String>,
        /// Override `links.gcs_link` ("" = none).
        #[arg(long, value_name = "ENDPOINT")]
        gcs_link: Option<String>,
    },
    /// Write the SITL and service configurations that fly one Monte Carlo world with the real
    /// binaries (`sitl.toml`, `service.toml`), and what the Monte Carlo predicts for it
    /// (`prediction.json`: detection frame over independent estimator draws).
    World {
        /// Experiment file, e.g. config/experiments/demo.toml.
        #[arg(long, default_value = "config/experiments/demo.toml")]
        config: PathBuf,
        /// Master seed (overrides the file).
        #[arg(long)]
        seed: Option<u64>,
        /// Test index of the world.
        #[arg(long, default_value_t = 0)]
        test: u64,
        /// Estimator replicas for the prediction.
        #[arg(long, default_value_t = 100)]
        replicas: usize,
        /// Speed-up written into sitl.toml.
        #[arg(long, default_value_t = 1.0)]
        speedup: f64,
        /// Output directory.
        #[arg(long, default_value = "out/world")]
        out: PathBuf,
    },
    /// Fly one row of an experiment end to end (SITL + service over loopback UDP) in the
    /// Monte Carlo's worlds, write its summary.json, and compare its success rate with the
    /// Monte Carlo's on the same worlds (two-proportion test).
    SitlBatch {
        /// Experiment file, e.g. config/experiments/clean.toml.
        #[arg(long)]
        config: PathBuf,
        /// Worlds (tests) to fly (default: the file's `tests`).
        #[arg(long)]
        episodes: Option<usize>,
        /// Simulated time runs this many times faster than real time.
        #[arg(long, default_value_t = 20.0)]
        speedup: f64,
        /// Master seed (overrides the file).
        #[arg(long)]
        seed: Option<u64>,
        /// Scenario name (default: the first).
        #[arg(long)]
        scenario: Option<String>,
        /// Strategy label (RF+V, optionally with :G_c=0 or :G_psi=0).
        #[arg(long, default_value = "RF+V")]
        strategy: String,
        /// Episodes flown at once (each has its own SITL, service and ports).
        #[arg(long, default_value_t = 2)]
        jobs: usize,
        /// Seed the service's filter for this estimator replica (0: the default draws).
        #[arg(long, default_value_t = 0)]
        replica: u64,
        /// Output directory: summary.json, tests.csv and plots of the end-to-end run,
        /// comparison.json, and the Monte Carlo's summary in mc/.
        #[arg(long, default_value = "out/sitl-batch")]
        out: PathBuf,
    },
    /// The end-to-end demo: the SITL and the service over loopback UDP take off, search,
    /// detect and track the target; a progress line per second, a summary, and a map (SVG).
    Demo {
        /// Experiment file whose world and models are flown.
        #[arg(long, default_value = "config/experiments/demo.toml")]
        config: PathBuf,
        /// Seed of the world (default: the file's).
        #[arg(long)]
        seed: Option<u64>,
        /// Output directory: map.svg, frames.csv, summary.json.
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
        /// Simulated time runs this many times faster than real time.
        #[arg(long, default_value_t = 10.0)]
        speedup: f64,
    },
    /// Print one episode frame by frame as CSV (truth, pose, estimate, detection).
    Trace {
        /// Experiment file.
        #[arg(long)]
        config: PathBuf,
        /// Test index.
        #[arg(long, default_value_t = 0)]
        test: u64,
        /// Scenario name (default: the first).
        #[arg(long)]
        scenario: Option<String>,
        /// Strategy label (default: the scenario's first).
        #[arg(long)]
        strategy: Option<String>,
        /// Master seed (overrides the file).
        #[arg(long)]
        seed: Option<u64>,
    },
    /// Plot the detection-time ECDFs of one row from several `mc` runs on one figure, e.g. the
    /// four controllers of docs/experiments.md.
    Compare {
        /// `LABEL=DIR`: a label and an `mc` output directory (its summary.json); repeat.
        #[arg(long = "run", value_name = "LABEL=DIR", required = true)]
        runs: Vec<String>,
        /// Scenario name.
        #[arg(long, default_value = "no-energy-limit")]
        scenario: String,
        /// Strategy label.
        #[arg(long, default_value = "RF+V")]
        strategy: String,
        /// Output SVG file.
        #[arg(long)]
        out: PathBuf,
    },
    /// Fit the radio model (`[radio]` kappa_dbm, exponent, sigma_db) to a calibration walk (a
    /// CSV or the service's tlog) and write radio.toml, samples.csv and residuals.svg.
    Calibrate(calibrate::CalibrateArgs),
    /// Feed a recorded flight (the service's tlog, exact with its core log `<tlog>.core`; or a
    /// GCS's tlog, approximate) through the service's core offline, frame by frame, and write
    /// map.svg, frames.csv and summary.json; with another --config, what that filter or radio
    /// model would have estimated on the same data.
    Replay {
        /// The tlog (or its core log).
        #[arg(long, value_name = "FILE")]
        tlog: PathBuf,
        /// Service configuration (TOML, as config/default.toml); default: the flight's own,
        /// recorded in its core log.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Output directory: map.svg, frames.csv, summary.json.
        #[arg(long, default_value = "out/replay")]
        out: PathBuf,
        /// Filter seed (overrides service.seed).
        #[arg(long)]
        seed: Option<u64>,
    },
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Mc {
            config,
            tests,
            seed,
            out,
            threads,
        } => {
            let mut cfg = ExperimentConfig::load(&config)?;
            if let Some(t) = tests {
                cfg.tests = t;
            }
            if let Some(s) = seed {
                cfg.seed = s;
            }
            cfg.validate()?;
            if let Some(n) = threads {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build_global()
                    .context("cannot start the worker pool")?;
            }
            let rows = cfg.rows().len();
            eprintln!(
                "{}: {} rows x {} tests, seed {}",
                cfg.name, rows, cfg.tests, cfg.seed
            );
            let bar = Arc::new(ProgressBar::new((rows * cfg.tests) as u64));
            bar.set_style(
                ProgressStyle::with_template("{bar:40} {pos}/{len} episodes {elapsed_precise}")
                    .expect("valid template"),
            );
            let run = mc::run(&cfg, {
                let bar = bar.clone();
                move || bar.inc(1)
            });
            bar.finish_and_clear();
            let summary = run.summary(&config.display().to_string());
            let files = report::write_all(&run, &summary, &out)?;
            print!("{}", report::table(&summary));
            println!(
                "{} episodes in {:.3} s wall; wrote {} to {}",
                rows * cfg.tests,
                run.wall_s,
                files.join(", "),
                out.display()
            );
            Ok(())
        }
        Command::Sitl {
            config,
            speedup,
            seed,
            truth,
            autopilot,
            autopilot_link,
            sensors_link,
            gcs_link,
        } => {
            use radiovis_sim::sitl::{self, SitlAutopilot, SitlConfig};
            sitl::init_tracing("info");
            let mut cfg = SitlConfig::load(&config).map_err(|e| anyhow::anyhow!("{e}"))?;
            if let Some(k) = speedup {
                cfg.speedup = k;
            }
            if let Some(s) = seed {
                cfg.seed = s;
            }
            if truth.is_some() {
                cfg.truth_path = truth;
            }
            if let Some(a) = autopilot {
                cfg.autopilot = match a.as_str() {
                    "px4" => SitlAutopilot::Px4,
                    "external" => SitlAutopilot::External,
                    _ => SitlAutopilot::Ardupilot,
                };
            }
            if let Some(l) = autopilot_link {
                cfg.links.autopilot_link = l;
            }
            if let Some(l) = sensors_link {
                cfg.links.sensors_link = l;
            }
            if let Some(l) = gcs_link {
                cfg.links.gcs_link = l;
            }
            cfg.validate_as(&config.display().to_string())
                .map_err(|e| anyhow::anyhow!("{e}"))?;
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .context("cannot start the runtime")?;
            let report = runtime.block_on(sitl::run(cfg, shutdown_signal()))?;
            eprintln!(
                "sitl: {:.1} s simulated, {} camera frames, first detection {:?}, {} frames in, {} out",
                report.sim_time_s,
                report.frames.len(),
                report.first_detection_frame,
                report.frames_in,
                report.frames_out
            );
            Ok(())
        }
        Command::SitlBatch {
            config,
            episodes,
            speedup,
            seed,
            scenario,
            strategy,
            jobs,
            replica,
            out,
        } => {
            radiovis_sim::sitl::init_tracing("warn");
            let mut cfg = ExperimentConfig::load(&config)?;
            if let Some(s) = seed {
                cfg.seed = s;
            }
            if cfg.controller.constraints != radiovis::controller::ConstraintMode::Projection {
                eprintln!(
                    "note: the service projects pan/tilt onto the feasible set; this file's \
                     Monte Carlo uses the authors' constraint rule (compare with clean.toml)"
                );
            }
            let n = episodes.unwrap_or(cfg.tests);
            let row = radiovis_sim::batch::single_row(&cfg, scenario.as_deref(), &strategy, n)?;
            eprintln!(
                "{}: {} x {} end to end at speed-up {speedup}, {jobs} at a time, seed {}",
                row.name, strategy, n, row.seed
            );
            let runtime = tokio::runtime::Builder::new_multi_thread()
                .enable_all()
                .build()
                .context("cannot start the runtime")?;
            let mut done = 0;
            let batch = runtime.block_on(radiovis_sim::batch::run(
                &row,
                speedup,
                jobs,
                replica,
                |test, ep, mc| {
                    done += 1;
                    eprintln!(
                        "[{done}/{n}] world {test}: t_D {} (Monte Carlo {}), {} frames, \
                         {:.0} m flown, {:.1} s, {} RSSI fused; dropped: service {}, SITL {}",
                        fmt_td(ep.result.t_d),
                        fmt_td(mc.t_d),
                        ep.result.frames,
                        ep.result.energy_used_m,
                        ep.wall_s,
                        ep.status.rssi_fused,
                        ep.status.counters.drops_line(),
                        ep.sitl.drops
                    );
                },
            ))?;
            let label = config.display().to_string();
            let summary = batch.sitl.summary(&format!("{label} (sitl-batch)"));
            let files = report::write_all(&batch.sitl, &summary, &out)?;
            let mc_summary = batch.mc.summary(&label);
            report::write_all(&batch.mc, &mc_summary, &out.join("mc"))?;
            let c = &batch.comparison;
            std::fs::write(
                out.join("comparison.json"),
                serde_json::to_string_pretty(c)? + "\n",
            )
            .context("cannot write comparison.json")?;
            print!("{}", report::table(&summary));
            println!("{c}");
            println!(
                "{:.0} s wall; wrote {}, comparison.json and mc/ to {}",
                batch.sitl.wall_s,
                files.join(", "),
                out.display()
            );
            Ok(())
        }
        Command::Demo {
            config,
            seed,
            out,
            speedup,
        } => demo(&config, seed, &out, speedup),
        Command::World {
            config,
            seed,
            test,
            replicas,
            speedup,
            out,
        } => write_world(&config, seed, test, replicas, speedup, &out),
        Command::Compare {
            runs,
            scenario,
            strategy,
            out,
        } => {
            let mut series = Vec::new();
            for run in &runs {
                let (label, dir) = run
                    .split_once('=')
                    .ok_or_else(|| anyhow::anyhow!("--run {run}: expected LABEL=DIR"))?;
                let path = PathBuf::from(dir).join("summary.json");
                let text = std::fs::read_to_string(&path)
                    .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
                series.push(radiovis_sim::report::ecdf_series(
                    label, &text, &scenario, &strategy,
                )?);
            }
            radiovis_sim::report::compare_ecdf(
                &out,
                &format!("Detection time, {scenario}, {strategy}"),
                &series,
            )?;
            println!("wrote {}", out.display());
            Ok(())
        }
        Command::Calibrate(args) => calibrate(&args),
        Command::Replay {
            tlog,
            config,
            out,
            seed,
        } => replay(&tlog, config.as_deref(), &out, seed),
        Command::Trace {
            config,
            test,
            scenario,
            strategy,
            seed,
        } => {
            let mut cfg = ExperimentConfig::load(&config)?;
            if let Some(s) = seed {
                cfg.seed = s;
            }
            let sc = match &scenario {
                Some(name) => cfg
                    .scenarios
                    .iter()
                    .find(|s| &s.name == name)
                    .with_context(|| format!("no scenario `{name}`"))?,
                None => &cfg.scenarios[0],
            };
            let label = strategy.unwrap_or_else(|| sc.strategies[0].clone());
            let strat = Strategy::parse(&label).map_err(anyhow::Error::msg)?;
            let world = World::generate(&cfg, test);
            println!(
                "t,target_n,target_e,uav_n,uav_e,pan,tilt,map_n,map_e,mean_n,mean_e,n_eff,detected"
            );
            let res = run_episode(&cfg, sc, &strat, &world, |f, _| {
                println!(
                    "{},{:.2},{:.2},{:.2},{:.2},{:.4},{:.4},{:.2},{:.2},{:.2},{:.2},{:.1},{}",
                    f.t,
                    f.target_ne_m.x,
                    f.target_ne_m.y,
                    f.pose.c_ne_m.x,
                    f.pose.c_ne_m.y,
                    f.pose.pan_rad,
                    f.pose.tilt_rad,
                    f.estimate.map_ne_m.x,
                    f.estimate.map_ne_m.y,
                    f.estimate.mean_ne_m.x,
                    f.estimate.mean_ne_m.y,
                    f.estimate.n_eff,
                    f.detected as u8
                );
            });
            eprintln!(
                "test {test} {label}: t_D {:?}, energy used {:.1} m, focal {:.1} mm, rmse {:.1} m",
                res.t_d,
                res.energy_used_m,
                1e3 * res.focal_m,
                res.rmse_m()
            );
            Ok(())
        }
    }
}

fn demo(
    config: &std::path::Path,
    seed: Option<u64>,
    out: &std::path::Path,
    speedup: f64,
) -> anyhow::Result<()> {
    use radiovis_sim::demo::{frames_csv, plot_map, progress_line, DemoSummary};
    use radiovis_sim::e2e;
    radiovis_sim::sitl::init_tracing("warn");
    let mut cfg = ExperimentConfig::load(config)?;
    if let Some(s) = seed {
        cfg.seed = s;
    }
    let label = cfg.scenarios[0].strategies[0].clone();
    let cfg = radiovis_sim::batch::single_row(&cfg, None, &label, 1)?;
    let (scenario, strategy) = (
        &cfg.scenarios[0],
        Strategy::parse(&label).map_err(anyhow::Error::msg)?,
    );
    let world = World::generate(&cfg, 0);
    let mc = run_episode(&cfg, scenario, &strategy, &world, |_, _| {});
    let setup = e2e::setup(&cfg, scenario, &strategy, &world, speedup)?;
    let (kind, camera) = (setup.estimate, setup.service.camera);
    eprintln!(
        "radiovis demo, seed {}: UAV from N{:.0} E{:.0}, target hidden near N{:.0} E{:.0}, prior \
         mean N{:.0} E{:.0}; {} frames of {} s at speed-up {speedup}",
        cfg.seed,
        world.uav_start_ne_m.x,
        world.uav_start_ne_m.y,
        world.target_start_ne_m.x,
        world.target_start_ne_m.y,
        world.prior_mean_ne_m.x,
        world.prior_mean_ne_m.y,
        cfg.frames,
        cfg.e2e.frame_period_s,
    );
    let limit = e2e::wall_limit(&cfg, speedup);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the runtime")?;
    let ep = runtime.block_on(e2e::run(
        setup,
        limit,
        std::time::Duration::from_secs(1),
        |p| println!("{}", progress_line(p)),
    ))?;
    let summary = DemoSummary::new(cfg.seed, &ep, mc.t_d);
    print!("{}", summary.text());
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let map = out.join("map.svg");
    plot_map(
        &map,
        &format!(
            "radiovis demo, seed {} ({} over MAVLink/UDP)",
            cfg.seed, label
        ),
        &ep,
        camera,
        kind,
    )?;
    std::fs::write(out.join("frames.csv"), frames_csv(&ep)).context("cannot write frames.csv")?;
    std::fs::write(
        out.join("summary.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )
    .context("cannot write summary.json")?;
    println!(
        "wrote {}, frames.csv and summary.json to {}",
        map.file_name().unwrap_or_default().to_string_lossy(),
        out.display()
    );
    Ok(())
}

fn write_world(
    config: &std::path::Path,
    seed: Option<u64>,
    test: u64,
    replicas: usize,
    speedup: f64,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    use radiovis_sim::e2e;
    let mut cfg = ExperimentConfig::load(config)?;
    if let Some(s) = seed {
        cfg.seed = s;
    }
    let label = cfg.scenarios[0].strategies[0].clone();
    let cfg = radiovis_sim::batch::single_row(&cfg, None, &label, test as usize + 1)?;
    let (scenario, strategy) = (
        &cfg.scenarios[0],
        Strategy::parse(&label).map_err(anyhow::Error::msg)?,
    );
    let world = World::generate(&cfg, test);
    let mut setup = e2e::setup(&cfg, scenario, &strategy, &world, speedup)?;
    // Files for the real binaries: their default loopback ports, the operator starts.
    let defaults = radiovis_sim::sitl::SitlConfig::default();
    setup.sitl.links = defaults.links;
    setup.sitl.stop_on_detection = false;
    let service_defaults = radiovis::config::Config::default();
    setup.service.links = service_defaults.links;
    setup.service.autopilot.auto_start = false;
    setup.service.service.status_period_s = service_defaults.service.status_period_s;
    let prediction = e2e::predict(&cfg, scenario, &strategy, &world, replicas.max(1));
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let header = format!(
        "# World {test} of {} (seed {}), written by `radiovis-sim world`.\n",
        config.display(),
        cfg.seed
    );
    let write = |name: &str, text: String| {
        std::fs::write(out.join(name), text)
            .with_context(|| format!("cannot write {}", out.join(name).display()))
    };
    write("sitl.toml", header.clone() + &toml::to_string(&setup.sitl)?)?;
    write("service.toml", header + &toml::to_string(&setup.service)?)?;
    write(
        "prediction.json",
        serde_json::to_string_pretty(&prediction)? + "\n",
    )?;
    println!(
        "world {test} (seed {}): the Monte Carlo detects in {}/{} estimator replicas, t_D median {}, \
         90th percentile {}; wrote sitl.toml, service.toml, prediction.json to {}",
        cfg.seed,
        prediction.detected,
        prediction.replicas,
        fmt_td(prediction.t_d_p50),
        fmt_td(prediction.t_d_p90),
        out.display()
    );
    Ok(())
}

fn calibrate(args: &calibrate::CalibrateArgs) -> anyhow::Result<()> {
    print!("{}", calibrate::run(args)?);
    Ok(())
}

fn replay(
    tlog: &std::path::Path,
    config: Option<&std::path::Path>,
    out: &std::path::Path,
    seed: Option<u64>,
) -> anyhow::Result<()> {
    radiovis_sim::sitl::init_tracing("warn");
    let summary = radiovis_sim::replay::run(tlog, config, out, seed)?;
    print!("{}", summary.text());
    println!("wrote {}", out.display());
    Ok(())
}

fn fmt_td(t: Option<u32>) -> String {
    t.map_or_else(|| "-".to_string(), |t| t.to_string())
}

/// Completes on SIGINT or SIGTERM.
async fn shutdown_signal() {
    let term = async {
        #[cfg(unix)]
        if let Ok(mut s) = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate())
        {
            s.recv().await;
            return;
        }
        std::future::pending::<()>().await
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => {},
        _ = term => {},
    }
}
