//! The MAVLink layer on the wire: encode -> Link -> decode on loopback UDP/TCP with OS-chosen
//! ports, MAVLink 1 acceptance, drop counting of garbage and truncated frames, signing, and
//! the tlog. Every await is bounded by a timeout.

use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use mavlink::{MavHeader, MavlinkReader, MavlinkVersion};
use nalgebra::UnitQuaternion;
use radiovis::mavlink::{
    apm, decode, encode, header, link, read_tlog, AutopilotKind, Command, Direction, DropReason,
    Endpoint, Event, Link, LinkError, LinkOptions, Msg, RawSink, Received, Signing, SigningOptions,
    Source, Tlog,
};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, UdpSocket};

const OWN: MavHeader = header(1, 191);
const RADIO: MavHeader = header(1, 158);
const AUTOPILOT: Source = Source::new(1, 1);
const KEY: [u8; 32] = *b"radiovis-test-key-32-bytes-long!";

async fn within<F: Future>(f: F) -> F::Output {
    tokio::time::timeout(Duration::from_secs(5), f)
        .await
        .expect("timed out")
}

/// A `udpin` server on loopback, on a port of the system's choosing.
async fn udpin_server(opts: &LinkOptions) -> Link {
    within(Link::open(&"udpin:127.0.0.1:0".parse().unwrap(), opts))
        .await
        .unwrap()
}

/// A plain UDP socket on loopback, to send a link bytes that no link wrote.
async fn raw_socket() -> UdpSocket {
    within(UdpSocket::bind("127.0.0.1:0")).await.unwrap()
}

/// A `udpin` server and a `udpout` client on loopback.
async fn udp_pair(server: &LinkOptions, client: &LinkOptions) -> (Link, Link) {
    let srv = udpin_server(server).await;
    let addr = srv.local_addr().unwrap();
    let cli = within(Link::open(&Endpoint::UdpOut(addr), client))
        .await
        .unwrap();
    (srv, cli)
}

/// A `tcpout` link connected to a local listener: the link, the listener's end of the stream
/// and its address.
async fn tcpout_pair() -> (Link, tokio::net::TcpStream, std::net::SocketAddr) {
    let listener = within(TcpListener::bind("127.0.0.1:0")).await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (endpoint, opts) = (Endpoint::TcpOut(addr), LinkOptions::default());
    let (link, accepted) = tokio::join!(
        within(Link::open(&endpoint, &opts)),
        within(listener.accept())
    );
    (link.unwrap(), accepted.unwrap().0, addr)
}

async fn next_frame(link: &mut Link) -> link::Frame {
    match within(link.recv()).await.unwrap() {
        Received::Frame(f) => f,
        other => panic!("expected a frame, got {other:?}"),
    }
}

async fn next_drop(link: &mut Link) -> DropReason {
    match within(link.recv()).await.unwrap() {
        Received::Dropped(r) => r,
        other => panic!("expected a drop, got {other:?}"),
    }
}

/// Field-wise equality with NaN == NaN (Debug prints every NaN as `NaN`).
fn same(a: &Msg, b: &Msg) -> bool {
    format!("{a:?}") == format!("{b:?}")
}

#[path = "support/wire_samples.rs"]
mod wire_samples;
use wire_samples::report;

/// The sample RSSI without its noise.
fn rssi_msg() -> Msg {
    wire_samples::rssi(f32::NAN)
}

fn detection_msg(detected: bool) -> Msg {
    wire_samples::detection(detected)
}

/// Every command, the gimbal off nadir.
fn every_command() -> Vec<Command> {
    wire_samples::commands(UnitQuaternion::from_euler_angles(0.0, -1.0, 0.5))
}

