//! Link trust on loopback: a `udpin` link keeps answering its first accepted peer under a flood
//! from another address, a `udpout` link ignores strangers, a datagram of thousands of frames
//! is cut at the per-datagram cap and the rest counted, the tlog holds no stranger's frame, and
//! `run` leaves no link task behind even with a TCP endpoint that never connects.
//!
//! Everything binds 127.0.0.1 with OS-chosen ports; every wait is bounded.

mod common;

use std::net::SocketAddr;

use common::{base_config, hdr, read, temp_path, within, Harness, TempPath};
use radiovis::mavlink::link::FRAMES_PER_DATAGRAM;
use radiovis::mavlink::{
    apm, deframe, radiovis as rv, read_tlog, to_frame, DropReason, Link, LinkOptions, Msg, Received,
};
use radiovis::service::{run_with_status, RunOptions};
use tokio::net::UdpSocket;
use tokio::sync::watch;

const AUTOPILOT_SYS: u8 = 1;
const STRANGER_SYS: u8 = 9;
/// The custom_mode of the flooder's HEARTBEATs that claim the autopilot's system.
const FLOOD_MODE: u32 = 0xDEAD;

fn heartbeat(custom_mode: u32) -> Msg {
    Msg::Std(apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
        custom_mode,
        mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
        autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
        base_mode: apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        system_status: apm::MavState::MAV_STATE_STANDBY,
        mavlink_version: 3,
    }))
}

/// The smallest MAVLink 2 frame (13 bytes): an all-zero RSSI truncated to one payload byte.
fn tiny_frame(sys: u8) -> Vec<u8> {
    let zero = rv::RADIOVIS_RSSI_DATA {
        time_usec: 0,
        rssi_dbm: 0.0,
        noise_dbm: 0.0,
        beacon_id: 0,
        receiver_id: 0,
    };
    to_frame(
        hdr(sys, 25),
        &Msg::Rv(rv::MavMessage::RADIOVIS_RSSI(zero)),
        None,
    )
}

async fn bind() -> UdpSocket {
    within(2.0, "bind", UdpSocket::bind("127.0.0.1:0"))
        .await
        .unwrap()
}

async fn send(sock: &UdpSocket, bytes: &[u8], to: SocketAddr) {
    within(1.0, "send_to", sock.send_to(bytes, to))
        .await
        .unwrap();
}

/// The next datagram on `sock` and its sender.
async fn next_datagram(sock: &UdpSocket, what: &str) -> (Vec<u8>, SocketAddr) {
    let mut buf = vec![0u8; 65_536];
    let (n, from) = within(3.0, what, sock.recv_from(&mut buf)).await.unwrap();
    buf.truncate(n);
    (buf, from)
}

async fn next(link: &mut Link) -> Received {
    within(2.0, "link.recv", link.recv()).await.unwrap()
}

/// A free UDP port on 127.0.0.1 (bound by the OS, then released for the service to bind).
fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .and_then(|s| s.local_addr())
        .map(|a| a.port())
        .unwrap()
}

/// A bare `udpin` link on an OS-chosen loopback port, with the default trust settings.
async fn open_udpin() -> Link {
    within(
        2.0,
        "open",
        Link::open(
            &"udpin:127.0.0.1:0".parse().unwrap(),
            &LinkOptions::default(),
        ),
    )
    .await
    .unwrap()
}

#[tokio::test]
async fn udpin_link_answers_only_its_first_accepted_peer() {
    let mut link = open_udpin().await;
    let at = link.local_addr().unwrap();
    let (first, stranger) = (bind().await, bind().await);
    send(&first, &to_frame(hdr(1, 1), &heartbeat(0), None), at).await;
    assert!(matches!(next(&mut link).await, Received::Frame(_)));
    assert_eq!(link.peer_addr(), first.local_addr().ok());
    // The stranger floods, claiming any system: every frame is an unknown peer.
    for sys in [AUTOPILOT_SYS, STRANGER_SYS] {
        let hbs = to_frame(hdr(sys, 1), &heartbeat(FLOOD_MODE), None).repeat(20);
        send(&stranger, &hbs, at).await;
    }
    for _ in 0..40 {
        assert_eq!(
            next(&mut link).await,
            Received::Dropped(DropReason::UnknownPeer)
        );
    }
    assert_eq!(link.peer_addr(), first.local_addr().ok());
    // Replies still go to the first peer.
    assert!(
        within(1.0, "send", link.send(hdr(1, 191), &heartbeat(0)))
            .await
            .unwrap()
            > 0
    );
    let (_, from) = next_datagram(&first, "the reply at the first peer").await;
    assert_eq!(Some(from), link.local_addr());
    let mut buf = [0u8; 64];
    assert!(
        stranger.try_recv_from(&mut buf).is_err(),
        "nothing for the stranger"
    );
}

