//! Cross-language check helper for `tests/pymavlink/test_dialect.py` (pymavlink <-> radiovis).
//!
//! ```text
//! wire_xcheck encode FILE [--key HEX]      the fixture frames (below) as MAVLink 2, then RSSI
//!                                          and ESTIMATE again signed (link id 5) if --key
//! wire_xcheck decode FILE [--key HEX] [--require-signed]
//!                                          one line per frame or drop found in FILE
//! wire_xcheck serve [--key HEX] [--require-signed] [--seconds N]
//!                                          udpin on 127.0.0.1 (OS port, printed first), one line
//!                                          per received item; replies RADIOVIS_ESTIMATE to each
//!                                          valid DETECTION and NAMED_VALUE_FLOAT "rssi" to each
//!                                          valid RSSI; stops on DETECTION frame_seq 4294967295
//! ```
//! Output lines: `frame name=.. sys=.. comp=.. seq=.. version=1|2 signed=0|1 decode=ok|REASON
//! field=value ...` or `dropped reason=REASON`; floats print in Rust's shortest round-trip form
//! (`NaN`, `inf`).

use std::io::Write;
use std::time::Duration;

use radiovis::mavlink::{
    apm, decode, encode, header, link, radiovis as rv, Command, EstimateReport, Event, Link,
    LinkOptions, MavHeader, MavlinkVersion, Msg, Received, Signing, SigningOptions, Source,
};
use radiovis::models::gimbal::pan_tilt_to_gimbal_q;

#[path = "../tests/support/wire_samples.rs"]
mod wire_samples;
use wire_samples::{detection, report};

const OWN: MavHeader = header(1, 191);
const AUTOPILOT: Source = Source::new(1, 1);
const SIGNED_LINK_ID: u8 = 5;

/// The sample RSSI, its noise reported.
fn rssi() -> Msg {
    wire_samples::rssi(-98.25)
}

/// Every command, the gimbal at nadir.
fn commands() -> Vec<Command> {
    wire_samples::commands(pan_tilt_to_gimbal_q(0.0, 0.0, 0.0).0)
}

fn fields(msg: &Msg) -> Vec<(&'static str, String)> {
    match msg {
        Msg::Rv(rv::MavMessage::RADIOVIS_RSSI(d)) => vec![
            ("time_usec", d.time_usec.to_string()),
            ("rssi_dbm", format!("{:?}", d.rssi_dbm)),
            ("noise_dbm", format!("{:?}", d.noise_dbm)),
            ("beacon_id", d.beacon_id.to_string()),
            ("receiver_id", d.receiver_id.to_string()),
        ],
        Msg::Rv(rv::MavMessage::RADIOVIS_DETECTION(d)) => vec![
            ("time_usec", d.time_usec.to_string()),
            ("frame_seq", d.frame_seq.to_string()),
            ("detected", d.detected.to_string()),
            ("u", format!("{:?}", d.u)),
            ("v", format!("{:?}", d.v)),
            ("confidence", format!("{:?}", d.confidence)),
            ("class_id", d.class_id.to_string()),
        ],
        Msg::Rv(rv::MavMessage::RADIOVIS_ESTIMATE(d)) => vec![
            ("time_usec", d.time_usec.to_string()),
            ("mean_n_m", format!("{:?}", d.mean_n_m)),
            ("mean_e_m", format!("{:?}", d.mean_e_m)),
            ("map_n_m", format!("{:?}", d.map_n_m)),
            ("map_e_m", format!("{:?}", d.map_e_m)),
            ("cov_nn", format!("{:?}", d.cov_nn)),
            ("cov_ne", format!("{:?}", d.cov_ne)),
            ("cov_ee", format!("{:?}", d.cov_ee)),
            ("n_eff", format!("{:?}", d.n_eff)),
            ("energy_used_m", format!("{:?}", d.energy_used_m)),
            ("particles", d.particles.to_string()),
            ("first_detection_seq", d.first_detection_seq.to_string()),
            ("detected", d.detected.to_string()),
        ],
        Msg::Std(apm::MavMessage::HEARTBEAT(d)) => vec![
            ("type", (d.mavtype as u8).to_string()),
            ("autopilot", (d.autopilot as u8).to_string()),
            ("base_mode", d.base_mode.bits().to_string()),
            ("custom_mode", d.custom_mode.to_string()),
            ("system_status", (d.system_status as u8).to_string()),
        ],
        _ => Vec::new(),
    }
}

fn line(r: &Received) -> String {
    match r {
        Received::Dropped(reason) => format!("dropped reason={}", reason.name()),
        Received::Frame(f) => {
            let mut s = format!(
                "frame name={} sys={} comp={} seq={} version={} signed={} decode={}",
                mavlink::Message::message_name(&f.msg),
                f.header.system_id,
                f.header.component_id,
                f.header.sequence,
                if f.version == MavlinkVersion::V1 {
                    1
                } else {
                    2
                },
                u8::from(f.signed),
                match decode(&f.header, &f.msg) {
                    Ok(_) => "ok",
                    Err(reason) => reason.name(),
                }
            );
            for (k, v) in fields(&f.msg) {
                s.push_str(&format!(" {k}={v}"));
            }
            s
        }
    }
}

