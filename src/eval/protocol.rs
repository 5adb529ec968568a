//! The evaluation grid: encoders x seeds x demo counts x views, each cell a
//! BC policy evaluated every `eval_every` steps under every shift; results
//! as JSON, a Figure-2 style markdown table and a PNG bar plot. Finished
//! cells are saved one file each, with the encoder's source and the
//! protocol they came from, and reused when both match.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;

use super::bc::{rollout, training_rows, Policy};
use super::expert::Demo;
use super::kitchen::{Kitchen, Placement, View, HORIZON};
use super::shifts::{self, Shift};
use crate::export::Encoder;

#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Protocol {
    pub name: String,
    pub seeds: Vec<u64>,
    pub demo_counts: Vec<usize>,
    pub views: Vec<View>,
    pub bc_steps: usize,
    pub eval_every: usize,
    pub episodes: usize,
    pub shifts: Vec<Shift>,
    pub horizon: usize,
    /// Rendered frame size (the encoder resizes to its own input size).
    pub image_size: usize,
    pub batch_size: i64,
    pub lr: f64,
}

impl Protocol {
    /// R3M's protocol (REFERENCE.md), with this env's horizon.
    pub fn r3m() -> Self {
        Self {
            name: "r3m".into(),
            seeds: vec![0, 1, 2],
            demo_counts: vec![5, 10, 25],
            views: View::ALL.to_vec(),
            bc_steps: 20000,
            eval_every: 1000,
            episodes: 50,
            shifts: Shift::ALL.to_vec(),
            horizon: HORIZON,
            image_size: 224,
            batch_size: 32,
            lr: 1e-3,
        }
    }

    /// CPU-sized: 1 seed, 5 demos, the left view, 1000 BC steps, one evaluation of 4 episodes per shift.
    pub fn quick() -> Self {
        Self { name: "quick".into(), seeds: vec![0], demo_counts: vec![5], views: vec![View::Left], bc_steps: 1000, eval_every: 1000, episodes: 4, image_size: 128, ..Self::r3m() }
    }

    pub fn by_name(name: &str) -> Result<Self> {
        match name {
            "quick" => Ok(Self::quick()),
            "r3m" => Ok(Self::r3m()),
            other => anyhow::bail!("unknown protocol `{other}` (quick, r3m)"),
        }
    }
}

/// One (encoder, seed, demos, view, shift) result.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunResult {
    pub encoder: String,
    pub seed: u64,
    pub demos: usize,
    pub view: View,
    pub shift: Shift,
    /// (BC step, success rate) at each evaluation.
    pub curve: Vec<(usize, f64)>,
    pub max_success: f64,
}

/// A finished cell on disk: what it was computed from, and its runs.
#[derive(serde::Serialize, serde::Deserialize)]
struct Cell {
    key: serde_json::Value,
    runs: Vec<RunResult>,
}

/// Training demos use placement seeds 1000.., evaluation episodes 0.. (+ 100 x policy seed).
const DEMO_SEED_BASE: u64 = 1000;

fn cell_file(out: &Path, encoder: &str, seed: u64, demos: usize, view: View) -> PathBuf {
    out.join("cells").join(format!("{encoder}__seed{seed}__demos{demos}__{}.json", view.name()))
}

