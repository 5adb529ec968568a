//! Reports of eval results in the seed paper's layout, with the instrument
//! check first: the controls' rows (state, blind, pixels, privileged) and a
//! verdict on whether this probe can tell representations apart at all;
//! then Figure 2 (rows representations; columns no shift, each shift, all
//! shifts pooled), Figure 3 (head masking) and the viewpoint shift, each a
//! markdown table and a PNG bar plot; then paired comparisons.
//!
//! Every number is a success count k/n of test episodes at the checkpoint
//! chosen on validation, pooled over seeds, demo counts and views, with its
//! 95% Wilson interval. Comparisons between two rows are paired over the
//! episodes both ran (same seed, demos, view, condition and start) and use
//! a bootstrap over seeds and episodes (`stats::paired_bootstrap`).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};

use super::kitchen::View;
use super::protocol::{FailedCell, Protocol, RunResult};
use super::shifts::Shift;
use super::kitchen::task::Task;
use super::stats::{self, Nested, Paired, Rate};
use crate::util::Provenance;

/// Rows (representation, columns (name, rate; None where the row has no such episodes)).
pub type Table = Vec<(String, Vec<(String, Option<Rate>)>)>;

/// Head-masking rows are named `{encoder}{FIXTURE_HEAD}{h}`, `{encoder}{SEGMENTING_HEAD}{h}`
/// and `{encoder}{RANDOM_HEAD}{h}`: the head with the most attention mass on the task's
/// fixture, the head that segments it best (Jaccard), and one other at random.
pub const FIXTURE_HEAD: &str = "_fixture_head";
pub const SEGMENTING_HEAD: &str = "_segmenting_head";
pub const RANDOM_HEAD: &str = "_random_head";
/// The head-masking suffixes in Figure 3's order.
pub const MASKED_SUFFIXES: [&str; 3] = [FIXTURE_HEAD, SEGMENTING_HEAD, RANDOM_HEAD];

/// Rows with these names are the probe's controls (a control's row carries its name).
pub const CONTROLS: [&str; 4] = ["state", "blind", "pixels", "privileged"];

/// The instrument check's thresholds (docs/EVAL.md, "Controls"): `state` at
/// least 90% unshifted in every (view, demo count) cell, on at least 50
/// distinct starts; `blind` at least 30 points under `state`; `privileged`
/// within 10 points of `state` in every cell and above the random-init
/// encoder with a paired interval above zero.
pub const STATE_CEILING_MIN: f64 = 0.9;
pub const MIN_CELL_STARTS: usize = 50;
pub const BLIND_GAP_MIN: f64 = 0.3;
pub const PRIVILEGED_GAP_MAX: f64 = 0.1;

/// One table column: the runs it pools.
struct Column {
    name: String,
    select: Box<dyn Fn(&RunResult) -> bool>,
}

fn names_in_order(results: &[RunResult]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for r in results {
        if !names.contains(&r.encoder) {
            names.push(r.encoder.clone());
        }
    }
    names
}

fn is_masked(name: &str) -> bool {
    MASKED_SUFFIXES.iter().any(|s| name.contains(s))
}

/// The test episodes of `encoder`'s runs that `select` keeps, nested as the evaluation drew them (pretraining run, policy seed, start).
pub fn nested(results: &[RunResult], encoder: &str, select: &dyn Fn(&RunResult) -> bool) -> Nested {
    let mut nested = Nested::new();
    for r in results.iter().filter(|r| r.encoder == encoder && select(r)) {
        let starts = nested.entry(r.pretrain_seed.unwrap_or(0)).or_default().entry(r.seed).or_default();
        for e in &r.episodes {
            starts.entry(e.start).or_default().push(e.success);
        }
    }
    nested
}

/// `encoder`'s rate over the runs `select` keeps, with the interval its design calls for (`stats::rate`).
pub fn rate(results: &[RunResult], encoder: &str, select: &dyn Fn(&RunResult) -> bool) -> Option<Rate> {
    stats::rate(&nested(results, encoder, select))
}

fn build(results: &[RunResult], rows: &[String], columns: &[Column]) -> Table {
    rows.iter().map(|row| (row.clone(), columns.iter().map(|c| (c.name.clone(), rate(results, row, &*c.select))).collect())).collect()
}

fn format_rate(r: &Option<Rate>) -> String {
    r.as_ref().map_or_else(|| "—".to_owned(), Rate::format)
}

fn unshifted(r: &RunResult) -> bool {
    r.shift == Shift::None && r.eval_view.is_none()
}

fn shifted(r: &RunResult) -> bool {
    r.shift != Shift::None && r.eval_view.is_none()
}

fn shift_columns(shifts: &[Shift]) -> Vec<Column> {
    let mut columns: Vec<Column> = shifts.iter().map(|&s| Column { name: s.name().to_owned(), select: Box::new(move |r: &RunResult| r.shift == s && r.eval_view.is_none()) }).collect();
    if shifts.iter().any(|s| *s != Shift::None) {
        columns.push(Column { name: "all_shifts".into(), select: Box::new(shifted) });
    }
    columns
}

/// Figure 2: per representation, test success unshifted, under each shift, and pooled over every shift but `none`.
pub fn figure2(results: &[RunResult], shifts: &[Shift]) -> Table {
    let rows: Vec<String> = names_in_order(results).into_iter().filter(|n| !is_masked(n)).collect();
    build(results, &rows, &shift_columns(shifts))
}

/// The encoders that have head-masking rows.
pub fn head_masked(results: &[RunResult]) -> Vec<String> {
    names_in_order(results).iter().filter_map(|n| n.split_once(FIXTURE_HEAD).map(|(base, _)| base.to_owned())).collect()
}

/// Figure 3: for each head-masked encoder, all heads vs its door head vs a random head; unshifted and all shifts.
pub fn figure3(results: &[RunResult], shifts: &[Shift]) -> Table {
    let all = names_in_order(results);
    let rows: Vec<String> = head_masked(results)
        .into_iter()
        .flat_map(|base| {
            let prefixes: Vec<String> = MASKED_SUFFIXES.iter().map(|suffix| format!("{base}{suffix}")).collect();
            let masked: Vec<String> = prefixes.iter().flat_map(|prefix| all.iter().filter(|n| n.starts_with(prefix.as_str())).cloned().collect::<Vec<_>>()).collect();
            std::iter::once(base).chain(masked)
        })
        .collect();
    let columns: Vec<Column> = shift_columns(shifts).into_iter().filter(|c| c.name == "none" || c.name == "all_shifts").collect();
    build(results, &rows, &columns)
}