#[tokio::test]
async fn udpout_link_ignores_a_stranger() {
    let target = bind().await;
    let endpoint = format!("udpout:{}", target.local_addr().unwrap());
    let mut link = within(
        2.0,
        "open",
        Link::open(&endpoint.parse().unwrap(), &LinkOptions::default()),
    )
    .await
    .unwrap();
    let local = link.local_addr().unwrap();
    assert!(local.ip().is_loopback(), "a loopback target: bound {local}");
    // A stranger's datagram (a valid frame, even from the autopilot's ids) is dropped unparsed.
    let stranger = bind().await;
    send(
        &stranger,
        &to_frame(hdr(1, 1), &heartbeat(FLOOD_MODE), None),
        local,
    )
    .await;
    send(&target, &to_frame(hdr(1, 1), &heartbeat(0), None), local).await;
    assert_eq!(
        next(&mut link).await,
        Received::Dropped(DropReason::UnknownPeer)
    );
    match next(&mut link).await {
        Received::Frame(f) => assert_eq!(f.peer, target.local_addr().ok()),
        other => panic!("{other:?}"),
    }
}

#[tokio::test]
async fn a_datagram_of_5000_frames_is_cut_at_the_cap() {
    let mut link = open_udpin().await;
    let at = link.local_addr().unwrap();
    let client = bind().await;
    let n = 5000;
    let bytes = tiny_frame(1).repeat(n);
    send(&client, &bytes, at).await;
    let (mut frames, mut limited) = (0, 0);
    for _ in 0..n {
        match next(&mut link).await {
            Received::Frame(_) => frames += 1,
            Received::Dropped(DropReason::RateLimited) => limited += 1,
            other => panic!("{other:?}"),
        }
    }
    assert_eq!(frames, FRAMES_PER_DATAGRAM);
    assert_eq!(limited, n - FRAMES_PER_DATAGRAM);
    // The next datagram is read normally.
    send(&client, &tiny_frame(1), at).await;
    assert!(matches!(next(&mut link).await, Received::Frame(_)));
}