struct Args {
    cmd: String,
    file: Option<String>,
    key: Option<[u8; 32]>,
    require_signed: bool,
    seconds: u64,
}

fn parse_args() -> Result<Args, String> {
    let mut it = std::env::args().skip(1);
    let cmd = it
        .next()
        .ok_or("usage: wire_xcheck encode|decode|serve ...")?;
    let mut args = Args {
        cmd,
        file: None,
        key: None,
        require_signed: false,
        seconds: 10,
    };
    while let Some(a) = it.next() {
        match a.as_str() {
            "--key" => {
                let hex = it.next().ok_or("--key needs 64 hex characters")?;
                args.key = Some(link::parse_hex_key(&hex).ok_or("bad --key")?);
            }
            "--require-signed" => args.require_signed = true,
            "--seconds" => {
                args.seconds = it
                    .next()
                    .and_then(|s| s.parse().ok())
                    .ok_or("--seconds needs an integer")?
            }
            _ if args.file.is_none() => args.file = Some(a),
            other => return Err(format!("unexpected argument {other}")),
        }
    }
    Ok(args)
}

fn signing_options(args: &Args, link_id: u8) -> Option<SigningOptions> {
    args.key.map(|key| SigningOptions {
        key,
        link_id,
        require_signed: args.require_signed,
    })
}

fn encode_file(args: &Args, path: &str) -> std::io::Result<()> {
    let mut msgs = vec![rssi(), detection(true), detection(false)];
    msgs.extend(commands().iter().map(|c| encode(c, AUTOPILOT)));
    let mut out = Vec::new();
    let mut seq = 0u8;
    for m in &msgs {
        out.extend(link::to_frame(
            MavHeader {
                sequence: seq,
                ..OWN
            },
            m,
            None,
        ));
        seq = seq.wrapping_add(1);
    }
    if let Some(opts) = signing_options(args, SIGNED_LINK_ID) {
        let signing = Signing::new(&opts);
        for m in [rssi(), encode(&Command::Estimate(report()), AUTOPILOT)] {
            out.extend(link::to_frame(
                MavHeader {
                    sequence: seq,
                    ..OWN
                },
                &m,
                Some(&signing),
            ));
            seq = seq.wrapping_add(1);
        }
    }
    std::fs::write(path, &out)?;
    println!("wrote {} frames, {} bytes", seq, out.len());
    Ok(())
}

fn decode_file(args: &Args, path: &str) -> std::io::Result<()> {
    let bytes = std::fs::read(path)?;
    let signing = signing_options(args, 0).map(|o| Signing::new(&o));
    let mut stdout = std::io::stdout().lock();
    for r in link::deframe(&bytes, signing.as_ref()) {
        writeln!(stdout, "{}", line(&r))?;
    }
    Ok(())
}

async fn serve(args: &Args) -> Result<(), String> {
    let options = LinkOptions {
        signing: signing_options(args, 0),
    };
    let mut link = Link::open(&"udpin:127.0.0.1:0".parse().unwrap(), &options)
        .await
        .map_err(|e| e.to_string())?;
    println!("listening {}", link.local_addr().ok_or("no local address")?);
    let deadline = tokio::time::Instant::now() + Duration::from_secs(args.seconds);
    loop {
        let r = match tokio::time::timeout_at(deadline, link.recv()).await {
            Err(_) => return Err("timed out".into()),
            Ok(r) => r.map_err(|e| e.to_string())?,
        };
        println!("{}", line(&r));
        let Received::Frame(f) = r else { continue };
        let reply = match decode(&f.header, &f.msg) {
            Ok(Event::Detection {
                frame_seq: u32::MAX,
                ..
            }) => return Ok(()),
            Ok(Event::Detection {
                time_usec,
                frame_seq,
                detection,
                ..
            }) => encode(
                &Command::Estimate(EstimateReport {
                    time_usec,
                    first_detection_seq: frame_seq,
                    detected: detection.is_some(),
                    ..report()
                }),
                AUTOPILOT,
            ),
            Ok(Event::Rssi { rssi_dbm, .. }) => encode(
                &Command::NamedValue {
                    time_ms: 0,
                    name: "rssi",
                    value: rssi_dbm as f32,
                },
                AUTOPILOT,
            ),
            _ => continue,
        };
        link.send(OWN, &reply).await.map_err(|e| e.to_string())?;
    }
}

#[tokio::main(flavor = "current_thread")]
async fn main() {
    let result = match parse_args() {
        Err(e) => Err(e),
        Ok(args) => match (args.cmd.as_str(), args.file.clone()) {
            ("encode", Some(f)) => encode_file(&args, &f).map_err(|e| e.to_string()),
            ("decode", Some(f)) => decode_file(&args, &f).map_err(|e| e.to_string()),
            ("serve", None) => serve(&args).await,
            _ => Err("usage: wire_xcheck encode FILE | decode FILE | serve [options]".into()),
        },
    };
    std::io::stdout().flush().ok();
    if let Err(e) = result {
        eprintln!("wire_xcheck: {e}");
        std::process::exit(1);
    }
}
