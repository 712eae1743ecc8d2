//! Energy model (the paper's eq. energy_model, residual_energy): the energy spent in a frame is
//! the planar distance flown, `Delta E_t = d(c_{t+1}, c_t)`, and `E_t = E_tot - sum Delta E`.

use serde::{Deserialize, Serialize};

/// Remaining-energy bookkeeping. `total_m = inf` means no limit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EnergyBudget {
    total_m: f64,
    used_m: f64,
}

impl EnergyBudget {
    /// A budget of `total_m` metres of flight (`f64::INFINITY` for no limit).
    pub fn new(total_m: f64) -> Self {
        Self {
            total_m: total_m.max(0.0),
            used_m: 0.0,
        }
    }

    /// No limit.
    pub fn unlimited() -> Self {
        Self::new(f64::INFINITY)
    }

    /// Whether a limit is set.
    pub fn is_limited(&self) -> bool {
        self.total_m.is_finite()
    }

    /// Total budget `E_tot`, metres.
    pub fn total_m(&self) -> f64 {
        self.total_m
    }

    /// Energy used so far, metres.
    pub fn used_m(&self) -> f64 {
        self.used_m
    }

    /// Residual energy `E_t`, metres (never negative).
    pub fn residual_m(&self) -> f64 {
        (self.total_m - self.used_m).max(0.0)
    }

    /// Whether the budget is spent (`E_t = 0`, to within a nanometre of rounding).
    pub fn is_exhausted(&self) -> bool {
        self.residual_m() <= 1e-9
    }

    /// Record a planar displacement of `distance_m` metres.
    pub fn spend(&mut self, distance_m: f64) {
        if distance_m.is_finite() && distance_m > 0.0 {
            self.used_m += distance_m;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn residual_by_hand() {
        let mut e = EnergyBudget::new(300.0);
        e.spend(120.5);
        e.spend(f64::NAN);
        e.spend(-3.0);
        assert_eq!(e.used_m(), 120.5);
        assert_eq!(e.residual_m(), 179.5);
        e.spend(179.5);
        assert!(e.is_exhausted());
        e.spend(1.0);
        assert_eq!(e.residual_m(), 0.0);
        assert!(!EnergyBudget::unlimited().is_exhausted());
        assert!(!EnergyBudget::unlimited().is_limited());
    }
}
