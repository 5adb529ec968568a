//! The scripted expert for the sliding door and its demonstrations.
//!
//! Damped-least-squares IK (lambda 0.05) on the `end_effector` site, 6-D
//! with the start orientation held, Cartesian error capped at 3 cm per
//! step; the joint change goes out as a velocity command dq / (2 rad/s x
//! 0.08 s); fingers held closed. Waypoints relative to the door handle
//! (`slide_site`): 8 cm left (-x) and 15 cm in front (-y); 6 cm left at the
//! handle's depth; then push along +x until the door is fully open.
//! Waypoints are checked on x and y only (position actuators sag ~2 cm in z).
//!
//! A demonstration holds, per step, the frame of each view, the 9 joint
//! positions and the action; `record` writes one as
//! `DIR/demo_{seed}/{front,left,right}.mp4` (H.264, one frame per step) +
//! `steps.safetensors` (`proprio` [T, 9], `actions` [T, 9]) + `meta.json`,
//! and `load` reads it back.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use tch::Tensor;

use super::kitchen::{Kitchen, Placement, View, DT, MAX_JOINT_VELOCITY};

const LAMBDA: f64 = 0.05;
const MAX_CARTESIAN_STEP: f64 = 0.03;
const WAYPOINT_TOLERANCE: f64 = 0.015;