#[tokio::test]
async fn radiovis_messages_round_trip_through_link_and_decode() {
    let opts = LinkOptions::default();
    let (mut srv, mut cli) = udp_pair(&opts, &opts).await;

    // Sensor -> service: RSSI and both kinds of DETECTION.
    for m in [rssi_msg(), detection_msg(true), detection_msg(false)] {
        assert!(within(cli.send(RADIO, &m)).await.unwrap() > 0);
    }
    let f = next_frame(&mut srv).await;
    assert!(same(&f.msg, &rssi_msg()));
    assert_eq!(f.version, MavlinkVersion::V2);
    assert!(!f.signed);
    assert_eq!(
        decode(&f.header, &f.msg),
        Ok(Event::Rssi {
            src: Source {
                system: 1,
                component: 158
            },
            time_usec: 1_700_000_000_123_456,
            rssi_dbm: -71.5,
            noise_dbm: None,
            beacon_id: 0xBEAC_0001,
            receiver_id: 2,
        })
    );
    let f = next_frame(&mut srv).await;
    assert_eq!(f.header.sequence, 1, "the link numbers its frames");
    match decode(&f.header, &f.msg) {
        Ok(Event::Detection {
            detection: Some((u, v)),
            frame_seq: 4242,
            confidence,
            class_id: 7,
            ..
        }) => assert_eq!((u, v, confidence), (0.625, 0.375, 0.875)),
        other => panic!("{other:?}"),
    }
    let f = next_frame(&mut srv).await;
    assert!(matches!(
        decode(&f.header, &f.msg),
        Ok(Event::Detection {
            detection: None,
            ..
        })
    ));

    // Service -> GCS: RADIOVIS_ESTIMATE from encode, back over the reply path.
    let est = encode(&Command::Estimate(report()), AUTOPILOT);
    assert!(within(srv.send(OWN, &est)).await.unwrap() > 0);
    let f = next_frame(&mut cli).await;
    assert_eq!(f.msg, est);
    assert_eq!((f.header.system_id, f.header.component_id), (1, 191));
    assert_eq!(decode(&f.header, &f.msg), Err(DropReason::Unused));
}

#[tokio::test]
async fn every_command_survives_the_wire() {
    let opts = LinkOptions::default();
    let (mut srv, mut cli) = udp_pair(&opts, &opts).await;
    let sent: Vec<Msg> = every_command()
        .iter()
        .map(|c| encode(c, AUTOPILOT))
        .collect();
    for m in &sent {
        within(cli.send(OWN, m)).await.unwrap();
    }
    for (i, m) in sent.iter().enumerate() {
        let f = next_frame(&mut srv).await;
        assert!(same(&f.msg, m), "{i}: {:?} != {m:?}", f.msg);
        assert_eq!(f.header.sequence, i as u8);
    }
}

#[tokio::test]
async fn udpin_replies_to_the_last_peer_only_after_hearing_one() {
    let opts = LinkOptions::default();
    let (mut srv, mut cli) = udp_pair(&opts, &opts).await;
    let hb = encode(&Command::Heartbeat { system_status: 4 }, AUTOPILOT);
    assert_eq!(within(srv.send(OWN, &hb)).await.unwrap(), 0);
    assert_eq!(srv.peer_addr(), None);

    // Garbage does not make a peer.
    let raw = raw_socket().await;
    let srv_addr = srv.local_addr().unwrap();
    within(raw.send_to(b"hello", srv_addr)).await.unwrap();
    assert_eq!(next_drop(&mut srv).await, DropReason::Malformed);
    assert_eq!(srv.peer_addr(), None);

    within(cli.send(OWN, &hb)).await.unwrap();
    let f = next_frame(&mut srv).await;
    assert_eq!(
        f.peer,
        cli.local_addr().map(|a| (srv_addr.ip(), a.port()).into())
    );
    assert_eq!(srv.peer_addr(), f.peer);
    assert!(within(srv.send(OWN, &hb)).await.unwrap() > 0);
    assert!(same(&next_frame(&mut cli).await.msg, &hb));
}

#[tokio::test]
async fn mavlink1_heartbeat_is_accepted() {
    let mut srv = udpin_server(&LinkOptions::default()).await;
    let hb = apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode: 4,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
        system_status: apm::MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    });
    let hdr = MavHeader {
        system_id: 1,
        component_id: 1,
        sequence: 42,
    };
    let mut v1 = Vec::new();
    mavlink::write_v1_msg(&mut v1, hdr, &hb).unwrap();
    assert_eq!(v1[0], mavlink::MAV_STX);
    let raw = raw_socket().await;
    within(raw.send_to(&v1, srv.local_addr().unwrap()))
        .await
        .unwrap();
    let f = next_frame(&mut srv).await;
    assert_eq!(f.version, MavlinkVersion::V1);
    assert_eq!(f.header, hdr);
    assert_eq!(f.raw, v1);
    assert_eq!(
        decode(&f.header, &f.msg),
        Ok(Event::Heartbeat {
            src: AUTOPILOT,
            autopilot: Some(AutopilotKind::ArduPilot),
            mav_type: 2,
            custom_mode: 4,
            armed: true,
            system_status: 4,
        })
    );
}

