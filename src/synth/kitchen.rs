//! `egossl synth --scene kitchen`: egocentric video of the project's own
//! MuJoCo FrankaKitchen, in the raw Ego4D layout `synth` writes for the
//! tabletop, so pretraining data carries the eval's visual world.
//!
//! - **Camera**: head-mounted. Each video starts with the wearer walking up
//!   to the counter (head bob, sway), then standing behind the arm with a
//!   slow drift, leaning towards what the arm works on; the gaze follows a
//!   low-passed target: the fixture and the hand while working, other
//!   fixtures and the room while idle. Never the eval's fixed cameras.
//! - **Arm**: the eval's damped-least-squares IK (`expert::ik_step`) drives
//!   the Franka to each fixture's handle; the world is animated
//!   kinematically (joint positions integrated, `mj_forward`, no dynamics),
//!   and the fixture's joint follows a smooth profile while the hand holds
//!   its handle: the sliding door (opened and closed, weighted 3x), both
//!   hinge doors, the microwave, the four stove knobs, the light switch,
//!   the kettle (pushed along the counter), with idle stretches between.
//! - **Kitchens vary**: desk placement (U(+-0.1 m)^3, as the eval draws
//!   it), the door panel's material from `DOOR_MATERIALS`, tints of the
//!   counters, walls, floor and cabinets, each light's direction tilted up
//!   to `LIGHT_TILT_MAX_DEG` (8) from the scene's and its diffuse scaled in
//!   [0.7, 1.3]. The pool is **disjoint from the shift suite**: the door
//!   never gets a shift's material or texture (wood, metal, tile), no light
//!   is switched off, and every tilted light stays more than
//!   `SHIFT_MARGIN_DEG` from every direction a lighting shift sets
//!   (`tests/data.rs` checks this by applying the real shifts).
//! - **Narrations** in Ego4D's form at the moment the hand reaches the
//!   handle (`#C C opens the sliding door`, `#C C pushes the kettle`), with
//!   the `#O`, `#unsure`, empty and duplicate cases of `synth`'s tabletop.
//! - **Resumable**: a video is done when its mp4 and its sidecar
//!   (`.synth/{uid}.json`: its narrations and metadata) exist; a rerun
//!   renders only what is missing, then writes the annotation files.
//!
//! Also here: the kitchen probe sets of the learning check
//! (`write_kitchen_probes`): renders labelled by the fixture in view, and by
//! how far the sliding door is open.

use std::path::Path;

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::tabletop::{narration_passes, uid, video_meta, write_annotations, SynthConfig, SynthOutput};
use crate::data::video::VideoWriter;
use crate::eval::kitchen::expert::ik_step;
use crate::eval::kitchen::{scene_xml, Kitchen, DESK_RANGE_M, START_QPOS};
use crate::eval::kitchen::shifts::unit;

/// Frame size of kitchen videos (4:3; `prepare` at short side 128 keeps detail to spare).
pub const KITCHEN_WIDTH: u32 = 256;
pub const KITCHEN_HEIGHT: u32 = 192;
/// Materials the sliding door's panel is drawn from (none is a shift's; none carries a shift's texture).
pub const DOOR_MATERIALS: [&str; 6] = ["M_slide_blue", "M_hinge_blue", "counter_blue", "wall_blue", "counter_marble", "kettle_white"];
/// Materials tinted per kitchen (rgb multipliers in [0.75, 1.25]).
const TINTED_MATERIALS: [&str; 9] = ["MatPlane", "counter_marble", "counter_blue", "counter_metal", "wall_white", "wall_blue", "M_slide_blue", "M_hinge_blue", "oven_black"];
pub const LIGHT_TILT_MAX_DEG: f64 = 8.0;
/// The least angle between a kitchen's light and any direction a lighting shift sets for it.
pub const SHIFT_MARGIN_DEG: f64 = 25.0;
/// Hand speed limit of the kinematic arm (m per frame at 15 fps: 0.45 m/s).
const HAND_STEP_M: f64 = 0.03;
/// The gaze's time constant (s).
const GAZE_TAU_S: f64 = 0.3;

