//! The evaluation grid: encoders x seeds x demo counts x views, each cell a
//! BC policy evaluated every `eval_every` steps under every shift; results
//! as JSON (`report` turns them into tables and plots). Finished
//! cells are saved one file each, with the encoder's source and the
//! protocol they came from, and reused when both match.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Result;

use super::bc::{demo_rows, preprocess_frames, training_rows, Inputs, Policy};
use super::rollouts::{RolloutPool, Task};
use super::expert::Demo;
use super::kitchen::{Kitchen, Placement, View, HORIZON};
use super::shifts::Shift;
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
    /// Viewpoint shift: a policy trained on each of `views` is also evaluated
    /// (no scene shift) on each of these other views.
    #[serde(default)]
    pub viewpoint_views: Vec<View>,
    pub horizon: usize,
    /// Rendered frame size (the encoder resizes to its own input size).
    pub image_size: usize,
    pub batch_size: i64,
    pub lr: f64,
    /// Fine-tune the encoder end to end with the policy (Adam at `finetune_lr`) instead of freezing it.
    #[serde(default)]
    pub finetune: bool,
    #[serde(default = "default_finetune_lr")]
    pub finetune_lr: f64,
}

fn default_finetune_lr() -> f64 {
    1e-4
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
            viewpoint_views: View::ALL.to_vec(),
            horizon: HORIZON,
            image_size: 224,
            batch_size: 32,
            lr: 1e-3,
            finetune: false,
            finetune_lr: default_finetune_lr(),
        }
    }

    /// CPU-sized: 1 seed, 25 demos, the left view, 1000 BC steps, one
    /// evaluation of 4 episodes per shift. 25 demos, not 5: with 5, no
    /// policy here succeeded at all (docs/EVAL.md), and more demos cost little
    /// (rollouts dominate, demos are recorded once).
    pub fn quick() -> Self {
        Self { name: "quick".into(), seeds: vec![0], demo_counts: vec![25], views: vec![View::Left], bc_steps: 1000, eval_every: 1000, episodes: 4, image_size: 128, viewpoint_views: vec![], ..Self::r3m() }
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
    /// The view the policy was trained on.
    pub view: View,
    pub shift: Shift,
    /// The view it was evaluated on when that is another one (viewpoint shift; `shift` is then `none`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eval_view: Option<View>,
    /// (BC step, success rate) at each evaluation.
    pub curve: Vec<(usize, f64)>,
    pub max_success: f64,
}

impl RunResult {
    /// Success at the last evaluation (the seed paper's Figure 3 reads the policy after a fixed number of BC steps).
    pub fn final_success(&self) -> f64 {
        self.curve.last().map(|c| c.1).unwrap_or(0.0)
    }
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

/// Runs one cell: BC on `demos` demos of `view`, evaluated under every
/// shift, and on every other view of `p.viewpoint_views`.
pub fn run_cell(pool: &RolloutPool, encoder: &Encoder, name: &str, demos: &[Demo], seed: u64, view: View, p: &Protocol) -> Result<Vec<RunResult>> {
    // A fine-tuned copy per cell: every cell starts from the same pretrained encoder.
    let tuned;
    let (inputs, y, encoder) = if p.finetune {
        tuned = encoder.try_clone()?;
        let (images, proprio, y) = demo_rows(demos, view, |f| preprocess_frames(&tuned, f));
        (Inputs::Finetune { encoder: &tuned, images, proprio, lr: p.finetune_lr }, y, &tuned)
    } else {
        let (x, y) = training_rows(encoder, demos, view);
        (Inputs::Frozen(x), y, encoder)
    };
    let policy = Policy::new(inputs.width(), seed as i64);
    let conditions: Vec<(Shift, Option<View>)> = p
        .shifts
        .iter()
        .map(|&s| (s, None))
        .chain(p.viewpoint_views.iter().filter(|&&v| v != view).map(|&v| (Shift::None, Some(v))))
        .collect();
    let tasks: Vec<Task> = conditions
        .iter()
        .flat_map(|&(shift, eval_view)| (0..p.episodes as u64).map(move |e| Task { shift, view: eval_view.unwrap_or(view), placement: Placement::sample(e + 100 * seed) }))
        .collect();
    let mut curves: BTreeMap<(Shift, Option<View>), Vec<(usize, f64)>> = BTreeMap::new();
    policy.fit(&inputs, &y, p.bc_steps, p.batch_size, p.lr, seed as i64 + 1, |step, _loss, policy| {
        if step % p.eval_every != 0 && step != p.bc_steps {
            return Ok(());
        }
        let successes = pool.run(encoder, policy, tasks.clone(), p.horizon)?;
        for (condition, wins) in conditions.iter().zip(successes.chunks(p.episodes)) {
            let rate = wins.iter().filter(|w| **w).count() as f64 / p.episodes as f64;
            curves.entry(*condition).or_default().push((step, rate));
        }
        Ok(())
    })?;
    Ok(curves
        .into_iter()
        .map(|((shift, eval_view), curve)| {
            let max_success = curve.iter().map(|c| c.1).fold(0.0, f64::max);
            RunResult { encoder: name.to_owned(), seed, demos: demos.len(), view, shift, eval_view, curve, max_success }
        })
        .collect())
}

/// The whole grid for named encoders, rollouts on `workers` threads; cells
/// already in `out/cells` are read, not rerun.
pub fn run(encoders: &[(String, Encoder)], p: &Protocol, demo_root: &Path, out: &Path, workers: usize, progress: bool) -> Result<Vec<RunResult>> {
    std::fs::create_dir_all(out.join("cells"))?;
    let mut env = Kitchen::new(p.image_size)?;
    std::thread::scope(|scope| {
        let pool = RolloutPool::start(scope, workers, p.image_size)?;
        grid(&pool, &mut env, encoders, p, demo_root, out, progress)
    })
}

fn grid(pool: &RolloutPool, env: &mut Kitchen, encoders: &[(String, Encoder)], p: &Protocol, demo_root: &Path, out: &Path, progress: bool) -> Result<Vec<RunResult>> {
    let max_demos = p.demo_counts.iter().copied().max().unwrap_or(0);
    let demos: Vec<Demo> = (0..max_demos as u64).map(|i| Demo::cached(env, demo_root, DEMO_SEED_BASE + i, &p.views, p.horizon)).collect::<Result<_>>()?;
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
                let cell = Cell { key, runs: run_cell(pool, encoder, name, &demos[..n], seed, view, p)? };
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
