//! Uncertainty for success rates: the Wilson score interval of k successes
//! in n episodes, and a paired bootstrap for the difference of two
//! representations' success over the episodes they share (same policy seed,
//! demo count, view, condition and start seed).

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// z for a two-sided 95% interval.
pub const Z95: f64 = 1.959963984540054;

/// The 95% Wilson score interval (lo, hi) of k successes in n trials; (0, 1) for n = 0.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (k, n, z2) = (k as f64, n as f64, Z95 * Z95);
    let p = k / n;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// k/n with its rate and 95% Wilson interval, in percent: `12/50 (24.0%, 14.3–37.4)`.
pub fn format_rate(k: usize, n: usize) -> String {
    let (lo, hi) = wilson(k, n);
    format!("{k}/{n} ({:.1}%, {:.1}–{:.1})", 100.0 * k as f64 / n.max(1) as f64, 100.0 * lo, 100.0 * hi)
}

/// A paired comparison: mean difference a - b of success and its 95% bootstrap interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Paired {
    pub diff: f64,
    pub lo: f64,
    pub hi: f64,
    /// Paired episodes behind it.
    pub pairs: usize,
}

impl Paired {
    /// The interval excludes zero.
    pub fn separates(&self) -> bool {
        self.lo > 0.0 || self.hi < 0.0
    }
}

/// Paired bootstrap of mean(a) - mean(b) over outcome pairs grouped by
/// policy seed: each resample draws seeds with replacement, then pairs with
/// replacement within each drawn seed, so both the seed-to-seed and the
/// episode-to-episode variation enter. `groups` maps a seed to its (a, b)
/// outcome pairs. Deterministic (fixed generator seed).
pub fn paired_bootstrap(groups: &BTreeMap<u64, Vec<(bool, bool)>>, resamples: usize) -> Option<Paired> {
    let groups: Vec<&Vec<(bool, bool)>> = groups.values().filter(|g| !g.is_empty()).collect();
    let pairs: usize = groups.iter().map(|g| g.len()).sum();
    if pairs == 0 {
        return None;
    }
    let diff_of = |pairs: &mut dyn Iterator<Item = (bool, bool)>| {
        let (mut sum, mut n) = (0.0, 0usize);
        for (a, b) in pairs {
            sum += a as u8 as f64 - b as u8 as f64;
            n += 1;
        }
        sum / n.max(1) as f64
    };
    let diff = diff_of(&mut groups.iter().flat_map(|g| g.iter().copied()));
    let mut rng = ChaCha8Rng::seed_from_u64(0x626f_6f74);
    let mut samples: Vec<f64> = (0..resamples)
        .map(|_| {
            let mut drawn = Vec::with_capacity(pairs);
            for _ in 0..groups.len() {
                let g = groups[rng.gen_range(0..groups.len())];
                drawn.extend((0..g.len()).map(|_| g[rng.gen_range(0..g.len())]));
            }
            diff_of(&mut drawn.into_iter())
        })
        .collect();
    samples.sort_by(f64::total_cmp);
    let at = |q: f64| samples[((q * (samples.len() - 1) as f64).round() as usize).min(samples.len() - 1)];
    Some(Paired { diff, lo: at(0.025), hi: at(0.975), pairs })
}
