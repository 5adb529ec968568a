//! Uncertainty for success rates, respecting how the episodes were drawn.
//!
//! The evaluation is nested: a report row pools pretraining runs; each run
//! is evaluated with policy seeds; each policy is tested on start seeds, and
//! a start's episodes under every shift, view and demo count are one draw
//! (the same start seed, so they are not independent). So:
//! - a rate from one run, one policy seed and one condition, each start
//!   once, gets the Wilson score interval of its k/n;
//! - any pooled rate gets the Wilson interval at its *effective* number of
//!   episodes: p(1-p) over the variance that a cluster bootstrap measures,
//!   resampling pretraining runs, then policy seeds within each, then starts
//!   within each (with all their episodes). 20 starts copied over 7 shifts
//!   are worth 20 episodes and get the interval of the 20, not one as narrow
//!   as 140 independent episodes would give. (Wilson at the effective size,
//!   not the bootstrap's own percentiles: those are too narrow for rates near
//!   0 or 1 on tens of starts, 85–100% for 19/20 where Wilson says 76–99%.)
//! - a difference of two rows is paired on starts: each resample draws each
//!   row's runs on its own (they are different pretraining runs), then policy
//!   seeds and starts once for both.

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// z for a two-sided 95% interval.
pub const Z95: f64 = 1.959963984540054;

/// Bootstrap resamples behind every interval.
pub const RESAMPLES: usize = 2000;

/// The 95% Wilson score interval (lo, hi) of k successes in n trials; (0, 1) for n = 0.
pub fn wilson(k: usize, n: usize) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    wilson_rate(k as f64 / n as f64, n as f64)
}

/// Episodes in the evaluation's nesting: pretraining run -> policy seed ->
/// start seed -> that start's outcomes (every condition the selection keeps).
pub type Nested = BTreeMap<u64, BTreeMap<u64, BTreeMap<u64, Vec<bool>>>>;

/// How an interval was computed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    /// One run, one policy seed, each start once: the Wilson interval of k/n.
    Wilson,
    /// Wilson at the effective number of episodes measured by resampling runs, then policy seeds, then starts.
    ClusterBootstrap,
}

/// A success rate and what it counts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rate {
    pub k: usize,
    pub n: usize,
    pub lo: f64,
    pub hi: f64,
    /// Distinct start seeds behind it (the most any (run, policy seed) has).
    pub starts: usize,
    pub seeds: usize,
    pub runs: usize,
    pub method: Method,
}

impl Rate {
    pub fn rate(&self) -> f64 {
        self.k as f64 / self.n.max(1) as f64
    }

    /// `82/140 from 20 starts × 3 runs (58.6%, 45.0–70.7)`: counts first, then what they are drawn from.
    pub fn format(&self) -> String {
        format!("{}/{} from {} ({:.1}%, {:.1}–{:.1})", self.k, self.n, self.drawn_from(), 100.0 * self.rate(), 100.0 * self.lo, 100.0 * self.hi)
    }

    /// `20 starts × 3 runs`: the independent draws behind the count.
    pub fn drawn_from(&self) -> String {
        let mut s = format!("{} starts", self.starts);
        if self.seeds > 1 {
            s.push_str(&format!(" × {} policy seeds", self.seeds));
        }
        if self.runs > 1 {
            s.push_str(&format!(" × {} runs", self.runs));
        }
        s
    }
}

fn totals(nested: &Nested) -> (usize, usize) {
    nested.values().flat_map(|s| s.values()).flat_map(|t| t.values()).fold((0, 0), |(k, n), o| (k + o.iter().filter(|x| **x).count(), n + o.len()))
}

/// The rate of `nested` with its 95% interval (Wilson or cluster bootstrap, see the module doc); None without episodes.
pub fn rate(nested: &Nested) -> Option<Rate> {
    let (k, n) = totals(nested);
    if n == 0 {
        return None;
    }
    let runs = nested.values().filter(|s| s.values().any(|t| !t.is_empty())).count();
    let seeds = nested.values().map(|s| s.values().filter(|t| !t.is_empty()).count()).max().unwrap_or(0);
    let starts = nested.values().flat_map(|s| s.values()).map(|t| t.len()).max().unwrap_or(0);
    let single = runs == 1 && seeds == 1 && nested.values().flat_map(|s| s.values()).flat_map(|t| t.values()).all(|o| o.len() == 1);
    let (lo, hi, method) = if single {
        let (lo, hi) = wilson(k, n);
        (lo, hi, Method::Wilson)
    } else {
        let clusters = nested.values().flat_map(|s| s.values()).map(|t| t.values().filter(|o| !o.is_empty()).count()).sum::<usize>();
        let (lo, hi) = wilson_rate(k as f64 / n as f64, effective_episodes(&bootstrap_rates(nested, RESAMPLES), k, n, clusters));
        (lo, hi, Method::ClusterBootstrap)
    };
    Some(Rate { k, n, lo, hi, starts, seeds, runs, method })
}