/// What the arm can work on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Fixture {
    SlideDoor,
    LeftDoor,
    RightDoor,
    Microwave,
    Knob(u8),
    LightSwitch,
    Kettle,
}

impl Fixture {
    pub const ALL: [Fixture; 10] =
        [Fixture::SlideDoor, Fixture::LeftDoor, Fixture::RightDoor, Fixture::Microwave, Fixture::Knob(1), Fixture::Knob(2), Fixture::Knob(3), Fixture::Knob(4), Fixture::LightSwitch, Fixture::Kettle];

    fn site(self) -> String {
        match self {
            Fixture::SlideDoor => "slide_site".into(),
            Fixture::LeftDoor => "hinge_site1".into(),
            Fixture::RightDoor => "hinge_site2".into(),
            Fixture::Microwave => "microhandle_site".into(),
            Fixture::Knob(i) => format!("knob{i}_site"),
            Fixture::LightSwitch => "light_site".into(),
            Fixture::Kettle => "kettle_site".into(),
        }
    }

    /// The joint an action moves and its value when open / on (the kettle: its free joint, moved by `kettle_push`).
    fn joint(self) -> (String, f64) {
        match self {
            Fixture::SlideDoor => ("slide_cabinet".into(), 0.44),
            Fixture::LeftDoor => ("left_hinge_cabinet".into(), -1.2),
            Fixture::RightDoor => ("right_hinge_cabinet".into(), 1.2),
            Fixture::Microwave => ("microwave".into(), -1.2),
            Fixture::Knob(i) => (format!("knob_Joint_{i}"), -1.3),
            Fixture::LightSwitch => ("light_switch".into(), -0.6),
            Fixture::Kettle => ("kettle".into(), 0.0),
        }
    }

    /// How often the arm picks it: the eval's sliding door 3x, each knob 0.5x.
    fn weight(self) -> f64 {
        match self {
            Fixture::SlideDoor => 3.0,
            Fixture::Knob(_) => 0.5,
            _ => 1.0,
        }
    }

    /// The narration when the arm opens (true) or closes it.
    pub fn narration(self, open: bool) -> String {
        let text = match (self, open) {
            (Fixture::SlideDoor, true) => "opens the sliding door",
            (Fixture::SlideDoor, false) => "closes the sliding door",
            (Fixture::LeftDoor, true) => "opens the left cabinet door",
            (Fixture::LeftDoor, false) => "closes the left cabinet door",
            (Fixture::RightDoor, true) => "opens the right cabinet door",
            (Fixture::RightDoor, false) => "closes the right cabinet door",
            (Fixture::Microwave, true) => "opens the microwave",
            (Fixture::Microwave, false) => "closes the microwave",
            (Fixture::Knob(_), true) => "turns on the stove knob",
            (Fixture::Knob(_), false) => "turns off the stove knob",
            (Fixture::LightSwitch, true) => "switches on the light",
            (Fixture::LightSwitch, false) => "switches off the light",
            (Fixture::Kettle, true) => "pushes the kettle",
            (Fixture::Kettle, false) => "pulls the kettle back",
        };
        format!("#C C {text}")
    }

    /// The probe's class of the fixture in view (one of `FIXTURE_CLASSES`).
    pub fn class(self) -> &'static str {
        match self {
            Fixture::SlideDoor => "sliding_door",
            Fixture::LeftDoor | Fixture::RightDoor => "hinge_cabinet",
            Fixture::Microwave => "microwave",
            Fixture::Knob(_) | Fixture::Kettle => "stove",
            Fixture::LightSwitch => "light_switch",
        }
    }
}

/// One kitchen's appearance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KitchenLook {
    pub desk_offset: [f64; 3],
    pub door_material: String,
    /// (material, rgb multipliers).
    pub tints: Vec<(String, [f32; 3])>,
    /// Each light's direction (the scene's, tilted).
    pub light_dirs: Vec<[f64; 3]>,
    pub light_diffuse_scale: Vec<f32>,
}

/// Angle between two directions, degrees.
pub fn angle_deg(a: [f64; 3], b: [f64; 3]) -> f64 {
    let (a, b) = (unit(a), unit(b));
    (a[0] * b[0] + a[1] * b[1] + a[2] * b[2]).clamp(-1.0, 1.0).acos().to_degrees()
}

