//! The scripted expert for the sliding door and its demonstrations.
//!
//! Damped-least-squares IK (lambda 0.05) on the `end_effector` site, 6-D
//! with the start orientation weighted 0.01 (held loosely), Cartesian error
//! capped at 12 cm per step; the joint change goes out at twice its size as
//! a velocity command 2 dq / (2 pi rad/s x 0.08 s), because the damped
//! joints (damping 100, force limit 87 N m) reach about half of a step's
//! target; fingers commanded at full scale (-1 closed; +1 open while a
//! grasping expert goes in). Waypoints relative to the door handle
//! (`slide_site`): 8 cm left (-x) and 8 cm in front (-y); 6 cm left at the
//! handle's depth; then push along +x. Waypoints are checked on x and y
//! only (position actuators sag ~2 cm in z). Over 100 randomised starts it
//! succeeds 100 times within the 50-step horizon (median 38 steps).
//!
//! Demos are recorded with Gaussian noise (`Task::demo_noise`) on the
//! executed arm commands and the clean expert action as the label, so BC
//! sees how the expert recovers from states off its own path.
//!
//! `record` runs it so, rendering the views, into an `eval::demos::Demo`.

use anyhow::Result;

use super::task::{Motion, Task};
use super::{Kitchen, Placement, View, DT, MAX_JOINT_VELOCITY};
use crate::eval::demos::{Demo, Episode};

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
/// The hand's height error is added to its height target again: position actuators sag under gravity (2-4 cm), enough to pass under the light switch.
const SAG_GAIN: f64 = 1.0;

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
    /// Fingers open, into the handle.
    Insert,
    /// At the grasp point with the fingers still open: close them.
    Grip,
    /// Pulling along the arc or carrying the lever round.
    Work,
}

/// The first grasping waypoint's distance in front of the handle.
const GRASP_APPROACH: f64 = 0.10;
/// Cartesian error handed to the IK per step while the hand goes into the
/// handle or onto the knob's bar: half the reach's, so the step's overshoot
/// does not knock the fingers against it. 6 cm (was 3): the microwave's
/// insertion took 13 of its 44 steps at 3 cm (docs/EVAL.md, "Tasks").
const INSERT_STEP: f64 = 0.06;
/// Cartesian error handed to the IK per step on a grasping expert's way to the handle and while it pulls.
const GRASP_STEP: f64 = 0.12;
/// How much of the sideways error is added to the insertion target.
const LATERAL_GAIN: f64 = 1.0;
/// The grasp's funnel: the hand is kept in front of the grasp point by
/// `GRASP_APPROACH` times its sideways error over this width (at most
/// `GRASP_APPROACH`), so it goes in as it lines up, with no waypoint to switch at.
const FUNNEL_WIDTH: f64 = 0.05;
/// Sideways and depth error within which the open fingers close.
const GRIP_TOLERANCE: f64 = 0.025;
/// The two fingers' summed opening under which they hold the bar (open: 0.08; on a 4 cm bar: 0.04).
const FINGERS_HOLDING: f64 = 0.06;
/// How far the hand may be from the grasp point while it still holds the bar and pulls.
const HOLD_DISTANCE: f64 = 0.05;
/// The angle the pull's target leads the fixture by, per step (rad).
const PULL_LEAD: f64 = 0.18;
/// The angle the lever push's target leads the knob by (rad).
const LEVER_LEAD: f64 = 0.5;

/// `v` rotated by `angle` about the unit `axis` (Rodrigues).
fn rotate(v: [f64; 3], axis: [f64; 3], angle: f64) -> [f64; 3] {
    let (s, c) = angle.sin_cos();
    let cross = [axis[1] * v[2] - axis[2] * v[1], axis[2] * v[0] - axis[0] * v[2], axis[0] * v[1] - axis[1] * v[0]];
    let dot: f64 = (0..3).map(|i| axis[i] * v[i]).sum();
    std::array::from_fn(|i| v[i] * c + cross[i] * s + axis[i] * dot * (1.0 - c))
}

/// The horizontal unit vector from the handle into its fixture: for a
/// hinge, against the handle's motion as the joint turns the goal's way;
/// for a knob, against its axis (which points out of the oven).
fn into_fixture(env: &Kitchen) -> [f64; 3] {
    let (anchor, axis) = env.task_joint_frame();
    let handle = env.site_pos(env.handle_site);
    let n = match env.task.motion() {
        Motion::Lever { .. } => [-axis[0], -axis[1], 0.0],
        _ => {
            let r = [handle[0] - anchor[0], handle[1] - anchor[1], handle[2] - anchor[2]];
            let s = -env.task.direction();
            [s * (axis[1] * r[2] - axis[2] * r[1]), s * (axis[2] * r[0] - axis[0] * r[2]), 0.0]
        }
    };
    let norm = (n[0] * n[0] + n[1] * n[1]).sqrt().max(1e-9);
    [n[0] / norm, n[1] / norm, 0.0]
}

