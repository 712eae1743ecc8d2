//! Counters of dropped inputs per reason, shared by the link tasks and the core.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use crate::mavlink::types::DropReason;

/// Drop counters, cheap to clone and share.
#[derive(Debug, Clone, Default)]
pub struct Counters {
    inner: Arc<Inner>,
}

#[derive(Debug, Default)]
struct Inner {
    dropped: [AtomicU64; DropReason::ALL.len()],
    frames_in: AtomicU64,
    frames_out: AtomicU64,
    send_failures: AtomicU64,
    ignored_nonfinite: AtomicU64,
}

/// A copy of the counters at one moment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct CounterSnapshot {
    /// Drops per reason, in the order of [`DropReason::ALL`].
    pub dropped: [u64; DropReason::ALL.len()],
    /// Frames received (parsed).
    pub frames_in: u64,
    /// Frames sent.
    pub frames_out: u64,
    /// Frames that could not be sent (queue full or socket error).
    pub send_failures: u64,
    /// Accepted messages with a NaN or infinity in a field the service ignores (not dropped:
    /// autopilots send NaN for unknown values, e.g. gimbal angular velocities).
    pub ignored_nonfinite: u64,
}

impl CounterSnapshot {
    /// Drops for one reason.
    pub fn dropped(&self, reason: DropReason) -> u64 {
        self.dropped[reason as usize]
    }

    /// All drops except unused messages.
    pub fn rejected(&self) -> u64 {
        DropReason::ALL
            .iter()
            .filter(|r| **r != DropReason::Unused)
            .map(|r| self.dropped(*r))
            .sum()
    }

    /// `reason=count` pairs of non-zero drop counts.
    pub fn drops_line(&self) -> String {
        let parts: Vec<String> = DropReason::ALL
            .iter()
            .filter(|r| self.dropped(**r) > 0)
            .map(|r| format!("{}={}", r.name(), self.dropped(*r)))
            .collect();
        if parts.is_empty() {
            "none".into()
        } else {
            parts.join(" ")
        }
    }
}

impl Counters {
    /// Count a drop.
    pub fn drop(&self, reason: DropReason) {
        self.inner.dropped[reason as usize].fetch_add(1, Ordering::Relaxed);
    }

    /// Count a received frame.
    pub fn frame_in(&self) {
        self.inner.frames_in.fetch_add(1, Ordering::Relaxed);
    }

    /// Count a sent frame.
    pub fn frame_out(&self) {
        self.inner.frames_out.fetch_add(1, Ordering::Relaxed);
    }

    /// Count a frame that could not be sent.
    pub fn send_failure(&self) {
        self.inner.send_failures.fetch_add(1, Ordering::Relaxed);
    }

    /// Count an accepted message with a non-finite value in a field the service ignores.
    pub fn ignored_nonfinite(&self) {
        self.inner.ignored_nonfinite.fetch_add(1, Ordering::Relaxed);
    }

    /// The current values.
    pub fn snapshot(&self) -> CounterSnapshot {
        let mut dropped = [0; DropReason::ALL.len()];
        for (d, a) in dropped.iter_mut().zip(&self.inner.dropped) {
            *d = a.load(Ordering::Relaxed);
        }
        CounterSnapshot {
            dropped,
            frames_in: self.inner.frames_in.load(Ordering::Relaxed),
            frames_out: self.inner.frames_out.load(Ordering::Relaxed),
            send_failures: self.inner.send_failures.load(Ordering::Relaxed),
            ignored_nonfinite: self.inner.ignored_nonfinite.load(Ordering::Relaxed),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_snapshots() {
        let c = Counters::default();
        let shared = c.clone();
        c.drop(DropReason::CoreBusy);
        shared.drop(DropReason::CoreBusy);
        c.drop(DropReason::Unused);
        c.ignored_nonfinite();
        c.frame_in();
        let s = c.snapshot();
        assert_eq!(s.dropped(DropReason::CoreBusy), 2);
        assert_eq!(s.rejected(), 2, "Unused is not a rejection");
        assert_eq!(s.ignored_nonfinite, 1);
        assert_eq!(s.frames_in, 1);
        assert_eq!(s.drops_line(), "unused=1 core_busy=2");
        assert_eq!(CounterSnapshot::default().drops_line(), "none");
    }
}
