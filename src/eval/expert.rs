//! The scripted expert for the sliding door and its demonstrations.
//!
//! Damped-least-squares IK (lambda 0.05) on the `end_effector` site, 6-D
//! with the start orientation weighted 0.01 (held loosely), Cartesian error
//! capped at 12 cm per step; the joint change goes out at twice its size as
//! a velocity command 2 dq / (2 pi rad/s x 0.08 s), because the damped
//! joints (damping 100, force limit 87 N m) reach about half of a step's
//! target; fingers held closed. Waypoints relative to the door handle
//! (`slide_site`): 8 cm left (-x) and 8 cm in front (-y); 6 cm left at the
//! handle's depth; then push along +x. Waypoints are checked on x and y
//! only (position actuators sag ~2 cm in z). Over 100 randomised starts it
//! succeeds 100 times within the 50-step horizon (median 38 steps).
//!
//! Demos are recorded with Gaussian noise (`DEMO_NOISE_SIGMA`) on the
//! executed arm commands and the clean expert action as the label, so BC
//! sees how the expert recovers from states off its own path.
//!
//! A demonstration holds, per step, the frame of each view, the 9 joint
//! positions, the task state and the action; `save` writes one as
//! `DIR/demo_{seed}/{front,left,right}/{step:03}.png` (lossless, one frame
//! per step) + `steps.safetensors` (`proprio` [T, 9], `state` [T, 4],
//! `actions` [T, 9]) + `meta.json`, and `load` reads it back.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use tch::Tensor;

use super::kitchen::{Kitchen, Placement, View, DT, MAX_JOINT_VELOCITY};

const LAMBDA: f64 = 0.05;
/// Cartesian error handed to the IK per step (the joints' force limits, 87 N m against damping 100, cap what is reached).
const MAX_CARTESIAN_STEP: f64 = 0.12;
/// Weight of the orientation rows in the IK: small, so the arm need not fight to hold the start orientation.
const ORIENTATION_WEIGHT: f64 = 0.01;
/// The joint change goes out at twice the IK's size: the damped joints reach about half a step's target.
const COMMAND_GAIN: f64 = 2.0;
/// The first waypoint's distance in front of the handle (-y).
const APPROACH_FRONT: f64 = 0.08;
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
        if self.phase == Phase::Approach && reached(offset(-0.08, -APPROACH_FRONT)) {
            self.phase = Phase::Align;
        }
        if self.phase == Phase::Align && reached(offset(-0.06, 0.0)) {
            self.phase = Phase::Push;
        }
        match self.phase {
            Phase::Approach => offset(-0.08, -APPROACH_FRONT),
            Phase::Align => offset(-0.06, 0.0),
            Phase::Push => [hand[0] + MAX_CARTESIAN_STEP, handle[1], handle[2]],
        }
    }

    /// The action for the current state: 9 joint velocities in [-1, 1].
    pub fn act(&mut self, env: &Kitchen) -> [f64; 9] {
        let target = self.target(env);
        let dq = ik_step(env, target, &self.orientation);
        let q = env.proprio();
        std::array::from_fn(|k| {
            let v = if k < 7 { COMMAND_GAIN * dq[k] / (MAX_JOINT_VELOCITY * DT) } else { -q[k] / (MAX_JOINT_VELOCITY * DT) };
            v.clamp(-1.0, 1.0)
        })
    }
}

/// One damped-least-squares IK step of the 7 arm joints moving the
/// `end_effector` site towards `target` (Cartesian error capped at
/// `MAX_CARTESIAN_STEP`) while holding `orientation` loosely (weight 0.01):
/// dq = J^T (J J^T + lambda^2 I)^-1 e.
pub fn ik_step(env: &Kitchen, target: [f64; 3], orientation: &[f64; 9]) -> [f64; 7] {
    let hand = env.site_pos(env.hand_site);
    let mut err = [0.0; 6];
    let dist = ((0..3).map(|i| (target[i] - hand[i]).powi(2)).sum::<f64>()).sqrt();
    let scale = if dist > MAX_CARTESIAN_STEP { MAX_CARTESIAN_STEP / dist } else { 1.0 };
    for i in 0..3 {
        err[i] = (target[i] - hand[i]) * scale;
    }
    let rot = orientation_error(&env.data.site_xmat()[env.hand_site], orientation);
    for i in 0..3 {
        err[3 + i] = ORIENTATION_WEIGHT * rot[i];
    }
    let (jacp, jacr) = env.data.jac_site(true, true, env.hand_site);
    let nv = env.model().ffi().nv as usize;
    let jac: Vec<[f64; 7]> = (0..6)
        .map(|r| {
            let (row, w) = if r < 3 { (&jacp[r * nv..], 1.0) } else { (&jacr[(r - 3) * nv..], ORIENTATION_WEIGHT) };
            std::array::from_fn(|c| w * row[c])
        })
        .collect();
    let jjt: Vec<Vec<f64>> =
        (0..6).map(|i| (0..6).map(|j| (0..7).map(|k| jac[i][k] * jac[j][k]).sum::<f64>() + if i == j { LAMBDA * LAMBDA } else { 0.0 }).collect()).collect();
    let y = solve(jjt, err.to_vec());
    std::array::from_fn(|k| (0..6).map(|i| jac[i][k] * y[i]).sum::<f64>())
}