/// `dir` tilted by `angle` degrees towards a random perpendicular.
fn tilt(dir: [f64; 3], angle: f64, rng: &mut ChaCha8Rng) -> [f64; 3] {
    let d = unit(dir);
    let helper = if d[2].abs() < 0.9 { [0.0, 0.0, 1.0] } else { [1.0, 0.0, 0.0] };
    let cross = |a: [f64; 3], b: [f64; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let (u, v) = (unit(cross(d, helper)), unit(cross(d, unit(cross(d, helper)))));
    let phi = rng.gen_range(0.0..std::f64::consts::TAU);
    let (s, c) = angle.to_radians().sin_cos();
    unit(std::array::from_fn(|i| c * d[i] + s * (phi.cos() * u[i] + phi.sin() * v[i])))
}

impl KitchenLook {
    /// A kitchen drawn from the pool, given the scene's light directions.
    pub fn draw(rng: &mut ChaCha8Rng, scene_light_dirs: &[[f64; 3]]) -> Self {
        let desk_offset = std::array::from_fn(|_| rng.gen_range(-DESK_RANGE_M..DESK_RANGE_M));
        let door_material = DOOR_MATERIALS[rng.gen_range(0..DOOR_MATERIALS.len())].to_owned();
        let tints = TINTED_MATERIALS.iter().map(|m| (m.to_string(), std::array::from_fn(|_| rng.gen_range(0.75..1.25)))).collect();
        let light_dirs = scene_light_dirs.iter().map(|d| tilt(*d, rng.gen_range(0.0..LIGHT_TILT_MAX_DEG), rng)).collect();
        let light_diffuse_scale = scene_light_dirs.iter().map(|_| rng.gen_range(0.7..1.3)).collect();
        Self { desk_offset, door_material, tints, light_dirs, light_diffuse_scale }
    }

    /// Sets `env` (fresh from the scene) to this kitchen.
    pub fn apply(&self, env: &mut Kitchen) -> Result<()> {
        let door = env.door_geom;
        let material = env.material(&self.door_material)? as i32;
        let tinted: Vec<(usize, [f32; 3])> = self.tints.iter().map(|(m, t)| Ok((env.material(m)?, *t))).collect::<Result<_>>()?;
        let (desk, desk_body) = (env.desk_nominal(), env.desk_body());
        let m = env.model_mut();
        m.body_pos_mut()[desk_body] = std::array::from_fn(|i| desk[i] + self.desk_offset[i]);
        // SAFETY: a material index that exists in this model.
        unsafe { m.geom_matid_mut()[door] = material };
        for (mat, tint) in tinted {
            let rgba = &mut m.mat_rgba_mut()[mat];
            (0..3).for_each(|c| rgba[c] = (rgba[c] * tint[c]).min(1.0));
        }
        m.light_dir_mut().iter_mut().zip(&self.light_dirs).for_each(|(d, new)| *d = *new);
        m.light_diffuse_mut().iter_mut().zip(&self.light_diffuse_scale).for_each(|(d, s)| d.iter_mut().for_each(|c| *c *= s));
        env.data.forward();
        Ok(())
    }
}

/// What the wearer and the arm do next.
#[derive(Clone, Copy, Debug)]
enum Activity {
    /// Toggle a fixture (open it when closed, close it when open); `seconds` of manipulation after contact.
    Work { fixture: Fixture, seconds: f64 },
    /// Arm at rest, the gaze wandering over `glances` fixtures.
    Idle { seconds: f64, glances: [Fixture; 3] },
}

fn draw_activity(rng: &mut ChaCha8Rng) -> Activity {
    if rng.gen_bool(0.2) {
        let glance = |rng: &mut ChaCha8Rng| Fixture::ALL[rng.gen_range(0..Fixture::ALL.len())];
        return Activity::Idle { seconds: rng.gen_range(1.5..3.0), glances: [glance(rng), glance(rng), glance(rng)] };
    }
    let total: f64 = Fixture::ALL.iter().map(|f| f.weight()).sum();
    let mut x = rng.gen_range(0.0..total);
    let fixture = *Fixture::ALL.iter().find(|f| {
        x -= f.weight();
        x < 0.0
    }).unwrap_or(&Fixture::SlideDoor);
    Activity::Work { fixture, seconds: rng.gen_range(1.2..2.2) }
}

/// Where the arm is in its current activity.
#[derive(Clone, Copy, Debug)]
enum Phase {
    Walk,
    Reach { fixture: Fixture, seconds: f64, deadline: f64 },
    Hold { fixture: Fixture, from: f64, to: f64, start: f64, seconds: f64 },
    Release { until: f64 },
    Idle { until: f64, glances: [Fixture; 3], start: f64 },
}

fn smooth(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

fn lerp3(a: [f64; 3], b: [f64; 3], t: f64) -> [f64; 3] {
    std::array::from_fn(|i| a[i] + (b[i] - a[i]) * t)
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>()).sqrt()
}

/// One video's world: the kitchen, the wearer's head and gaze, the arm's
/// activities; stepped frame by frame.
struct Episode {
    env: Kitchen,
    rng: ChaCha8Rng,
    fps: f64,
    walk_from: [f64; 3],
    stand: [f64; 3],
    walk_seconds: f64,
    gaze: [f64; 3],
    head: [f64; 3],
    phase: Phase,
    orientation: [f64; 9],
    rest: [f64; 3],
    kettle_qpos: usize,
    kettle_home: [f64; 3],
    kettle_pushed: bool,
    /// (time, narration) so far.
    narrations: Vec<(f32, String)>,
    /// The arm's 7 joint ranges.
    arm_ranges: [[f64; 2]; 7],
    /// Each fixture's handle site and joint qpos address, looked up once.
    handles: Vec<(Fixture, usize, usize)>,
}

impl Episode {
    fn new(mut env: Kitchen, look: &KitchenLook, mut rng: ChaCha8Rng, fps: f64) -> Result<Self> {
        look.apply(&mut env)?;
        {
            let noise: [f64; 7] = std::array::from_fn(|_| rng.gen_range(-0.05..0.05));
            let qpos = env.data.qpos_mut();
            (0..9).for_each(|j| qpos[j] = START_QPOS[j] + if j < 7 { noise[j] } else { 0.0 });
        }
        env.data.forward();
        let rest = env.site_pos(env.hand_site);
        let orientation = env.data.site_xmat()[env.hand_site];
        let stand = [rng.gen_range(-0.35..0.15), rng.gen_range(-0.75..-0.5), rng.gen_range(2.55..2.7)];
        let walk_from = [stand[0] + rng.gen_range(-0.8..0.8), stand[1] - rng.gen_range(1.2..1.8), stand[2]];
        let kettle_qpos = env.joint_qpos("kettle")?;
        let kettle_home = std::array::from_fn(|i| env.data.qpos()[kettle_qpos + i]);
        let gaze = [stand[0], 0.8, 2.1];
        let arm_ranges = std::array::from_fn(|j| env.model().jnt_range()[j]);
        let handles = Fixture::ALL.into_iter().map(|f| Ok((f, env.site(&f.site())?, env.joint_qpos(&f.joint().0)?))).collect::<Result<_>>()?;
        Ok(Self {
            env,
            walk_from,
            stand,
            walk_seconds: rng.gen_range(2.0..3.5),
            rng,
            fps,
            gaze,
            head: walk_from,
            phase: Phase::Walk,
            orientation,
            rest,
            kettle_qpos,
            kettle_home,
            kettle_pushed: false,
            narrations: Vec::new(),
            arm_ranges,
            handles,
        })
    }

    /// `fixture`'s handle site and joint qpos address.
    fn handle(&self, fixture: Fixture) -> (usize, usize) {
        let &(_, site, qpos) = self.handles.iter().find(|h| h.0 == fixture).expect("every fixture is in Fixture::ALL");
        (site, qpos)
    }

    fn site(&self, fixture: Fixture) -> Result<[f64; 3]> {
        Ok(self.env.site_pos(self.handle(fixture).0))
    }

    /// The grasp point: the handle, 4 cm towards the wearer (-y) so the fingers stay outside the panel.
    fn grasp(&self, fixture: Fixture) -> Result<[f64; 3]> {
        let s = self.site(fixture)?;
        Ok([s[0], s[1] - 0.04, s[2]])
    }

    fn next_phase(&mut self, t: f64) -> Result<()> {
        self.phase = match draw_activity(&mut self.rng) {
            Activity::Work { fixture, seconds } => Phase::Reach { fixture, seconds, deadline: t + 2.0 },
            Activity::Idle { seconds, glances } => Phase::Idle { until: t + seconds, glances, start: t },
        };
        Ok(())
    }

    /// The arm's target and the gaze's target at time `t`; advances phases.
    fn targets(&mut self, t: f64) -> Result<([f64; 3], [f64; 3])> {
        let hand = self.env.site_pos(self.env.hand_site);
        match self.phase {
            Phase::Walk => {
                if t >= self.walk_seconds {
                    self.next_phase(t)?;
                    return self.targets(t);
                }
                Ok((self.rest, [self.stand[0] + 0.5 * (0.6 * t).sin(), 0.8, 2.2]))
            }
            Phase::Reach { fixture, seconds, deadline } => {
                let grasp = self.grasp(fixture)?;
                if dist(hand, grasp) < 0.05 || t >= deadline {
                    let (_, open_value) = fixture.joint();
                    let (from, opening) = if fixture == Fixture::Kettle {
                        (if self.kettle_pushed { 1.0 } else { 0.0 }, !self.kettle_pushed)
                    } else {
                        let from = self.env.data.qpos()[self.handle(fixture).1];
                        (from, from.abs() < 0.5 * open_value.abs())
                    };
                    let to = match (fixture == Fixture::Kettle, opening) {
                        (true, true) => 1.0,
                        (false, true) => open_value,
                        (_, false) => 0.0,
                    };
                    self.narrations.push((t as f32, fixture.narration(opening)));
                    self.phase = Phase::Hold { fixture, from, to, start: t, seconds };
                    return self.targets(t);
                }
                Ok((grasp, lerp3(grasp, hand, 0.4)))
            }
            Phase::Hold { fixture, from, to, start, seconds } => {
                let s = smooth((t - start) / seconds);
                self.set_fixture(fixture, from + (to - from) * s)?;
                if t - start >= seconds {
                    if fixture == Fixture::Kettle {
                        self.kettle_pushed = to > 0.5;
                    }
                    self.phase = Phase::Release { until: t + 0.6 };
                }
                let grasp = self.grasp(fixture)?;
                Ok((grasp, lerp3(grasp, hand, 0.4)))
            }
            Phase::Release { until } => {
                if t >= until {
                    self.next_phase(t)?;
                    return self.targets(t);
                }
                Ok((lerp3(hand, self.rest, 0.5), hand))
            }
            Phase::Idle { until, glances, start } => {
                if t >= until {
                    self.next_phase(t)?;
                    return self.targets(t);
                }
                let which = (((t - start) / (until - start)) * glances.len() as f64) as usize;
                Ok((self.rest, self.site(glances[which.min(glances.len() - 1)])?))
            }
        }
    }

    /// Sets a fixture's joint (the kettle: its position between home and pushed 12 cm along x).
    fn set_fixture(&mut self, fixture: Fixture, value: f64) -> Result<()> {
        if fixture == Fixture::Kettle {
            let (k, home) = (self.kettle_qpos, self.kettle_home);
            let qpos = self.env.data.qpos_mut();
            qpos[k] = home[0] + 0.12 * value;
            qpos[k + 1] = home[1];
            qpos[k + 2] = home[2];
            return Ok(());
        }
        let adr = self.handle(fixture).1;
        self.env.data.qpos_mut()[adr] = value;
        Ok(())
    }

    /// One frame: move arm, head and gaze, then render.
    fn frame(&mut self, index: usize) -> Result<image::RgbImage> {
        let t = index as f64 / self.fps;
        let (arm_target, gaze_target) = self.targets(t)?;
        let hand = self.env.site_pos(self.env.hand_site);
        let d = dist(arm_target, hand);
        let step_target = if d > HAND_STEP_M { lerp3(hand, arm_target, HAND_STEP_M / d) } else { arm_target };
        let dq = ik_step(&self.env, step_target, &self.orientation);
        let ranges = self.arm_ranges;
        let closing = matches!(self.phase, Phase::Hold { .. });
        let qpos = self.env.data.qpos_mut();
        for j in 0..7 {
            qpos[j] = (qpos[j] + dq[j]).clamp(ranges[j][0], ranges[j][1]);
        }
        qpos[7] = if closing { 0.01 } else { 0.04 };
        qpos[8] = qpos[7];
        self.env.data.forward();
        // The head: walking in with bob and sway, then standing with a slow drift, leaning towards the work.
        let walking = t < self.walk_seconds;
        let base = if walking { lerp3(self.walk_from, self.stand, smooth(t / self.walk_seconds)) } else { self.stand };
        let step = if walking { 1.0 } else { 0.15 };
        let bob = [0.015 * step * (std::f64::consts::PI * 1.9 * t).sin(), 0.0, 0.03 * step * (std::f64::consts::TAU * 1.9 * t).sin()];
        let drift = [0.04 * (0.7 * t).sin(), 0.03 * (0.45 * t + 1.0).sin(), 0.02 * (0.3 * t + 2.0).sin()];
        let lean = if walking { 0.0 } else { (0.3 * (gaze_target[0] - self.stand[0])).clamp(-0.25, 0.25) };
        let head_target = [base[0] + bob[0] + drift[0] + lean, base[1] + drift[1], base[2] + bob[2] + drift[2]];
        let k = 1.0 - (-1.0 / (self.fps * GAZE_TAU_S)).exp();
        self.head = lerp3(self.head, head_target, if walking { 1.0 } else { k });
        self.gaze = lerp3(self.gaze, gaze_target, k);
        self.env.render_from(self.head, self.gaze)
    }
}

/// The kitchen one video seed gets.
pub fn look_for(seed: u64, scene_light_dirs: &[[f64; 3]]) -> KitchenLook {
    KitchenLook::draw(&mut ChaCha8Rng::seed_from_u64(seed ^ 0x6c6f_6f6b), scene_light_dirs)
}

/// The scene's own light directions.
pub fn scene_light_dirs(env: &Kitchen) -> Vec<[f64; 3]> {
    env.model().light_dir().to_vec()
}

/// What a finished video left beside its mp4.
#[derive(Serialize, Deserialize)]
struct Sidecar {
    meta: serde_json::Value,
    passes: serde_json::Value,
    clean: usize,
    look: KitchenLook,
}

fn render_video(root: &Path, video_uid: &str, seed: u64, cfg: &SynthConfig, bar: &crate::progress::Progress) -> Result<Sidecar> {
    let sidecar_path = root.join(".synth").join(format!("{video_uid}.json"));
    let mp4 = root.join("v2").join("full_scale").join(format!("{video_uid}.mp4"));
    let frames = (cfg.seconds * cfg.fps as f32).round() as usize;
    if mp4.is_file() {
        if let Ok(sidecar) = std::fs::read_to_string(&sidecar_path).map_err(anyhow::Error::from).and_then(|t| Ok(serde_json::from_str::<Sidecar>(&t)?)) {
            bar.inc(frames as u64);
            return Ok(sidecar);
        }
    }
    let env = Kitchen::with_frame(&scene_xml()?, cfg.width, cfg.height)?;
    let look = look_for(seed, &scene_light_dirs(&env));
    let mut episode = Episode::new(env, &look, ChaCha8Rng::seed_from_u64(seed), cfg.fps as f64)?;
    let tmp = mp4.with_extension("partial.mp4");
    let mut writer = VideoWriter::create(&tmp, cfg.width, cfg.height, cfg.fps, cfg.fps * 2)?;
    for i in 0..frames {
        writer.push(&episode.frame(i)?)?;
        bar.inc(1);
    }
    writer.finish()?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6e61_7272);
    let (passes, clean) = narration_passes(&episode.narrations, "#O a woman walks into the kitchen", cfg, &mut rng);
    let sidecar = Sidecar { meta: video_meta(video_uid, cfg), passes, clean, look };
    crate::util::write_atomic(&sidecar_path, serde_json::to_string(&sidecar)?.as_bytes())?;
    std::fs::rename(&tmp, &mp4).with_context(|| format!("cannot move {} into place", tmp.display()))?;
    Ok(sidecar)
}

