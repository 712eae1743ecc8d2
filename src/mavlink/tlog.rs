//! Telemetry log in pymavlink's `.tlog` layout: for every frame, 8 bytes of big-endian
//! microseconds since the UNIX epoch, then the raw frame bytes (MAVLink 1 or 2, with signature
//! if any). MAVProxy, QGroundControl, `mavlogdump.py` and [`read_tlog`] read it.
//!
//! [`Tlog`] is a cheap-to-clone handle around a `BufWriter<File>` behind a mutex, so the link
//! task (through [`RawSink`]) and any other task can append; a record is a
//! memory copy except when the 64 KiB buffer fills and is written on the caller's thread.
//! Call [`Tlog::flush`] on shutdown; the last handle dropped also flushes.
//!
//! [`Tlog::create_capped`] bounds the file: when a record would take it past the cap, the
//! file is renamed to `<path>.1` (replacing an older one) and a fresh file is started, so at
//! most about twice the cap is on disk. [`Tlog::rotations`] counts the renames.
//!
//! A tlog holds what crossed the wire, stamped by the link task (wall clock, before the core
//! sees the frame), with no direction, link or core time. [`CoreLog`], written beside it as
//! `<tlog>.core` ([`core_log_path`]), holds what the service's core was given, in order and at
//! the service time it was given it: the start (UNIX time of service time 0 and the
//! configuration), every tick, every event with its link and raw frame, the stop. Fed to a
//! `Core` built from the same configuration ([`read_core_log`]; `radiovis-sim replay`), it
//! reproduces the flight's estimates exactly (`docs/replay.md`).

use std::fs::File;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{SystemTime, UNIX_EPOCH};

use super::link::{frame_len, Direction, RawSink};

const BUFFER_BYTES: usize = 64 * 1024;

/// Appends timestamped raw frames to a `.tlog` file. Clones share the file.
#[derive(Clone)]
pub struct Tlog {
    inner: Arc<Inner>,
}

struct Inner {
    out: Mutex<Output>,
    path: Option<PathBuf>,
    /// Rotate before the file would exceed this many bytes (only with a path).
    max_bytes: Option<u64>,
    frames: AtomicU64,
    write_errors: AtomicU64,
    rotations: AtomicU64,
}

/// The writer and the bytes written to the current file.
struct Output {
    writer: Box<dyn Write + Send>,
    written: u64,
}

impl std::fmt::Debug for Tlog {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tlog")
            .field("path", &self.inner.path)
            .field("frames", &self.frames())
            .finish()
    }
}

impl Tlog {
    /// Create (or truncate) the log at `path`, creating missing parent directories.
    pub fn create(path: impl AsRef<Path>) -> io::Result<Self> {
        Self::create_capped(path, None)
    }