/// Runs one cell: BC on `demos` demos of `view`, evaluated under every shift.
pub fn run_cell(env: &mut Kitchen, encoder: &Encoder, name: &str, demos: &[Demo], seed: u64, view: View, p: &Protocol) -> Result<Vec<RunResult>> {
    let (x, y) = training_rows(encoder, demos, view);
    let policy = Policy::new(x.size()[1], seed as i64);
    let baseline = shifts::Baseline::of(env);
    let mut curves: BTreeMap<Shift, Vec<(usize, f64)>> = BTreeMap::new();
    policy.fit(&x, &y, p.bc_steps, p.batch_size, p.lr, seed as i64 + 1, |step, _loss, policy| {
        if step % p.eval_every != 0 && step != p.bc_steps {
            return Ok(());
        }
        for &shift in &p.shifts {
            shifts::apply(env, &baseline, shift)?;
            let mut wins = 0;
            for e in 0..p.episodes as u64 {
                wins += rollout(env, encoder, policy, view, &Placement::sample(e + 100 * seed), p.horizon)?.success as usize;
            }
            curves.entry(shift).or_default().push((step, wins as f64 / p.episodes as f64));
        }
        shifts::apply(env, &baseline, Shift::None)
    })?;
    Ok(curves
        .into_iter()
        .map(|(shift, curve)| {
            let max_success = curve.iter().map(|c| c.1).fold(0.0, f64::max);
            RunResult { encoder: name.to_owned(), seed, demos: demos.len(), view, shift, curve, max_success }
        })
        .collect())
}