pub struct Expert {
    phase: Phase,
    orientation: [f64; 9],
    motion: Motion,
    /// How deep past the handle site the open fingers go before closing (m, into the fixture).
    depth: f64,
}

impl Expert {
    /// Starts holding the hand's current orientation, for the env's task.
    pub fn new(env: &Kitchen) -> Self {
        Self { phase: Phase::Approach, orientation: env.data.site_xmat()[env.hand_site], motion: env.task.motion(), depth: env.task.grasp_depth() }
    }

    /// The hand orientation the IK holds (the one at the start of the episode).
    pub fn orientation(&self) -> [f64; 9] {
        self.orientation
    }

    /// Holds `orientation` instead (an expert built mid-episode holding the start's).
    pub fn set_orientation(&mut self, orientation: [f64; 9]) {
        self.orientation = orientation;
    }

    fn target(&mut self, env: &Kitchen) -> [f64; 3] {
        match self.motion {
            Motion::Push { sign } => self.push_target(env, sign as f64),
            Motion::Pull => self.grasp_target(env),
            Motion::Lever { beside, up } => self.lever_target(env, beside, up),
        }
    }

    /// A grasp and pull as a function of the state alone, so that BC, which
    /// sees no phase, can imitate it (its `state` control on the microwave:
    /// 57/100 against 26/100 for the same grasp as waypoints; docs/EVAL.md).
    /// The grasp point is the handle site raised by the task's grasp height,
    /// `depth` into the fixture. Fingers closed (they are part of the
    /// proprioception) and the hand within `HOLD_DISTANCE` of the grasp
    /// point: pull, the target leading the grasp point along its arc by
    /// `PULL_LEAD` (until the goal). Else, within `GRIP_TOLERANCE` of it:
    /// close the fingers there. Else, fingers open, go to the funnel's point
    /// in front of it.
    fn grasp_target(&mut self, env: &Kitchen) -> [f64; 3] {
        let hand = env.site_pos(env.hand_site);
        let handle = env.site_pos(env.handle_site);
        let n = into_fixture(env);
        let l = [-n[1], n[0]];
        let grip_z = handle[2] + env.task.grasp_height();
        let z = grip_z + SAG_GAIN * (grip_z - hand[2]);
        let along = |d: f64| [handle[0] + d * n[0], handle[1] + d * n[1], z];
        let grip = along(self.depth);
        let lateral = (grip[0] - hand[0]) * l[0] + (grip[1] - hand[1]) * l[1];
        let depth = (hand[0] - grip[0]) * n[0] + (hand[1] - grip[1]) * n[1];
        let distance = ((0..3).map(|i| (hand[i] - grip[i]).powi(2)).sum::<f64>()).sqrt();
        let q = env.proprio();
        let fingers = q[7] + q[8];
        let front = (GRASP_APPROACH * lateral.abs() / FUNNEL_WIDTH).min(GRASP_APPROACH);
        self.phase = if fingers < FINGERS_HOLDING && distance < HOLD_DISTANCE {
            Phase::Work
        } else if lateral.abs() < GRIP_TOLERANCE && depth > -GRIP_TOLERANCE {
            Phase::Grip
        } else if front < GRASP_APPROACH {
            Phase::Insert
        } else {
            Phase::Approach
        };
        match self.phase {
            Phase::Work => {
                let (anchor, axis) = env.task_joint_frame();
                let lead = (env.task.goal() - env.task_joint()).clamp(-PULL_LEAD, PULL_LEAD);
                let r = rotate([grip[0] - anchor[0], grip[1] - anchor[1], grip[2] - anchor[2]], axis, lead);
                // Keep the hand centred on the bar sideways: its swing while pulling slides the bar out between the fingers.
                [anchor[0] + r[0] + LATERAL_GAIN * lateral * l[0], anchor[1] + r[1] + LATERAL_GAIN * lateral * l[1], anchor[2] + r[2]]
            }
            Phase::Grip => grip,
            _ => {
                // The hand lags sideways on its way in: aim past the point by the lateral error, as for sag.
                let t = along(self.depth - front);
                [t[0] + LATERAL_GAIN * lateral * l[0], t[1] + LATERAL_GAIN * lateral * l[1], t[2]]
            }
        }
    }