    /// [`Tlog::create`] with a size cap: before a record would take the file past `max_bytes`,
    /// the file is renamed to `<path>.1` (replacing an older `.1`) and a fresh one is started.
    /// A single record larger than the cap still goes into a fresh file. `None`: no cap.
    pub fn create_capped(path: impl AsRef<Path>, max_bytes: Option<u64>) -> io::Result<Self> {
        let path = path.as_ref();
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)?;
        }
        Ok(Self::with_writer(
            open_file(path)?,
            Some(path.to_path_buf()),
            max_bytes,
        ))
    }

    /// A log written to any writer (tests, pipes); `write` is called under a mutex. No cap.
    pub fn from_writer(w: impl Write + Send + 'static) -> Self {
        Self::with_writer(w, None, None)
    }

    fn with_writer(
        w: impl Write + Send + 'static,
        path: Option<PathBuf>,
        max_bytes: Option<u64>,
    ) -> Self {
        Self {
            inner: Arc::new(Inner {
                out: Mutex::new(Output {
                    writer: Box::new(w),
                    written: 0,
                }),
                max_bytes: max_bytes.filter(|_| path.is_some()),
                path,
                frames: AtomicU64::new(0),
                write_errors: AtomicU64::new(0),
                rotations: AtomicU64::new(0),
            }),
        }
    }

    /// Record one frame stamped with the current wall-clock time.
    pub fn record(&self, frame: &[u8]) -> io::Result<()> {
        self.record_at(now_us(), frame)
    }

    /// Record one frame with timestamp `time_us` (microseconds since the UNIX epoch).
    pub fn record_at(&self, time_us: u64, frame: &[u8]) -> io::Result<()> {
        self.record_parts(time_us, &[frame])
    }

    /// One record: the timestamp, then `parts` one after the other (kept together across a
    /// rotation).
    fn record_parts(&self, time_us: u64, parts: &[&[u8]]) -> io::Result<()> {
        let mut out = self.inner.out.lock().unwrap_or_else(|e| e.into_inner());
        let size = 8 + parts.iter().map(|p| p.len() as u64).sum::<u64>();
        if let (Some(cap), Some(path)) = (self.inner.max_bytes, &self.inner.path) {
            if out.written > 0 && out.written.saturating_add(size) > cap {
                self.rotate(&mut out, path)?;
            }
        }
        out.writer.write_all(&time_us.to_be_bytes())?;
        for p in parts {
            out.writer.write_all(p)?;
        }
        out.written += size;
        self.inner.frames.fetch_add(1, Ordering::Relaxed);
        Ok(())
    }

    /// Close the current file, rename it to `<path>.1` and continue in a fresh file. If the
    /// rename fails the file is truncated anyway (the cap holds) and the error is returned.
    fn rotate(&self, out: &mut Output, path: &Path) -> io::Result<()> {
        let flushed = out.writer.flush();
        // Close the file before renaming it (required on Windows).
        out.writer = Box::new(io::sink());
        let old = rotated_path(path);
        let renamed = std::fs::rename(path, &old);
        out.writer = Box::new(open_file(path)?);
        out.written = 0;
        let n = self.inner.rotations.fetch_add(1, Ordering::Relaxed) + 1;
        tracing::info!(path = %path.display(), old = %old.display(), rotations = n, "tlog rotated");
        flushed.and(renamed)
    }

    /// Write everything buffered to the file.
    pub fn flush(&self) -> io::Result<()> {
        self.inner
            .out
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .writer
            .flush()
    }

    /// Times the file was renamed to `<path>.1` because of the size cap.
    pub fn rotations(&self) -> u64 {
        self.inner.rotations.load(Ordering::Relaxed)
    }

    /// Frames recorded so far.
    pub fn frames(&self) -> u64 {
        self.inner.frames.load(Ordering::Relaxed)
    }

    /// Frames that could not be written (through [`RawSink`], which cannot return errors).
    pub fn write_errors(&self) -> u64 {
        self.inner.write_errors.load(Ordering::Relaxed)
    }

    /// The file path, if the log was created with [`Tlog::create`].
    pub fn path(&self) -> Option<&Path> {
        self.inner.path.as_deref()
    }
}

impl RawSink for Tlog {
    fn record(&self, _direction: Direction, frame: &[u8]) {
        if let Err(e) = Tlog::record(self, frame) {
            if self.inner.write_errors.fetch_add(1, Ordering::Relaxed) == 0 {
                tracing::warn!(path = ?self.inner.path, error = %e, "tlog write failed");
            }
        }
    }
}

/// Create (or truncate) `path`, buffered.
fn open_file(path: &Path) -> io::Result<BufWriter<File>> {
    Ok(BufWriter::with_capacity(BUFFER_BYTES, File::create(path)?))
}

/// `<path>.1`: where a full log goes on rotation.
pub fn rotated_path(path: &Path) -> PathBuf {
    let mut name = path.as_os_str().to_owned();
    name.push(".1");
    PathBuf::from(name)
}

/// Microseconds since the UNIX epoch (0 if the clock is before it).
pub fn now_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

