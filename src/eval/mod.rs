//! Evaluation: the probe (demonstrations, the behaviour-cloning probe
//! `bc`, rollouts, the grid `protocol`, workers, statistics, the report) and
//! the simulator it runs in, one folder per simulator (`kitchen`, FrankaKitchen).
//! docs/EVAL.md has the protocol.

pub mod attention;
pub mod bc;
pub mod demos;
pub mod fingerprint;
pub mod kitchen;
pub mod protocol;
pub mod report;
pub mod rollouts;
pub mod shifts;
pub mod stats;
pub mod privileged;
pub mod renderer;
pub mod workers;
pub mod plan;
pub mod segscore;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use std::time::Duration;

use anyhow::Result;

/// How long a worker's claim on a cell, a demo set or a privileged encoder
/// outlives its last heartbeat before another worker takes it over
/// (`egossl study --lease`, `EGOSSL_LEASE_SECS`).
pub const DEFAULT_LEASE: Duration = Duration::from_secs(600);

/// The lease: `EGOSSL_LEASE_SECS` when set (and a positive number), else `DEFAULT_LEASE`.
pub fn lease_from_env() -> Result<Duration> {
    Ok(crate::util::env_number("EGOSSL_LEASE_SECS")?.map_or(DEFAULT_LEASE, Duration::from_secs_f64))
}

/// A short, file-safe name for an encoder source: the run folder's name, not `ckpt` or `step-N`.
pub fn encoder_name(path: &Path) -> String {
    let name: String = path.components().rev().take(3).map(|c| c.as_os_str().to_string_lossy().into_owned()).filter(|c| c != "ckpt" && !c.starts_with("step-")).take(1).collect();
    name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect()
}

/// The report rows of `sources`: each source's `encoder_name`, and
/// `NAME@step-N` (or `NAME@latest`) where two sources share a run; an error
/// names both sources when two rows would still be one.
pub fn row_names(sources: &[PathBuf]) -> Result<Vec<String>> {
    let plain: Vec<String> = sources.iter().map(|s| encoder_name(s)).collect();
    let checkpoint = |s: &Path| s.components().rev().map(|c| c.as_os_str().to_string_lossy().into_owned()).find(|c| c.starts_with("step-") || c == "final").unwrap_or_else(|| "latest".into());
    let names: Vec<String> = plain.iter().zip(sources).map(|(n, s)| if plain.iter().filter(|m| *m == n).count() > 1 { format!("{n}@{}", checkpoint(s)) } else { n.clone() }).collect();
    for (i, a) in names.iter().enumerate() {
        if let Some(j) = names[..i].iter().position(|b| b == a) {
            anyhow::bail!("{} and {} would both be reported as row `{a}`: give each checkpoint once, or evaluate them in separate `egossl eval` runs", sources[j].display(), sources[i].display());
        }
    }
    Ok(names)
}

/// One row source of an evaluation, as `egossl eval` and a study both
/// describe what they evaluate.
pub enum Row {
    /// An encoder's weights (a run, checkpoint or encoder folder), as row `row`
    /// (one pretraining run `pretrain_seed` of it when several are pooled),
    /// with Figure 3's head-masked variants when `head_masking`.
    Encoder { row: String, pretrain_seed: Option<u64>, path: PathBuf, network: crate::objectives::Network, head_masking: bool },
    /// The architecture of the encoder at `like`, at random init `seed`.
    RandomLike { row: String, pretrain_seed: Option<u64>, like: PathBuf, seed: i64 },
    /// A fixed control (`state`, `blind`, `pixels`).
    Control(bc::Control),
    /// The `privileged` control: the encoder egossl trains in `dir` (trained
    /// here when missing or trained under another configuration).
    Privileged { dir: PathBuf },
}