    /// Waypoints of a lever push (the knob): the closed fingertips beside
    /// the end of the knob's bar (`beside` x and `up` z of its centre,
    /// `depth` into it), first 10 cm in front of that point, then at it;
    /// then the point carried round the knob's axis by the turn so far plus
    /// `PULL_LEAD`, until the goal angle.
    fn lever_target(&mut self, env: &Kitchen, beside: f64, up: f64) -> [f64; 3] {
        let hand = env.site_pos(env.hand_site);
        let centre = env.site_pos(env.handle_site);
        let n = into_fixture(env);
        let (anchor, axis) = env.task_joint_frame();
        let closed = [centre[0] + beside + self.depth * n[0], centre[1] + self.depth * n[1], centre[2] + up];
        let turned = env.task_joint() + if self.phase == Phase::Work { (env.task.goal() - env.task_joint()).clamp(-LEVER_LEAD, LEVER_LEAD) } else { 0.0 };
        let r = rotate([closed[0] - anchor[0], closed[1] - anchor[1], closed[2] - anchor[2]], axis, turned);
        let contact = [anchor[0] + r[0], anchor[1] + r[1], anchor[2] + r[2] + SAG_GAIN * (anchor[2] + r[2] - hand[2])];
        let front = [contact[0] - GRASP_APPROACH * n[0], contact[1] - GRASP_APPROACH * n[1], contact[2]];
        let reached = |t: [f64; 3]| ((hand[0] - t[0]).powi(2) + (hand[1] - t[1]).powi(2)).sqrt() < WAYPOINT_TOLERANCE;
        self.phase = match self.phase {
            Phase::Approach if reached(front) => Phase::Insert,
            // The contact point may be inside the bar once it turns: at the bar's depth is enough.
            Phase::Insert if (contact[0] - hand[0]) * n[0] + (contact[1] - hand[1]) * n[1] < WAYPOINT_TOLERANCE => Phase::Work,
            phase => phase,
        };
        if self.phase == Phase::Approach { front } else { contact }
    }

    /// Fingers open on the way into a bar they grasp, closed otherwise.
    fn fingers_open(&self) -> bool {
        self.motion == Motion::Pull && matches!(self.phase, Phase::Approach | Phase::Insert)
    }

    /// Waypoints relative to the handle, for a push along `sign` x: 8 cm
    /// behind it and 8 cm in front (-y), 6 cm behind it at its depth, then
    /// along the push.
    fn push_target(&mut self, env: &Kitchen, sign: f64) -> [f64; 3] {
        let hand = env.site_pos(env.hand_site);
        let handle = env.site_pos(env.handle_site);
        let z = handle[2] + SAG_GAIN * (handle[2] - hand[2]);
        let offset = |dx: f64, dy: f64| [handle[0] + sign * dx, handle[1] + dy, z];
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
            _ => [hand[0] + sign * MAX_CARTESIAN_STEP, handle[1], z],
        }
    }

    /// The current phase, for traces.
    pub fn phase(&self) -> String {
        format!("{:?}", self.phase)
    }

    /// The action for the current state: 9 joint velocities in [-1, 1].
    pub fn act(&mut self, env: &Kitchen) -> [f64; 9] {
        let target = self.target(env);
        let cap = match (self.phase, self.motion) {
            (Phase::Insert | Phase::Grip, _) => INSERT_STEP,
            (_, Motion::Push { .. }) => MAX_CARTESIAN_STEP,
            _ => GRASP_STEP,
        };
        let dq = ik_step_capped(env, target, &self.orientation, cap);
        // Full scale: the fingers' target (q + a x 0.5 m) is clipped to their 0-0.04 m range, so +-1 opens or
        // closes them as fully as the exact command would, and the label is one BC's squared error cannot ignore
        // (the exact command is at most 0.08; docs/EVAL.md, "What BC was missing").
        let finger = if self.fingers_open() { 1.0 } else { -1.0 };
        std::array::from_fn(|k| if k < 7 { (COMMAND_GAIN * dq[k] / (MAX_JOINT_VELOCITY * DT)).clamp(-1.0, 1.0) } else { finger })
    }
}

/// One damped-least-squares IK step of the 7 arm joints moving the
/// `end_effector` site towards `target` (Cartesian error capped at
/// `MAX_CARTESIAN_STEP`) while holding `orientation` loosely (weight 0.01):
/// dq = J^T (J J^T + lambda^2 I)^-1 e.
pub fn ik_step(env: &Kitchen, target: [f64; 3], orientation: &[f64; 9]) -> [f64; 7] {
    ik_step_capped(env, target, orientation, MAX_CARTESIAN_STEP)
}

/// `ik_step` with the Cartesian error capped at `cap` (m).
pub fn ik_step_capped(env: &Kitchen, target: [f64; 3], orientation: &[f64; 9], cap: f64) -> [f64; 7] {
    let hand = env.site_pos(env.hand_site);
    let mut err = [0.0; 6];
    let dist = ((0..3).map(|i| (target[i] - hand[i]).powi(2)).sum::<f64>()).sqrt();
    let scale = if dist > cap { cap / dist } else { 1.0 };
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
    damped_least_squares(&jac, &err, LAMBDA)
}

