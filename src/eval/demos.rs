//! Demonstrations and episode outcomes, as the probe keeps them whatever
//! recorded them: a demo holds, per step, the frame of each view, the joint
//! positions, the task state and the expert's action; `save` writes one as
//! `DIR/demo_{seed}/{front,left,right}/{step:03}.png` (lossless, one frame
//! per step) + `steps.safetensors` (`proprio` [T, 9], `state` [T, 7],
//! `actions` [T, 9]) + `meta.json`, and `load` reads it back. `fetch` is the
//! demo cache: it reads a demo back or has the simulator record it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use tch::Tensor;

use super::kitchen::task::Task;
use super::kitchen::{Placement, TaskState, View, TASK_STATE_LEN};

/// Outcome of one episode.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    pub success: bool,
    /// Steps taken (the episode stops at success).
    pub steps: usize,
    /// The furthest the task joint moved towards its goal (the simulator's measure: the sliding door's opening in m, a hinge's angle in rad).
    #[serde(alias = "max_opening")]
    pub max_progress: f64,
    /// The step at which the episode became a success.
    #[serde(default)]
    pub success_step: Option<usize>,
}

/// Rows of `N` values (joint positions, actions, task states) as a float tensor [T, N].
pub fn rows<const N: usize>(v: &[[f64; N]]) -> Tensor {
    let flat: Vec<f32> = v.iter().flat_map(|r| r.iter().map(|&x| x as f32)).collect();
    Tensor::from_slice(&flat).view([v.len() as i64, N as i64])
}

/// One recorded demonstration.
pub struct Demo {
    pub seed: u64,
    pub task: Task,
    pub placement: Placement,
    /// Per view, one frame per step.
    pub frames: Vec<(View, Vec<image::RgbImage>)>,
    pub proprio: Vec<[f64; 9]>,
    /// Per step, `Kitchen::task_state` (desk offset, task joint, hand minus handle).
    pub states: Vec<TaskState>,
    pub actions: Vec<[f64; 9]>,
    pub episode: Episode,
    /// The horizon it was recorded with.
    pub horizon: usize,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct DemoMeta {
    seed: u64,
    placement: Placement,
    episode: Episode,
    views: Vec<View>,
    image_size: usize,
    /// The task it demonstrates (older demos: the sliding door).
    #[serde(default = "super::kitchen::task::sliding_door")]
    task: Task,
    /// The environment code it was recorded with (`fingerprint::environment`); a demo of other code is recorded again.
    #[serde(default)]
    env: String,
    /// The horizon it was recorded with (0 in older demos: recorded again).
    #[serde(default)]
    horizon: usize,
}

pub fn demo_dir(root: &Path, seed: u64) -> PathBuf {
    root.join(format!("demo_{seed:05}"))
}

fn unrows<const N: usize>(t: &Tensor) -> Result<Vec<[f64; N]>> {
    let flat = Vec::<f32>::try_from(t.flatten(0, -1))?;
    Ok(flat.chunks(N).map(|c| std::array::from_fn(|i| c[i] as f64)).collect())
}

fn frame_file(dir: &Path, view: View, step: usize) -> PathBuf {
    dir.join(view.name()).join(format!("{step:03}.png"))
}

impl Demo {
    /// Writes the demo folder atomically (a temp folder renamed into place).
    /// Frames are PNG files, so BC trains on exactly the pixels rollouts render.
    pub fn save(&self, root: &Path) -> Result<PathBuf> {
        let dest = demo_dir(root, self.seed);
        let tmp = root.join(format!(".demo_{:05}.tmp", self.seed));
        let _ = std::fs::remove_dir_all(&tmp);
        crate::util::create_dir_all(&tmp)?;
        let size = self.frames.first().and_then(|(_, f)| f.first()).map(|f| f.width()).unwrap_or(0);
        for (view, list) in &self.frames {
            crate::util::create_dir_all(tmp.join(view.name()))?;
            for (step, f) in list.iter().enumerate() {
                f.save(frame_file(&tmp, *view, step))?;
            }
        }
        Tensor::write_safetensors(&[("proprio", rows(&self.proprio)), ("state", rows(&self.states)), ("actions", rows(&self.actions))], tmp.join("steps.safetensors"))?;
        let meta = DemoMeta { seed: self.seed, task: self.task, placement: self.placement, episode: self.episode.clone(), views: self.frames.iter().map(|(v, _)| *v).collect(), image_size: size as usize, env: super::fingerprint::environment(), horizon: self.horizon };
        crate::util::write_atomic(&tmp.join("meta.json"), serde_json::to_string_pretty(&meta)?.as_bytes())?;
        let _ = std::fs::remove_dir_all(&dest);
        std::fs::rename(&tmp, &dest)?;
        Ok(dest)
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let meta: DemoMeta = serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).with_context(|| format!("{}: no meta.json", dir.display()))?)?;
        let env = super::fingerprint::environment();
        if meta.env != env {
            anyhow::bail!("recorded with environment code `{}`, not this build's `{env}`", meta.env);
        }
        let steps: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(dir.join("steps.safetensors"))?.into_iter().collect();
        let get = |name: &str| steps.get(name).with_context(|| format!("{}: steps.safetensors has no `{name}`", dir.display()));
        let proprio = unrows::<9>(get("proprio")?)?;
        let states = unrows::<TASK_STATE_LEN>(get("state")?)?;
        let actions = unrows::<9>(get("actions")?)?;
        if states.len() != proprio.len() || actions.len() != proprio.len() {
            anyhow::bail!("{}: proprio, state and actions differ in length", dir.display());
        }
        let mut frames = Vec::new();
        for view in &meta.views {
            let list = (0..proprio.len())
                .map(|step| {
                    let path = frame_file(dir, *view, step);
                    Ok(image::open(&path).with_context(|| path.display().to_string())?.to_rgb8())
                })
                .collect::<Result<Vec<_>>>()?;
            frames.push((*view, list));
        }
        Ok(Self { seed: meta.seed, task: meta.task, placement: meta.placement, frames, proprio, states, actions, episode: meta.episode, horizon: meta.horizon })
    }

    /// The demo of `task` from placement `seed` in the cache at `root`, or
    /// `record`ed now (and saved) when it is missing, lacks a view, is of
    /// another task, horizon or environment code, or is unreadable (the
    /// cache folder is per image size and task); with whether it was recorded now.
    pub fn fetch(root: &Path, seed: u64, task: Task, views: &[View], horizon: usize, record: impl FnOnce() -> Result<Demo>) -> Result<(Self, bool)> {
        let dir = demo_dir(root, seed);
        if dir.join("meta.json").is_file() {
            match Self::load(&dir) {
                Ok(demo) if demo.task == task && demo.horizon == horizon && views.iter().all(|v| demo.frames.iter().any(|(w, _)| w == v)) => return Ok((demo, false)),
                Ok(_) => {}
                Err(e) => eprintln!("[eval] cached demo {} is unusable ({e:#}); recording it again", dir.display()),
            }
        }
        let demo = record()?;
        crate::util::create_dir_all(root)?;
        demo.save(root)?;
        Ok((demo, true))
    }
}
