//! `radiovis`: the companion-computer service. Parses the CLI, loads and validates the
//! configuration (every problem is listed before any socket opens), sets up logging and runs
//! the service until SIGINT or SIGTERM. A start that fails (an unreadable or invalid
//! configuration, a missing signing key, a port in use, a missing serial device) prints one
//! `radiovis: ...` line per problem, naming the setting and what to do, and exits non-zero
//! (2 for the configuration, 1 otherwise).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use clap::Parser;
use radiovis::config::{Config, ConfigError};
use radiovis::mavlink::link::Endpoint;
use radiovis::service::{self, RunOptions};

/// Radio-visual search and tracking of a radio-emitting ground target, beside a MAVLink
/// autopilot (ArduPilot GUIDED or PX4 OFFBOARD).
///
/// The service listens for RADIOVIS_RSSI and RADIOVIS_DETECTION from the radio receiver and
/// camera, fuses them in a particle filter, and while the vehicle is armed and in the guided
/// mode streams SET_POSITION_TARGET_LOCAL_NED and GIMBAL_MANAGER_SET_ATTITUDE. A pilot's mode
/// change stops it at once. Endpoints: udpin:HOST:PORT, udpout:HOST:PORT, tcpout:HOST:PORT,
/// serial:PATH:BAUD.
#[derive(Parser, Debug)]
#[command(name = "radiovis", version, about, long_about)]
struct Cli {
    /// Configuration file (TOML); see config/default.toml for every field with its default.
    #[arg(long, short, default_value = "config/default.toml")]
    config: PathBuf,
    /// Override links.autopilot, e.g. udpin:0.0.0.0:14550.
    #[arg(long)]
    autopilot: Option<String>,
    /// Override links.sensors (radio and camera link).
    #[arg(long)]
    sensors: Option<String>,
    /// Override links.gcs.
    #[arg(long)]
    gcs: Option<String>,
    /// Override service.log_level (tracing filter, e.g. info or radiovis=debug).
    #[arg(long)]
    log_level: Option<String>,
    /// Set autopilot.auto_start: set the guided mode, arm and take off without an operator.
    #[arg(long)]
    auto_start: bool,
    /// Record every accepted frame in and every frame out to FILE (pymavlink .tlog layout).
    #[arg(long, value_name = "FILE")]
    tlog: Option<PathBuf>,
    /// Size cap of the tlog in MiB: a full FILE is renamed to FILE.1 (replacing an older one)
    /// and a fresh FILE is started. 0: no cap.
    #[arg(long, value_name = "N", default_value_t = 256)]
    tlog_max_mib: u64,
    /// Check the configuration and exit.
    #[arg(long)]
    check: bool,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let mut cfg = match load_config(&cli.config) {
        Ok(c) => c,
        Err(lines) => return fail(&lines, ExitCode::from(2)),
    };
    let mut bad_links = Vec::new();
    let mut endpoint = |key: &str, spec: Option<String>| -> Option<Endpoint> {
        let spec = spec?;
        spec.parse()
            .map_err(|e| bad_links.push(format!("{key} = {spec:?} (command line): {e}")))
            .ok()
    };
    if let Some(a) = endpoint("links.autopilot", cli.autopilot) {
        cfg.links.autopilot = a;
    }
    if let Some(s) = endpoint("links.sensors", cli.sensors) {
        cfg.links.sensors = Some(s);
    }
    if let Some(g) = endpoint("links.gcs", cli.gcs) {
        cfg.links.gcs = Some(g);
    }
    if !bad_links.is_empty() {
        return fail(&bad_links, ExitCode::from(2));
    }
    if let Some(l) = cli.log_level {
        cfg.service.log_level = l;
    }
    if cli.auto_start {
        cfg.autopilot.auto_start = true;
    }
    if let Err(e) = cfg.validate(&format!(
        "{} (with command-line overrides)",
        cli.config.display()
    )) {
        return fail(&problem_lines(&e), ExitCode::from(2));
    }
    if cli.check {
        println!("{}: ok", cli.config.display());
        return ExitCode::SUCCESS;
    }
    let filter = tracing_subscriber::EnvFilter::try_new(&cfg.service.log_level)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    // One thread: the core's step is the only CPU work, and a frame's path from socket to
    // core to socket then needs no cross-thread wake-up (the latency bench measured p50
    // 740 -> 586 us at N = 10 000 against the multi-threaded runtime on 2 cores).
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            return fail(
                &[format!("cannot start the runtime: {e}")],
                ExitCode::FAILURE,
            )
        }
    };
    let opts = RunOptions {
        tlog: cli.tlog,
        tlog_max_bytes: tlog_cap_bytes(cli.tlog_max_mib),
    };
    match runtime.block_on(service::run(cfg, opts, shutdown_signal())) {
        Ok(status) => {
            tracing::info!(
                phase = status.phase.name(),
                frames = status.frames,
                rf_only_steps = status.rf_only_steps,
                first_detection = ?status.first_detection_seq,
                energy_used_m = status.energy_used_m,
                dropped = %status.counters.drops_line(),
                "radiovis stopped"
            );
            ExitCode::SUCCESS
        }
        Err(e) => fail(&[e.to_string()], ExitCode::FAILURE),
    }
}

/// Print each of `lines` as `radiovis: LINE` on stderr and return `code`: a start that fails
/// says what and what to do in one line per problem, without a backtrace.
fn fail(lines: &[String], code: ExitCode) -> ExitCode {
    for line in lines {
        eprintln!("radiovis: {line}");
    }
    code
}

/// The configuration file at `path`, parsed and validated, or one line per problem.
fn load_config(path: &Path) -> Result<Config, Vec<String>> {
    let origin = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|e| {
        vec![format!(
            "cannot read the configuration {origin}: {e} — give an existing file with --config \
             (config/default.toml lists every field)"
        )]
    })?;
    Config::from_toml(&text, &origin).map_err(|e| problem_lines(&e))
}

/// One line per problem of a configuration, each naming the file (a TOML error's source line
/// and caret follow it, indented).
fn problem_lines(e: &ConfigError) -> Vec<String> {
    e.problems
        .iter()
        .map(|p| {
            format!(
                "invalid configuration {}: {}",
                e.origin,
                p.replace('\n', "\n    ")
            )
        })
        .collect()
}

/// `--tlog-max-mib` in bytes; 0 is no cap.
fn tlog_cap_bytes(mib: u64) -> Option<u64> {
    (mib > 0).then(|| mib.saturating_mul(1024 * 1024))
}

/// Completes on SIGINT or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tlog_cap_defaults_to_256_mib() {
        let cli = Cli::parse_from(["radiovis", "--tlog", "x.tlog"]);
        assert_eq!(tlog_cap_bytes(cli.tlog_max_mib), Some(256 << 20));
        let cli = Cli::parse_from(["radiovis", "--tlog-max-mib", "0"]);
        assert_eq!(tlog_cap_bytes(cli.tlog_max_mib), None);
        assert_eq!(tlog_cap_bytes(3), Some(3 << 20));
    }
}
