//! Reports: STATUSTEXT notices, the GCS map marker, and the published [`Status`].

use super::*;

/// ADSB_VEHICLE marker of the estimate on the GCS link: period, us.
pub(super) const MARKER_PERIOD_US: u64 = 1_000_000;

/// ICAO address of the marker (in the range of no real aircraft: 0xRV...).
pub(super) const MARKER_ICAO: u32 = 0x00_52_56_01;

impl Core {
    /// The MAP estimate as an ADSB_VEHICLE marker for the GCS map, at most once a second.
    pub(super) fn send_marker(&mut self, now: u64, map_ne_m: Vector2<f64>) {
        let Some((lat0, lon0, alt0)) = self.origin else {
            return;
        };
        if !self.cfg.service.gcs_target_marker || now < self.next_marker_us {
            return;
        }
        self.next_marker_us = now + MARKER_PERIOD_US;
        let (lat_deg, lon_deg) = geodesy::ned_to_lat_lon(lat0, lon0, map_ne_m.x, map_ne_m.y);
        self.send_gcs(Command::TargetMarker {
            icao: MARKER_ICAO,
            lat_deg,
            lon_deg,
            alt_amsl_m: alt0,
            callsign: "RVTARGET",
        });
    }

    pub(super) fn notice(&mut self, severity: u8, text: &str) {
        let cmd = Command::StatusText {
            severity,
            text: text.to_string(),
        };
        self.command_autopilot(cmd.clone());
        self.send_gcs(cmd);
    }

    pub(super) fn particle_sample(&self) -> Arc<[[f64; 2]]> {
        let (north, east) = self.tracker.filter().particles();
        let stride = north.len().div_ceil(STATUS_PARTICLES).max(1);
        north
            .iter()
            .zip(east)
            .step_by(stride)
            .map(|(&n, &e)| [n, e])
            .collect()
    }

    /// Mark the status as changed.
    pub(super) fn publish(&mut self) {
        self.status_dirty = true;
    }

    /// The latest state of the service.
    pub fn status(&self) -> Status {
        let last = self.tracker.last();
        let s = Status {
            phase: self.supervisor.phase(),
            frames: self.frames,
            rf_only_steps: self.rf_only_steps,
            map_ne_m: last.map(|o| [o.estimate.map_ne_m.x, o.estimate.map_ne_m.y]),
            mean_ne_m: last.map(|o| [o.estimate.mean_ne_m.x, o.estimate.mean_ne_m.y]),
            cov_m2: last.map(|o| {
                let c = &o.estimate.cov_m2;
                [c[(0, 0)], c[(0, 1)], c[(1, 1)]]
            }),
            last_frame_seq: self.last_frame_seq,
            first_detection_seq: self.tracker.first_detection_seq(),
            energy_used_m: self.tracker.energy().used_m(),
            reinitialisations: self.tracker.filter().stats().reinitialisations,
            rssi_fused: self.rssi_fused,
            particles_ne_m: self.particle_sample(),
            gimbal_control: self.gimbal.state,
            frames_before_search: self.frames_before_search,
            speed_limit_mps: self.speed_limit_mps,
            sensor_hold: self.data_hold_ned_m.is_some(),
            counters: self.counters.snapshot(),
        };
        s
    }
}