/// The viewpoint shift: the training view itself (`same_view`), each other view (`to_{view}`) and all other views pooled.
pub fn viewpoint(results: &[RunResult]) -> Table {
    let views: Vec<View> = View::ALL.into_iter().filter(|v| results.iter().any(|r| r.eval_view == Some(*v))).collect();
    if views.is_empty() {
        return Vec::new();
    }
    let mut columns = vec![Column { name: "same_view".into(), select: Box::new(unshifted) }];
    columns.extend(views.into_iter().map(|v| Column { name: format!("to_{}", v.name()), select: Box::new(move |r: &RunResult| r.eval_view == Some(v)) }));
    columns.push(Column { name: "other_views".into(), select: Box::new(|r: &RunResult| r.eval_view.is_some()) });
    let rows: Vec<String> = names_in_order(results).into_iter().filter(|n| !is_masked(n) && results.iter().any(|r| &r.encoder == n && r.eval_view.is_some())).collect();
    build(results, &rows, &columns)
}

/// The markdown table: `k/n from S starts (rate%, 95% interval)`.
pub fn markdown_table(table: &Table) -> String {
    let Some((_, first)) = table.first() else { return String::new() };
    let mut md = format!("| representation | {} |\n|---|{}\n", first.iter().map(|c| c.0.as_str()).collect::<Vec<_>>().join(" | "), "---|".repeat(first.len()));
    for (row, cols) in table {
        let cells: Vec<String> = cols.iter().map(|(_, c)| format_rate(c)).collect();
        md.push_str(&format!("| {row} | {} |\n", cells.join(" | ")));
    }
    md
}

/// The paired comparison of rows `a` and `b` over the test starts both ran that `select` keeps (`stats::paired_bootstrap`).
pub fn compare(results: &[RunResult], a: &str, b: &str, select: &dyn Fn(&RunResult) -> bool) -> Option<Paired> {
    stats::paired_bootstrap(&nested(results, a, select), &nested(results, b, select), stats::RESAMPLES)
}

/// The (demo count, training view) cells of the grid.
fn cells_of(results: &[RunResult]) -> Vec<(usize, View)> {
    let mut cells: Vec<(usize, View)> = results.iter().map(|r| (r.demos, r.view)).collect();
    cells.sort_by_key(|(d, v)| (*d, v.name()));
    cells.dedup();
    cells
}

fn cell_label(demos: usize, view: View) -> String {
    format!("{demos} demos, {} view", view.name())
}

/// Rows that read frames: every one but `state` and `blind`.
fn reads_frames(name: &str) -> bool {
    name != "state" && name != "blind"
}

/// The rows evaluated at random initialisation.
fn random_init_rows(results: &[RunResult]) -> Vec<String> {
    names_in_order(results).into_iter().filter(|n| results.iter().any(|r| &r.encoder == n && r.random_init)).collect()
}

/// Shifts under which no frame-reading row's episode differs from its unshifted episode on the same start (outcome, steps and maximum opening all equal): the shift changed nothing the encoders see.
pub fn shifts_that_change_nothing(results: &[RunResult]) -> Vec<Shift> {
    type Key = (String, Option<u64>, u64, usize, View, u64);
    let key = |r: &RunResult, start: u64| (r.encoder.clone(), r.pretrain_seed, r.seed, r.demos, r.view, start);
    let unshifted: BTreeMap<Key, &super::protocol::EpisodeRecord> = results.iter().filter(|r| reads_frames(&r.encoder) && unshifted(r)).flat_map(|r| r.episodes.iter().map(move |e| (key(r, e.start), e))).collect();
    let mut shifts: Vec<Shift> = results.iter().filter(|r| shifted(r)).map(|r| r.shift).collect();
    shifts.sort_by_key(|s| s.name());
    shifts.dedup();
    shifts
        .into_iter()
        .filter(|&shift| {
            let mut compared = 0;
            let same = results.iter().filter(|r| reads_frames(&r.encoder) && r.shift == shift && r.eval_view.is_none()).flat_map(|r| r.episodes.iter().map(move |e| (key(r, e.start), e))).all(|(k, e)| match unshifted.get(&k) {
                Some(u) => {
                    compared += 1;
                    u.success == e.success && u.steps == e.steps && u.max_progress == e.max_progress
                }
                None => true,
            });
            same && compared > 0
        })
        .collect()
}

/// The instrument check (docs/EVAL.md, "Controls"): (passed, each condition with its numbers). It fails when this probe cannot rank encoders:
/// - `state` under 90% unshifted in any (demo count, view) cell, or on fewer than 50 distinct starts there;
/// - `blind` less than 30 points under `state`;
/// - `privileged` more than 10 points under `state` in any cell, or not above the random-init encoder with a paired interval above zero;
/// - a shift that changes nothing a frame-reading row sees.
pub fn instrument_check(results: &[RunResult]) -> (bool, Vec<(bool, String)>) {
    let has = |name: &str| results.iter().any(|r| r.encoder == name);
    let mut checks: Vec<(bool, String)> = Vec::new();
    let in_cell = |d: usize, v: View| move |r: &RunResult| unshifted(r) && r.demos == d && r.view == v;
    if !has("state") {
        checks.push((false, "no `state` control was evaluated".into()));
    }
    for (d, v) in cells_of(results).into_iter().filter(|_| has("state")) {
        let Some(state) = rate(results, "state", &in_cell(d, v)) else { continue };
        let label = cell_label(d, v);
        if state.starts < MIN_CELL_STARTS {
            checks.push((false, format!("`state` at {label}: {} — too few distinct starts to check the ceiling (needed: at least {MIN_CELL_STARTS})", state.format())));
        } else if state.rate() < STATE_CEILING_MIN {
            checks.push((false, format!("`state` at {label} reaches only {} with no shift (needed: at least 90%), so behaviour cloning itself falls short there", state.format())));
        } else {
            checks.push((true, format!("`state` at {label}: {} with no shift (needed: at least 90%)", state.format())));
        }
        if has("privileged") {
            match rate(results, "privileged", &in_cell(d, v)) {
                Some(p) if p.rate() + PRIVILEGED_GAP_MAX + 1e-9 >= state.rate() => checks.push((true, format!("`privileged` at {label}: {}, within 10 points of `state`", p.format()))),
                Some(p) => checks.push((false, format!("`privileged` at {label} reaches only {}, {:.1} points under `state` (needed: within 10), so the pixel path does not reach the ceiling there", p.format(), 100.0 * (state.rate() - p.rate())))),
                None => checks.push((false, format!("`privileged` has no unshifted episodes at {label}"))),
            }
        }
    }
    match (rate(results, "state", &unshifted), rate(results, "blind", &unshifted)) {
        (Some(s), Some(b)) if s.rate() - b.rate() >= BLIND_GAP_MIN - 1e-9 => checks.push((true, format!("`blind` {} is {:.1} points under `state` (needed: at least 30)", b.format(), 100.0 * (s.rate() - b.rate())))),
        (Some(s), Some(b)) => checks.push((false, format!("`blind` reaches {}, only {:.1} points under `state` (needed: at least 30), so the task does not need vision", b.format(), 100.0 * (s.rate() - b.rate())))),
        _ => checks.push((false, "the `state` and `blind` controls were not both evaluated".into())),
    }
    match (has("privileged"), random_init_rows(results).first()) {
        (true, Some(random)) => match compare(results, "privileged", random, &unshifted) {
            Some(p) if p.lo > 0.0 => checks.push((true, format!("`privileged` beats `{random}` (random init) by {} with no shift", p.format()))),
            Some(p) => checks.push((false, format!("`privileged` vs `{random}` (random init) with no shift: {} (needed: interval above zero), so an encoder that knows the scene does not separate from one that knows nothing", p.format()))),
            None => checks.push((false, format!("`privileged` and `{random}` share no test starts"))),
        },
        (true, None) => checks.push((false, "no random-init encoder was evaluated to set `privileged` against".into())),
        (false, _) => checks.push((false, "the `privileged` control was not evaluated".into())),
    }
    for shift in shifts_that_change_nothing(results) {
        checks.push((false, format!("shift `{}` changes nothing the encoders see: every frame-reading row's episode under it equals its unshifted one on the same start", shift.name())));
    }
    (checks.iter().all(|c| c.0), checks)
}

