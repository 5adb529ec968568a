//! `egossl embed`: images of a folder or frames of a video through an
//! encoder, one batch at a time, into a safetensors file.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use tch::{Kind, Tensor};

use super::weights::write_safetensors;
use super::Encoder;

/// What `embed` reads.
pub enum EmbedInput {
    /// Every .png / .jpg / .jpeg in a folder, by name.
    Images(PathBuf),
    /// Frames of a video sampled at `fps`.
    Video { file: PathBuf, fps: f64 },
}

/// `egossl embed`: one row per image or sampled frame into a safetensors
/// file (`embeddings` [N, D]; video: `timestamps` [N]; metadata `names`
/// (JSON list), `source`, `pooling`). Images are read and video frames
/// decoded one batch at a time, so memory is bounded by the batch size
/// whatever the input's length.
pub fn embed(encoder: &Encoder, input: &EmbedInput, out: &Path, batch_size: usize, progress: bool) -> Result<usize> {
    let batch_size = batch_size.max(1);
    let (names, timestamps, mut read_batch): (Vec<String>, Option<Vec<f64>>, Box<dyn FnMut(std::ops::Range<usize>) -> Result<Vec<image::RgbImage>>>) = match input {
        EmbedInput::Images(dir) => {
            let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
                .with_context(|| format!("cannot list {}", dir.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().and_then(|e| e.to_str()).is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_lowercase().as_str())))
                .collect();
            files.sort();
            let names = files.iter().map(|f| f.file_name().unwrap_or_default().to_string_lossy().into_owned()).collect();
            let read = move |range: std::ops::Range<usize>| files[range].iter().map(|f| Ok(image::open(f).with_context(|| format!("cannot read {}", f.display()))?.to_rgb8())).collect();
            (names, None, Box::new(read))
        }
        EmbedInput::Video { file, fps } => {
            if !(*fps > 0.0 && fps.is_finite()) {
                bail!("--fps must be a positive number of frames per second (got {fps})");
            }
            let mut reader = crate::data::video::VideoReader::open(file, 0)?;
            let duration = reader.info().duration_sec;
            let times: Vec<f64> = (0..).map(|i| i as f64 / fps).take_while(|t| *t < duration).collect();
            let names = times.iter().map(|t| format!("{}@{t:.3}", file.display())).collect();
            let batch_times = times.clone();
            let read = move |range: std::ops::Range<usize>| reader.frames_at(&batch_times[range], crate::data::video::FrameSize::Native);
            (names, Some(times), Box::new(read))
        }
    };
    if names.is_empty() {
        bail!("nothing to embed");
    }
    let bar = crate::progress::Progress::new_if(progress, names.len() as u64, "embed", "images");
    let mut rows = Vec::new();
    for start in (0..names.len()).step_by(batch_size) {
        let chunk = read_batch(start..(start + batch_size).min(names.len()))?;
        rows.push(encoder.embed_images(&chunk));
        bar.inc(chunk.len() as u64);
    }
    bar.finish();
    let mut tensors = vec![("embeddings".to_owned(), Tensor::cat(&rows, 0))];
    if let Some(t) = timestamps {
        tensors.push(("timestamps".to_owned(), Tensor::from_slice(&t).to_kind(Kind::Float)));
    }
    let metadata = HashMap::from([
        ("names".to_owned(), serde_json::to_string(&names)?),
        ("pooling".to_owned(), format!("{:?}", encoder.config.pooling).to_lowercase()),
        ("source".to_owned(), serde_json::to_string(&encoder.config.source)?),
    ]);
    write_safetensors(out, &tensors, metadata)?;
    Ok(names.len())
}
