//! `radiovis-sim`: the Monte Carlo runner, the SITL, the end-to-end demo and batches.
//!
//! `main` parses the command line and hands it to one function per subcommand; a failure is
//! printed as `radiovis-sim: error: ...` (the error and its causes, no backtrace), exit code 1.

mod calibrate;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use radiovis::mavlink::link::Endpoint;
use radiovis_sim::episode::run_episode;
use radiovis_sim::experiment::{ExperimentConfig, Scenario, Strategy};
use radiovis_sim::world::World;
use radiovis_sim::{batch, e2e, mc, report};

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
    Mc(McArgs),
    /// Run the software-in-the-loop simulator over UDP (autopilot, gimbal, radio, camera and
    /// the hidden target) until Ctrl-C or `max_sim_s`.
    Sitl(SitlArgs),
    /// Write the SITL and service configurations that fly one Monte Carlo world with the real
    /// binaries (`sitl.toml`, `service.toml`), and what the Monte Carlo predicts for it
    /// (`prediction.json`: detection frame over independent estimator draws).
    World(WorldArgs),
    /// Fly one row of an experiment end to end (SITL + service over loopback UDP) in the
    /// Monte Carlo's worlds, write its summary.json, and compare its success rate with the
    /// Monte Carlo's on the same worlds (two-proportion test).
    SitlBatch(SitlBatchArgs),
    /// The end-to-end demo: the SITL and the service over loopback UDP take off, search,
    /// detect and track the target; a progress line per second, a summary, and a map (SVG).
    Demo(DemoArgs),
    /// Print one episode frame by frame as CSV (truth, pose, estimate, detection).
    Trace(TraceArgs),
    /// Plot the detection-time ECDFs of one row from several `mc` runs on one figure, e.g. the
    /// four controllers of docs/experiments.md.
    Compare(CompareArgs),
    /// Fit the radio model (`[radio]` kappa_dbm, exponent, sigma_db) to a calibration walk (a
    /// CSV or the service's tlog) and write radio.toml, samples.csv and residuals.svg.
    Calibrate(calibrate::CalibrateArgs),
    /// Feed a recorded flight (the service's tlog, exact with its core log `<tlog>.core`; or a
    /// GCS's tlog, approximate) through the service's core offline, frame by frame, and write
    /// map.svg, frames.csv and summary.json; with another --config, what that filter or radio
    /// model would have estimated on the same data.
    Replay(ReplayArgs),
}

fn main() -> ExitCode {
    match run(Cli::parse().command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(err) => {
            // `{:#}`: the error and its causes, without the debug form's backtrace.
            let text = format!("{err:#}");
            eprintln!("radiovis-sim: error: {}", text.trim_end());
            ExitCode::FAILURE
        }
    }
}

/// Run one subcommand.
fn run(command: Command) -> anyhow::Result<()> {
    match command {
        Command::Mc(args) => run_mc(args),
        Command::Sitl(args) => run_sitl(args),
        Command::World(args) => run_world(args),
        Command::SitlBatch(args) => run_sitl_batch(args),
        Command::Demo(args) => run_demo(args),
        Command::Trace(args) => run_trace(args),
        Command::Compare(args) => run_compare(args),
        Command::Calibrate(args) => run_calibrate(&args),
        Command::Replay(args) => run_replay(args),
    }
}

/// `radiovis-sim mc`'s command line.
#[derive(Args)]
struct McArgs {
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
}

fn run_mc(args: McArgs) -> anyhow::Result<()> {
    let mut cfg = load_experiment(&args.config, args.seed)?;
    if let Some(t) = args.tests {
        cfg.tests = t;
    }
    cfg.validate()?;
    if let Some(n) = args.threads {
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
    let bar = ProgressBar::new((rows * cfg.tests) as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} episodes {elapsed_precise}")
            .expect("valid template"),
    );
    let run = mc::run(&cfg, || bar.inc(1));
    bar.finish_and_clear();
    let summary = run.summary(&args.config.display().to_string());
    let files = report::write_all(&run, &summary, &args.out)?;
    print!("{}", report::table(&summary));
    println!(
        "{} episodes in {:.3} s wall; wrote {} to {}",
        rows * cfg.tests,
        run.wall_s,
        files.join(", "),
        args.out.display()
    );
    Ok(())
}