/// The Wilson interval of rate `p` over `n` (possibly fractional) independent trials.
pub fn wilson_rate(p: f64, n: f64) -> (f64, f64) {
    let z2 = Z95 * Z95;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = Z95 / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// How many independent episodes the pooled episodes are worth: p(1-p) over
/// the cluster bootstrap's variance of the rate (n over the design effect),
/// between 1 and n. A rate of 0 or 1 has no variance to measure, and counts
/// as its independent clusters (distinct run, policy seed and start).
pub fn effective_episodes(samples: &[f64], k: usize, n: usize, clusters: usize) -> f64 {
    let p = k as f64 / n as f64;
    let mean = samples.iter().sum::<f64>() / samples.len().max(1) as f64;
    let var = samples.iter().map(|s| (s - mean).powi(2)).sum::<f64>() / samples.len().max(1) as f64;
    let n_eff = if k == 0 || k == n || var <= 0.0 { clusters as f64 } else { p * (1.0 - p) / var };
    n_eff.clamp(1.0, n as f64)
}

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(0x626f_6f74)
}

fn draw<'a, T>(rng: &mut ChaCha8Rng, items: &'a [T]) -> &'a T {
    &items[rng.gen_range(0..items.len())]
}

/// The cluster bootstrap's resampled rates: runs, then policy seeds within each drawn run, then starts within each drawn seed. Deterministic.
pub fn bootstrap_rates(nested: &Nested, resamples: usize) -> Vec<f64> {
    let runs: Vec<Vec<Vec<&Vec<bool>>>> = nested
        .values()
        .map(|seeds| seeds.values().map(|starts| starts.values().filter(|o| !o.is_empty()).collect::<Vec<_>>()).filter(|s| !s.is_empty()).collect::<Vec<_>>())
        .filter(|r| !r.is_empty())
        .collect();
    if runs.is_empty() {
        return Vec::new();
    }
    let mut rng = rng();
    (0..resamples)
        .map(|_| {
            let (mut k, mut n) = (0usize, 0usize);
            for _ in 0..runs.len() {
                let run = draw(&mut rng, &runs);
                for _ in 0..run.len() {
                    let seed = draw(&mut rng, run);
                    for _ in 0..seed.len() {
                        let outcomes = draw(&mut rng, seed);
                        k += outcomes.iter().filter(|x| **x).count();
                        n += outcomes.len();
                    }
                }
            }
            k as f64 / n.max(1) as f64
        })
        .collect()
}

/// The 2.5% and 97.5% points of bootstrap samples (paired differences).
fn percentile_interval(mut samples: Vec<f64>) -> (f64, f64) {
    if samples.is_empty() {
        return (0.0, 1.0);
    }
    samples.sort_by(f64::total_cmp);
    let at = |q: f64| samples[((q * (samples.len() - 1) as f64).round() as usize).min(samples.len() - 1)];
    (at(0.025), at(0.975))
}

/// A paired comparison: mean difference a - b of success and its 95% bootstrap interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Paired {
    pub diff: f64,
    pub lo: f64,
    pub hi: f64,
    /// Distinct starts both rows ran (the most any policy seed has), policy seeds, and each row's pretraining runs.
    pub starts: usize,
    pub seeds: usize,
    pub runs: (usize, usize),
}

impl Paired {
    /// The interval excludes zero.
    pub fn separates(&self) -> bool {
        self.lo > 0.0 || self.hi < 0.0
    }

    /// `+13.6 points (95% CI +4.3 to +22.9; 20 paired starts, 3 vs 3 runs)`.
    pub fn format(&self) -> String {
        let seeds = if self.seeds > 1 { format!(" × {} policy seeds", self.seeds) } else { String::new() };
        format!("{:+.1} points (95% CI {:+.1} to {:+.1}; {} paired starts{seeds}, {} vs {} runs)", 100.0 * self.diff, 100.0 * self.lo, 100.0 * self.hi, self.starts, self.runs.0, self.runs.1)
    }
}

