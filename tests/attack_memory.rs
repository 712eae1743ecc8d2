//! Memory under attack, over loopback: a running service is flooded, through the very
//! sockets its accepted autopilot and sensors use, with lies of every class the trust rules
//! exclude plus garbage, bad CRCs, truncated frames, MAVLink 1 and a huge datagram. It must
//! keep running and counting, and its resident memory must not grow by more than 1 MiB.
//!
//! One test in its own binary, so that no other test's allocations are measured with it.

mod common;

use common::*;
use radiovis::mavlink::{apm, DropReason, Msg};

/// Resident set size of this process, KiB (Linux).
fn rss_kib() -> u64 {
    let status = std::fs::read_to_string("/proc/self/status").expect("/proc/self/status");
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .expect("VmRSS")
}

/// A LOCAL_POSITION_NED `north_m` north, 10 m up.
fn position(t_ms: u32, north_m: f32) -> Msg {
    local_position_msg(t_ms, [north_m, 0.0, -10.0])
}

/// A disarmed copter's HEARTBEAT in LOITER.
fn heartbeat() -> Msg {
    copter_heartbeat(ardupilot::LOITER, false, apm::MavState::MAV_STATE_ACTIVE)
}

/// One round of lies and junk, `k` making stamps and values differ between rounds.
async fn attack_round(h: &Harness, k: u32) {
    let ap = &h.ap.peer;
    let sensors = &h.sensors.peer;
    // Another system's HEARTBEAT and position on the autopilot link.
    ap.send(42, 1, heartbeat()).await;
    ap.send(42, 1, position(k, 400.0)).await;
    // The autopilot's position on the sensors link, and an implausible one on its own link.
    sensors.send(1, 1, position(k, 400.0)).await;
    ap.send(1, 1, position(k, 1e20)).await;
    // A detection from the camera's ids on the autopilot link; a far-future and a stale one.
    ap.send(
        1,
        100,
        detection_msg(1_000 + u64::from(k), k, Some((0.1, 0.1))),
    )
    .await;
    sensors
        .send(
            1,
            100,
            detection_msg(3_600_000_000_000 + u64::from(k), k, Some((0.1, 0.1))),
        )
        .await;
    sensors
        .send(1, 100, detection_msg(1, 0, Some((0.1, 0.1))))
        .await;
    // Garbage, a bad CRC, a truncated frame, an empty datagram.
    let frame = ap.unsigned_frame(1, 1, &heartbeat());
    let mut bad_crc = frame.clone();
    let last = bad_crc.len() - 1;
    bad_crc[last] ^= 0xff;
    ap.send_raw(&[0x55; 64]).await;
    ap.send_raw(&bad_crc).await;
    ap.send_raw(&frame[..frame.len() / 2]).await;
    ap.send_raw(&[]).await;
    // A MAVLink 1 frame (0xFE) of garbage payload.
    ap.send_raw(&[0xfe, 9, 0, 42, 1, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 0, 0])
        .await;
}

/// Lies and junk frames in one [`attack_round`].
const LIES_PER_ROUND: u64 = 12;
/// Frames in the huge datagram.
const HUGE_FRAMES: u64 = 5000;
/// Lies sent in the measured attack: 3000 rounds and the huge datagram.
const SENT: u64 = 3000 * LIES_PER_ROUND + HUGE_FRAMES;

/// Every drop counted so far, of every reason.
fn counted(c: &radiovis::service::counters::CounterSnapshot) -> u64 {
    DropReason::ALL.iter().map(|r| c.dropped(*r)).sum()
}

/// Wait until the service has drained the attack: its count of rejected inputs (all drops but
/// the unused messages a flight sends anyway) stands still over three statuses (it publishes
/// one per camera frame, 10 Hz), at most 10 s.
async fn wait_drained(h: &mut Harness) {
    within(10.0, "the service drained the attack", async {
        let mut last = h.status().counters.rejected();
        loop {
            let now = h.next_statuses(2.0, 3).await.counters.rejected();
            if now == last {
                return;
            }
            last = now;
        }
    })
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_lies_and_junk_does_not_grow_memory() {
    let mut h = Harness::builder().start().await;
    h.wait_phase(5.0, radiovis::service::supervisor::Phase::Engaged)
        .await;
    // Warm up: every path allocates what it keeps once.
    for k in 0..1000 {
        attack_round(&h, k).await;
        if k % 5 == 0 {
            tokio::time::sleep(std::time::Duration::from_millis(1)).await;
        }
    }
    let huge: Vec<u8> = (0..5000)
        .flat_map(|_| h.ap.peer.unsigned_frame(42, 1, &heartbeat()))
        .collect();
    for chunk in huge.chunks(60_000) {
        h.ap.peer.send_raw(chunk).await;
    }
    wait_drained(&mut h).await;
    // The control: the same flight for as long without an attack (the fakes record every
    // frame the service sends, in this process).
    let t_attack = std::time::Instant::now();
    let before_kib = rss_kib();
    let counted_before = h.status().counters;
    for k in 1000..4000 {
        attack_round(&h, k).await;
        // Paced, so that the kernel's socket buffer (whose overflow no one can count) does
        // not overflow; the service's own full queue would be counted `core_busy`.
        if k % 5 == 0 {
            tokio::time::sleep(std::time::Duration::from_millis(1)).await;
        }
    }
    for chunk in huge.chunks(60_000) {
        h.ap.peer.send_raw(chunk).await;
    }
    wait_drained(&mut h).await;
    let after_kib = rss_kib();
    let attack_s = t_attack.elapsed().as_secs_f64();
    let quiet_kib = rss_kib();
    // The control is a stretch of time as long as the attack: nothing to wait for but time.
    tokio::time::sleep(std::time::Duration::from_secs_f64(attack_s)).await;
    let quiet_growth = rss_kib().saturating_sub(quiet_kib);
    let s = h.status();
    let (_, fin) = h.stop().await;

    assert_eq!(s.phase, radiovis::service::supervisor::Phase::Engaged);
    let counted_of = |r: DropReason| fin.counters.dropped(r) - counted_before.dropped(r);
    let growth = after_kib.saturating_sub(before_kib);
    eprintln!(
        "RSS {before_kib} -> {after_kib} KiB under 3000 rounds of 12 lies and a 5000-frame \
         datagram in {attack_s:.1} s; {quiet_growth} KiB in as long without; drops: {}",
        fin.counters.drops_line()
    );
    // Every rule fired, and nearly every lie was counted: those the gate would have judged
    // but that found the core's queue full are counted `core_busy`; a few may be lost in the
    // kernel's socket buffer, which no one can count.
    for r in [
        DropReason::UnknownSource,
        DropReason::WrongLink,
        DropReason::Implausible,
        DropReason::Malformed,
        DropReason::FutureTimestamp,
        DropReason::Reordered,
    ] {
        // (The link's rate limit, 4000 frames/s, takes a share of the accepted sources'
        // frames first: `rate_limited`.)
        assert!(counted_of(r) >= 1000, "{}: {}", r.name(), counted_of(r));
    }
    let total = counted(&fin.counters) - counted(&counted_before);
    assert!(
        total as f64 >= 0.99 * SENT as f64,
        "{total} of {SENT} counted"
    );
    assert!(
        growth < quiet_growth + 1024,
        "resident memory grew by {growth} KiB under attack, {quiet_growth} KiB without"
    );
}