/// Writes the kitchen dataset under `root`, rendering only videos not yet done.
pub fn synthesize_kitchen(root: &Path, cfg: &SynthConfig) -> Result<SynthOutput> {
    for dir in [root.join("v2").join("full_scale"), root.join(".synth")] {
        crate::util::create_dir_all(&dir)?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x6b69_7463);
    let plans: Vec<(String, u64)> = (0..cfg.videos).map(|_| (uid(&mut rng), rng.gen())).collect();
    let frames = (cfg.seconds * cfg.fps as f32).round() as u64;
    let bar = crate::progress::Progress::new(plans.len() as u64 * frames, "synth kitchen", "frames");
    let sidecars: Vec<Result<Sidecar>> = plans.par_iter().map(|(video_uid, seed)| render_video(root, video_uid, *seed, cfg, &bar)).collect();
    bar.finish();
    let (mut videos, mut narrations, mut clean) = (Vec::new(), serde_json::Map::new(), 0);
    for ((video_uid, _), sidecar) in plans.iter().zip(sidecars) {
        let sidecar = sidecar?;
        videos.push(sidecar.meta);
        narrations.insert(video_uid.clone(), sidecar.passes);
        clean += sidecar.clean;
    }
    write_annotations(root, videos, narrations)?;
    Ok(SynthOutput { root: root.to_owned(), video_uids: plans.into_iter().map(|p| p.0).collect(), clean_narrations: clean })
}