/// Solves A x = b for a small dense system (Gaussian elimination, partial pivoting).
fn solve(mut a: Vec<Vec<f64>>, mut b: Vec<f64>) -> Vec<f64> {
    let n = b.len();
    for col in 0..n {
        let pivot = (col..n).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs())).unwrap_or(col);
        a.swap(col, pivot);
        b.swap(col, pivot);
        for row in col + 1..n {
            let f = a[row][col] / a[col][col];
            for k in col..n {
                a[row][k] -= f * a[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = vec![0.0; n];
    for row in (0..n).rev() {
        let s: f64 = (row + 1..n).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    x
}

/// Rotation error taking orientation `current` to `target` (row-major 3x3): 0.5 sum_i c_i x t_i over columns.
fn orientation_error(current: &[f64; 9], target: &[f64; 9]) -> [f64; 3] {
    let col = |m: &[f64; 9], j: usize| [m[j], m[3 + j], m[6 + j]];
    let mut e = [0.0; 3];
    for j in 0..3 {
        let (c, t) = (col(current, j), col(target, j));
        e[0] += 0.5 * (c[1] * t[2] - c[2] * t[1]);
        e[1] += 0.5 * (c[2] * t[0] - c[0] * t[2]);
        e[2] += 0.5 * (c[0] * t[1] - c[1] * t[0]);
    }
    e
}

/// The expert's phase.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    Approach,
    Align,
    Push,
}

pub struct Expert {
    phase: Phase,
    orientation: [f64; 9],
}

impl Expert {
    /// Starts holding the hand's current orientation.
    pub fn new(env: &Kitchen) -> Self {
        Self { phase: Phase::Approach, orientation: env.data.site_xmat()[env.hand_site] }
    }

    fn target(&mut self, env: &Kitchen) -> [f64; 3] {
        let hand = env.site_pos(env.hand_site);
        let handle = env.site_pos(env.handle_site);
        let offset = |dx: f64, dy: f64| [handle[0] + dx, handle[1] + dy, handle[2]];
        let reached = |t: [f64; 3]| ((hand[0] - t[0]).powi(2) + (hand[1] - t[1]).powi(2)).sqrt() < WAYPOINT_TOLERANCE;
        if self.phase == Phase::Approach && reached(offset(-0.08, -0.15)) {
            self.phase = Phase::Align;
        }
        if self.phase == Phase::Align && reached(offset(-0.06, 0.0)) {
            self.phase = Phase::Push;
        }
        match self.phase {
            Phase::Approach => offset(-0.08, -0.15),
            Phase::Align => offset(-0.06, 0.0),
            Phase::Push => [hand[0] + MAX_CARTESIAN_STEP, handle[1], handle[2]],
        }
    }

    /// The action for the current state: 9 joint velocities in [-1, 1].
    pub fn act(&mut self, env: &Kitchen) -> [f64; 9] {
        let target = self.target(env);
        let hand = env.site_pos(env.hand_site);
        let mut err = [0.0; 6];
        let dist = ((0..3).map(|i| (target[i] - hand[i]).powi(2)).sum::<f64>()).sqrt();
        let scale = if dist > MAX_CARTESIAN_STEP { MAX_CARTESIAN_STEP / dist } else { 1.0 };
        for i in 0..3 {
            err[i] = (target[i] - hand[i]) * scale;
        }
        let rot = orientation_error(&env.data.site_xmat()[env.hand_site], &self.orientation);
        err[3..].copy_from_slice(&rot);
        let (jacp, jacr) = env.data.jac_site(true, true, env.hand_site);
        let nv = env.model().ffi().nv as usize;
        let jac: Vec<[f64; 7]> = (0..6)
            .map(|r| {
                let row = if r < 3 { &jacp[r * nv..] } else { &jacr[(r - 3) * nv..] };
                std::array::from_fn(|c| row[c])
            })
            .collect();
        // dq = J^T (J J^T + lambda^2 I)^-1 e
        let jjt: Vec<Vec<f64>> =
            (0..6).map(|i| (0..6).map(|j| (0..7).map(|k| jac[i][k] * jac[j][k]).sum::<f64>() + if i == j { LAMBDA * LAMBDA } else { 0.0 }).collect()).collect();
        let y = solve(jjt, err.to_vec());
        let q = env.proprio();
        std::array::from_fn(|k| {
            let v = if k < 7 { (0..6).map(|i| jac[i][k] * y[i]).sum::<f64>() / (MAX_JOINT_VELOCITY * DT) } else { -q[k] / (MAX_JOINT_VELOCITY * DT) };
            v.clamp(-1.0, 1.0)
        })
    }
}

/// Outcome of one episode.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    pub success: bool,
    pub steps: usize,
    pub max_opening: f64,
}

/// Runs the expert for up to `horizon` steps (stopping at success), calling
/// `record(env, action)` before each step.
pub fn run_expert(env: &mut Kitchen, placement: &Placement, horizon: usize, mut record: impl FnMut(&mut Kitchen, &[f64; 9]) -> Result<()>) -> Result<Episode> {
    env.reset(placement);
    let mut expert = Expert::new(env);
    let mut max_opening = env.door_opening();
    for _ in 0..horizon {
        let action = expert.act(env);
        record(env, &action)?;
        env.step(&action);
        max_opening = max_opening.max(env.door_opening());
        if env.success() {
            break;
        }
    }
    Ok(Episode { success: env.success(), steps: env.steps, max_opening })
}

/// Rows of 9 values (joint positions, actions) as a float tensor [T, 9].
pub fn rows(v: &[[f64; 9]]) -> Tensor {
    let flat: Vec<f32> = v.iter().flat_map(|r| r.iter().map(|&x| x as f32)).collect();
    Tensor::from_slice(&flat).view([v.len() as i64, 9])
}

/// One recorded demonstration.
pub struct Demo {
    pub seed: u64,
    pub placement: Placement,
    /// Per view, one frame per step.
    pub frames: Vec<(View, Vec<image::RgbImage>)>,
    pub proprio: Vec<[f64; 9]>,
    pub actions: Vec<[f64; 9]>,
    pub episode: Episode,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct DemoMeta {
    seed: u64,
    placement: Placement,
    episode: Episode,
    views: Vec<View>,
    image_size: usize,
}

pub fn demo_dir(root: &Path, seed: u64) -> PathBuf {
    root.join(format!("demo_{seed:05}"))
}

/// Records the expert from placement `seed`, rendering `views`.
pub fn record(env: &mut Kitchen, seed: u64, views: &[View], horizon: usize) -> Result<Demo> {
    let placement = Placement::sample(seed);
    let mut frames: Vec<(View, Vec<image::RgbImage>)> = views.iter().map(|v| (*v, Vec::new())).collect();
    let (mut proprio, mut actions) = (Vec::new(), Vec::new());
    let episode = run_expert(env, &placement, horizon, |env, action| {
        for (view, list) in frames.iter_mut() {
            list.push(env.render(*view)?);
        }
        proprio.push(env.proprio());
        actions.push(*action);
        Ok(())
    })?;
    Ok(Demo { seed, placement, frames, proprio, actions, episode })
}

fn unrows(t: &Tensor) -> Result<Vec<[f64; 9]>> {
    let flat = Vec::<f32>::try_from(t.flatten(0, -1))?;
    Ok(flat.chunks(9).map(|c| std::array::from_fn(|i| c[i] as f64)).collect())
}

impl Demo {
    /// Writes the demo folder atomically (a temp folder renamed into place).
    pub fn save(&self, root: &Path) -> Result<PathBuf> {
        let dest = demo_dir(root, self.seed);
        let tmp = root.join(format!(".demo_{:05}.tmp", self.seed));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp)?;
        let size = self.frames.first().and_then(|(_, f)| f.first()).map(|f| f.width()).unwrap_or(0);
        for (view, list) in &self.frames {
            let mut writer = crate::data::video::VideoWriter::create(&tmp.join(format!("{}.mp4", view.name())), size, size, 12, 1)?;
            for f in list {
                writer.push(f)?;
            }
            writer.finish()?;
        }
        Tensor::write_safetensors(&[("proprio", rows(&self.proprio)), ("actions", rows(&self.actions))], tmp.join("steps.safetensors"))?;
        let meta = DemoMeta { seed: self.seed, placement: self.placement, episode: self.episode.clone(), views: self.frames.iter().map(|(v, _)| *v).collect(), image_size: size as usize };
        crate::util::write_atomic(&tmp.join("meta.json"), serde_json::to_string_pretty(&meta)?.as_bytes())?;
        let _ = std::fs::remove_dir_all(&dest);
        std::fs::rename(&tmp, &dest)?;
        Ok(dest)
    }

    pub fn load(dir: &Path) -> Result<Self> {
        let meta: DemoMeta = serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).with_context(|| format!("{}: no meta.json", dir.display()))?)?;
        let steps: std::collections::HashMap<String, Tensor> = Tensor::read_safetensors(dir.join("steps.safetensors"))?.into_iter().collect();
        let proprio = unrows(&steps["proprio"])?;
        let actions = unrows(&steps["actions"])?;
        let mut frames = Vec::new();
        for view in &meta.views {
            let mut reader = crate::data::video::VideoReader::open(&dir.join(format!("{}.mp4", view.name())), 1)?;
            let times: Vec<f64> = (0..proprio.len()).map(|i| i as f64 / 12.0).collect();
            frames.push((*view, reader.frames_at(&times, crate::data::video::FrameSize::Native)?));
        }
        Ok(Self { seed: meta.seed, placement: meta.placement, frames, proprio, actions, episode: meta.episode })
    }

    /// The demo from the cache, recorded first when missing, lacking a view, or unreadable.
    pub fn cached(env: &mut Kitchen, root: &Path, seed: u64, views: &[View], horizon: usize) -> Result<Self> {
        let dir = demo_dir(root, seed);
        if dir.join("meta.json").is_file() {
            match Self::load(&dir) {
                Ok(demo) if views.iter().all(|v| demo.frames.iter().any(|(w, _)| w == v)) => return Ok(demo),
                Ok(_) => {}
                Err(e) => eprintln!("[eval] cached demo {} is unreadable ({e:#}); recording it again", dir.display()),
            }
        }
        let demo = record(env, seed, views, horizon)?;
        std::fs::create_dir_all(root)?;
        demo.save(root)?;
        Ok(demo)
    }
}