/// One record of a `.tlog`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TlogRecord {
    /// Microseconds since the UNIX epoch.
    pub time_us: u64,
    /// The raw MAVLink frame.
    pub frame: Vec<u8>,
}

/// A `.tlog` that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("tlog byte {offset}: {reason}")]
pub struct TlogError {
    /// Byte offset of the bad record.
    pub offset: usize,
    /// What is wrong.
    pub reason: &'static str,
}

/// The big-endian 8-byte timestamp that starts a record at `pos` (tlog and core log alike).
fn read_stamp(bytes: &[u8], pos: usize) -> Option<u64> {
    let ts: [u8; 8] = bytes.get(pos..pos + 8)?.try_into().ok()?;
    Some(u64::from_be_bytes(ts))
}

/// Split `bytes` into records that each start with a big-endian 8-byte timestamp:
/// `record(bytes, pos, time_us)` reads the one at `pos` and returns it with where the next one
/// starts. An error's offset is the start of the record it is in.
fn read_records<T>(
    bytes: &[u8],
    record: impl Fn(&[u8], usize, u64) -> Result<(T, usize), &'static str>,
) -> Result<Vec<T>, TlogError> {
    let mut out = Vec::new();
    let mut pos = 0;
    while pos < bytes.len() {
        let err = |reason| TlogError {
            offset: pos,
            reason,
        };
        let time_us = read_stamp(bytes, pos).ok_or_else(|| err("truncated timestamp"))?;
        let (item, next) = record(bytes, pos, time_us).map_err(err)?;
        out.push(item);
        pos = next;
    }
    Ok(out)
}

/// The MAVLink frame that starts at `start` (its length from its header).
fn read_frame(bytes: &[u8], start: usize) -> Result<&[u8], &'static str> {
    let len = frame_len(bytes.get(start..).unwrap_or_default()).ok_or("not a MAVLink frame")?;
    bytes.get(start..start + len).ok_or("truncated frame")
}

/// Split a `.tlog` into records. Frame lengths come from the frame headers; CRCs are not
/// checked (feed [`TlogRecord::frame`] to a reader for that).
pub fn read_tlog(bytes: &[u8]) -> Result<Vec<TlogRecord>, TlogError> {
    read_records(bytes, |bytes, pos, time_us| {
        let frame = read_frame(bytes, pos + 8)?;
        let next = pos + 8 + frame.len();
        Ok((
            TlogRecord {
                time_us,
                frame: frame.to_vec(),
            },
            next,
        ))
    })
}

// ---------------------------------------------------------------------------------------------
// Core log

/// Kind byte of a [`CoreRecord::Start`].
const CORE_START: u8 = b'S';
/// Kind byte of a [`CoreRecord::Tick`].
const CORE_TICK: u8 = b'T';
/// Kind byte of a [`CoreRecord::Event`].
const CORE_EVENT: u8 = b'E';
/// Kind byte of a [`CoreRecord::Stop`].
const CORE_STOP: u8 = b'X';

/// Where the core log of the tlog at `tlog` goes: `<tlog>.core`.
pub fn core_log_path(tlog: &Path) -> PathBuf {
    let mut name = tlog.as_os_str().to_owned();
    name.push(".core");
    PathBuf::from(name)
}

/// The core's input log: every call the service makes into its core, in order, each with the
/// service time (microseconds since the service started) it was made at. Records are a tlog's
/// 8-byte big-endian timestamp, then a kind byte and its payload:
///
/// | kind | timestamp | payload |
/// |---|---|---|
/// | `S` start | UNIX time of service time 0, us | u32 big-endian length, configuration TOML, links byte |
/// | `T` tick | service time, us | none |
/// | `E` event | service time, us | link (0 autopilot, 1 sensors, 2 GCS), the raw frame |
/// | `X` stop | service time, us | none |
///
/// The links byte says which optional links were configured (bit 0 sensors, bit 1 GCS): TOML
/// cannot say that `links.sensors` is absent (the field defaults to a link). A frame's length
/// comes from its header, as in a tlog. The ninth byte of the file is `S`
/// (never a MAVLink start byte), so the two kinds of file cannot be confused
/// ([`is_core_log`]). Written like a [`Tlog`] (buffered, optionally capped with rotation to
/// `<path>.1`); write errors are counted and warned about once, never returned: recording
/// must not stop the service.
#[derive(Clone, Debug)]
pub struct CoreLog {
    log: Tlog,
}