/// Where `synth --scene kitchen` puts the learning check's kitchen renders, under the raw root.
pub const PROBE_KITCHEN_FIXTURE: &str = "probe_kitchen_fixture";
pub const PROBE_KITCHEN_DOOR: &str = "probe_kitchen_door";
/// Sliding-door opening classes of the door probe (m): closed, half, open.
/// Renders per kitchen probe set: a test third of 200 (one binomial standard error at most 3.5 points).
pub const PROBE_KITCHEN_ITEMS: usize = 600;
/// The fixture probe's classes, drawn uniformly.
pub const FIXTURE_CLASSES: [&str; 5] = ["sliding_door", "hinge_cabinet", "microwave", "stove", "light_switch"];
pub const DOOR_BINS: [(&str, f64, f64); 3] = [("closed", 0.0, 0.05), ("half", 0.18, 0.26), ("open", 0.36, 0.44)];

/// The two kitchen probe sets, `items` renders each (`size` square) with
/// their own kitchens (seeds disjoint from any video's): `fixture` (the
/// gaze on one fixture class, every fixture's state random) and `door`
/// (the gaze near the sliding door, its opening drawn from `DOOR_BINS`).
/// Each folder gets PNGs and `labels.csv` (file, label), as the object probe.
pub fn write_kitchen_probes(root: &Path, items: usize, size: u32, seed: u64) -> Result<usize> {
    let mut written = 0;
    for (dir, label) in [(PROBE_KITCHEN_FIXTURE, "fixture"), (PROBE_KITCHEN_DOOR, "door")] {
        let dir = root.join(dir);
        crate::util::create_dir_all(&dir)?;
        let chunks: Vec<Vec<usize>> = (0..items).collect::<Vec<_>>().chunks(items.div_ceil(2).max(1)).map(<[usize]>::to_vec).collect();
        let rows: Vec<Result<Vec<String>>> = chunks
            .par_iter()
            .map(|chunk| {
                let mut env = Kitchen::with_frame(&scene_xml()?, size, size)?;
                let lights = scene_light_dirs(&env);
                let unlooked = Unlooked::of(&env);
                let mut rows = Vec::new();
                for &i in chunk {
                    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7072_6f62_0000_0000 ^ ((label.len() as u64) << 24) ^ i as u64);
                    unlooked.restore(&mut env);
                    let look = KitchenLook::draw(&mut rng, &lights);
                    let file = format!("{label}_{i:04}.png");
                    let value = probe_render(&mut env, &look, label, &mut rng)?.save_with(&dir.join(&file))?;
                    rows.push(format!("{file},{value}"));
                }
                Ok(rows)
            })
            .collect();
        let mut csv = format!("file,{label}\n");
        for row in rows {
            row?.iter().for_each(|r| {
                csv.push_str(r);
                csv.push('\n');
            });
        }
        crate::util::write_atomic(&dir.join("labels.csv"), csv.as_bytes())?;
        written += items;
    }
    Ok(written)
}

