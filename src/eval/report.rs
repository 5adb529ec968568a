//! Reports of eval results in the seed paper's layout: Figure 2 (rows
//! encoders; columns no shift, each shift, mean over shifts), Figure 3 (head
//! masking: all heads vs the door head vs a random head) and the viewpoint
//! shift, each as a markdown table and a PNG bar plot, plus a short summary
//! of which encoder wins under shift and by how much.
//!
//! Every number is a success rate; per seed it is averaged over demo counts
//! and training views, then the table shows mean ± standard error over seeds.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};

use super::kitchen::View;
use super::protocol::{Protocol, RunResult};
use super::shifts::Shift;

/// Rows (encoder, columns (name, mean, standard error)), success in [0, 1].
pub type Table = Vec<(String, Vec<(String, f64, f64)>)>;

/// Head-masking rows are named `{encoder}{DOOR_HEAD}{h}` and `{encoder}{RANDOM_HEAD}{h}`.
pub const DOOR_HEAD: &str = "_door_head";
pub const RANDOM_HEAD: &str = "_random_head";

/// One table column: the runs it averages, and whether it enters the row's mean column.
struct Column {
    name: String,
    select: Box<dyn Fn(&RunResult) -> bool>,
    in_mean: bool,
}

fn encoders_in_order(results: &[RunResult]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for r in results {
        if !names.contains(&r.encoder) {
            names.push(r.encoder.clone());
        }
    }
    names
}

/// Per seed, the mean of `metric` over the encoder's runs that `select` keeps.
fn per_seed(results: &[RunResult], encoder: &str, select: &dyn Fn(&RunResult) -> bool, metric: fn(&RunResult) -> f64) -> BTreeMap<u64, f64> {
    let mut acc: BTreeMap<u64, (f64, usize)> = BTreeMap::new();
    for r in results.iter().filter(|r| r.encoder == encoder && select(r)) {
        let e = acc.entry(r.seed).or_default();
        e.0 += metric(r);
        e.1 += 1;
    }
    acc.into_iter().map(|(s, (sum, n))| (s, sum / n as f64)).collect()
}