/// Outcome of one episode.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct Episode {
    pub success: bool,
    /// Steps taken (the episode stops at success).
    pub steps: usize,
    /// The largest door opening reached (m).
    pub max_opening: f64,
    /// The step at which the episode became a success.
    #[serde(default)]
    pub success_step: Option<usize>,
}

impl Episode {
    /// The outcome of the episode `env` has just run.
    pub fn of(env: &Kitchen, max_opening: f64) -> Self {
        Self { success: env.success(), steps: env.steps, max_opening, success_step: env.success_step }
    }
}

/// Runs the expert for up to `horizon` steps (stopping at success), calling
/// `record(env, action)` before each step.
pub fn run_expert(env: &mut Kitchen, placement: &Placement, horizon: usize, record: impl FnMut(&mut Kitchen, &[f64; 9]) -> Result<()>) -> Result<Episode> {
    run_expert_perturbed(env, placement, horizon, None, record)
}

/// Standard deviation of the noise on the arm's executed commands while demos
/// are recorded (DART-style: the label stays the clean expert action). A
/// noiseless scripted expert visits a thin tube of states, and BC drifts out
/// of it; with this noise the `state` control went from 227/250 to 247/250
/// (5 seeds, quick protocol), and 1 demo in 101 fails (0.2: 31 in 131).
pub const DEMO_NOISE_SIGMA: f64 = 0.1;

/// Gaussian noise added to the arm's executed commands while the clean expert action is what gets recorded.
#[derive(Clone, Copy, Debug)]
pub struct Perturbation {
    pub sigma: f64,
    pub seed: u64,
}

/// `run_expert`, executing each action plus `perturbation`'s noise on the 7 arm joints (clipped to [-1, 1]); `record` sees the clean action.
pub fn run_expert_perturbed(env: &mut Kitchen, placement: &Placement, horizon: usize, perturbation: Option<Perturbation>, mut record: impl FnMut(&mut Kitchen, &[f64; 9]) -> Result<()>) -> Result<Episode> {
    use rand::SeedableRng;
    use rand_distr::Distribution;
    env.reset(placement);
    let mut expert = Expert::new(env);
    let mut max_opening = env.door_opening();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(perturbation.map_or(0, |p| p.seed) ^ 0x6461_7274);
    let normal = rand_distr::Normal::new(0.0, perturbation.map_or(0.0, |p| p.sigma))?;
    for _ in 0..horizon {
        let action = expert.act(env);
        record(env, &action)?;
        let executed: [f64; 9] = std::array::from_fn(|k| if k < 7 && perturbation.is_some() { (action[k] + normal.sample(&mut rng)).clamp(-1.0, 1.0) } else { action[k] });
        env.step(&executed);
        max_opening = max_opening.max(env.door_opening());
        if env.success() {
            break;
        }
    }
    Ok(Episode::of(env, max_opening))
}

/// Rows of `N` values (joint positions, actions, task states) as a float tensor [T, N].
pub fn rows<const N: usize>(v: &[[f64; N]]) -> Tensor {
    let flat: Vec<f32> = v.iter().flat_map(|r| r.iter().map(|&x| x as f32)).collect();
    Tensor::from_slice(&flat).view([v.len() as i64, N as i64])
}