/// Paired comparisons of every two non-control representations, unshifted and under all shifts.
pub fn comparisons(results: &[RunResult]) -> String {
    let rows: Vec<String> = names_in_order(results).into_iter().filter(|n| !is_masked(n) && !CONTROLS.contains(&n.as_str())).collect();
    let mut md = String::from("| a vs b | no shift: a − b | all shifts: a − b |\n|---|---|---|\n");
    let mut any = false;
    for (i, a) in rows.iter().enumerate() {
        for b in &rows[i + 1..] {
            let cell = |select: &dyn Fn(&RunResult) -> bool| match compare(results, a, b, select) {
                Some(p) => format!("{}: {}", p.format(), if p.separates() { "outside the noise" } else { "within the noise" }),
                None => "no shared episodes".into(),
            };
            md.push_str(&format!("| {a} vs {b} | {} | {} |\n", cell(&unshifted), cell(&shifted)));
            any = true;
        }
    }
    if any { md } else { String::new() }
}

/// Which ranking picks the better head to keep: for every head-masked
/// encoder, its attention-mass head's row against its segmenting head's,
/// paired on starts, unshifted and under all shifts. Empty without both rows.
pub fn head_rankings(results: &[RunResult]) -> String {
    let all = names_in_order(results);
    let row_of = |base: &str, suffix: &str| all.iter().find(|n| n.starts_with(&format!("{base}{suffix}"))).cloned();
    let mut md = String::new();
    for base in head_masked(results) {
        let (Some(mass), Some(segmenting)) = (row_of(&base, FIXTURE_HEAD), row_of(&base, SEGMENTING_HEAD)) else { continue };
        let cell = |select: &dyn Fn(&RunResult) -> bool| match compare(results, &mass, &segmenting, select) {
            Some(p) => format!("{}: {}", p.format(), if p.separates() { "outside the noise" } else { "within the noise" }),
            None => "no shared episodes".into(),
        };
        md.push_str(&format!("| {mass} vs {segmenting} | {} | {} |\n", cell(&unshifted), cell(&shifted)));
    }
    if md.is_empty() {
        return md;
    }
    format!("\nWhich ranking keeps the better head (where both pick the same head in a run, that run's difference is zero):\n\n| by attention mass vs by segmentation | no shift: a − b | all shifts: a − b |\n|---|---|---|\n{md}")
}

/// The summary: the instrument verdict first (each failed condition named with its numbers), then which representation leads under shift and whether that is outside the noise.
pub fn summary(results: &[RunResult]) -> String {
    let (calibrated, checks) = instrument_check(results);
    let verdict = if calibrated {
        format!("**Instrument check: passed.** {}.", checks.iter().map(|c| c.1.as_str()).collect::<Vec<_>>().join("; "))
    } else {
        let failed: Vec<&str> = checks.iter().filter(|c| !c.0).map(|c| c.1.as_str()).collect();
        format!("**Instrument check: failed — the comparisons below between encoders are not trustworthy.** {}.", failed.join("; "))
    };
    let rows: Vec<(String, Rate)> = names_in_order(results).into_iter().filter(|n| !is_masked(n) && !CONTROLS.contains(&n.as_str())).filter_map(|n| rate(results, &n, &shifted).map(|r| (n, r))).collect();
    if rows.len() < 2 {
        return format!("{verdict}\n\nFewer than two encoders were evaluated under shift; there is nothing to compare.");
    }
    let mut sorted = rows.clone();
    sorted.sort_by(|a, b| b.1.rate().total_cmp(&a.1.rate()));
    let (best, runner) = (&sorted[0], &sorted[1]);
    let line = match compare(results, &best.0, &runner.0, &shifted) {
        Some(p) if p.separates() => format!("Under shift (all shifts pooled), **{}** leads with {}, ahead of {} ({}) by {}: outside the noise.", best.0, best.1.format(), runner.0, runner.1.format(), p.format()),
        Some(p) => format!("Under shift (all shifts pooled), {} ({}) and {} ({}) differ by {}: within the noise, so this run does not rank them.", best.0, best.1.format(), runner.0, runner.1.format(), p.format()),
        None => "The encoders share no shifted test episodes; there is nothing to compare.".into(),
    };
    format!("{verdict}\n\n{line}")
}

/// The spread between pretraining runs: for each row with several, each run's own rate (unshifted, all shifts) beside the pooled one.
pub fn run_spread(results: &[RunResult]) -> String {
    let mut md = String::new();
    for row in names_in_order(results).into_iter().filter(|n| !is_masked(n)) {
        let mut seeds: Vec<u64> = results.iter().filter(|r| r.encoder == row).filter_map(|r| r.pretrain_seed).collect();
        seeds.sort();
        seeds.dedup();
        if seeds.len() < 2 {
            continue;
        }
        for seed in &seeds {
            let of = |select: fn(&RunResult) -> bool| move |r: &RunResult| r.pretrain_seed == Some(*seed) && select(r);
            md.push_str(&format!("| {row} | run {seed} | {} | {} |\n", format_rate(&rate(results, &row, &of(unshifted))), format_rate(&rate(results, &row, &of(shifted)))));
        }
        md.push_str(&format!("| **{row}** | **pooled** | {} | {} |\n", format_rate(&rate(results, &row, &unshifted)), format_rate(&rate(results, &row, &shifted))));
    }
    if md.is_empty() {
        return md;
    }
    format!("| representation | pretraining run | none | all_shifts |\n|---|---|---|---|\n{md}")
}

