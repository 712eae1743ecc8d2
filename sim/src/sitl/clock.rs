//! The simulation clock: real (tokio) time since start times a speed-up factor.

use std::time::Duration;

use tokio::time::Instant;

/// Simulation time = real time since `start` x `speedup`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SimClock {
    /// Real time at simulation time 0.
    pub start: Instant,
    /// Simulation seconds per real second (> 0).
    pub speedup: f64,
}

impl SimClock {
    /// A clock starting now.
    pub fn start_now(speedup: f64) -> Self {
        Self {
            start: Instant::now(),
            speedup,
        }
    }

    /// Simulation time now, microseconds.
    pub fn now_us(&self) -> u64 {
        self.sim_us_at(Instant::now())
    }

    /// Simulation time at real instant `at`, microseconds (0 before the start).
    pub fn sim_us_at(&self, at: Instant) -> u64 {
        let real = at.saturating_duration_since(self.start);
        (real.as_secs_f64() * self.speedup * 1e6) as u64
    }

    /// The real duration of `sim_us` microseconds of simulation time.
    pub fn real_duration(&self, sim_us: u64) -> Duration {
        Duration::from_secs_f64(sim_us as f64 * 1e-6 / self.speedup)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sim_time_is_real_time_times_speedup() {
        let c = SimClock {
            start: Instant::now(),
            speedup: 4.0,
        };
        assert_eq!(c.sim_us_at(c.start), 0);
        assert_eq!(c.sim_us_at(c.start + Duration::from_millis(250)), 1_000_000);
        assert_eq!(c.real_duration(2_000_000), Duration::from_millis(500));
    }
}
