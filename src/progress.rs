//! Progress of long work. In a terminal: an indicatif bar with rate and
//! ETA. Where stderr is not a terminal (SLURM, nohup, CI, `| tee`), where a
//! bar would be hidden: one plain line to stderr every
//! `EGOSSL_PROGRESS_SECS` seconds (default 30) and one at the end, with the
//! count, rate, ETA and the caller's message (training puts its loss, lr,
//! data-wait fraction and peak memory there), which a job log keeps and
//! `grep` finds.

use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

pub struct Progress {
    bar: ProgressBar,
    plain: Option<Mutex<Plain>>,
    label: String,
    unit: String,
}

struct Plain {
    started: Instant,
    last_line: Instant,
    every: Duration,
    start_position: u64,
    position: u64,
    total: u64,
    message: String,
}

/// Seconds between plain progress lines.
fn interval() -> Duration {
    // A bad value was refused at start-up (`util::check_environment`).
    let secs = crate::util::env_number("EGOSSL_PROGRESS_SECS").ok().flatten().unwrap_or(30.0);
    Duration::from_secs_f64(secs)
}

/// "1h02m", "3m05s", "12s".
pub fn duration_text(secs: f64) -> String {
    if !secs.is_finite() {
        return "?".into();
    }
    let s = secs.round() as u64;
    match (s / 3600, s % 3600 / 60, s % 60) {
        (0, 0, s) => format!("{s}s"),
        (0, m, s) => format!("{m}m{s:02}s"),
        (h, m, _) => format!("{h}h{m:02}m"),
    }
}

impl Progress {
    /// Progress over `total` `unit`s of work named `label`.
    pub fn new(total: u64, label: &str, unit: &str) -> Self {
        let terminal = std::io::stderr().is_terminal();
        let bar = if terminal { ProgressBar::new(total) } else { ProgressBar::hidden() };
        let template = format!("{label} {{bar:30}} {{pos}}/{{len}} {unit}  {{per_sec}}  ETA {{eta}}  {{msg}}");
        bar.set_style(ProgressStyle::with_template(&template).expect("a valid template"));
        let now = Instant::now();
        let plain = (!terminal).then(|| Mutex::new(Plain { started: now, last_line: now, every: interval(), start_position: 0, position: 0, total, message: String::new() }));
        Self { bar, plain, label: label.to_owned(), unit: unit.to_owned() }
    }

    /// Progress that shows nothing.
    pub fn hidden() -> Self {
        Self { bar: ProgressBar::hidden(), plain: None, label: String::new(), unit: String::new() }
    }

    /// `new` when `show`, else `hidden`.
    pub fn new_if(show: bool, total: u64, label: &str, unit: &str) -> Self {
        if show {
            Self::new(total, label, unit)
        } else {
            Self::hidden()
        }
    }

    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.update(|p| p.position += n);
    }

    /// Where the work starts or now is (a resumed run starts past 0; rates count from there).
    pub fn set_position(&self, position: u64) {
        self.bar.set_position(position);
        self.update(|p| {
            if p.position == 0 && p.start_position == 0 {
                p.start_position = position;
            }
            p.position = position;
        });
    }

    pub fn set_message(&self, message: impl Into<String>) {
        let message = message.into();
        if let Some(plain) = &self.plain {
            plain.lock().unwrap_or_else(|e| e.into_inner()).message = message.clone();
        }
        self.bar.set_message(message);
    }

    /// `set_message` that also prints the plain line when the interval has
    /// passed: for work whose position moves rarely (an eval cell takes minutes).
    pub fn note(&self, message: impl Into<String>) {
        let message = message.into();
        self.bar.set_message(message.clone());
        self.update(|p| p.message = message);
    }

    /// Clears the bar; a plain log gets its last line.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
        if let Some(plain) = &self.plain {
            let p = plain.lock().unwrap_or_else(|e| e.into_inner());
            eprintln!("{}", self.line(&p, true));
        }
    }

    fn update(&self, change: impl FnOnce(&mut Plain)) {
        let Some(plain) = &self.plain else { return };
        let mut p = plain.lock().unwrap_or_else(|e| e.into_inner());
        change(&mut p);
        if p.last_line.elapsed() >= p.every {
            p.last_line = Instant::now();
            eprintln!("{}", self.line(&p, false));
        }
    }

    fn line(&self, p: &Plain, done: bool) -> String {
        let secs = p.started.elapsed().as_secs_f64();
        let rate = (p.position - p.start_position.min(p.position)) as f64 / secs.max(1e-9);
        let percent = if p.total > 0 { 100.0 * p.position as f64 / p.total as f64 } else { 100.0 };
        let when = if done { format!("done in {}", duration_text(secs)) } else { format!("ETA {}", duration_text(p.total.saturating_sub(p.position) as f64 / rate)) };
        let message = if p.message.is_empty() { String::new() } else { format!("  {}", p.message) };
        format!("[{}] {}/{} {} ({percent:.0}%)  {rate:.3} {}/s  {when}{message}", self.label, p.position, p.total, self.unit, self.unit)
    }
}