/// Mean and standard error of the mean (sample standard deviation / sqrt n; 0 for one value).
fn mean_se(values: &[f64]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n.max(1.0);
    let se = if values.len() > 1 { (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() / n.sqrt() } else { 0.0 };
    (mean, se)
}

fn build(results: &[RunResult], encoders: &[String], columns: &[Column], mean_name: &str, metric: fn(&RunResult) -> f64) -> Table {
    encoders
        .iter()
        .map(|enc| {
            let seeds: Vec<BTreeMap<u64, f64>> = columns.iter().map(|c| per_seed(results, enc, &*c.select, metric)).collect();
            let mut cols: Vec<(String, f64, f64)> = columns
                .iter()
                .zip(&seeds)
                .map(|(c, s)| {
                    let (m, se) = mean_se(&s.values().copied().collect::<Vec<_>>());
                    (c.name.clone(), m, se)
                })
                .collect();
            let in_mean: Vec<&BTreeMap<u64, f64>> = columns.iter().zip(&seeds).filter(|(c, _)| c.in_mean).map(|(_, s)| s).collect();
            if let Some(first) = in_mean.first() {
                // The mean over columns is taken per seed first, over the seeds every column has.
                let common: Vec<u64> = first.keys().copied().filter(|s| in_mean.iter().all(|t| t.contains_key(s))).collect();
                let means: Vec<f64> = common.iter().map(|s| in_mean.iter().map(|t| t[s]).sum::<f64>() / in_mean.len() as f64).collect();
                let (m, se) = mean_se(&means);
                cols.push((mean_name.to_owned(), m, se));
            }
            (enc.clone(), cols)
        })
        .collect()
}

fn shift_columns(shifts: &[Shift]) -> Vec<Column> {
    shifts
        .iter()
        .map(|&s| Column { name: s.name().to_owned(), select: Box::new(move |r: &RunResult| r.shift == s && r.eval_view.is_none()), in_mean: s != Shift::None })
        .collect()
}

/// Figure 2: per encoder and shift, mean ± s.e. over seeds of max success
/// (averaged over demo counts and views); the last column `mean_shifted` is
/// the per-seed mean over every shift but `none`.
pub fn figure2(results: &[RunResult], shifts: &[Shift]) -> Table {
    build(results, &encoders_in_order(results), &shift_columns(shifts), "mean_shifted", |r| r.max_success)
}

/// The encoders that have head-masking rows.
pub fn head_masked(results: &[RunResult]) -> Vec<String> {
    encoders_in_order(results).iter().filter_map(|n| n.split_once(DOOR_HEAD).map(|(base, _)| base.to_owned())).collect()
}

/// Figure 3: for each head-masked encoder, all heads vs its door head vs a
/// random head; success after the last BC step, no shift and mean over shifts.
pub fn figure3(results: &[RunResult], shifts: &[Shift]) -> Table {
    let all = encoders_in_order(results);
    let rows: Vec<String> = head_masked(results)
        .into_iter()
        .flat_map(|base| {
            let masked: Vec<String> = all.iter().filter(|n| n.starts_with(&format!("{base}{DOOR_HEAD}")) || n.starts_with(&format!("{base}{RANDOM_HEAD}"))).cloned().collect();
            std::iter::once(base).chain(masked)
        })
        .collect();
    let table = build(results, &rows, &shift_columns(shifts), "mean_shifted", RunResult::final_success);
    table.into_iter().map(|(enc, cols)| (enc, cols.into_iter().filter(|c| c.0 == "none" || c.0 == "mean_shifted").collect())).collect()
}

/// The viewpoint shift: the training view itself (`same_view`, no shift),
/// each other view (`to_{view}`) and their per-seed mean (`mean_viewpoint`).
pub fn viewpoint(results: &[RunResult]) -> Table {
    let views: Vec<View> = View::ALL.into_iter().filter(|v| results.iter().any(|r| r.eval_view == Some(*v))).collect();
    if views.is_empty() {
        return Vec::new();
    }
    let mut columns = vec![Column { name: "same_view".into(), select: Box::new(|r: &RunResult| r.shift == Shift::None && r.eval_view.is_none()), in_mean: false }];
    columns.extend(views.into_iter().map(|v| Column { name: format!("to_{}", v.name()), select: Box::new(move |r: &RunResult| r.eval_view == Some(v)), in_mean: true }));
    build(results, &encoders_in_order(results), &columns, "mean_viewpoint", |r| r.max_success)
}

/// The markdown table (success in %, mean ± s.e. over seeds).
pub fn markdown_table(table: &Table) -> String {
    let Some((_, first)) = table.first() else { return String::new() };
    let mut md = format!("| encoder | {} |\n|---|{}\n", first.iter().map(|c| c.0.as_str()).collect::<Vec<_>>().join(" | "), "---|".repeat(first.len()));
    for (enc, cols) in table {
        let cells: Vec<String> = cols.iter().map(|(_, m, se)| format!("{:.1} ± {:.1}", 100.0 * m, 100.0 * se)).collect();
        md.push_str(&format!("| {enc} | {} |\n", cells.join(" | ")));
    }
    md
}

/// Which encoder has the highest `mean_shifted`, by how much over the
/// runner-up, and how uncertain that is: the standard errors over seeds when
/// there are several, else the binomial standard error of the rollouts behind
/// each number (one seed says nothing about seed-to-seed variation).
pub fn summary(figure2: &Table, p: &Protocol) -> String {
    let mut rows: Vec<(&str, f64, f64)> = figure2
        .iter()
        .filter(|(name, _)| !name.contains(DOOR_HEAD) && !name.contains(RANDOM_HEAD))
        .filter_map(|(name, cols)| cols.iter().find(|c| c.0 == "mean_shifted").map(|c| (name.as_str(), c.1, c.2)))
        .collect();
    if rows.len() < 2 {
        return "Fewer than two encoders were evaluated under shift; there is nothing to compare.".into();
    }
    rows.sort_by(|a, b| b.1.total_cmp(&a.1));
    let (best, runner) = (rows[0], rows[1]);
    if best.1 == 0.0 {
        return format!("No encoder opened the door in any shifted episode ({} rollouts each), so this run cannot tell the encoders apart.", rollouts_per_number(p));
    }
    let seeds = p.seeds.len();
    let (se, how) = if seeds > 1 {
        ((best.2.powi(2) + runner.2.powi(2)).sqrt(), format!("standard error over {seeds} seeds"))
    } else {
        let n = rollouts_per_number(p) as f64;
        let binomial = |m: f64| m * (1.0 - m) / n;
        ((binomial(best.1) + binomial(runner.1)).sqrt(), format!("binomial standard error of {n} rollouts per number; one seed, so no seed-to-seed variation is included"))
    };
    let diff = best.1 - runner.1;
    let tied: Vec<&str> = rows.iter().filter(|r| r.1 == best.1).map(|r| r.0).collect();
    if tied.len() > 1 {
        return format!(
            "Under shift (mean over the {} shifts), {} tie at {:.1}% success (±{:.1} points, {how}), so this run does not pick a winner.",
            p.shifts.iter().filter(|s| **s != Shift::None).count(),
            tied.iter().map(|t| format!("**{t}**")).collect::<Vec<_>>().join(", "),
            100.0 * best.1,
            100.0 * best.2.max(se / 2f64.sqrt()),
        );
    }
    let verdict = if diff > 2.0 * se { "more than two standard errors" } else { "within two standard errors, so not a clear win" };
    format!(
        "Under shift (mean over the {} shifts), **{}** wins with {:.1}% success, {:.1} points above {} ({:.1}%); the difference's uncertainty is ±{:.1} points ({how}): {verdict}.",
        p.shifts.iter().filter(|s| **s != Shift::None).count(),
        best.0,
        100.0 * best.1,
        100.0 * diff,
        runner.0,
        100.0 * runner.1,
        100.0 * se,
    )
}

/// Rollouts behind one seed's `mean_shifted`: episodes x shifted conditions x demo counts x views (one evaluation).
fn rollouts_per_number(p: &Protocol) -> usize {
    p.episodes * p.shifts.iter().filter(|s| **s != Shift::None).count().max(1) * p.demo_counts.len() * p.views.len()
}

/// Grouped bar plot of a table (one group per column, one bar per encoder, error bars ± s.e.).
pub fn bar_plot(table: &Table, title: &str, path: &Path) -> Result<()> {
    use plotters::prelude::*;
    let Some((_, first)) = table.first() else { return Ok(()) };
    let groups = first.len();
    let root = BitMapBackend::new(path, (120 * groups as u32 + 160, 420)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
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

fn view_names(views: &[View]) -> Vec<&'static str> {
    views.iter().map(|v| v.name()).collect()
}

/// results.json: the protocol and every run.
pub fn save_results(path: &Path, p: &Protocol, results: &[RunResult]) -> Result<()> {
    let json = serde_json::json!({"protocol": p, "runs": results});
    crate::util::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes())
}

pub fn load_results(path: &Path) -> Result<(Protocol, Vec<RunResult>)> {
    #[derive(serde::Deserialize)]
    struct Saved {
        protocol: Protocol,
        runs: Vec<RunResult>,
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {} (has the eval stage run?)", path.display()))?;
    let saved: Saved = serde_json::from_str(&text).with_context(|| format!("{}: not an egossl results file", path.display()))?;
    Ok((saved.protocol, saved.runs))
}

/// Writes `dir/report.md` with figure2.png, and figure3.png / viewpoint.png
/// when the results have head-masking rows / viewpoint runs; returns the markdown.
pub fn write(dir: &Path, title: &str, p: &Protocol, results: &[RunResult]) -> Result<String> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let fig2 = figure2(results, &p.shifts);
    let mut md = format!(
        "# {title}\n\nSliding door, protocol `{}`: {} BC steps, evaluated every {} steps with {} episodes. Max success (%) over evaluations; mean ± standard error over seeds {:?} after averaging demo counts {:?} and views {:?}.\n\n## Figure 2: visual shifts\n\n{}\n![figure 2](figure2.png)\n\n{}\n",
        p.name,
        p.bc_steps,
        p.eval_every,
        p.episodes,
        p.seeds,
        p.demo_counts,
        view_names(&p.views),
        markdown_table(&fig2),
        summary(&fig2, p),
    );
    bar_plot(&fig2, "sliding door under visual shift: max success (%)", &dir.join("figure2.png"))?;
    let fig3 = figure3(results, &p.shifts);
    if !fig3.is_empty() {
        md.push_str(&format!(
            "\n## Figure 3: head masking\n\nLast block: all heads, only the head whose attention mass is most on the door, only one other head at random. Success after {} BC steps.\n\n{}\n![figure 3](figure3.png)\n",
            p.bc_steps,
            markdown_table(&fig3)
        ));
        bar_plot(&fig3, &format!("head masking: success (%) after {} BC steps", p.bc_steps), &dir.join("figure3.png"))?;
    }
    let views = viewpoint(results);
    if !views.is_empty() {
        md.push_str(&format!(
            "\n## Viewpoint shift\n\nPolicies trained on views {:?}, evaluated (no scene shift) on the training view and on each other view.\n\n{}\n![viewpoint](viewpoint.png)\n",
            view_names(&p.views),
            markdown_table(&views)
        ));
        bar_plot(&views, "viewpoint shift: max success (%)", &dir.join("viewpoint.png"))?;
    }
    crate::util::write_atomic(&dir.join("report.md"), md.as_bytes())?;
    Ok(md)
}