/// `radiovis-sim sitl`'s command line.
#[derive(Args)]
struct SitlArgs {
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
    #[arg(long)]
    autopilot: Option<radiovis_sim::sitl::SitlAutopilot>,
    /// Override `links.autopilot_link` (e.g. udpout:127.0.0.1:14550).
    #[arg(long, value_name = "ENDPOINT")]
    autopilot_link: Option<Endpoint>,
    /// Override `links.sensors_link` ("" = on the autopilot link).
    #[arg(long, value_name = "ENDPOINT")]
    sensors_link: Option<OptionalLink>,
    /// Override `links.gcs_link` ("" = none).
    #[arg(long, value_name = "ENDPOINT")]
    gcs_link: Option<OptionalLink>,
}

/// An optional link on the command line: an endpoint, or "" for none.
#[derive(Debug, Clone)]
struct OptionalLink(Option<Endpoint>);

impl std::str::FromStr for OptionalLink {
    type Err = radiovis::mavlink::link::EndpointError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        radiovis_sim::sitl::config::parse_optional_endpoint(s).map(Self)
    }
}

impl SitlArgs {
    /// Apply the command-line overrides to the configuration file's `cfg`.
    fn apply(self, cfg: &mut radiovis_sim::sitl::SitlConfig) {
        if let Some(k) = self.speedup {
            cfg.speedup = k;
        }
        if let Some(s) = self.seed {
            cfg.seed = s;
        }
        if self.truth.is_some() {
            cfg.truth_path = self.truth;
        }
        if let Some(a) = self.autopilot {
            cfg.autopilot = a;
        }
        if let Some(l) = self.autopilot_link {
            cfg.links.autopilot_link = l;
        }
        if let Some(OptionalLink(l)) = self.sensors_link {
            cfg.links.sensors_link = l;
        }
        if let Some(OptionalLink(l)) = self.gcs_link {
            cfg.links.gcs_link = l;
        }
    }
}