/// The evaluated representations of `rows`, in their order, with every
/// head-masked variant after them.
/// Privileged encoders are trained under a claim (`lease`), so workers sharing a folder train each once.
pub fn entries(rows: &[Row], p: &protocol::Protocol, device: tch::Device, lease: Duration) -> Result<Vec<protocol::Entry>> {
    use bc::Representation;
    use crate::encoder::Encoder;
    use crate::objectives::Network;
    let mut entries = Vec::new();
    let mut variants = Vec::new();
    for row in rows {
        match row {
            Row::Encoder { row, pretrain_seed, path, network, head_masking } => {
                entries.push(protocol::Entry { row: row.clone(), pretrain_seed: *pretrain_seed, rep: Representation::Encoder(Encoder::load(path, device, *network, None)?), only_task: None });
                if !*head_masking {
                    continue;
                }
                // Each task's variants keep the head most on that task's fixture; one set per task.
                for &task in &p.tasks {
                    let masked = attention::head_masking_variants(row, || Encoder::load(path, device, *network, None), p.image_size, kitchen::View::Left, task)?;
                    let pooled = masked_rows_pooled(*pretrain_seed, p);
                    variants.extend(masked.into_iter().map(|(n, e)| protocol::Entry { row: masked_row(n, pooled), pretrain_seed: *pretrain_seed, rep: Representation::Encoder(e), only_task: Some(task) }));
                }
            }
            Row::RandomLike { row, pretrain_seed, like, seed } => {
                let random = Encoder::random_like(&Encoder::load(like, device, Network::Teacher, None)?, *seed)?;
                entries.push(protocol::Entry { row: row.clone(), pretrain_seed: *pretrain_seed, rep: Representation::Encoder(random), only_task: None });
            }
            Row::Control(c) => entries.push(protocol::Entry::single(c.name(), Representation::Control(*c))),
            Row::Privileged { dir } => {
                // The privileged control regresses each task's own fixture: one encoder per task.
                for &task in &p.tasks {
                    let dir = dir.join(task.name());
                    privileged::train_if_missing(&dir, p, task, lease)?;
                    let rep = Representation::Encoder(Encoder::load(&dir, device, Network::Teacher, None)?);
                    entries.push(protocol::Entry { only_task: Some(task), ..protocol::Entry::single(bc::ControlName::Privileged.name(), rep) });
                }
            }
        }
    }
    entries.extend(variants);
    for e in &mut entries {
        if let Representation::Encoder(encoder) = &mut e.rep {
            encoder.precision = p.encoder_precision;
        }
    }
    Ok(entries)
}

/// Pooled over pretraining runs (or tasks), a head-masked row is "the fixture head", whichever head that is in each run.
fn masked_rows_pooled(pretrain_seed: Option<u64>, p: &protocol::Protocol) -> bool {
    pretrain_seed.is_some() || p.tasks.len() > 1
}

/// A head-masked variant's row: its name without the head when pooled.
fn masked_row(name: String, pooled: bool) -> String {
    if pooled {
        name.trim_end_matches(|c: char| c.is_ascii_digit()).to_owned()
    } else {
        name
    }
}

/// Frames per view the report's segmentation scores use (test-stream placements, no shift).
pub const SEGSCORE_FRAMES: u64 = 4;

/// The segmentation score of every ViT representation `rows` evaluate (the
/// report's "Segmentation score vs out-of-domain success"): each encoder run
/// and random-init copy on the held-out kitchen frames (`segscore::held_out_samples`
/// at the protocol's render size), pooled per row; a head-masked row
/// (`entries`) scores its one kept head, per run and task. ResNets and
/// controls have no heads and no point.
pub fn segscore_points(rows: &[Row], p: &protocol::Protocol, device: tch::Device) -> Result<Vec<report::SegPoint>> {
    use crate::encoder::Encoder;
    let mut samples: BTreeMap<u32, Vec<segscore::Sample>> = BTreeMap::new();
    let mut pooled: Vec<(String, Vec<f64>)> = Vec::new();
    let mut add = |row: String, values: &[f64]| match pooled.iter_mut().find(|(r, _)| *r == row) {
        Some((_, all)) => all.extend_from_slice(values),
        None => pooled.push((row, values.to_vec())),
    };
    for row in rows {
        let (name, encoder, masking) = match row {
            Row::Encoder { row, pretrain_seed, path, network, head_masking } => (row, Encoder::load(path, device, *network, None)?, head_masking.then_some(*pretrain_seed)),
            Row::RandomLike { row, like, seed, .. } => (row, Encoder::random_like(&Encoder::load(like, device, crate::objectives::Network::Teacher, None)?, *seed)?, None),
            Row::Control(_) | Row::Privileged { .. } => continue,
        };
        if encoder.heads().is_none() {
            continue;
        }
        let size = encoder.config.model.img_size as u32;
        if !samples.contains_key(&size) {
            samples.insert(size, segscore::held_out_samples(SEGSCORE_FRAMES, p.image_size, size)?);
        }
        let score = segscore::score(name, &encoder, &samples[&size], 0.9)?;
        add(name.clone(), &score.per_image.iter().map(|(_, s)| *s).collect::<Vec<_>>());
        let Some(pretrain_seed) = masking else { continue };
        for &task in &p.tasks {
            let Some(chosen) = attention::masking_heads(&encoder, p.image_size, kitchen::View::Left, task)? else { continue };
            for (keep, label) in chosen.labelled() {
                let variant = masked_row(attention::variant_name(name, label, keep), masked_rows_pooled(pretrain_seed, p));
                add(variant, &score.heads[keep as usize].per_image);
            }
        }
    }
    Ok(pooled
        .into_iter()
        .map(|(row, values)| {
            let (score, interval) = segscore::mean_with_interval(&values);
            report::SegPoint { row, score, interval, images: values.len() }
        })
        .collect())
}