impl CoreLog {
    /// Create (or truncate) the log at `path`, capped at `max_bytes` like
    /// [`Tlog::create_capped`].
    pub fn create_capped(path: impl AsRef<Path>, max_bytes: Option<u64>) -> io::Result<Self> {
        Ok(Self {
            log: Tlog::create_capped(path, max_bytes)?,
        })
    }

    /// A log written to any writer (tests). No cap.
    pub fn from_writer(w: impl Write + Send + 'static) -> Self {
        Self {
            log: Tlog::from_writer(w),
        }
    }

    /// The service started: `unix_us` is the UNIX time of service time 0, microseconds;
    /// `config_toml` the configuration its core was built from, with a sensors link and a GCS
    /// link configured or not.
    pub fn start(&self, unix_us: u64, config_toml: &str, sensors_link: bool, gcs_link: bool) {
        let len = u32::try_from(config_toml.len()).unwrap_or(u32::MAX);
        let text = &config_toml.as_bytes()[..len as usize];
        let links = u8::from(sensors_link) | u8::from(gcs_link) << 1;
        self.write(
            unix_us,
            &[&[CORE_START], &len.to_be_bytes(), text, &[links]],
        );
    }

    /// A tick of the core at service time `now_us`.
    pub fn tick(&self, now_us: u64) {
        self.write(now_us, &[&[CORE_TICK]]);
    }

    /// An event for the core at service time `now_us`, decoded from `frame` (raw bytes), which
    /// came in on link `link` (0 autopilot, 1 sensors, 2 GCS).
    pub fn event(&self, now_us: u64, link: u8, frame: &[u8]) {
        self.write(now_us, &[&[CORE_EVENT, link], frame]);
    }

    /// The stop began at service time `now_us` (`Core::begin_stop`).
    pub fn stop(&self, now_us: u64) {
        self.write(now_us, &[&[CORE_STOP]]);
    }

    fn write(&self, time_us: u64, parts: &[&[u8]]) {
        if let Err(e) = self.log.record_parts(time_us, parts) {
            if self.log.inner.write_errors.fetch_add(1, Ordering::Relaxed) == 0 {
                tracing::warn!(path = ?self.log.path(), error = %e, "core log write failed");
            }
        }
    }

    /// Write everything buffered to the file.
    pub fn flush(&self) -> io::Result<()> {
        self.log.flush()
    }

    /// Records written so far.
    pub fn records(&self) -> u64 {
        self.log.frames()
    }

    /// Records that could not be written.
    pub fn write_errors(&self) -> u64 {
        self.log.write_errors()
    }

    /// Times the file was renamed to `<path>.1` because of the size cap.
    pub fn rotations(&self) -> u64 {
        self.log.rotations()
    }
}

/// One record of a [`CoreLog`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CoreRecord {
    /// The service started.
    Start {
        /// UNIX time of service time 0, us.
        unix_us: u64,
        /// The configuration its core was built from (TOML).
        config_toml: String,
        /// A sensors link was configured (`links.sensors`).
        sensors_link: bool,
        /// A GCS link was configured (`links.gcs`).
        gcs_link: bool,
    },
    /// `Core::on_tick`.
    Tick {
        /// Service time, us.
        now_us: u64,
    },
    /// `Core::on_event` of the event decoded from `frame`.
    Event {
        /// Service time, us.
        now_us: u64,
        /// The link it came in on: 0 autopilot, 1 sensors, 2 GCS.
        link: u8,
        /// The raw MAVLink frame.
        frame: Vec<u8>,
    },
    /// `Core::begin_stop`.
    Stop {
        /// Service time, us.
        now_us: u64,
    },
}