#[tokio::test]
async fn garbage_and_truncated_frames_are_counted_and_skipped() {
    let mut srv = udpin_server(&LinkOptions::default()).await;
    let addr = srv.local_addr().unwrap();
    let raw = raw_socket().await;
    let frame = link::to_frame(RADIO, &rssi_msg(), None);

    // 1. A datagram of pure garbage: one drop.
    within(raw.send_to(&[0x55; 40], addr)).await.unwrap();
    // 2. A truncated frame alone: one drop.
    within(raw.send_to(&frame[..frame.len() - 3], addr))
        .await
        .unwrap();
    // 3. Garbage, a frame, a truncated frame + garbage, a frame: drop, frame, drop, frame.
    let mut mixed = b"\x00\xfd\x10junk".to_vec();
    mixed.extend(&frame);
    mixed.extend(&frame[..10]);
    mixed.extend(b"tail");
    mixed.extend(&frame);
    within(raw.send_to(&mixed, addr)).await.unwrap();
    // 4. A corrupted CRC, then a good datagram.
    let mut bad = frame.clone();
    bad[12] ^= 0x40;
    within(raw.send_to(&bad, addr)).await.unwrap();
    within(raw.send_to(&frame, addr)).await.unwrap();

    let mut drops = 0;
    let mut frames = 0;
    let mut order = Vec::new();
    while frames < 3 {
        match within(srv.recv()).await.unwrap() {
            Received::Frame(f) => {
                assert!(same(&f.msg, &rssi_msg()));
                frames += 1;
                order.push('F');
            }
            Received::Dropped(r) => {
                assert_eq!(r, DropReason::Malformed);
                drops += 1;
                order.push('D');
            }
        }
    }
    assert_eq!(order.iter().collect::<String>(), "DDDFDFDF");
    assert_eq!(drops, 5);
}

#[tokio::test]
async fn signing_required_rejects_unsigned_and_wrong_keys() {
    let strict = LinkOptions {
        signing: Some(SigningOptions {
            key: KEY,
            link_id: 0,
            require_signed: true,
        }),
    };
    let signer = LinkOptions {
        signing: Some(SigningOptions {
            key: KEY,
            link_id: 1,
            require_signed: true,
        }),
    };
    let (mut srv, mut cli) = udp_pair(&strict, &signer).await;
    assert!(srv.is_signing());

    // Signed by the client: accepted and marked as verified.
    within(cli.send(RADIO, &rssi_msg())).await.unwrap();
    let f = next_frame(&mut srv).await;
    assert!(f.signed);
    assert_eq!(f.raw[2] & 1, 1, "IFLAG_SIGNED");
    assert_eq!(f.raw[f.raw.len() - 13], 1, "link id of the signature");

    // The server's reply is signed too and verifies at the client.
    within(srv.send(OWN, &detection_msg(true))).await.unwrap();
    assert!(next_frame(&mut cli).await.signed);

    // Unsigned from another socket: dropped as Unsigned, and it does not become the peer.
    let addr = srv.local_addr().unwrap();
    let peer_before = srv.peer_addr();
    let raw = raw_socket().await;
    within(raw.send_to(&link::to_frame(RADIO, &rssi_msg(), None), addr))
        .await
        .unwrap();
    assert_eq!(next_drop(&mut srv).await, DropReason::Unsigned);
    // MAVLink 1 cannot be signed: dropped too.
    let mut v1 = Vec::new();
    mavlink::write_v1_msg(
        &mut v1,
        RADIO,
        &apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::DEFAULT),
    )
    .unwrap();
    within(raw.send_to(&v1, addr)).await.unwrap();
    assert_eq!(next_drop(&mut srv).await, DropReason::Unsigned);
    assert_eq!(srv.peer_addr(), peer_before);

    // Wrong key: dropped.
    let wrong = Signing::new(&SigningOptions {
        key: [9; 32],
        link_id: 2,
        require_signed: true,
    });
    within(raw.send_to(&link::to_frame(RADIO, &rssi_msg(), Some(&wrong)), addr))
        .await
        .unwrap();
    assert_eq!(next_drop(&mut srv).await, DropReason::Unsigned);

    // A replayed signed frame: dropped.
    within(raw.send_to(&f.raw, addr)).await.unwrap();
    assert_eq!(next_drop(&mut srv).await, DropReason::Unsigned);

    // And the signed client still gets through afterwards.
    within(cli.send(RADIO, &rssi_msg())).await.unwrap();
    assert!(next_frame(&mut srv).await.signed);
}