/// For each policy seed both rows have, the starts every run of both has.
fn shared_starts(a: &Nested, b: &Nested) -> BTreeMap<u64, Vec<u64>> {
    let all: Vec<&BTreeMap<u64, BTreeMap<u64, Vec<bool>>>> = a.values().chain(b.values()).collect();
    let mut shared = BTreeMap::new();
    let Some(first) = all.first() else { return shared };
    for (seed, starts) in first.iter() {
        let common: Vec<u64> = starts.keys().copied().filter(|t| all.iter().all(|run| run.get(seed).and_then(|s| s.get(t)).is_some_and(|o| !o.is_empty()))).collect();
        if !common.is_empty() {
            shared.insert(*seed, common);
        }
    }
    shared
}

/// Sum of successes and episodes of `runs` over the drawn (seed, start) pairs.
fn tally(runs: &[&BTreeMap<u64, BTreeMap<u64, Vec<bool>>>], drawn: &[(u64, u64)]) -> f64 {
    let (mut k, mut n) = (0usize, 0usize);
    for run in runs {
        for (seed, start) in drawn {
            let o = &run[seed][start];
            k += o.iter().filter(|x| **x).count();
            n += o.len();
        }
    }
    k as f64 / n.max(1) as f64
}

/// Paired bootstrap of rate(a) - rate(b) over the starts both ran: each
/// resample draws a's runs and b's runs (each with replacement, on their
/// own), then policy seeds, then starts within each drawn seed, the same
/// (seed, start) draws for both rows. Deterministic. None when they share no start.
pub fn paired_bootstrap(a: &Nested, b: &Nested, resamples: usize) -> Option<Paired> {
    let shared = shared_starts(a, b);
    if shared.is_empty() {
        return None;
    }
    let (runs_a, runs_b): (Vec<_>, Vec<_>) = (a.values().collect(), b.values().collect());
    let all_pairs: Vec<(u64, u64)> = shared.iter().flat_map(|(s, ts)| ts.iter().map(move |t| (*s, *t))).collect();
    let diff = tally(&runs_a, &all_pairs) - tally(&runs_b, &all_pairs);
    let seeds: Vec<(&u64, &Vec<u64>)> = shared.iter().collect();
    let mut rng = rng();
    let samples: Vec<f64> = (0..resamples)
        .map(|_| {
            let ra: Vec<_> = (0..runs_a.len()).map(|_| *draw(&mut rng, &runs_a)).collect();
            let rb: Vec<_> = (0..runs_b.len()).map(|_| *draw(&mut rng, &runs_b)).collect();
            let mut drawn = Vec::with_capacity(all_pairs.len());
            for _ in 0..seeds.len() {
                let (seed, starts) = *draw(&mut rng, &seeds);
                drawn.extend((0..starts.len()).map(|_| (*seed, *draw(&mut rng, starts))));
            }
            tally(&ra, &drawn) - tally(&rb, &drawn)
        })
        .collect();
    let (lo, hi) = percentile_interval(samples);
    let starts = shared.values().map(|t| t.len()).max().unwrap_or(0);
    Some(Paired { diff, lo, hi, starts, seeds: shared.len(), runs: (runs_a.len(), runs_b.len()) })
}

/// Pearson's r of two equally long series; None when either is constant or shorter than 2.
pub fn pearson(xs: &[f64], ys: &[f64]) -> Option<f64> {
    let n = xs.len().min(ys.len());
    if n < 2 {
        return None;
    }
    let mean = |v: &[f64]| v[..n].iter().sum::<f64>() / n as f64;
    let (mx, my) = (mean(xs), mean(ys));
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in xs.iter().zip(ys).take(n) {
        sxy += (x - mx) * (y - my);
        sxx += (x - mx).powi(2);
        syy += (y - my).powi(2);
    }
    (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

/// Ranks from 1, ties given their mean rank.
fn ranks(v: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..v.len()).collect();
    order.sort_by(|&a, &b| v[a].total_cmp(&v[b]));
    let mut ranks = vec![0.0; v.len()];
    let mut i = 0;
    while i < order.len() {
        let j = (i..order.len()).take_while(|&j| v[order[j]] == v[order[i]]).last().unwrap_or(i);
        let mean_rank = (i + j) as f64 / 2.0 + 1.0;
        order[i..=j].iter().for_each(|&k| ranks[k] = mean_rank);
        i = j + 1;
    }
    ranks
}

/// Spearman's rank correlation (Pearson's r of the ranks, ties at their mean rank).
pub fn spearman(xs: &[f64], ys: &[f64]) -> Option<f64> {
    pearson(&ranks(xs), &ranks(ys))
}

/// A statistic of paired points and its 95% percentile bootstrap interval
/// over the points (resampled with replacement; resamples where the
/// statistic is undefined, e.g. all points equal, are left out).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct PointStatistic {
    pub value: f64,
    pub low: f64,
    pub high: f64,
    pub points: usize,
}

