//! Training logs: TensorBoard event files (tboard), a JSONL file with one
//! record per logged step for scripts, and PNG-encoded input crops.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;

use anyhow::{anyhow, Result};
use serde::Serialize;

pub struct RunLog {
    tb: tboard::EventWriter<std::fs::File>,
    jsonl: std::fs::File,
}

#[derive(Serialize)]
struct Record<'a> {
    step: u64,
    #[serde(flatten)]
    values: &'a BTreeMap<String, f64>,
}

impl RunLog {
    /// Opens `run_dir/tb/` (a new event file) and appends to `run_dir/log.jsonl`.
    pub fn open(run_dir: &Path) -> Result<Self> {
        let dir = super::RunDir::new(run_dir);
        let tb = tboard::EventWriter::create(dir.tensorboard()).map_err(|e| anyhow!("cannot create TensorBoard log: {e}"))?;
        let jsonl = std::fs::OpenOptions::new().create(true).append(true).open(dir.log())?;
        Ok(Self { tb, jsonl })
    }

    /// A training run's log continuing from `step`: `log.jsonl` keeps only the
    /// records up to `step` (none for a fresh start), so a resumed run's log
    /// holds each step once, however often it was killed and replayed; a line
    /// a kill cut short is dropped.
    pub fn open_at_step(run_dir: &Path, step: u64) -> Result<Self> {
        let path = super::RunDir::new(run_dir).log();
        if let Ok(text) = std::fs::read_to_string(&path) {
            let kept: String = text
                .split_inclusive('\n')
                .filter(|line| line.ends_with('\n'))
                .filter(|line| serde_json::from_str::<serde_json::Value>(line).ok().and_then(|v| v["step"].as_u64()).is_some_and(|s| s <= step))
                .collect();
            if kept.len() != text.len() {
                crate::util::write_atomic(&path, kept.as_bytes())?;
            }
        }
        Self::open(run_dir)
    }

    /// Every value as a TensorBoard scalar (`tag` = key) and one JSONL line.
    pub fn scalars(&mut self, step: u64, values: &BTreeMap<String, f64>) -> Result<()> {
        for (tag, v) in values {
            self.tb.write_scalar(step as i64, tag, *v as f32).map_err(|e| anyhow!("TensorBoard write: {e}"))?;
        }
        self.tb.flush().map_err(|e| anyhow!("TensorBoard flush: {e}"))?;
        writeln!(self.jsonl, "{}", serde_json::to_string(&Record { step, values })?)?;
        Ok(())
    }

    pub fn image(&mut self, step: u64, tag: &str, image: &image::RgbImage) -> Result<()> {
        let mut png = Vec::new();
        image.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)?;
        self.tb
            .write_image(step as i64, tag, image.width() as i32, image.height() as i32, 3, png)
            .map_err(|e| anyhow!("TensorBoard image: {e}"))?;
        Ok(())
    }
}