fn run_sitl(args: SitlArgs) -> anyhow::Result<()> {
    use radiovis_sim::sitl::{self, SitlConfig};
    sitl::init_tracing("info");
    let origin = args.config.display().to_string();
    let mut cfg = SitlConfig::load(&args.config).map_err(|e| anyhow::anyhow!("{e}"))?;
    args.apply(&mut cfg);
    cfg.validate_as(&origin)
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let report = runtime()?.block_on(sitl::run(cfg, shutdown_signal()))?;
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

/// `radiovis-sim world`'s command line.
#[derive(Args)]
struct WorldArgs {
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
}

fn run_world(args: WorldArgs) -> anyhow::Result<()> {
    let exp = load_experiment(&args.config, args.seed)?;
    let first = FirstRow::of(&exp, args.test as usize + 1)?;
    let (cfg, scenario, strategy) = (&first.cfg, first.scenario(), &first.strategy);
    let world = World::generate(cfg, args.test);
    let mut setup = e2e::setup(cfg, scenario, strategy, &world, args.speedup)?;
    // Files for the real binaries: their default loopback ports, the operator starts.
    let defaults = radiovis_sim::sitl::SitlConfig::default();
    setup.sitl.links = defaults.links;
    setup.sitl.stop_on_detection = false;
    let service_defaults = radiovis::config::Config::default();
    setup.service.links = service_defaults.links;
    setup.service.autopilot.auto_start = false;
    setup.service.service.status_period_s = service_defaults.service.status_period_s;
    let prediction = e2e::predict(cfg, scenario, strategy, &world, args.replicas.max(1));
    let out = &args.out;
    create_dir(out)?;
    let header = format!(
        "# World {} of {} (seed {}), written by `radiovis-sim world`.\n",
        args.test,
        args.config.display(),
        cfg.seed
    );
    write_file(
        out,
        "sitl.toml",
        header.clone() + &toml::to_string(&setup.sitl)?,
    )?;
    write_file(
        out,
        "service.toml",
        header + &toml::to_string(&setup.service)?,
    )?;
    write_json(out, "prediction.json", &prediction)?;
    println!(
        "world {} (seed {}): the Monte Carlo detects in {}/{} estimator replicas, t_D median {}, \
         90th percentile {}; wrote sitl.toml, service.toml, prediction.json to {}",
        args.test,
        cfg.seed,
        prediction.detected,
        prediction.replicas,
        fmt_td(prediction.t_d_p50),
        fmt_td(prediction.t_d_p90),
        out.display()
    );
    Ok(())
}

/// `radiovis-sim sitl-batch`'s command line.
#[derive(Args)]
struct SitlBatchArgs {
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
}

fn run_sitl_batch(args: SitlBatchArgs) -> anyhow::Result<()> {
    radiovis_sim::sitl::init_tracing("warn");
    let cfg = load_experiment(&args.config, args.seed)?;
    if cfg.controller.constraints != radiovis::controller::ConstraintMode::Projection {
        eprintln!(
            "note: the service projects pan/tilt onto the feasible set; this file's \
             Monte Carlo uses the authors' constraint rule (compare with clean.toml)"
        );
    }
    let n = args.episodes.unwrap_or(cfg.tests);
    let row = batch::single_row(&cfg, args.scenario.as_deref(), &args.strategy, n)?;
    eprintln!(
        "{}: {} x {} end to end at speed-up {}, {} at a time, seed {}",
        row.name, args.strategy, n, args.speedup, args.jobs, row.seed
    );
    let runtime = runtime()?;
    let mut done = 0;
    let batch = runtime.block_on(batch::run(
        &row,
        args.speedup,
        args.jobs,
        args.replica,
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
    let label = args.config.display().to_string();
    let summary = batch.sitl.summary(&format!("{label} (sitl-batch)"));
    let files = report::write_all(&batch.sitl, &summary, &args.out)?;
    let mc_summary = batch.mc.summary(&label);
    report::write_all(&batch.mc, &mc_summary, &args.out.join("mc"))?;
    write_json(&args.out, "comparison.json", &batch.comparison)?;
    print!("{}", report::table(&summary));
    println!("{}", batch.comparison);
    println!(
        "{:.0} s wall; wrote {}, comparison.json and mc/ to {}",
        batch.sitl.wall_s,
        files.join(", "),
        args.out.display()
    );
    Ok(())
}

/// `radiovis-sim demo`'s command line.
#[derive(Args)]
struct DemoArgs {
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
}

fn run_demo(args: DemoArgs) -> anyhow::Result<()> {
    use radiovis_sim::demo::{frames_csv, plot_map, progress_line, DemoSummary};
    radiovis_sim::sitl::init_tracing("warn");
    let speedup = args.speedup;
    let exp = load_experiment(&args.config, args.seed)?;
    let first = FirstRow::of(&exp, 1)?;
    let (cfg, scenario, strategy) = (&first.cfg, first.scenario(), &first.strategy);
    let world = World::generate(cfg, 0);
    // The Monte Carlo of this world with the camera on the SITL's gimbal.
    let mc = run_episode(&e2e::as_flown(cfg), scenario, strategy, &world, |_, _| {});
    let setup = e2e::setup(cfg, scenario, strategy, &world, speedup)?;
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
    let limit = e2e::wall_limit(cfg, speedup);
    let ep = runtime()?.block_on(e2e::run(
        setup,
        limit,
        std::time::Duration::from_secs(1),
        |p| println!("{}", progress_line(p)),
    ))?;
    let summary = DemoSummary::new(cfg.seed, &ep, mc.t_d);
    print!("{}", summary.text());
    let out = &args.out;
    create_dir(out)?;
    let title = format!(
        "radiovis demo, seed {} ({} over MAVLink/UDP)",
        cfg.seed, first.label
    );
    plot_map(&out.join("map.svg"), &title, &ep, camera, kind)?;
    write_file(out, "frames.csv", frames_csv(&ep))?;
    write_json(out, "summary.json", &summary)?;
    println!(
        "wrote map.svg, frames.csv and summary.json to {}",
        out.display()
    );
    Ok(())
}

/// `radiovis-sim trace`'s command line.
#[derive(Args)]
struct TraceArgs {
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
}

fn run_trace(args: TraceArgs) -> anyhow::Result<()> {
    let cfg = load_experiment(&args.config, args.seed)?;
    let sc = match &args.scenario {
        Some(name) => cfg
            .scenarios
            .iter()
            .find(|s| &s.name == name)
            .with_context(|| format!("no scenario `{name}`"))?,
        None => &cfg.scenarios[0],
    };
    let label = args.strategy.unwrap_or_else(|| sc.strategies[0].clone());
    let strat = Strategy::parse(&label).map_err(anyhow::Error::msg)?;
    let world = World::generate(&cfg, args.test);
    // The episode's rows are written at the end, so that a reader that stops early (`| head`)
    // ends the command quietly instead of a failed print.
    let mut csv = String::from(
        "t,target_n,target_e,uav_n,uav_e,pan,tilt,map_n,map_e,mean_n,mean_e,n_eff,detected\n",
    );
    let res = run_episode(&cfg, sc, &strat, &world, |f, _| {
        use std::fmt::Write as _;
        let _ = writeln!(
            csv,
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
    use std::io::Write as _;
    match std::io::stdout().lock().write_all(csv.as_bytes()) {
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => return Ok(()),
        written => written.context("writing the trace")?,
    }
    eprintln!(
        "test {} {label}: t_D {:?}, energy used {:.1} m, focal {:.1} mm, rmse {:.1} m",
        args.test,
        res.t_d,
        res.energy_used_m,
        1e3 * res.focal_m,
        res.rmse_m()
    );
    Ok(())
}

/// `radiovis-sim compare`'s command line.
#[derive(Args)]
struct CompareArgs {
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
}

fn run_compare(args: CompareArgs) -> anyhow::Result<()> {
    let mut series = Vec::new();
    for run in &args.runs {
        let (label, dir) = run
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--run {run}: expected LABEL=DIR"))?;
        let path = PathBuf::from(dir).join("summary.json");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| anyhow::anyhow!("cannot read {}: {e}", path.display()))?;
        series.push(report::ecdf_series(
            label,
            &text,
            &args.scenario,
            &args.strategy,
        )?);
    }
    let title = format!("Detection time, {}, {}", args.scenario, args.strategy);
    report::compare_ecdf(&args.out, &title, &series)?;
    println!("wrote {}", args.out.display());
    Ok(())
}

fn run_calibrate(args: &calibrate::CalibrateArgs) -> anyhow::Result<()> {
    print!("{}", calibrate::run(args)?);
    Ok(())
}

/// `radiovis-sim replay`'s command line.
#[derive(Args)]
struct ReplayArgs {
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
}

fn run_replay(args: ReplayArgs) -> anyhow::Result<()> {
    radiovis_sim::sitl::init_tracing("warn");
    let summary =
        radiovis_sim::replay::run(&args.tlog, args.config.as_deref(), &args.out, args.seed)?;
    print!("{}", summary.text());
    println!("wrote {}", args.out.display());
    Ok(())
}

/// The experiment file at `path`, with the master seed overridden by `seed`.
fn load_experiment(path: &Path, seed: Option<u64>) -> anyhow::Result<ExperimentConfig> {
    let mut cfg = ExperimentConfig::load(path)?;
    if let Some(s) = seed {
        cfg.seed = s;
    }
    Ok(cfg)
}

/// The first row (first scenario, its first strategy) of an experiment, alone, over `tests`
/// worlds: what `demo` and `world` fly.
struct FirstRow {
    /// The experiment cut down to that row.
    cfg: ExperimentConfig,
    /// The strategy's label.
    label: String,
    /// The strategy.
    strategy: Strategy,
}

impl FirstRow {
    fn of(exp: &ExperimentConfig, tests: usize) -> anyhow::Result<Self> {
        let label = exp.scenarios[0].strategies[0].clone();
        let cfg = batch::single_row(exp, None, &label, tests)?;
        let strategy = Strategy::parse(&label).map_err(anyhow::Error::msg)?;
        Ok(Self {
            cfg,
            label,
            strategy,
        })
    }

    /// The row's scenario.
    fn scenario(&self) -> &Scenario {
        &self.cfg.scenarios[0]
    }
}

/// A multi-threaded tokio runtime for the subcommands that fly over sockets.
fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("cannot start the runtime")
}

/// Create the output directory `dir` (and its parents).
fn create_dir(dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))
}

/// Write `text` to `dir/name`.
fn write_file(dir: &Path, name: &str, text: impl AsRef<[u8]>) -> anyhow::Result<()> {
    let path = dir.join(name);
    std::fs::write(&path, text).with_context(|| format!("cannot write {}", path.display()))
}

/// Write `value` as pretty JSON (with a final newline) to `dir/name`.
fn write_json(dir: &Path, name: &str, value: &impl Serialize) -> anyhow::Result<()> {
    write_file(dir, name, serde_json::to_string_pretty(value)? + "\n")
}

/// A detection frame, or `-` for none.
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