/// The whole grid for named encoders; cells already in `out/cells` are read, not rerun.
pub fn run(encoders: &[(String, Encoder)], p: &Protocol, demo_root: &Path, out: &Path, progress: bool) -> Result<Vec<RunResult>> {
    std::fs::create_dir_all(out.join("cells"))?;
    let mut env = Kitchen::new(p.image_size)?;
    let max_demos = p.demo_counts.iter().copied().max().unwrap_or(0);
    let demos: Vec<Demo> = (0..max_demos as u64).map(|i| Demo::cached(&mut env, demo_root, DEMO_SEED_BASE + i, &p.views, p.horizon)).collect::<Result<_>>()?;
    let cells: Vec<(usize, u64, usize, View)> = (0..encoders.len())
        .flat_map(|e| p.seeds.iter().flat_map(move |&s| p.demo_counts.iter().flat_map(move |&d| p.views.iter().map(move |&v| (e, s, d, v)))))
        .collect();
    let bar = if progress { indicatif::ProgressBar::new(cells.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("eval {bar:30} {pos}/{len} cells  {per_sec}  ETA {eta}  {msg}").expect("template"));
    let mut results = Vec::new();
    for (e, seed, n, view) in cells {
        let (name, encoder) = &encoders[e];
        bar.set_message(format!("{name} seed {seed} demos {n} {}", view.name()));
        let file = cell_file(out, name, seed, n, view);
        // A cell is reused only for the same encoder weights (source) and protocol.
        let key = serde_json::json!({"source": encoder.config.source, "model": encoder.config.model, "protocol": p});
        let saved: Option<Cell> = std::fs::read_to_string(&file).ok().and_then(|t| serde_json::from_str(&t).ok());
        let cell = match saved.filter(|c| c.key == key) {
            Some(c) => c,
            None => {
                let cell = Cell { key, runs: run_cell(&mut env, encoder, name, &demos[..n], seed, view, p)? };
                crate::util::write_atomic(&file, serde_json::to_string_pretty(&cell)?.as_bytes())?;
                cell
            }
        };
        results.extend(cell.runs);
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(results)
}

/// Figure 2: per encoder and shift, the mean and standard error over seeds
/// of (max success averaged over demo counts and views). Columns are the
/// shifts in `shifts` order plus `mean_shifted` (the mean over all shifts
/// but `none`, per seed).
pub fn figure2(results: &[RunResult], shifts: &[Shift]) -> Vec<(String, Vec<(String, f64, f64)>)> {
    let mut encoders: Vec<String> = Vec::new();
    for r in results {
        if !encoders.contains(&r.encoder) {
            encoders.push(r.encoder.clone());
        }
    }
    let per_seed = |enc: &str, shift: Shift| -> BTreeMap<u64, f64> {
        let mut acc: BTreeMap<u64, (f64, usize)> = BTreeMap::new();
        for r in results.iter().filter(|r| r.encoder == enc && r.shift == shift) {
            let e = acc.entry(r.seed).or_default();
            e.0 += r.max_success;
            e.1 += 1;
        }
        acc.into_iter().map(|(s, (sum, n))| (s, sum / n as f64)).collect()
    };
    let stats = |values: Vec<f64>| -> (f64, f64) {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n.max(1.0);
        let se = if values.len() > 1 { (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() / n.sqrt() } else { 0.0 };
        (mean, se)
    };
    encoders
        .into_iter()
        .map(|enc| {
            let mut cols: Vec<(String, f64, f64)> = shifts.iter().map(|&s| {
                let (m, se) = stats(per_seed(&enc, s).into_values().collect());
                (s.name().to_owned(), m, se)
            }).collect();
            let shifted: Vec<Shift> = shifts.iter().copied().filter(|s| *s != Shift::None).collect();
            if !shifted.is_empty() {
                let tables: Vec<BTreeMap<u64, f64>> = shifted.iter().map(|&s| per_seed(&enc, s)).collect();
                let seeds: Vec<u64> = tables[0].keys().copied().collect();
                let means = seeds.iter().map(|s| tables.iter().map(|t| t[s]).sum::<f64>() / tables.len() as f64).collect();
                let (m, se) = stats(means);
                cols.push(("mean_shifted".into(), m, se));
            }
            (enc, cols)
        })
        .collect()
}

/// The markdown table of `figure2` (success in %, mean +- s.e. over seeds).
pub fn markdown_table(table: &[(String, Vec<(String, f64, f64)>)]) -> String {
    let Some((_, first)) = table.first() else { return String::new() };
    let mut md = format!("| encoder | {} |\n|---|{}\n", first.iter().map(|c| c.0.as_str()).collect::<Vec<_>>().join(" | "), "---|".repeat(first.len()));
    for (enc, cols) in table {
        let cells: Vec<String> = cols.iter().map(|(_, m, se)| format!("{:.1} ± {:.1}", 100.0 * m, 100.0 * se)).collect();
        md.push_str(&format!("| {enc} | {} |\n", cells.join(" | ")));
    }
    md
}

/// Grouped bar plot of the table (one group per column, one bar per encoder).
pub fn bar_plot(table: &[(String, Vec<(String, f64, f64)>)], path: &Path) -> Result<()> {
    use plotters::prelude::*;
    let Some((_, first)) = table.first() else { return Ok(()) };
    let groups = first.len();
    let root = BitMapBackend::new(path, (120 * groups as u32 + 160, 420)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption("sliding door: max success (%), mean ± s.e. over seeds", ("sans-serif", 18))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(40)
        .build_cartesian_2d(0f64..groups as f64, 0f64..100f64)?;
    let labels: Vec<String> = first.iter().map(|c| c.0.clone()).collect();
    chart.configure_mesh().disable_x_mesh().x_labels(0).y_desc("success %").draw()?;
    chart.draw_series(labels.iter().enumerate().map(|(g, l)| Text::new(l.clone(), (g as f64 + 0.1, 97.0), ("sans-serif", 14))))?;
    let width = 0.8 / table.len() as f64;
    for (i, (enc, cols)) in table.iter().enumerate() {
        let colour = Palette99::pick(i).to_rgba();
        let bars = cols.iter().enumerate().map(|(g, (_, m, _))| {
            let x0 = g as f64 + 0.1 + i as f64 * width;
            Rectangle::new([(x0, 0.0), (x0 + width, 100.0 * m)], colour.filled())
        });
        chart.draw_series(bars)?.label(enc.clone()).legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], colour.filled()));
        let errors = cols.iter().enumerate().map(|(g, (_, m, se))| {
            let x = g as f64 + 0.1 + (i as f64 + 0.5) * width;
            PathElement::new(vec![(x, 100.0 * (m - se)), (x, 100.0 * (m + se))], BLACK)
        });
        chart.draw_series(errors)?;
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present()?;
    Ok(())
}