/// A render and its label.
struct Labelled {
    image: image::RgbImage,
    label: String,
}

impl Labelled {
    fn save_with(self, path: &Path) -> Result<String> {
        self.image.save(path).with_context(|| format!("cannot write {}", path.display()))?;
        Ok(self.label)
    }
}

/// The model fields a look changes (materials, lights, desk), as the scene
/// has them, to put back before the next look.
struct Unlooked {
    rgba: Vec<[f32; 4]>,
    light_dir: Vec<[f64; 3]>,
    light_diffuse: Vec<[f32; 3]>,
    body_pos: Vec<[f64; 3]>,
    geom_matid: Vec<i32>,
}

impl Unlooked {
    fn of(env: &Kitchen) -> Self {
        let m = env.model();
        Self {
            rgba: m.mat_rgba().to_vec(),
            light_dir: m.light_dir().to_vec(),
            light_diffuse: m.light_diffuse().to_vec(),
            body_pos: m.body_pos().to_vec(),
            geom_matid: m.geom_matid().to_vec(),
        }
    }

    fn restore(&self, env: &mut Kitchen) {
        let m = env.model_mut();
        m.mat_rgba_mut().copy_from_slice(&self.rgba);
        m.light_dir_mut().copy_from_slice(&self.light_dir);
        m.light_diffuse_mut().copy_from_slice(&self.light_diffuse);
        m.body_pos_mut().copy_from_slice(&self.body_pos);
        // SAFETY: material indices of the same scene.
        unsafe { m.geom_matid_mut().copy_from_slice(&self.geom_matid) };
        env.data.reset();
    }
}

