//! Systematic resampling.

use rand::Rng;

/// Systematic resampling: one uniform offset `u0 ~ U[0, 1/N)` and the points
/// `u0 + k/N`, k = 0..N, mapped through the cumulative weights. Writes the N chosen source
/// indices, in increasing order, to `out`. `weights` must be normalised (sum 1) and non-empty.
pub fn systematic_resample<R: Rng + ?Sized>(weights: &[f64], rng: &mut R, out: &mut Vec<usize>) {
    let n = weights.len();
    out.clear();
    if n == 0 {
        return;
    }
    let step = 1.0 / n as f64;
    let mut u = rng.random::<f64>() * step;
    let mut cumulative = weights[0];
    let mut i = 0;
    for _ in 0..n {
        while u > cumulative && i + 1 < n {
            i += 1;
            cumulative += weights[i];
        }
        out.push(i);
        u += step;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn copies_by_hand() {
        // Weights 0.5, 0.25, 0.25 with N = 4: the points u0 + k/4 give 2, 1, 1 copies for any
        // u0 in [0, 1/4).
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut out = Vec::new();
        for _ in 0..100 {
            systematic_resample(&[0.5, 0.25, 0.0, 0.25], &mut rng, &mut out);
            assert_eq!(out, vec![0, 0, 1, 3]);
        }
    }
}
