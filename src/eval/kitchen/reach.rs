//! How close the arm can get to a task's handle, by kinematics alone, so a
//! task no expert reaches is shown out of reach rather than assumed so
//! (`egossl kitchen reach`; docs/EVAL.md, "Tasks").
//!
//! The hand holds the handle when the handle's axis passes between the
//! finger pads: the segment of the hand's approach axis from 4.5 cm behind
//! the `end_effector` site to 2.8 cm past it (the pads span link 7's z
//! 0.163..0.260 m, the site sits at 0.210, and a 2.2 cm bar must sit its
//! radius inside the fingertips). For each seeded desk placement (drawn as
//! episodes draw them) and each door angle asked for: damped-least-squares
//! IK (lambda 0.01, 5 cm a step) moving the nearest point of that segment to
//! the nearest point of the handle's graspable span, position only, from
//! uniform random configurations of the 7 arm joints within their limits,
//! every step clipped to the limits, collisions ignored. Orientation and
//! collisions only constrain an expert further, so the closest approach
//! found is a lower bound on the distance any expert is left with.

use anyhow::{bail, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::task::Task;
use super::{Kitchen, SOLVED_TOLERANCE};

const ARM_JOINTS: usize = 7;
const ITERATIONS: usize = 300;
const LAMBDA: f64 = 0.01;
const STEP: f64 = 0.05;
/// The hand is on the handle within this distance of its span (m).
pub const REACHED: f64 = 0.01;

/// Half the length of the handle a hand may close on, along world z (m):
/// the vertical bars between their standoffs (the hinge door's at +-0.114 m,
/// 0.019 m thick; the microwave's at +-0.13 m, 0.02 m thick); a point (the
/// handle site) for the sliding door's, the switch's and the knob's.
fn handle_span(task: Task) -> f64 {
    match task {
        Task::LdoorOpen => 0.09,
        Task::MicroOpen => 0.11,
        _ => 0.0,
    }
}

/// The hand's graspable segment along its approach axis, from the `end_effector` site (m).
const PADS: (f64, f64) = (-0.045, 0.028);

/// The closest the hand came to the handle and the arm joints that took it there.
#[derive(Clone, Copy, Debug)]
pub struct Closest {
    pub distance: f64,
    pub joints: [f64; ARM_JOINTS],
}

fn norm(v: [f64; 3]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// `a + s u` (`u` a unit vector) and `b + t v`, `s` and `t` within their
/// ranges, at their closest: (s, t), by alternating projections (the squared
/// distance is convex in (s, t), so each projection only brings them closer).
pub fn closest_params(a: [f64; 3], u: [f64; 3], s_range: (f64, f64), b: [f64; 3], v: [f64; 3], t_range: (f64, f64)) -> (f64, f64) {
    let dot = |x: [f64; 3], y: [f64; 3]| x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
    let (mut s, mut t) = (0.0_f64.clamp(s_range.0, s_range.1), 0.0_f64.clamp(t_range.0, t_range.1));
    for _ in 0..32 {
        s = dot(std::array::from_fn(|i| b[i] + t * v[i] - a[i]), u).clamp(s_range.0, s_range.1);
        t = dot(std::array::from_fn(|i| a[i] + s * u[i] - b[i]), v).clamp(t_range.0, t_range.1);
    }
    (s, t)
}

/// With the arm at `q`: the nearest point of the hand's pad segment and its
/// offset to the nearest point of the handle's span.
fn offset(env: &mut Kitchen, q: &[f64; ARM_JOINTS], handle: [f64; 3], span: f64) -> ([f64; 3], [f64; 3]) {
    env.data.qpos_mut()[..ARM_JOINTS].copy_from_slice(q);
    env.data.kinematics();
    env.data.com_pos();
    let site = env.site_pos(env.hand_site);
    let m = env.data.site_xmat()[env.hand_site];
    let axis = [m[2], m[5], m[8]];
    let (s, t) = closest_params(site, axis, PADS, handle, [0.0, 0.0, 1.0], (-span, span));
    let hand: [f64; 3] = std::array::from_fn(|i| site[i] + s * axis[i]);
    let target = [handle[0], handle[1], handle[2] + t];
    (hand, std::array::from_fn(|i| target[i] - hand[i]))
}

/// The closest approach from `restarts` random arm configurations, with the scene as it is now (placement, door angle).
pub fn closest(env: &mut Kitchen, restarts: usize, rng: &mut ChaCha8Rng) -> Closest {
    let ranges = env.robot_ranges;
    let handle = env.site_pos(env.handle_site);
    let span = handle_span(env.task);
    let nv = env.model().ffi().nv as usize;
    let hand_body = env.model().site_bodyid()[env.hand_site] as usize;
    let mut best = Closest { distance: f64::INFINITY, joints: [0.0; ARM_JOINTS] };
    for _ in 0..restarts {
        let mut q: [f64; ARM_JOINTS] = std::array::from_fn(|j| rng.gen_range(ranges[j][0]..ranges[j][1]));
        for _ in 0..ITERATIONS {
            let (hand, e) = offset(env, &q, handle, span);
            let distance = norm(e);
            if distance < best.distance {
                best = Closest { distance, joints: q };
            }
            if distance < 1e-4 {
                break;
            }
            let scale = (STEP / distance).min(1.0);
            let (jacp, _) = env.data.jac(true, false, &hand, hand_body);
            let jac: Vec<[f64; ARM_JOINTS]> = (0..3).map(|r| std::array::from_fn(|c| jacp[r * nv + c])).collect();
            let dq = super::expert::damped_least_squares(&jac, &e.map(|x| x * scale), LAMBDA);
            for (k, qk) in q.iter_mut().enumerate() {
                *qk = (*qk + dq[k]).clamp(ranges[k][0], ranges[k][1]);
            }
        }
    }
    best
}

/// The door angles `egossl kitchen reach` checks by default: closed, and the
/// edge of the success band nearest it (the least a success needs).
pub fn default_angles(env: &Kitchen) -> Vec<f64> {
    let [lo, hi] = task_joint_range(env);
    vec![0.0, env.task.goal() - env.task.direction() * SOLVED_TOLERANCE * (hi - lo)]
}

fn task_joint_range(env: &Kitchen) -> [f64; 2] {
    env.model().jnt_range()[env.task_joint_id]
}

/// `egossl kitchen reach`: the closest approach per placement and door angle, and how many placements are reached.
pub fn command(task: Task, placements: u64, restarts: usize, angles: Option<Vec<f64>>) -> Result<()> {
    let mut env = Kitchen::new(16)?;
    env.set_task(task)?;
    let angles = angles.unwrap_or_else(|| default_angles(&env));
    let [lo, hi] = task_joint_range(&env);
    if let Some(a) = angles.iter().find(|a| !(lo..=hi).contains(*a)) {
        bail!("door angle {a} is outside {}'s range {lo}..{hi}", task.joint());
    }
    println!("{task}: closest approach of the hand's finger pads to the handle's span, kinematics only ({restarts} random arm starts x {ITERATIONS} IK steps per placement and angle of `{}`; reached: within {:.0} cm)", task.joint(), 100.0 * REACHED);
    let mut rng = ChaCha8Rng::seed_from_u64(0x7265_6163_68);
    for &angle in &angles {
        let mut distances = Vec::new();
        for seed in 0..placements {
            let placement = env.placement(seed)?;
            env.reset(&placement);
            env.set_task_joint(angle);
            let c = closest(&mut env, restarts, &mut rng);
            let d = placement.desk_offset;
            println!("  angle {angle:+.3}, placement {seed} (desk offset {:+.3} {:+.3} {:+.3}): {:.1} cm, joints {:.2?}", d[0], d[1], d[2], 100.0 * c.distance, c.joints);
            distances.push(c.distance);
        }
        distances.sort_by(f64::total_cmp);
        let reached = distances.iter().filter(|&&d| d <= REACHED).count();
        println!("angle {angle:+.3}: reached at {reached}/{placements} placements; closest {:.1} cm, median {:.1} cm, farthest {:.1} cm", 100.0 * distances[0], 100.0 * distances[distances.len() / 2], 100.0 * distances[distances.len() - 1]);
    }
    Ok(())
}