/// `statistic` of (xs, ys) with its bootstrap interval over points; None when it is undefined on the points themselves.
pub fn bootstrap_points(xs: &[f64], ys: &[f64], statistic: fn(&[f64], &[f64]) -> Option<f64>) -> Option<PointStatistic> {
    let value = statistic(xs, ys)?;
    let n = xs.len().min(ys.len());
    let mut rng = rng();
    let samples: Vec<f64> = (0..RESAMPLES)
        .filter_map(|_| {
            let drawn: Vec<usize> = (0..n).map(|_| rng.gen_range(0..n)).collect();
            let (x, y): (Vec<f64>, Vec<f64>) = drawn.iter().map(|&i| (xs[i], ys[i])).unzip();
            statistic(&x, &y)
        })
        .collect();
    let (low, high) = percentile_interval(samples);
    Some(PointStatistic { value, low, high, points: n })
}

/// R² of the least-squares line of ys on xs (Pearson's r squared).
pub fn r_squared(xs: &[f64], ys: &[f64]) -> Option<f64> {
    pearson(xs, ys).map(|r| r * r)
}

#[cfg(test)]
mod tests {
    use super::wilson;

    #[test]
    fn wilson_matches_published_intervals() {
        // Wilson 95% intervals from the closed form, as statsmodels' proportion_confint(method="wilson") gives them.
        let close = |(lo, hi): (f64, f64), (a, b): (f64, f64)| (lo - a).abs() < 5e-5 && (hi - b).abs() < 5e-5;
        assert!(close(wilson(19, 20), (0.763_88, 0.991_11)), "{:?}", wilson(19, 20));
        assert!(close(wilson(0, 10), (0.0, 0.277_53)), "{:?}", wilson(0, 10));
        assert!(close(wilson(5, 10), (0.236_59, 0.763_41)), "{:?}", wilson(5, 10));
        assert_eq!(wilson(0, 0), (0.0, 1.0));
    }

    #[test]
    fn correlations_match_hand_computed_values() {
        use super::{bootstrap_points, pearson, r_squared, spearman};
        // x = 1..5, y = 2, 4, 5, 4, 5: sxy = 6, sxx = 10, syy = 6, so r = 6 / sqrt(60) = 0.774597.
        let (x, y) = ([1.0, 2.0, 3.0, 4.0, 5.0], [2.0, 4.0, 5.0, 4.0, 5.0]);
        assert!((pearson(&x, &y).unwrap() - 0.774_596_7).abs() < 1e-6);
        assert!((r_squared(&x, &y).unwrap() - 0.6).abs() < 1e-12);
        // Ranks of y with ties at their mean: 1, 2.5, 4.5, 2.5, 4.5; Pearson of those with 1..5 is 0.7378648 (scipy.stats.spearmanr).
        assert!((spearman(&x, &y).unwrap() - 0.737_864_8).abs() < 1e-6, "{:?}", spearman(&x, &y));
        // A monotone but non-linear relation: rank correlation 1, r below it.
        let cubes = x.map(|v: f64| v.powi(3));
        assert_eq!(spearman(&x, &cubes), Some(1.0));
        assert!(pearson(&x, &cubes).unwrap() < 0.99);
        assert_eq!(pearson(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]), None);
        let b = bootstrap_points(&x, &y, r_squared).unwrap();
        assert!(b.low <= b.value && b.value <= b.high && b.high <= 1.0 && b.low >= 0.0 && b.points == 5, "{b:?}");
        assert!(bootstrap_points(&[1.0], &[2.0], r_squared).is_none());
    }
}