/// Whether `bytes` start like a [`CoreLog`] (a start record) rather than a tlog.
pub fn is_core_log(bytes: &[u8]) -> bool {
    bytes.get(8) == Some(&CORE_START)
}

/// Split a [`CoreLog`] into records. On a bad record the error's offset is where it starts, so
/// the records before it can be read from `&bytes[..offset]` (a log cut short by a crash).
pub fn read_core_log(bytes: &[u8]) -> Result<Vec<CoreRecord>, TlogError> {
    read_records(bytes, |bytes, pos, time_us| {
        let kind = *bytes.get(pos + 8).ok_or("truncated record")?;
        let body = pos + 9;
        Ok(match kind {
            CORE_START => {
                let len: [u8; 4] = bytes
                    .get(body..body + 4)
                    .and_then(|b| b.try_into().ok())
                    .ok_or("truncated start record")?;
                let end = body + 4 + u32::from_be_bytes(len) as usize;
                let text = bytes.get(body + 4..end).ok_or("truncated configuration")?;
                let config_toml =
                    String::from_utf8(text.to_vec()).map_err(|_| "configuration is not UTF-8")?;
                let links = *bytes.get(end).ok_or("truncated start record")?;
                (
                    CoreRecord::Start {
                        unix_us: time_us,
                        config_toml,
                        sensors_link: links & 1 != 0,
                        gcs_link: links & 2 != 0,
                    },
                    end + 1,
                )
            }
            CORE_TICK => (CoreRecord::Tick { now_us: time_us }, body),
            CORE_STOP => (CoreRecord::Stop { now_us: time_us }, body),
            CORE_EVENT => {
                let link = *bytes.get(body).ok_or("truncated event")?;
                let start = body + 1;
                let frame = read_frame(bytes, start)?;
                (
                    CoreRecord::Event {
                        now_us: time_us,
                        link,
                        frame: frame.to_vec(),
                    },
                    start + frame.len(),
                )
            }
            _ => return Err("unknown core log record"),
        })
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Clone, Default)]
    struct Shared(Arc<Mutex<Vec<u8>>>);

    impl Write for Shared {
        fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(buf);
            Ok(buf.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn layout_is_big_endian_timestamp_then_frame() {
        let buf = Shared::default();
        let log = Tlog::from_writer(buf.clone());
        // A MAVLink 1 HEARTBEAT-sized frame header (payload 9) and a MAVLink 2 one (payload 3).
        let v1 = [&[0xFE, 9][..], &[0; 4 + 9 + 2]].concat();
        let v2 = [&[0xFD, 3, 0][..], &[0; 7 + 3 + 2]].concat();
        log.record_at(0x0102_0304_0506_0708, &v1).unwrap();
        log.record_at(42, &v2).unwrap();
        log.flush().unwrap();
        let bytes = buf.0.lock().unwrap().clone();
        assert_eq!(&bytes[..8], &[1, 2, 3, 4, 5, 6, 7, 8]);
        assert_eq!(bytes.len(), 8 + 17 + 8 + 15);
        let recs = read_tlog(&bytes).unwrap();
        assert_eq!(recs.len(), 2);
        assert_eq!(recs[0].time_us, 0x0102_0304_0506_0708);
        assert_eq!(recs[0].frame, v1);
        assert_eq!(recs[1].time_us, 42);
        assert_eq!(recs[1].frame, v2);
        assert_eq!(log.frames(), 2);
        assert_eq!(
            read_tlog(&bytes[..bytes.len() - 1]).unwrap_err().reason,
            "truncated frame"
        );
        assert_eq!(
            read_tlog(&bytes[..3]).unwrap_err().reason,
            "truncated timestamp"
        );
    }

    #[test]
    fn core_log_reads_back_in_order() {
        let buf = Shared::default();
        let log = CoreLog::from_writer(buf.clone());
        let v2 = [&[0xFD, 3, 0][..], &[0; 7 + 3 + 2]].concat();
        log.start(1_700_000_000_000_000, "[service]\nseed = 7\n", true, false);
        log.tick(0);
        log.event(20_017, 1, &v2);
        log.tick(20_000);
        log.stop(40_001);
        log.flush().unwrap();
        assert_eq!(log.records(), 5);
        let bytes = buf.0.lock().unwrap().clone();
        assert!(is_core_log(&bytes));
        assert!(!is_core_log(&[0; 8]));
        let recs = read_core_log(&bytes).unwrap();
        assert_eq!(
            recs,
            [
                CoreRecord::Start {
                    unix_us: 1_700_000_000_000_000,
                    config_toml: "[service]\nseed = 7\n".into(),
                    sensors_link: true,
                    gcs_link: false,
                },
                CoreRecord::Tick { now_us: 0 },
                CoreRecord::Event {
                    now_us: 20_017,
                    link: 1,
                    frame: v2.clone()
                },
                CoreRecord::Tick { now_us: 20_000 },
                CoreRecord::Stop { now_us: 40_001 },
            ]
        );
        // Cut short inside the event: the error says where, the records before it read.
        // Start 8 + 1 + 4 + 19 + 1, tick 9, then the event's stamp, kind, link and 12 of 15
        // bytes.
        let cut = 33 + 9 + 9 + 1 + 12;
        let e = read_core_log(&bytes[..cut]).unwrap_err();
        assert_eq!(e.reason, "truncated frame");
        assert_eq!(read_core_log(&bytes[..e.offset]).unwrap(), recs[..2]);
        assert_eq!(
            core_log_path(Path::new("a/b.tlog")),
            Path::new("a/b.tlog.core")
        );
    }

    /// A unique empty directory under the temp directory.
    fn temp_dir(stem: &str) -> PathBuf {
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_nanos())
            .unwrap_or(0);
        let dir = std::env::temp_dir().join(format!(
            "radiovis-tlog-{stem}-{}-{nanos}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn size_cap_rotates_to_dot_one() {
        let dir = temp_dir("cap");
        let path = dir.join("flight.tlog");
        // A 17-byte MAVLink 1 frame: 25 bytes a record; a 60-byte cap holds two.
        let frame = [&[0xFE, 9][..], &[0; 4 + 9 + 2]].concat();
        let log = Tlog::create_capped(&path, Some(60)).unwrap();
        for t in 0..5u64 {
            log.record_at(t, &frame).unwrap();
        }
        log.flush().unwrap();
        assert_eq!(log.frames(), 5);
        // Records 0,1 -> rotated away (replaced), 2,3 -> .1, 4 -> the current file.
        assert_eq!(log.rotations(), 2);
        let times = |p: &Path| -> Vec<u64> {
            read_tlog(&std::fs::read(p).unwrap())
                .unwrap()
                .iter()
                .map(|r| r.time_us)
                .collect()
        };
        assert_eq!(times(&path), [4]);
        assert_eq!(times(&rotated_path(&path)), [2, 3]);
        assert!(std::fs::metadata(&path).unwrap().len() <= 60);
        // A record larger than the cap still goes into a (fresh) file.
        let tiny = Tlog::create_capped(dir.join("tiny.tlog"), Some(10)).unwrap();
        tiny.record_at(1, &frame).unwrap();
        tiny.record_at(2, &frame).unwrap();
        tiny.flush().unwrap();
        assert_eq!(tiny.rotations(), 1);
        assert_eq!(times(&dir.join("tiny.tlog")), [2]);
        // No cap: no rotation.
        let free = Tlog::create(dir.join("free.tlog")).unwrap();
        for t in 0..100 {
            free.record_at(t, &frame).unwrap();
        }
        assert_eq!(free.rotations(), 0);
        assert_eq!(rotated_path(Path::new("a/b.tlog")), Path::new("a/b.tlog.1"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