/// The report of `results` in `dir` (`report::write`), with the
/// segmentation scores of the ViT rows among `rows` (`segscore_points`, also
/// written to `dir/segscore.json`): what `egossl eval` and a study's report stage write.
pub fn write_report(dir: &Path, title: &str, p: &protocol::Protocol, results: &[protocol::RunResult], failed: &[protocol::FailedCell], provenance: Option<&crate::util::Provenance>, rows: &[Row], device: tch::Device) -> Result<String> {
    let started = std::time::Instant::now();
    let points = segscore_points(rows, p, device)?;
    if !points.is_empty() {
        crate::util::create_dir_all(dir)?;
        crate::util::write_atomic(&dir.join("segscore.json"), &serde_json::to_vec_pretty(&points)?)?;
        println!("[eval] segmentation scores of {} representations on the held-out kitchen frames ({:.0} s)", points.len(), started.elapsed().as_secs_f64());
    }
    report::write(dir, title, p, results, failed, provenance, &points)
}

/// The grid on `entries` with demos cached under `demos` (per frame size)
/// and cells under `out`, then `out/results.json`: what `egossl eval` and a
/// study's eval stage both run.
pub fn evaluate(entries: &[protocol::Entry], p: &protocol::Protocol, demos: &Path, out: &Path, lease: Duration) -> Result<protocol::Grid> {
    let grid = protocol::run(entries, p, &demos.join(format!("size{}", p.image_size)), out, rollouts::default_workers()?, true, lease)?;
    report::save_results(&out.join("results.json"), p, &grid.runs, &grid.failed)?;
    Ok(grid)
}

/// `egossl eval` (and the demo's eval): encoders from `sources`, their
/// head-masked variants, a random-init copy of the first, and the controls;
/// then the grid, results.json and the report.
pub fn command(sources: &[PathBuf], controls: &[bc::ControlName], p: &protocol::Protocol, out: &Path, demos: &Path, random_baseline: bool, head_masking: bool) -> Result<()> {
    let p = p.clone().validated()?;
    if sources.is_empty() && controls.is_empty() {
        anyhow::bail!("give encoders to evaluate, or --controls");
    }
    crate::util::check_output_dir(out)?;
    crate::util::check_output_dir(demos)?;
    let device = crate::config::parse_device("auto").unwrap_or(tch::Device::Cpu);
    let names = row_names(sources)?;
    let network = crate::objectives::Network::Teacher;
    let mut rows: Vec<Row> = sources.iter().zip(&names).map(|(path, row)| Row::Encoder { row: row.clone(), pretrain_seed: None, path: path.clone(), network, head_masking }).collect();
    if let (true, Some(first), Some(name)) = (random_baseline, sources.first(), names.first()) {
        rows.push(Row::RandomLike { row: format!("{name}_random_init"), pretrain_seed: None, like: first.clone(), seed: 0 });
    }
    rows.extend(controls.iter().map(|c| match c.fixed() {
        Some(fixed) => Row::Control(fixed),
        None => Row::Privileged { dir: out.join("privileged") },
    }));
    let t = std::time::Instant::now();
    let lease = lease_from_env()?;
    let grid = evaluate(&entries(&rows, &p, device, lease)?, &p, demos, out, lease)?;
    let md = write_report(out, "Kitchen eval", &p, &grid.runs, &grid.failed, Some(&crate::util::Provenance::of_this_process()), &rows, device)?;
    println!("{md}");
    rollouts::print_rate();
    println!("eval took {:.0} s; wrote {}/results.json, report.md, figure2.png", t.elapsed().as_secs_f64(), out.display());
    Ok(())
}
