//! `radiovis-sim`: the Monte Carlo runner (and, later, the SITL simulator and demo).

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
            cfg.validate().map_err(|e| anyhow::anyhow!("{e}"))?;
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
