//! The `radiovis` binary when it cannot start: a UDP port held by another socket, a bad
//! endpoint, a missing configuration, signing key or serial device. Each run prints one line
//! that names the link or setting, the address or path and what to do, exits non-zero, and
//! shows no backtrace although `RUST_BACKTRACE=1` is set.
//!
//! Sockets bind 127.0.0.1 with OS-chosen ports; every run of the binary is bounded.

mod common;

use std::io::Read;
use std::net::UdpSocket;
use std::path::Path;
use std::process::{Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::Duration;

use common::{temp_path, TempPath};

/// How long the binary may take to give up.
const EXIT_TIMEOUT: Duration = Duration::from_secs(20);

/// Run `radiovis ARGS` with `RUST_BACKTRACE=1`: its exit status and stderr.
fn radiovis(args: &[&str]) -> (ExitStatus, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_radiovis"))
        .args(args)
        .env("RUST_BACKTRACE", "1")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start radiovis");
    let mut stderr = child.stderr.take().expect("piped stderr");
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let mut text = String::new();
        let _ = stderr.read_to_string(&mut text);
        let _ = tx.send(text);
    });
    match rx.recv_timeout(EXIT_TIMEOUT) {
        Ok(text) => (child.wait().expect("wait for radiovis"), text),
        Err(_) => {
            let _ = child.kill();
            let _ = child.wait();
            panic!("radiovis did not exit within {EXIT_TIMEOUT:?}");
        }
    }
}

/// A configuration file `dir/name` with these `[links]` (and more TOML after them).
fn config(dir: &Path, name: &str, links: &str, more: &str) -> String {
    let path = dir.join(name);
    std::fs::write(&path, format!("[links]\n{links}\n{more}")).unwrap();
    path.display().to_string()
}

/// `stderr` is one line holding every one of `needles` and no backtrace.
fn assert_one_line(stderr: &str, needles: &[&str]) {
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "not one line:\n{stderr}");
    for needle in needles {
        assert!(lines[0].contains(needle), "no {needle:?} in: {stderr}");
    }
    assert!(lines[0].starts_with("radiovis: "), "{stderr}");
    for noise in ["backtrace", "panicked", "RUST_BACKTRACE"] {
        assert!(!stderr.contains(noise), "{noise:?} in: {stderr}");
    }
}

#[test]
fn a_udpin_port_in_use_is_one_line_naming_the_link_and_the_address() {
    let held = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = held.local_addr().unwrap();
    let dir = TempPath(temp_path("startup-in-use"));
    std::fs::create_dir_all(&dir.0).unwrap();
    let cfg = config(
        &dir.0,
        "in-use.toml",
        &format!("autopilot = \"udpin:{addr}\"\nsensors = \"udpin:127.0.0.1:0\""),
        "",
    );
    let (status, stderr) = radiovis(&["--config", &cfg]);
    assert!(!status.success(), "{status}");
    assert_one_line(
        &stderr,
        &[
            "links.autopilot",
            &format!("udpin:{addr}"),
            "in use",
            "choose another address in [links]",
        ],
    );
}

#[test]
fn other_start_failures_are_one_line_each() {
    let dir = TempPath(temp_path("startup-failures"));
    std::fs::create_dir_all(&dir.0).unwrap();
    let free = "autopilot = \"udpin:127.0.0.1:0\"\nsensors = \"udpin:127.0.0.1:0\"";
    let missing = dir.0.join("missing.toml").display().to_string();
    let key = dir.0.join("no-such.key").display().to_string();
    let plain = config(&dir.0, "plain.toml", free, "");
    let (status, stderr) = radiovis(&["--config", &plain, "--sensors", "udp:1.2.3.4:5"]);
    assert_eq!(status.code(), Some(2), "{stderr}");
    assert_one_line(
        &stderr,
        &["links.sensors", "udp:1.2.3.4:5", "expected udpin:"],
    );

    let (status, stderr) = radiovis(&["--config", &missing]);
    assert_eq!(status.code(), Some(2), "{stderr}");
    assert_one_line(&stderr, &[&missing, "cannot read", "--config"]);

    let serial = "serial:/dev/radiovis-no-such-tty:57600";
    let (status, stderr) = radiovis(&["--config", &plain, "--autopilot", serial]);
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert_one_line(&stderr, &["links.autopilot", serial, "plugged in"]);

    let no_key = config(
        &dir.0,
        "no-key.toml",
        free,
        &format!("[signing]\nkey_file = {key:?}\n"),
    );
    let (status, stderr) = radiovis(&["--config", &no_key]);
    assert_eq!(status.code(), Some(1), "{stderr}");
    assert_one_line(&stderr, &["signing.key_file", &key, "create the key"]);
}