#[tokio::test]
async fn signing_optional_accepts_unsigned_but_not_bad_signatures() {
    let lax = LinkOptions {
        signing: Some(SigningOptions {
            key: KEY,
            link_id: 0,
            require_signed: false,
        }),
    };
    let (mut srv, mut cli) = udp_pair(&lax, &LinkOptions::default()).await;
    within(cli.send(RADIO, &rssi_msg())).await.unwrap();
    assert!(!next_frame(&mut srv).await.signed);
    let wrong = Signing::new(&SigningOptions {
        key: [9; 32],
        link_id: 2,
        require_signed: false,
    });
    let raw = raw_socket().await;
    within(raw.send_to(
        &link::to_frame(RADIO, &rssi_msg(), Some(&wrong)),
        srv.local_addr().unwrap(),
    ))
    .await
    .unwrap();
    assert_eq!(next_drop(&mut srv).await, DropReason::Unsigned);
}

#[tokio::test]
async fn tcpout_stream_keeps_partial_frames_across_reads() {
    let (mut link, mut peer, addr) = tcpout_pair().await;
    assert_eq!(link.peer_addr(), Some(addr));

    let mut bytes = b"noise".to_vec();
    for m in [rssi_msg(), detection_msg(true), detection_msg(false)] {
        bytes.extend(link::to_frame(RADIO, &m, None));
    }
    // Dribble the bytes in small writes.
    let writer = tokio::spawn(async move {
        for chunk in bytes.chunks(7) {
            peer.write_all(chunk).await.unwrap();
            peer.flush().await.unwrap();
            tokio::time::sleep(Duration::from_millis(1)).await;
        }
        peer
    });
    assert_eq!(next_drop(&mut link).await, DropReason::Malformed);
    assert!(same(&next_frame(&mut link).await.msg, &rssi_msg()));
    assert!(same(&next_frame(&mut link).await.msg, &detection_msg(true)));
    assert!(same(
        &next_frame(&mut link).await.msg,
        &detection_msg(false)
    ));
    let peer = within(writer).await.unwrap();

    // Sending on the stream, then the peer closing it.
    let mut peer = peer;
    let hb = encode(&Command::Heartbeat { system_status: 4 }, AUTOPILOT);
    let n = within(link.send(OWN, &hb)).await.unwrap();
    let mut got = vec![0u8; n];
    within(peer.read_exact(&mut got)).await.unwrap();
    let back = link::deframe(&got, None);
    assert!(matches!(&back[..], [Received::Frame(f)] if same(&f.msg, &hb)));
    drop(peer);
    match within(link.recv()).await {
        Err(LinkError::Closed(name)) => assert!(name.starts_with("tcpout:")),
        other => panic!("{other:?}"),
    }
}

/// `recv` may be cancelled (by a `select!` or a timeout) while a frame is half read: the bytes
/// already taken from the socket stay in the link, and the next `recv` completes the frame.
#[tokio::test]
async fn recv_is_cancel_safe() {
    let (mut link, mut peer, _) = tcpout_pair().await;
    let frame = link::to_frame(RADIO, &rssi_msg(), None);
    let (head, tail) = frame.split_at(frame.len() / 2);
    peer.write_all(head).await.unwrap();
    peer.flush().await.unwrap();
    // The first half arrives and is read; the frame is incomplete, so recv waits and is then
    // cancelled by the timeout with those bytes inside the link.
    for _ in 0..3 {
        assert!(tokio::time::timeout(Duration::from_millis(50), link.recv())
            .await
            .is_err());
    }
    peer.write_all(tail).await.unwrap();
    peer.flush().await.unwrap();
    assert!(same(&next_frame(&mut link).await.msg, &rssi_msg()));
    // Nothing else was made of the halves (no malformed bytes counted, no second frame).
    assert!(tokio::time::timeout(Duration::from_millis(50), link.recv())
        .await
        .is_err());
}

#[tokio::test]
async fn a_missing_serial_device_is_a_clear_error() {
    let path = "/dev/radiovis-no-such-tty";
    let e = within(Link::open(
        &format!("serial:{path}:57600").parse().unwrap(),
        &LinkOptions::default(),
    ))
    .await
    .unwrap_err();
    assert!(matches!(e, LinkError::Io { .. }), "{e:?}");
    assert!(e.to_string().contains(path), "{e}");
}