/// The joint change dq = J^T (J J^T + lambda^2 I)^-1 e for task rows `jac`
/// (each over the 7 arm joints) and their errors `err`.
pub(super) fn damped_least_squares(jac: &[[f64; 7]], err: &[f64], lambda: f64) -> [f64; 7] {
    let rows = jac.len();
    let jjt: Vec<Vec<f64>> =
        (0..rows).map(|i| (0..rows).map(|j| (0..7).map(|k| jac[i][k] * jac[j][k]).sum::<f64>() + if i == j { lambda * lambda } else { 0.0 }).collect()).collect();
    let y = solve(jjt, err.to_vec());
    std::array::from_fn(|k| (0..rows).map(|i| jac[i][k] * y[i]).sum::<f64>())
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
/// The sliding door's; each task has its own (`Task::demo_noise`).
pub const DEMO_NOISE_SIGMA: f64 = Task::SdoorOpen.demo_noise();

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
    let mut max_progress = env.progress();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(perturbation.map_or(0, |p| p.seed) ^ 0x6461_7274);
    let normal = rand_distr::Normal::new(0.0, perturbation.map_or(0.0, |p| p.sigma))?;
    for _ in 0..horizon {
        let action = expert.act(env);
        record(env, &action)?;
        let executed: [f64; 9] = std::array::from_fn(|k| if k < 7 && perturbation.is_some() { (action[k] + normal.sample(&mut rng)).clamp(-1.0, 1.0) } else { action[k] });
        env.step(&executed);
        max_progress = max_progress.max(env.progress());
        if env.success() {
            break;
        }
    }
    Ok(outcome(env, max_progress))
}

/// The outcome of the episode `env` has just run.
pub fn outcome(env: &Kitchen, max_progress: f64) -> Episode {
    Episode { success: env.success(), steps: env.steps, max_progress, success_step: env.success_step }
}

/// Records the expert on the env's task from placement `seed`, rendering `views`, with the task's `demo_noise` on the executed arm commands (seeded by `seed`).
pub fn record(env: &mut Kitchen, seed: u64, views: &[View], horizon: usize) -> Result<Demo> {
    let placement = env.placement(seed)?;
    let mut frames: Vec<(View, Vec<image::RgbImage>)> = views.iter().map(|v| (*v, Vec::new())).collect();
    let (mut proprio, mut states, mut actions) = (Vec::new(), Vec::new(), Vec::new());
    let perturbation = Perturbation { sigma: env.task.demo_noise(), seed };
    let episode = run_expert_perturbed(env, &placement, horizon, Some(perturbation), |env, action| {
        for (view, list) in frames.iter_mut() {
            list.push(env.render(*view)?);
        }
        proprio.push(env.proprio());
        states.push(env.task_state());
        actions.push(*action);
        Ok(())
    })?;
    Ok(Demo { seed, task: env.task, placement, frames, proprio, states, actions, episode, horizon })
}

/// `egossl kitchen expert`: the scripted expert on `task` over seeded starts: successes, steps to success, speed;
/// with `noise`, executing its commands with that much Gaussian noise as demos are recorded (`Task::demo_noise`).
pub fn statistics(task: Task, episodes: u64, horizon: usize, noise: Option<f64>) -> Result<()> {
    let mut env = Kitchen::new(64)?;
    env.set_task(task)?;
    let bar = crate::progress::Progress::new(episodes, "expert", "episodes");
    let (mut wins, mut steps, mut win_steps) = (0, 0, Vec::new());
    let t = std::time::Instant::now();
    let mut failures = Vec::new();
    for seed in 0..episodes {
        let placement = env.placement(seed)?;
        let perturbation = noise.map(|sigma| Perturbation { sigma, seed });
        let ep = run_expert_perturbed(&mut env, &placement, horizon, perturbation, |_, _| Ok(()))?;
        steps += ep.steps;
        if ep.success { wins += 1; win_steps.push(ep.steps) } else { failures.push(format!("seed {seed}: {} joint reached {:.3} of goal {}", task.joint(), ep.max_progress * task.direction(), task.goal())) }
        bar.inc(1);
    }
    bar.finish();
    let noise = noise.map(|s| format!(" with noise {s} on its commands")).unwrap_or_default();
    println!("expert on {task}{noise}: {wins}/{episodes} successes ({:.1}%), {:.0} env steps/s without rendering", 100.0 * wins as f64 / episodes as f64, steps as f64 / t.elapsed().as_secs_f64());
    win_steps.sort();
    if let (Some(lo), Some(hi)) = (win_steps.first(), win_steps.last()) {
        println!("steps to success: median {}, range {lo}..{hi} (horizon {horizon})", win_steps[win_steps.len() / 2]);
    }
    failures.iter().take(10).for_each(|f| println!("  failed {f}"));
    Ok(())
}