/// The service on a `udpin` autopilot link: a flood of HEARTBEATs from another address neither
/// takes the link's replies nor reaches the core or the tlog; every flood frame is counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn service_udpin_keeps_its_autopilot_under_a_flood_and_logs_none_of_it() {
    let dir = TempPath(temp_path("link-trust"));
    let path = dir.0.join("flood.tlog");
    let port = free_udp_port();
    let service: SocketAddr = ([127, 0, 0, 1], port).into();
    let mut run = Harness::builder()
        .config(|c| {
            c.links.autopilot = format!("udpin:{service}").parse().unwrap();
            c.links.sensors = None;
            c.links.gcs = None;
            // A long link timeout (the peer lock holds through the test); a status every tick.
            c.autopilot.link_timeout_s = 10.0;
            c.service.status_period_s = 0.02;
        })
        .tlog(path.clone())
        .start_service();

    // The autopilot says HEARTBEAT until the service answers (the link binds in its task).
    let autopilot = bind().await;
    let hb = to_frame(hdr(AUTOPILOT_SYS, 1), &heartbeat(0), None);
    let mut buf = vec![0u8; 65_536];
    within(5.0, "the service answers the autopilot", async {
        loop {
            send(&autopilot, &hb, service).await;
            let recv = autopilot.recv_from(&mut buf);
            if let Ok(Ok((_, from))) =
                tokio::time::timeout(std::time::Duration::from_millis(50), recv).await
            {
                assert_eq!(from, service);
                return;
            }
        }
    })
    .await;

    // The flood: 100 datagrams of 10 HEARTBEATs, claiming system 9 and the autopilot's own.
    let flooder = bind().await;
    let mut flood = Vec::new();
    for i in 0..10 {
        let sys = if i % 2 == 0 {
            STRANGER_SYS
        } else {
            AUTOPILOT_SYS
        };
        flood.extend(to_frame(hdr(sys, 1), &heartbeat(FLOOD_MODE), None));
    }
    for _ in 0..100 {
        send(&flooder, &flood, service).await;
    }
    // From the locked peer itself, a frame of another system: an unknown source.
    let foreign = to_frame(hdr(STRANGER_SYS, 1), &heartbeat(0), None);
    for _ in 0..5 {
        send(&autopilot, &foreign, service).await;
    }
    let counted = run
        .wait_status(5.0, "the flood counted", |s| {
            s.counters.dropped(DropReason::UnknownPeer) >= 1000
                && s.counters.dropped(DropReason::UnknownSource) >= 5
        })
        .await
        .counters;
    assert_eq!(counted.dropped(DropReason::UnknownPeer), 1000);
    assert_eq!(counted.dropped(DropReason::UnknownSource), 5);

    // The service keeps sending to the autopilot (its 1 Hz HEARTBEAT at least), never to the
    // flooder.
    let (_, from) = next_datagram(&autopilot, "a frame after the flood").await;
    assert_eq!(from, service);
    let mut small = [0u8; 64];
    assert!(
        flooder.try_recv_from(&mut small).is_err(),
        "the flooder got a frame"
    );

    let (_, fin) = run.stop().await;
    assert_eq!(fin.counters.dropped(DropReason::UnknownPeer), 1000);
    assert_eq!(fin.counters.dropped(DropReason::UnknownSource), 5);

    // The tlog: the autopilot's frames and the service's, nothing of the flood.
    let records = read_tlog(&read(&path)).expect("tlog reads back");
    let mut incoming = 0u64;
    for r in &records {
        let got = deframe(&r.frame, None);
        let [Received::Frame(f)] = &got[..] else {
            panic!("record does not parse: {got:?}")
        };
        assert_ne!(f.header.system_id, u32::from(STRANGER_SYS), "{f:?}");
        if let Msg::Std(apm::MavMessage::HEARTBEAT(d)) = &f.msg {
            assert_ne!(d.custom_mode, FLOOD_MODE, "a flood frame in the tlog");
        }
        if (f.header.system_id, f.header.component_id) == (AUTOPILOT_SYS.into(), 1) {
            incoming += 1;
        }
    }
    assert!(incoming >= 1);
    assert_eq!(
        incoming, fin.counters.frames_in,
        "tlog records in vs frames_in"
    );
}

/// A `tcpout` link to a port nobody listens on retries opening forever; stopping the service
/// ends it at once, and `run` returns with no link task left on the runtime.
#[tokio::test(flavor = "current_thread")]
async fn shutdown_ends_a_link_that_never_connects() {
    let closed = std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .unwrap();
    let mut cfg = base_config();
    cfg.links.autopilot = format!("tcpout:127.0.0.1:{closed}").parse().unwrap();
    cfg.links.sensors = None;
    cfg.links.gcs = None;
    cfg.validate("link trust test").unwrap();
    let metrics = tokio::runtime::Handle::current().metrics();
    let before = metrics.num_alive_tasks();
    let (status_tx, mut status) = watch::channel(common::initial_status());
    let started = std::time::Instant::now();
    // Stop once the core has published its first status (the links are started by then).
    let stop = async move {
        let _ = status.changed().await;
    };
    let fin = within(
        1.5,
        "run returns before the 2 s abort fallback",
        run_with_status(cfg, RunOptions::default(), stop, status_tx),
    )
    .await
    .expect("service run");
    assert!(started.elapsed().as_secs_f64() < 1.5);
    assert_eq!(fin.counters.frames_in, 0);
    assert_eq!(
        metrics.num_alive_tasks(),
        before,
        "a link task outlived run"
    );
}
