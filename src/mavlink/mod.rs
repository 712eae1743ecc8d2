//! The MAVLink edge of the service (`docs/mavlink.md`): dialect, pure decode/encode, links, tlog.
//!
//! - [`consts`]: flight modes, severities, command and result numbers shared by the service,
//!   the SITL and the tests.
//! - [`dialect`]: [`Msg`], the standard `ardupilotmega` (+ `common`) messages joined by id with
//!   the radiovis messages that `build.rs` generates from `radiovis.xml` (ids 61500..61502).
//! - [`types`]: the typed boundary: [`Event`] (what arrived), [`Command`] (what to send),
//!   [`DropReason`], [`Source`], [`AutopilotKind`], [`EstimateReport`].
//! - [`decode`](mod@decode) (pure): `(MavHeader, Msg) -> Result<Event, DropReason>`, with range
//!   and finiteness checks.
//! - [`encode`](mod@encode) (pure): `(Command, target) -> Msg`.
//! - [`gimbal`] (pure): which gimbal flag bits put a quaternion's yaw in the earth frame (the
//!   pan/tilt <-> quaternion geometry is in [`crate::models::gimbal`]).
//! - [`link`]: [`Endpoint`]s and [`Link`]: tokio UDP/TCP sockets, own framing so every dropped
//!   byte run is counted, MAVLink 2 signing, sequence numbers, a raw-frame hook.
//! - [`tlog`]: [`Tlog`], pymavlink-compatible telemetry logs of every frame in and out.
//!
//! ## Data flow
//! ```text
//! socket bytes -> Link::recv -> Received::Frame { header, msg } -> decode -> Event -> service
//!                      \-> Received::Dropped(reason)             \-> Err(DropReason) (counted)
//! service -> Command -> encode(cmd, target) -> Msg -> Link::send(header, msg) -> socket bytes
//!                         both directions -> RawSink (Tlog)
//! ```
//! Everything except `link` and `tlog` is pure and tested against fixtures; `link` is tested on
//! loopback (`tests/mavlink_wire.rs`) and against pymavlink (`tests/pymavlink/`).

pub mod consts;
pub mod decode;
pub mod dialect;
pub mod encode;
pub mod gimbal;
pub mod link;
pub mod tlog;
pub mod types;

pub use decode::decode;
pub use dialect::{apm, radiovis, Msg};
pub use encode::encode;
pub use link::{
    deframe, load_key, to_frame, Direction, Endpoint, EndpointError, Frame, Link, LinkError,
    LinkOptions, RawSink, Received, Signing, SigningOptions,
};
pub use mavlink::{MavHeader, MavlinkVersion};
pub use tlog::{read_tlog, Tlog, TlogRecord};
pub use types::{AutopilotKind, Command, DropReason, EstimateReport, Event, Source};

/// The header of a frame from `system_id`/`component_id`, sequence 0 (for tests, tools and
/// constants; a link numbers what it sends itself).
pub const fn header(system_id: u32, component_id: u8) -> MavHeader {
    MavHeader {
        system_id,
        component_id,
        sequence: 0,
    }
}