/// One recorded demonstration.
pub struct Demo {
    pub seed: u64,
    pub placement: Placement,
    /// Per view, one frame per step.
    pub frames: Vec<(View, Vec<image::RgbImage>)>,
    pub proprio: Vec<[f64; 9]>,
    /// Per step, `Kitchen::task_state` (desk offset, door opening).
    pub states: Vec<[f64; 4]>,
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

/// Records the expert from placement `seed`, rendering `views`, with `DEMO_NOISE_SIGMA` on the executed arm commands (seeded by `seed`).
pub fn record(env: &mut Kitchen, seed: u64, views: &[View], horizon: usize) -> Result<Demo> {
    let placement = env.placement(seed)?;
    let mut frames: Vec<(View, Vec<image::RgbImage>)> = views.iter().map(|v| (*v, Vec::new())).collect();
    let (mut proprio, mut states, mut actions) = (Vec::new(), Vec::new(), Vec::new());
    let perturbation = Perturbation { sigma: DEMO_NOISE_SIGMA, seed };
    let episode = run_expert_perturbed(env, &placement, horizon, Some(perturbation), |env, action| {
        for (view, list) in frames.iter_mut() {
            list.push(env.render(*view)?);
        }
        proprio.push(env.proprio());
        states.push(env.task_state());
        actions.push(*action);
        Ok(())
    })?;
    Ok(Demo { seed, placement, frames, proprio, states, actions, episode, horizon })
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
        std::fs::create_dir_all(&tmp)?;
        let size = self.frames.first().and_then(|(_, f)| f.first()).map(|f| f.width()).unwrap_or(0);
        for (view, list) in &self.frames {
            std::fs::create_dir_all(tmp.join(view.name()))?;
            for (step, f) in list.iter().enumerate() {
                f.save(frame_file(&tmp, *view, step))?;
            }
        }
        Tensor::write_safetensors(&[("proprio", rows(&self.proprio)), ("state", rows(&self.states)), ("actions", rows(&self.actions))], tmp.join("steps.safetensors"))?;
        let meta = DemoMeta { seed: self.seed, placement: self.placement, episode: self.episode.clone(), views: self.frames.iter().map(|(v, _)| *v).collect(), image_size: size as usize, env: super::fingerprint::environment(), horizon: self.horizon };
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
        let states = unrows::<4>(get("state")?)?;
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
        Ok(Self { seed: meta.seed, placement: meta.placement, frames, proprio, states, actions, episode: meta.episode, horizon: meta.horizon })
    }

    /// The demo from the cache, recorded first when missing, lacking a view, of another horizon or environment code, or unreadable (the cache folder is per image size).
    pub fn cached(env: &mut Kitchen, root: &Path, seed: u64, views: &[View], horizon: usize) -> Result<Self> {
        let dir = demo_dir(root, seed);
        if dir.join("meta.json").is_file() {
            match Self::load(&dir) {
                Ok(demo) if demo.horizon == horizon && views.iter().all(|v| demo.frames.iter().any(|(w, _)| w == v)) => return Ok(demo),
                Ok(_) => {}
                Err(e) => eprintln!("[eval] cached demo {} is unusable ({e:#}); recording it again", dir.display()),
            }
        }
        let demo = record(env, seed, views, horizon)?;
        std::fs::create_dir_all(root)?;
        demo.save(root)?;
        Ok(demo)
    }
}

/// `egossl kitchen expert`: the scripted expert over seeded starts: successes, steps to success, speed.
pub fn statistics(episodes: u64, horizon: usize) -> Result<()> {
    let mut env = Kitchen::new(64)?;
    let bar = crate::progress::Progress::new(episodes, "expert", "episodes");
    let (mut wins, mut steps, mut win_steps) = (0, 0, Vec::new());
    let t = std::time::Instant::now();
    let mut failures = Vec::new();
    for seed in 0..episodes {
        let placement = env.placement(seed)?;
        let ep = run_expert(&mut env, &placement, horizon, |_, _| Ok(()))?;
        steps += ep.steps;
        if ep.success { wins += 1; win_steps.push(ep.steps) } else { failures.push(format!("seed {seed}: door {:.3} m", ep.max_opening)) }
        bar.inc(1);
    }
    bar.finish();
    println!("expert: {wins}/{episodes} successes ({:.1}%), {:.0} env steps/s without rendering", 100.0 * wins as f64 / episodes as f64, steps as f64 / t.elapsed().as_secs_f64());
    win_steps.sort();
    if let (Some(lo), Some(hi)) = (win_steps.first(), win_steps.last()) {
        println!("steps to success: median {}, range {lo}..{hi} (horizon {horizon})", win_steps[win_steps.len() / 2]);
    }
    failures.iter().take(10).for_each(|f| println!("  failed {f}"));
    Ok(())
}