#[test]
fn signing_keys_load_from_binary_or_hex_files() {
    let dir = std::env::temp_dir().join(format!("radiovis-keys-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bin = dir.join("key.bin");
    std::fs::write(&bin, KEY).unwrap();
    assert_eq!(link::load_key(&bin).unwrap(), KEY);
    let hex = dir.join("key.hex");
    let text: String = KEY.iter().map(|b| format!("{b:02x}")).collect();
    std::fs::write(&hex, format!("{text}\n")).unwrap();
    assert_eq!(link::load_key(&hex).unwrap(), KEY);
    let bad = dir.join("key.bad");
    std::fs::write(&bad, b"too short").unwrap();
    let e = link::load_key(&bad).unwrap_err().to_string();
    assert!(e.contains("32 raw bytes or 64 hexadecimal"), "{e}");
    assert!(e.contains("key.bad"), "{e}");
    let e = link::load_key(&dir.join("missing"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[derive(Default)]
struct Capture(Mutex<Vec<(Direction, Vec<u8>)>>);

impl RawSink for Capture {
    fn record(&self, direction: Direction, frame: &[u8]) {
        self.0.lock().unwrap().push((direction, frame.to_vec()));
    }
}

#[tokio::test]
async fn tlog_records_every_frame_in_and_out() {
    let dir = std::env::temp_dir().join(format!("radiovis-tlog-{}", std::process::id()));
    let path = dir.join("logs").join("flight.tlog");
    let tlog = Tlog::create(&path).unwrap();
    let capture = Arc::new(Capture::default());

    let opts = LinkOptions::default();
    let (mut srv, mut cli) = udp_pair(&opts, &opts).await;
    srv.set_raw_sink(Arc::new(tlog.clone()));
    cli.set_raw_sink(capture.clone());

    let before = radiovis::mavlink::tlog::now_us();
    let sent_in = [rssi_msg(), detection_msg(true)];
    for m in &sent_in {
        within(cli.send(RADIO, m)).await.unwrap();
    }
    // Garbage is not logged.
    let raw = raw_socket().await;
    within(raw.send_to(b"garbage", srv.local_addr().unwrap()))
        .await
        .unwrap();
    for _ in 0..2 {
        next_frame(&mut srv).await;
    }
    assert_eq!(next_drop(&mut srv).await, DropReason::Malformed);
    let est = encode(&Command::Estimate(report()), AUTOPILOT);
    within(srv.send(OWN, &est)).await.unwrap();
    next_frame(&mut cli).await;
    tlog.flush().unwrap();
    assert_eq!(tlog.frames(), 3);

    // pymavlink layout: 8-byte big-endian us timestamp, then the frame.
    let bytes = std::fs::read(&path).unwrap();
    let records = read_tlog(&bytes).unwrap();
    assert_eq!(records.len(), 3);
    let after = radiovis::mavlink::tlog::now_us();
    let expected = [sent_in[0].clone(), sent_in[1].clone(), est];
    for (rec, want) in records.iter().zip(&expected) {
        assert!((before..=after).contains(&rec.time_us));
        let mut reader = MavlinkReader::new(&rec.frame[..]);
        let (_, got) = reader.read_any_message::<Msg>().unwrap();
        assert!(same(&got, want), "{got:?}");
    }
    // The same bytes, read by hand: skip each timestamp and hand the rest to MavlinkReader.
    let mut pos = 0;
    let mut n = 0;
    while pos < bytes.len() {
        let ts = u64::from_be_bytes(bytes[pos..pos + 8].try_into().unwrap());
        assert!(ts >= before);
        let len = link::frame_len(&bytes[pos + 8..]).unwrap();
        let mut reader = MavlinkReader::new(&bytes[pos + 8..pos + 8 + len]);
        reader.read_any_message::<Msg>().unwrap();
        pos += 8 + len;
        n += 1;
    }
    assert_eq!(n, 3);

    // The client's sink saw its two frames out and the estimate in.
    let cap = capture.0.lock().unwrap();
    let dirs: Vec<Direction> = cap.iter().map(|(d, _)| *d).collect();
    assert_eq!(dirs, [Direction::Out, Direction::Out, Direction::In]);
    assert_eq!(cap[0].1, records[0].frame);
    assert_eq!(cap[2].1, records[2].frame);
    drop(cap);
    std::fs::remove_dir_all(&dir).unwrap();
}