/// Bar colours: Tableau 10 (distinct, none too pale on white), cycled.
const BAR_COLOURS: [(u8, u8, u8); 10] =
    [(78, 121, 167), (242, 142, 43), (225, 87, 89), (118, 183, 178), (89, 161, 79), (237, 201, 72), (176, 122, 161), (255, 157, 167), (156, 117, 95), (186, 176, 172)];

/// Grouped bar plot of a table: one group per column (its name under it),
/// one bar per row, each with its 95% Wilson interval as a capped whisker;
/// a bar at 0% shows as a coloured tick on the axis. Light gridlines every
/// 20%, a faint rule between groups, the legend in its own strip (controls
/// marked), all text at least 13 pt.
pub fn bar_plot(table: &Table, title: &str, path: &Path) -> Result<()> {
    use plotters::prelude::*;
    let Some((_, first)) = table.first() else { return Ok(()) };
    let groups = first.len();
    let group_px = (18 * table.len() as u32).clamp(90, 180);
    let legend_width = 190;
    let plot_width = group_px * groups as u32 + 110;
    let root = BitMapBackend::new(path, (plot_width + legend_width, 480)).into_drawing_area();
    root.fill(&WHITE)?;
    // The legend gets its own strip on the right, so it never covers a bar.
    let (plot, legend) = root.split_horizontally(plot_width);
    let labels: Vec<String> = first.iter().map(|c| c.0.clone()).collect();
    let mut chart = ChartBuilder::on(&plot)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(36)
        .y_label_area_size(52)
        .build_cartesian_2d(0f64..groups as f64, 0f64..100f64)?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .y_labels(6)
        .y_max_light_lines(0)
        .light_line_style(WHITE)
        .bold_line_style(BLACK.mix(0.12))
        .y_label_formatter(&|y| format!("{y:.0}"))
        .x_labels(groups * 2 + 1)
        .x_label_formatter(&|x| {
            let g = (x - 0.5).round();
            if (x - 0.5 - g).abs() < 1e-6 && g >= 0.0 && (g as usize) < labels.len() { labels[g as usize].clone() } else { String::new() }
        })
        .y_desc("test success % (95% interval)")
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 14))
        .draw()?;
    chart.draw_series((1..groups).map(|g| PathElement::new(vec![(g as f64, 0.0), (g as f64, 100.0)], BLACK.mix(0.08).stroke_width(1))))?;
    let width = 0.8 / table.len() as f64;
    for (i, (row, cols)) in table.iter().enumerate() {
        let (r, g, b) = BAR_COLOURS[i % BAR_COLOURS.len()];
        let colour = RGBColor(r, g, b);
        let x0 = |group: usize| group as f64 + 0.1 + i as f64 * width;
        chart.draw_series(cols.iter().enumerate().filter_map(|(g, (_, c))| c.map(|c| (g, c))).map(|(g, c)| {
            let top = (100.0 * c.rate()).max(0.6);
            Rectangle::new([(x0(g), 0.0), (x0(g) + width * 0.9, top)], colour.filled())
        }))?;
        for (g, c) in cols.iter().enumerate().filter_map(|(g, (_, c))| c.map(|c| (g, c))) {
            let (lo, hi) = (c.lo, c.hi);
            let (x, cap) = (x0(g) + width * 0.45, width * 0.22);
            let whisker = BLACK.mix(0.8).stroke_width(1);
            chart.draw_series([(x, x, 100.0 * lo, 100.0 * hi), (x - cap, x + cap, 100.0 * lo, 100.0 * lo), (x - cap, x + cap, 100.0 * hi, 100.0 * hi)].map(|(xa, xb, ya, yb)| PathElement::new(vec![(xa, ya), (xb, yb)], whisker)))?;
        }
        let y = 50 + 24 * i as i32;
        let name = if CONTROLS.contains(&row.as_str()) { format!("{row} (control)") } else { row.clone() };
        legend.draw(&Rectangle::new([(8, y - 7), (22, y + 7)], colour.filled()))?;
        legend.draw(&Text::new(name, (28, y - 8), ("sans-serif", 14)))?;
    }
    root.present()?;
    Ok(())
}

fn view_names(views: &[View]) -> Vec<&'static str> {
    views.iter().map(|v| v.name()).collect()
}

/// results.json: where it came from (commit, command), the protocol and every run (each with its test episodes and training evaluations).
pub fn save_results(path: &Path, p: &Protocol, results: &[RunResult], failed: &[FailedCell]) -> Result<()> {
    let json = serde_json::json!({"provenance": Provenance::of_this_process(), "protocol": p, "runs": results, "failed_cells": failed});
    crate::util::write_atomic(path, serde_json::to_string_pretty(&json)?.as_bytes())
}

/// A results.json as written by `save_results`.
#[derive(serde::Deserialize)]
pub struct Saved {
    /// Absent in files written before provenance was recorded.
    #[serde(default)]
    pub provenance: Option<Provenance>,
    pub protocol: Protocol,
    pub runs: Vec<RunResult>,
    /// Cells that crashed their worker on every attempt (absent before cells could fail).
    #[serde(default, rename = "failed_cells")]
    pub failed: Vec<FailedCell>,
}

pub fn load(path: &Path) -> Result<Saved> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {} (has the eval stage run?)", path.display()))?;
    serde_json::from_str(&text).with_context(|| format!("{}: not an egossl results file of this version (rerun the eval stage)", path.display()))
}

pub fn load_results(path: &Path) -> Result<(Protocol, Vec<RunResult>)> {
    let saved = load(path)?;
    Ok((saved.protocol, saved.runs))
}

/// The chosen checkpoints and R3M's best-over-evaluations number (validation episodes), per representation.
fn selection_table(results: &[RunResult]) -> String {
    let mut md = String::from("| representation | chosen BC step(s) | best validation success over evaluations (R3M's number; not a test result) |\n|---|---|---|\n");
    for name in names_in_order(results) {
        let cells: Vec<&RunResult> = results.iter().filter(|r| r.encoder == name && unshifted(r)).collect();
        let steps: Vec<String> = cells.iter().map(|r| r.chosen_step.to_string()).collect();
        let best: Vec<String> = cells.iter().map(|r| format!("{:.0}%", 100.0 * r.best_validation())).collect();
        md.push_str(&format!("| {name} | {} | {} |\n", steps.join(", "), best.join(", ")));
    }
    md
}

/// The tasks the results hold, in order.
fn tasks_of(results: &[RunResult]) -> Vec<Task> {
    results.iter().map(|r| r.task).collect::<std::collections::BTreeSet<_>>().into_iter().collect()
}

/// The results of one task.
fn of_task(results: &[RunResult], task: Task) -> Vec<RunResult> {
    results.iter().filter(|r| r.task == task).cloned().collect()
}