fn probe_render(env: &mut Kitchen, look: &KitchenLook, label: &str, rng: &mut ChaCha8Rng) -> Result<Labelled> {
    look.apply(env)?;
    let mut episode_rng = ChaCha8Rng::seed_from_u64(rng.gen());
    let fixtures = Fixture::ALL;
    // Every fixture in a random state; the arm somewhere near its start.
    for f in fixtures.iter().filter(|f| **f != Fixture::Kettle) {
        let (joint, open) = f.joint();
        let adr = env.joint_qpos(&joint)?;
        env.data.qpos_mut()[adr] = open * episode_rng.gen_range(0.0..1.0);
    }
    let qpos = env.data.qpos_mut();
    (0..7).for_each(|j| qpos[j] = START_QPOS[j] + episode_rng.gen_range(-0.15..0.15));
    let (label_value, gaze_fixture) = if label == "door" {
        let (name, lo, hi) = DOOR_BINS[rng.gen_range(0..DOOR_BINS.len())];
        let adr = env.joint_qpos("slide_cabinet")?;
        env.data.qpos_mut()[adr] = rng.gen_range(lo..hi);
        (name.to_owned(), Fixture::SlideDoor)
    } else {
        // A class uniformly (chance is one in five), then one of its fixtures.
        let class = FIXTURE_CLASSES[rng.gen_range(0..FIXTURE_CLASSES.len())];
        let members: Vec<Fixture> = fixtures.into_iter().filter(|f| f.class() == class).collect();
        (class.to_owned(), members[rng.gen_range(0..members.len())])
    };
    env.data.forward();
    let site = env.site_pos(env.site(&gaze_fixture.site())?);
    // For the door probe, aim at the cabinet's middle (the handle moves with the door).
    let aim = if label == "door" { [0.08 + look.desk_offset[0], site[1], site[2]] } else { site };
    let gaze: [f64; 3] = std::array::from_fn(|i| aim[i] + rng.gen_range(-0.06..0.06));
    let eye = [rng.gen_range(-0.4..0.2), rng.gen_range(-0.8..-0.45), rng.gen_range(2.5..2.75)];
    Ok(Labelled { image: env.render_from(eye, gaze)?, label: label_value })
}