/// Writes `dir/report.md` with figure2.png, and figure3.png / viewpoint.png
/// when the results have head-masking rows / viewpoint runs, and
/// segscore.png beside the representations' segmentation scores
/// (`segscores`, none to leave that section out); returns the markdown.
/// `provenance` is the eval's (from results.json); the report adds the command that drew it.
pub fn write(dir: &Path, title: &str, p: &Protocol, results: &[RunResult], failed: &[FailedCell], provenance: Option<&Provenance>, segscores: &[SegPoint]) -> Result<String> {
    crate::util::create_dir_all(dir)?;
    let tasks = tasks_of(results);
    let now = Provenance::of_this_process();
    let measured = match provenance {
        Some(e) => format!("Episodes measured at commit `{}` by `{}`; report drawn at commit `{}` by `{}`.", e.commit, e.command, now.commit, now.command),
        None => format!("Episodes from a results file that does not record its commit; report drawn at commit `{}` by `{}`.", now.commit, now.command),
    };
    let measured = format!("{measured}{}", failed_paragraph(failed));
    let protocol = format!(
        "Protocol `{}` (R3M's `kitchen_{{task}}-v3` rules, horizon {}): {} BC steps; every {} steps the policy is evaluated on {} unshifted validation episodes, and the best is tested once on {} unshifted episodes and {} per shift and per other view (start seeds of their own, the same for every representation and task). Each cell is `k/n` test episodes `from` the independent draws behind them (distinct start seeds, policy seeds {:?}, pretraining runs), pooled over demo counts {:?} and views {:?}, with a 95% interval: Wilson for one run, one policy seed and one condition; otherwise a cluster bootstrap that resamples pretraining runs, then policy seeds, then starts with all their episodes (docs/EVAL.md, \"Statistics\").\n",
        p.name, p.horizon, p.bc_steps, p.eval_every, p.val_episodes, p.episodes, p.shift_episodes, p.seeds, p.demo_counts, view_names(&p.views),
    );
    let mut md = match tasks.as_slice() {
        [] | [_] => {
            let task = tasks.first().copied().unwrap_or(Task::SdoorOpen);
            format!("# {title}\n\n{}\n\n{measured}\n\nTask `{task}`. {protocol}{}", summary(results), task_body(dir, task, p, results, "", "##")?)
        }
        _ => {
            let mut md = format!("# {title}\n\n{measured}\n\nTasks {}. {protocol}", tasks.iter().map(|t| format!("`{t}`")).collect::<Vec<_>>().join(", "));
            for &task in &tasks {
                let task_results = of_task(results, task);
                md.push_str(&format!("\n**{task}**: {}\n", summary(&task_results)));
            }
            let mean = figure2(results, &p.shifts);
            md.push_str(&format!(
                "\n## Mean over the {} tasks\n\nEvery task has the same test starts, so pooling their episodes is the mean of the tasks' rates; the interval's bootstrap resamples a start with all its episodes in every task.\n\n{}\n![mean over tasks](figure2.png)\n",
                tasks.len(),
                markdown_table(&mean)
            ));
            bar_plot(&mean, "mean over tasks under visual shift: test success (%)", &dir.join("figure2.png"))?;
            md.push_str(&domain_section(results, "mean over tasks", dir, "domain.png", "##")?);
            for &task in &tasks {
                let task_results = of_task(results, task);
                md.push_str(&format!("\n## Task `{task}`\n{}", task_body(dir, task, p, &task_results, &format!("_{task}"), "###")?));
            }
            md
        }
    };
    md.push_str(&segscore_section(results, segscores, dir, "##")?);
    crate::util::write_atomic(&dir.join("report.md"), md.as_bytes())?;
    Ok(md)
}

/// The cells left out because they crashed their worker on every attempt, named (empty when none).
pub fn failed_paragraph(failed: &[FailedCell]) -> String {
    if failed.is_empty() {
        return String::new();
    }
    let cells: Vec<String> = failed.iter().map(|f| format!("`{}` ({} on `{}`: {})", f.cell, f.representation, f.task, f.why)).collect();
    format!("\n\n**{} cell(s) failed and are left out of every table below:** {}.", failed.len(), cells.join("; "))
}

/// The seed paper's in-domain vs out-of-domain plot: one point per row
/// (head-masked variants left out), x its unshifted success, y its success
/// over all shifts, each with its 95% interval as whiskers; the diagonal is
/// "no loss under shift". Returns the rows plotted.
pub fn domain_plot(results: &[RunResult], title: &str, path: &Path) -> Result<Vec<(String, Rate, Rate)>> {
    let points: Vec<(String, Rate, Rate)> = names_in_order(results)
        .into_iter()
        .filter(|n| !is_masked(n))
        .filter_map(|n| Some((n.clone(), rate(results, &n, &unshifted)?, rate(results, &n, &shifted)?)))
        .collect();
    let percent = |r: &Rate| Whiskered { value: 100.0 * r.rate(), low: 100.0 * r.lo, high: 100.0 * r.hi };
    let plotted: Vec<(String, Whiskered, Whiskered)> = points.iter().map(|(n, x, y)| (n.clone(), percent(x), percent(y))).collect();
    let axes = Axes { title, x_desc: "in-domain success % (no shift)", y_desc: "out-of-domain success % (all shifts)", x_max: 100.0, diagonal: true };
    scatter_plot(&plotted, &axes, path)?;
    Ok(points)
}

/// A value with its interval, as a scatter plot draws it.
#[derive(Clone, Copy, Debug)]
pub struct Whiskered {
    pub value: f64,
    pub low: f64,
    pub high: f64,
}

/// A scatter plot's frame: y always 0–100 (a success rate), x from 0 to `x_max`.
pub struct Axes<'a> {
    pub title: &'a str,
    pub x_desc: &'a str,
    pub y_desc: &'a str,
    pub x_max: f64,
    pub diagonal: bool,
}

/// One point per named row with both intervals as whiskers, the legend in
/// its own strip on the right (controls marked); nothing drawn without points.
pub fn scatter_plot(points: &[(String, Whiskered, Whiskered)], axes: &Axes, path: &Path) -> Result<()> {
    use plotters::prelude::*;
    if points.is_empty() {
        return Ok(());
    }
    let root = BitMapBackend::new(path, (560 + 190, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let (plot, legend) = root.split_horizontally(560);
    let mut chart = ChartBuilder::on(&plot)
        .caption(axes.title, ("sans-serif", 18))
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(52)
        .build_cartesian_2d(0f64..axes.x_max, 0f64..100f64)?;
    chart
        .configure_mesh()
        .x_labels(6)
        .y_labels(6)
        .max_light_lines(0)
        .bold_line_style(BLACK.mix(0.12))
        .x_label_formatter(&|x| format!("{x:.0}"))
        .y_label_formatter(&|y| format!("{y:.0}"))
        .x_desc(axes.x_desc)
        .y_desc(axes.y_desc)
        .label_style(("sans-serif", 14))
        .axis_desc_style(("sans-serif", 14))
        .draw()?;
    if axes.diagonal {
        chart.draw_series(std::iter::once(PathElement::new(vec![(0.0, 0.0), (100.0, 100.0)], BLACK.mix(0.25).stroke_width(1))))?;
    }
    for (i, (name, x, y)) in points.iter().enumerate() {
        let (r, g, b) = BAR_COLOURS[i % BAR_COLOURS.len()];
        let colour = RGBColor(r, g, b);
        let whisker = colour.stroke_width(1);
        chart.draw_series([((x.low, y.value), (x.high, y.value)), ((x.value, y.low), (x.value, y.high))].map(|(a, b)| PathElement::new(vec![a, b], whisker)))?;
        chart.draw_series(std::iter::once(Circle::new((x.value, y.value), 5, colour.filled())))?;
        let label = if CONTROLS.contains(&name.as_str()) { format!("{name} (control)") } else { name.clone() };
        let at = 50 + 24 * i as i32;
        legend.draw(&Circle::new((15, at), 5, colour.filled()))?;
        legend.draw(&Text::new(label, (28, at - 8), ("sans-serif", 14)))?;
    }
    root.present()?;
    Ok(())
}

/// A representation's segmentation score (docs/EVAL.md, "Segmentation
/// score") on the kitchen's held-out frames, in [0, 1], with its 95%
/// bootstrap interval over the frames of all its pretraining runs.
#[derive(Clone, Debug, serde::Serialize)]
pub struct SegPoint {
    pub row: String,
    pub score: f64,
    pub interval: (f64, f64),
    /// Scored frames, over all runs (and tasks, for a head-masked row).
    pub images: usize,
}

/// The full seed paper's fit over its ViTs: segmentation score vs
/// out-of-domain success (R² and rank correlation), and in-domain vs
/// out-of-domain success (R²).
const PAPER_SEGSCORE_R2: f64 = 0.85;
const PAPER_SEGSCORE_RANK: f64 = 0.90;
const PAPER_IN_DOMAIN_R2: f64 = 0.64;
/// The fewest representations a fit over them is printed for.
const MIN_FIT_POINTS: usize = 3;

/// The segmentation score set beside out-of-domain success: one point per
/// scored representation that the results hold, a scatter plot, R² and the
/// rank correlation with bootstrap intervals over the representations, and
/// the paper's fit for reference. Empty without points.
pub fn segscore_section(results: &[RunResult], points: &[SegPoint], dir: &Path, level: &str) -> Result<String> {
    let rows: Vec<(&SegPoint, Rate, Rate)> = points.iter().filter_map(|p| Some((p, rate(results, &p.row, &unshifted)?, rate(results, &p.row, &shifted)?))).collect();
    if rows.is_empty() {
        return Ok(String::new());
    }
    let x: Vec<f64> = rows.iter().map(|(p, _, _)| 100.0 * p.score).collect();
    let ood: Vec<f64> = rows.iter().map(|(_, _, y)| 100.0 * y.rate()).collect();
    let in_domain: Vec<f64> = rows.iter().map(|(_, d, _)| 100.0 * d.rate()).collect();
    let plotted: Vec<(String, Whiskered, Whiskered)> = rows
        .iter()
        .map(|(p, _, y)| (p.row.clone(), Whiskered { value: 100.0 * p.score, low: 100.0 * p.interval.0, high: 100.0 * p.interval.1 }, Whiskered { value: 100.0 * y.rate(), low: 100.0 * y.lo, high: 100.0 * y.hi }))
        .collect();
    let x_max = (plotted.iter().map(|(_, x, _)| x.high).fold(0.0, f64::max) * 1.2).clamp(10.0, 100.0).ceil();
    let axes = Axes { title: "segmentation score vs out-of-domain success", x_desc: "segmentation score (Jaccard x 100, kitchen frames)", y_desc: "out-of-domain success % (all shifts)", x_max, diagonal: false };
    scatter_plot(&plotted, &axes, &dir.join("segscore.png"))?;
    let table: String = rows.iter().map(|(p, d, y)| format!("| {} | {:.1} [{:.1}, {:.1}] ({} frames) | {} | {} |
", p.row, 100.0 * p.score, 100.0 * p.interval.0, 100.0 * p.interval.1, p.images, d.format(), y.format())).collect();
    // Through two points every line fits exactly (R² 1, rank correlation +-1), so a fit needs three.
    let fit = |name: &str, s: Option<stats::PointStatistic>, paper: f64| match s {
        Some(s) if s.points >= MIN_FIT_POINTS => format!("| {name} | {:.2} [{:.2}, {:.2}] | {paper:.2} |
", s.value, s.low, s.high),
        Some(_) => format!("| {name} | undefined (2 points: any line fits them exactly; a fit needs at least {MIN_FIT_POINTS}) | {paper:.2} |
"),
        None => format!("| {name} | undefined (fewer than 2 points, or one of the two constant) | {paper:.2} |
"),
    };
    let fits = [
        fit("R² of out-of-domain success on the segmentation score", stats::bootstrap_points(&x, &ood, stats::r_squared), PAPER_SEGSCORE_R2),
        fit("rank correlation of the two (Spearman)", stats::bootstrap_points(&x, &ood, stats::spearman), PAPER_SEGSCORE_RANK),
        fit("R² of out-of-domain success on in-domain success", stats::bootstrap_points(&in_domain, &ood, stats::r_squared), PAPER_IN_DOMAIN_R2),
    ]
    .concat();
    let caution = if rows.len() < 8 {
        format!("Only {} representations: the intervals over them are wide and a fit through so few points is no evidence either way; the paper fitted its ViTs (of its 15 pretrained encoders).", rows.len())
    } else {
        format!("{} representations.", rows.len())
    };
    Ok(format!(
        "\n{level} Segmentation score vs out-of-domain success\n\nThe full seed paper's predictor of robustness: how well the last block's attention heads segment the objects of the kitchen's held-out frames (test-stream placements, both views, no shift; the best head per object, Jaccard x 100, 95% bootstrap interval over frames), beside each ViT representation's success (head-masked rows score their one kept head). Intervals of the fits resample the representations. {caution}\n\n| representation | segmentation score | in-domain | out-of-domain |\n|---|---|---|---|\n{table}\n| fit | here [95% interval] | the paper (across its ViTs, PASCAL VOC scores) |\n|---|---|---|\n{fits}\n![segmentation score vs out-of-domain success](segscore.png)\n"
    ))
}

/// The in-domain vs out-of-domain section: the plot and its numbers.
fn domain_section(results: &[RunResult], what: &str, dir: &Path, file: &str, level: &str) -> Result<String> {
    let points = domain_plot(results, &format!("{what}: in-domain vs out-of-domain"), &dir.join(file))?;
    if points.is_empty() {
        return Ok(String::new());
    }
    let rows: String = points.iter().map(|(n, x, y)| format!("| {n} | {} | {} |\n", x.format(), y.format())).collect();
    Ok(format!(
        "\n{level} In-domain vs out-of-domain ({what})\n\nThe seed paper's plot: one point per representation, x its success with no shift, y over all shifts pooled (95% intervals as whiskers); the diagonal is no loss under shift.\n\n| representation | in-domain | out-of-domain |\n|---|---|---|\n{rows}\n![in-domain vs out-of-domain]({file})\n"
    ))
}

/// One task's sections (`results` of that task alone), headed at `level`; figures are named with `suffix`.
fn task_body(dir: &Path, task: Task, p: &Protocol, results: &[RunResult], suffix: &str, level: &str) -> Result<String> {
    let fig2 = figure2(results, &p.shifts);
    let controls: Table = fig2.iter().filter(|(n, _)| CONTROLS.contains(&n.as_str())).cloned().collect();
    let mut md = String::new();
    if !controls.is_empty() {
        md.push_str(&format!("\n{level} Instrument check: the controls\n\n`state`: proprioception + desk offset + the task joint + the hand's position relative to the task's handle (no rendering, the ceiling). `blind`: proprioception only (the floor). `pixels`: the frame at 16 x 16. `privileged`: an encoder trained by egossl to regress the desk offset, the `{}` handle position and the hand's position relative to it from frames.\n\n{}", task.site(), markdown_table(&controls)));
    }
    md.push_str(&format!("\n{level} Figure 2: visual shifts\n\n{}\n![figure 2](figure2{suffix}.png)\n", markdown_table(&fig2)));
    let spread = run_spread(results);
    if !spread.is_empty() {
        md.push_str(&format!("\n{level} Between pretraining runs\n\nEach pretraining run's own rate beside its row's pooled one: the spread between runs of one recipe is part of every pooled interval above.\n\n{spread}"));
    }
    bar_plot(&fig2, &format!("{task} under visual shift: test success (%)"), &dir.join(format!("figure2{suffix}.png")))?;
    md.push_str(&domain_section(results, task.name(), dir, &format!("domain{suffix}.png"), level)?);
    let pairs = comparisons(results);
    if !pairs.is_empty() {
        md.push_str(&format!("\n{level} Paired comparisons\n\nDifference in success over the test starts both rows ran; 95% bootstrap interval resampling each row's pretraining runs on its own, then policy seeds and starts (with all their episodes) for both.\n\n{pairs}"));
    }
    let fig3 = figure3(results, &p.shifts);
    if !fig3.is_empty() {
        md.push_str(&format!(
            "\n{level} Figure 3: head masking\n\nLast block: all heads, only the head whose attention mass is most on the task's fixture (`{}`; `{FIXTURE_HEAD}`), only the head that segments the fixture best (the Jaccard of its 90% patch set, the seed paper's measure; `{SEGMENTING_HEAD}`), only one head other than the first at random. Test success at the chosen checkpoint.\n\n{}\n![figure 3](figure3{suffix}.png)\n{}",
            task.fixture_body(),
            markdown_table(&fig3),
            head_rankings(results)
        ));
        bar_plot(&fig3, "head masking: test success (%)", &dir.join(format!("figure3{suffix}.png")))?;
    }
    let views = viewpoint(results);
    if !views.is_empty() {
        md.push_str(&format!(
            "\n{level} Viewpoint shift\n\nPolicies trained on views {:?}, tested (no scene shift) on the training view and on each other view.\n\n{}\n![viewpoint](viewpoint{suffix}.png)\n",
            view_names(&p.views),
            markdown_table(&views)
        ));
        bar_plot(&views, "viewpoint shift: test success (%)", &dir.join(format!("viewpoint{suffix}.png")))?;
    }
    md.push_str(&format!("\n{level} Checkpoint selection\n\n{}", selection_table(results)));
    Ok(md)
}

pub fn card_evaluation(results_file: &Path, row: &str) -> Result<crate::encoder::card::Evaluation> {
    let (protocol, results) = load_results(results_file)?;
    let figure2 = figure2(&results, &protocol.shifts);
    if !figure2.iter().any(|(name, _)| name == row) {
        let rows: Vec<&str> = figure2.iter().map(|(name, _)| name.as_str()).collect();
        bail!("{} has no row `{row}` (rows: {}); name it with --row", results_file.display(), rows.join(", "));
    }
    let table: Table = figure2.into_iter().filter(|(name, _)| name == row || (name.starts_with("random") && name != row)).collect();
    Ok(crate::encoder::card::Evaluation { results_file: results_file.to_owned(), row: row.to_owned(), table_markdown: markdown_table(&table) })
}

/// docs/RESULTS.md: what each shipped study found, drawn from its results
/// file (`studies` holds each study's name and its results.json, in the
/// order given), so no number there is typed by hand: an overview table
/// (one row per study), then per study each encoder's rate unshifted and
/// under shift and DINO's paired differences from the others.
pub fn results_page(studies: &[(String, Saved)], command: &str) -> String {
    let mut md = format!(
        "# Results\n\nWhat the shipped studies found, generated by `{command}` from their results files (do not edit by hand; \
         docs/STUDY.md says how to run each study). A rate is the share of test episodes that succeeded with its 95% interval, \
         which resamples pretraining runs, policy seeds and starts (docs/EVAL.md, \"Statistics\"); a difference is paired on the \
         starts both rows ran and is outside the noise when its interval excludes zero. Rates pool the study's tasks (each task \
         has the same starts, so that is the mean over tasks).\n\n{}",
        results_overview(studies)
    );
    for (name, saved) in studies {
        let measured = saved.provenance.as_ref().map_or_else(|| "Its results file does not record its commit.".to_owned(), |p| format!("Measured at commit `{}` by `{}`.", p.commit, p.command));
        md.push_str(&format!("\n## `{name}`\n\n{measured}\n\n{}", study_results(saved)));
    }
    md
}

/// The overview table alone (the README shows it too): one row per study.
pub fn results_overview(studies: &[(String, Saved)]) -> String {
    if studies.is_empty() {
        return "No shipped study has a results file yet: `./egossl study recipes/study_demo.toml` makes one (docs/STUDY.md).\n".into();
    }
    let mut md = String::from("| study | protocol | tasks | pretraining runs per row | test starts: no shift / per shift | instrument check | DINO: no shift / all shifts | DINO vs the others under shift |\n|---|---|---|---|---|---|---|---|\n");
    for (name, saved) in studies {
        let results = &saved.runs;
        let tasks = tasks_of(results);
        let runs = names_in_order(results).iter().map(|n| results.iter().filter(|r| &r.encoder == n).filter_map(|r| r.pretrain_seed).collect::<std::collections::BTreeSet<_>>().len().max(1)).max().unwrap_or(0);
        let dino = dino_row(results).map_or_else(|| "—".to_owned(), |d| format!("{} / {}", share(&rate(results, &d, &unshifted)), share(&rate(results, &d, &shifted))));
        let p = &saved.protocol;
        md.push_str(&format!(
            "| `{name}` | {} | {} | {runs} | {} / {} | {} | {dino} | {} |\n",
            p.name,
            tasks.iter().map(|t| format!("`{t}`")).collect::<Vec<_>>().join(", "),
            p.episodes,
            p.shift_episodes,
            verdict_per_task(results),
            dino_verdict(results),
        ));
    }
    md
}

fn share(r: &Option<Rate>) -> String {
    r.as_ref().map_or_else(|| "—".to_owned(), |r| format!("{:.1}%", 100.0 * r.rate()))
}

/// `passed`, or `failed (task: the failed conditions' count)` for each task whose check fails.
fn verdict_per_task(results: &[RunResult]) -> String {
    let tasks = tasks_of(results);
    let failed: Vec<String> = tasks
        .iter()
        .filter_map(|&t| {
            let task_results = of_task(results, t);
            let (passed, checks) = instrument_check(&task_results);
            (!passed).then(|| format!("`{t}`: {} of {} conditions", checks.iter().filter(|c| !c.0).count(), checks.len()))
        })
        .collect();
    if failed.is_empty() { "passed".into() } else { format!("failed ({})", failed.join("; ")) }
}

/// The pretrained (non-control) rows, and DINO's among them.
fn encoder_rows(results: &[RunResult]) -> Vec<String> {
    names_in_order(results).into_iter().filter(|n| !is_masked(n) && !CONTROLS.contains(&n.as_str())).collect()
}

fn dino_row(results: &[RunResult]) -> Option<String> {
    encoder_rows(results).into_iter().find(|n| n.starts_with("dino"))
}

/// Under shift, which rows DINO is ahead of or behind outside the noise; `no DINO row` without one.
fn dino_verdict(results: &[RunResult]) -> String {
    let Some(dino) = dino_row(results) else { return "no DINO row".into() };
    let (mut ahead, mut behind) = (Vec::new(), Vec::new());
    for other in encoder_rows(results).into_iter().filter(|n| *n != dino) {
        match compare(results, &dino, &other, &shifted) {
            Some(p) if p.lo > 0.0 => ahead.push(other),
            Some(p) if p.hi < 0.0 => behind.push(other),
            _ => {}
        }
    }
    match (ahead.is_empty(), behind.is_empty()) {
        (true, true) => "separates from no other encoder".into(),
        _ => [("ahead of", &ahead), ("behind", &behind)].iter().filter(|(_, v)| !v.is_empty()).map(|(w, v)| format!("{w} {}", v.join(", "))).collect::<Vec<_>>().join("; "),
    }
}

fn percent(r: &Option<Rate>) -> String {
    r.as_ref().map_or_else(|| "—".to_owned(), |r| format!("{:.1}% ({:.1}–{:.1}; {}/{})", 100.0 * r.rate(), 100.0 * r.lo, 100.0 * r.hi, r.k, r.n))
}

fn points(p: &Option<Paired>) -> String {
    match p {
        Some(p) => format!("{:+.1} ({:+.1} to {:+.1}): {}", 100.0 * p.diff, 100.0 * p.lo, 100.0 * p.hi, if p.separates() { "**outside the noise**" } else { "within the noise" }),
        None => "no shared starts".into(),
    }
}

/// One study's section: every row's rates (controls last), DINO's differences, the instrument check's conditions.
fn study_results(saved: &Saved) -> String {
    let results = &saved.runs;
    let mut rows = encoder_rows(results);
    rows.extend(names_in_order(results).into_iter().filter(|n| CONTROLS.contains(&n.as_str())));
    let mut md = String::from("| row | no shift | all shifts |\n|---|---|---|\n");
    for row in &rows {
        md.push_str(&format!("| {row} | {} | {} |\n", percent(&rate(results, row, &unshifted)), percent(&rate(results, row, &shifted))));
    }
    if let Some(dino) = dino_row(results) {
        md.push_str(&format!("\n| {dino} − row | no shift (points) | all shifts (points) |\n|---|---|---|\n"));
        for other in encoder_rows(results).into_iter().filter(|n| *n != dino) {
            md.push_str(&format!("| {dino} − {other} | {} | {} |\n", points(&compare(results, &dino, &other, &unshifted)), points(&compare(results, &dino, &other, &shifted))));
        }
    }
    let tasks = tasks_of(results);
    md.push_str("\nInstrument check (docs/EVAL.md, \"Controls\"):\n\n");
    for &task in &tasks {
        let task_results = of_task(results, task);
        for (passed, line) in instrument_check(&task_results).1 {
            md.push_str(&format!("- `{task}` {}: {line}\n", if passed { "passes" } else { "**fails**" }));
        }
    }
    md.push_str(&failed_paragraph(&saved.failed));
    md
}

/// The name a results file's study goes by: `NAME` for `.../NAME/eval/results.json` (a study folder's), else the file's stem.
pub fn study_name(file: &Path) -> String {
    let in_study = file.file_name().is_some_and(|f| f == "results.json") && file.parent().and_then(Path::file_name).is_some_and(|d| d == "eval");
    let study = file.parent().and_then(Path::parent).and_then(Path::file_name).filter(|_| in_study);
    study.or(file.file_stem()).map_or_else(|| file.display().to_string(), |n| n.to_string_lossy().into_owned())
}

/// The results files `sources` names: each a results file, or a folder whose `*.json` files are taken in name order.
pub fn results_files(sources: &[std::path::PathBuf]) -> Result<Vec<std::path::PathBuf>> {
    let mut files = Vec::new();
    for source in sources {
        if !source.is_dir() {
            files.push(source.clone());
            continue;
        }
        let listing = std::fs::read_dir(source).with_context(|| format!("cannot list {}", source.display()))?;
        let mut found: Vec<std::path::PathBuf> = listing.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| e == "json")).collect();
        found.sort();
        files.extend(found);
    }
    Ok(files)
}

/// The command that writes `out` from `files` (the page names it).
pub fn results_command(files: &[std::path::PathBuf], out: &Path) -> String {
    let files: Vec<String> = files.iter().map(|f| f.display().to_string()).collect();
    format!("egossl results {} --out {}", files.join(" "), out.display())
}
