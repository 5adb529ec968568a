//! The FrankaKitchen tasks on real MuJoCo (mujoco-rs, libmujoco of PyPI
//! `mujoco==3.17.0`), with the scene of PyPI `gymnasium-robotics==1.4.2`
//! located by the bootstrap (`.deps/kitchen`), set up as R3M's
//! `kitchen_{task}-v3` (robohive v0.0.5, `KitchenFrankaRandomDesk`; the
//! tasks are `task::Task`); docs/EVAL.md lists what still differs.
//!
//! - Control: an action in [-1, 1]^9 is a joint velocity x 2 pi rad/s (the
//!   `vel_range` of every Franka actuator in robohive's config); each position
//!   actuator gets target = observed qpos + velocity x dt, clipped to the
//!   joint's range, dt = 40 substeps x 2 ms = 0.08 s.
//! - Reset: the arm at robohive's keyframe 1 (from the relay-policy demos)
//!   plus 0.05 x (U(0,1) - 0.5) x joint range on each of the 9 robot joints;
//!   the `desk` body at its nominal (-0.1, 0.75, 0) + U(-0.1, 0.1)^3,
//!   resampled until the reset state has at most 4 contacts.
//! - Task: the task's joint has robohive's goal (the sliding door 0.44 m);
//!   every other object keeps its reset value as its goal. A step is
//!   `solved` when every object joint is within 15% of its range of its goal
//!   (door past 0.374 m, nothing else disturbed); an episode succeeds when
//!   more than 5 steps are solved, within `HORIZON` = 50 steps. Episodes stop
//!   at that point: the outcome cannot change after it.
//! - Cameras as R3M's eval: `left` = `left_cap2` at (-1.4, -1.0, 1.8) aimed
//!   at body `knob 1`, `right` = `right_cap2` at (1.3, -0.7, 3.4) aimed at
//!   body `microwave` (both targets move with the desk), `front` = R3M's
//!   `default` (mujoco-py's free camera: lookat the median geom position,
//!   distance = the model's extent, azimuth 90, elevation -45). The scene's
//!   frame is robohive's (robot base at (0, 0, 1.8), desk at (-0.1, 0.75, 0)).
//! - Rendering through EGL (Mesa llvmpipe, no X): antialiasing, shadows and
//!   reflections are switched off before the renderer exists (~25 fps at
//!   224 x 224 on 2 cores instead of ~0.5).

pub mod expert;
pub mod meshes;
pub mod reach;
pub mod shifts;
pub mod task;

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use mujoco_rs::prelude::*;
use mujoco_rs::wrappers::mj_model::MjtObjBase;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use task::Task;

pub const SLIDE_GOAL: f64 = Task::SdoorOpen.goal();
/// A step is solved when each object joint is within this fraction of its range of its goal.
pub const SOLVED_TOLERANCE: f64 = 0.15;
/// The door opening past which the door is within tolerance of its goal: 0.44 - 0.15 x 0.44 = 0.374 m.
pub const SUCCESS_OPENING: f64 = SLIDE_GOAL - SOLVED_TOLERANCE * SLIDE_GOAL;
/// An episode succeeds when more than this many of its steps are solved.
pub const SOLVED_STEPS_NEEDED: usize = 5;
pub const FRAME_SKIP: usize = 40;
/// Control period: 40 substeps of the XML's 2 ms.
pub const DT: f64 = 0.08;

/// The checker material the `tile` shift puts on the sliding door panel (added to the scene at load).
pub const TILE_MATERIAL: &str = "egossl_tile";

/// The distractor objects egossl adds to the desk at load, hidden until a
/// distractor shift shows them (`shifts`): visual only (no contacts), so
/// physics and experts are the same with and without them. Each is (level
/// that first shows it, MuJoCo geom type, size, world position at the
/// nominal desk, material). Level 1 is the seed paper's `cracker_box` (one
/// box of a YCB cracker box's size on the cooktop), 2 adds a can and a
/// block (`medium`), 3 adds three more next to the knobs, the light
/// switch and the microwave (`hard`). None is within reach of the arm's
/// reset pose or inside a fixture's swing (tested).
pub const DISTRACTORS: [(u8, GeomShape, [f64; 3], [f64; 3], &str); 6] = [
    (1, GeomShape::Box, [0.03, 0.08, 0.105], [0.25, 0.45, 1.723], "egossl_cracker"),
    (2, GeomShape::Cylinder, [0.033, 0.06, 0.0], [-0.05, 0.30, 1.678], "egossl_can"),
    (2, GeomShape::Box, [0.05, 0.05, 0.04], [-0.70, 0.05, 1.64], "egossl_block"),
    (3, GeomShape::Sphere, [0.04, 0.0, 0.0], [0.05, 0.50, 1.658], "egossl_can"),
    (3, GeomShape::Cylinder, [0.04, 0.025, 0.0], [-0.42, 0.52, 1.643], "egossl_cracker"),
    (3, GeomShape::Box, [0.04, 0.06, 0.08], [-0.56, 0.36, 1.68], "egossl_block"),
];
/// Geom groups: a distractor is drawn in group 1 (the scene's visual geoms) and hidden in group 3 (not rendered by default).
pub const SHOWN_GROUP: i32 = 1;
pub const HIDDEN_GROUP: i32 = 3;

/// The primitive shapes distractors are made of.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GeomShape {
    Box,
    Cylinder,
    Sphere,
}

/// robohive's `vel_range` for every Franka actuator: (-2 pi, 2 pi) rad/s.
pub const MAX_JOINT_VELOCITY: f64 = 2.0 * std::f64::consts::PI;
/// The arm (7 joints) and fingers (2) of robohive's keyframe 1, where R3M's env starts.
pub const START_QPOS: [f64; 9] = [0.101020992, -1.76349747, 1.88974607, -2.4766171, 0.325189114, 0.82909441, 1.62463629, 0.039976038, 0.0399791002];
/// Each robot joint's start noise is this times (U(0,1) - 0.5) times its range.
pub const ARM_NOISE_FRACTION: f64 = 0.05;
/// The desk moves by U(-0.1, 0.1) m on each axis.
pub const DESK_RANGE_M: f64 = 0.1;
/// A desk placement is redrawn while the reset state has more contacts than this.
pub const MAX_RESET_CONTACTS: i32 = 4;
pub const HORIZON: usize = 50;
/// Values in `Kitchen::task_state`.
pub const TASK_STATE_LEN: usize = 7;
/// `Kitchen::task_state`: desk offset (3), task joint, hand minus handle site (3).
pub type TaskState = [f64; TASK_STATE_LEN];
/// Tessellation of rendered cylinders, capsules and spheres (MuJoCo's
/// defaults are 28 and 16): the kitchen's 53 such geoms then cost about as
/// many triangles as the re-meshed arm, and frames at 128 px look the same.
const PRIMITIVE_SLICES: i32 = 16;
const PRIMITIVE_STACKS: i32 = 8;
/// The object joints of robohive's task (hinges and slides; the kettle is checked separately).
const OBJECT_JOINTS: [&str; 9] = ["knob_Joint_1", "knob_Joint_2", "knob_Joint_3", "knob_Joint_4", "light_switch", "slide_cabinet", "left_hinge_cabinet", "right_hinge_cabinet", "microwave"];
/// robohive's kettle joint ranges: 3 m on each translation axis, 2 pi on each rotation.
const KETTLE_TRANSLATION_RANGE: f64 = 3.0;
const KETTLE_ROTATION_RANGE: f64 = 2.0 * std::f64::consts::PI;

/// The three camera views (R3M's `default`, `left_cap2`, `right_cap2`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum View {
    Front,
    Left,
    Right,
}

impl View {
    pub const ALL: [View; 3] = [View::Front, View::Left, View::Right];

    /// The fixed camera position and the body it aims at (targetbody mode), or None for the free `default` camera.
    fn target_camera(self) -> Option<([f64; 3], &'static str)> {
        match self {
            View::Front => None,
            View::Left => Some(([-1.4, -1.0, 1.8], "knob 1")),
            View::Right => Some(([1.3, -0.7, 3.4], "microwave")),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            View::Front => "front",
            View::Left => "left",
            View::Right => "right",
        }
    }
}

/// A free camera at `eye` looking at `target` (what MuJoCo's targetbody mode does: no roll about the view axis).
fn camera_looking_at(model: &MjModel, eye: [f64; 3], target: [f64; 3]) -> MjvCamera {
    let d = [target[0] - eye[0], target[1] - eye[1], target[2] - eye[2]];
    let distance = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let mut camera = MjvCamera::new_free(model);
    camera.lookat = target;
    camera.distance = distance;
    camera.azimuth = d[1].atan2(d[0]).to_degrees();
    camera.elevation = (d[2] / distance).asin().to_degrees();
    camera
}

/// Where the kitchen scene XML is: `$EGOSSL_KITCHEN`, else `.deps/kitchen`
/// (the bootstrap's link into the venv) of the working folder, else of the
/// checkout this binary was built from (so a command run elsewhere finds it).
pub fn scene_xml() -> Result<PathBuf> {
    let built_from = Path::new(env!("CARGO_MANIFEST_DIR")).join(".deps/kitchen");
    let dir = match std::env::var("EGOSSL_KITCHEN") {
        Ok(dir) => PathBuf::from(dir),
        Err(_) => [PathBuf::from(".deps/kitchen"), built_from].into_iter().find(|d| d.join("kitchen_env_model.xml").is_file()).unwrap_or_else(|| PathBuf::from(".deps/kitchen")),
    };
    let xml = dir.join("kitchen_env_model.xml");
    if !xml.is_file() {
        bail!("no FrankaKitchen scene at {} (run scripts/bootstrap.sh, or set EGOSSL_KITCHEN)", xml.display());
    }
    // The scene includes `../franka_assets`: resolve the link so that is the venv's folder.
    std::fs::canonicalize(&xml).with_context(|| xml.display().to_string())
}

/// Per-episode randomisation, drawn by `Kitchen::placement` from a seed.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Placement {
    /// The desk's offset from its nominal position (m).
    pub desk_offset: [f64; 3],
    /// Added to the 9 robot joints' start positions.
    pub arm_noise: [f64; 9],
}

impl Placement {
    pub fn nominal() -> Self {
        Self { desk_offset: [0.0; 3], arm_noise: [0.0; 9] }
    }
}

/// The hinge and slide joints of the task's objects: qpos address and range.
#[derive(Clone, Debug)]
struct ObjectJoint {
    qpos: usize,
    range: f64,
}

/// The simulation plus its thread's offscreen renderer (`renderer`: one per thread and frame size, shared by the thread's Kitchens).
pub struct Kitchen {
    pub data: MjData<Box<MjModel>>,
    renderer: crate::eval::renderer::Shared,
    /// The eval's square frame side (the width of a non-square renderer).
    pub image_size: usize,
    /// Rendered frames' (width, height).
    frame: (u32, u32),
    desk_body: usize,
    desk_pos: [f64; 3],
    robot_ranges: [[f64; 2]; 9],
    objects: Vec<ObjectJoint>,
    kettle_qpos: usize,
    /// Object goals (door 0.44, every other object its reset value) and the kettle's reset pose.
    goals: Vec<f64>,
    kettle_start: [f64; 7],
    /// Camera targets of the left and right views (bodies), and the default camera's lookat and distance.
    target_bodies: [usize; 2],
    default_camera: ([f64; 3], f64),
    pub hand_site: usize,
    /// The task's handle site (`Task::site`).
    pub handle_site: usize,
    /// The task, and its joint's qpos address.
    pub task: Task,
    task_qpos: usize,
    task_joint_id: usize,
    /// The door panel geom (retextured by the texture shifts).
    pub door_geom: usize,
    pub door_material: i32,
    /// The geoms of `DISTRACTORS`, in its order.
    pub distractor_geoms: Vec<usize>,
    pub steps: usize,
    /// Steps of this episode on which the task was solved.
    pub solved_steps: usize,
    /// The step at which the episode became a success (more than 5 solved steps).
    pub success_step: Option<usize>,
    pub placement: Placement,
}

fn id(model: &MjModel, kind: MjtObjBase, name: &str) -> Result<usize> {
    model.name_to_id(kind, name).ok_or_else(|| anyhow!("the kitchen scene has no {kind:?} `{name}`"))
}

/// The success rule on a sequence of per-step `solved` flags: more than 5 solved steps.
pub fn episode_success(solved: impl IntoIterator<Item = bool>) -> bool {
    solved.into_iter().filter(|s| *s).count() > SOLVED_STEPS_NEEDED
}

/// Rotation angle (rad) between two unit quaternions (w, x, y, z).
fn quat_angle(a: &[f64], b: &[f64]) -> f64 {
    let dot: f64 = (0..4).map(|i| a[i] * b[i]).sum::<f64>().abs().min(1.0);
    2.0 * dot.acos()
}

impl Kitchen {
    pub fn new(image_size: usize) -> Result<Self> {
        Self::from_xml(&scene_xml()?, image_size)
    }

    pub fn from_xml(xml: &Path, image_size: usize) -> Result<Self> {
        Self::with_frame(xml, image_size as u32, image_size as u32)
    }

    /// The scene with a `width` x `height` renderer (synth's egocentric video).
    pub fn with_frame(xml: &Path, width: u32, height: u32) -> Result<Self> {
        let image_size = width as usize;
        let mut model = Box::new(load_scene(xml)?);
        Self::make_cheap_to_render(&mut model);
        let desk_body = id(&model, MjtObjBase::mjOBJ_BODY, "desk")?;
        let desk_pos = model.body_pos()[desk_body];
        let hand_site = id(&model, MjtObjBase::mjOBJ_SITE, "end_effector")?;
        let task = Task::SdoorOpen;
        let handle_site = id(&model, MjtObjBase::mjOBJ_SITE, task.site())?;
        let task_joint_id = id(&model, MjtObjBase::mjOBJ_JOINT, task.joint())?;
        let task_qpos = model.jnt_qposadr()[task_joint_id] as usize;
        let slidelink = id(&model, MjtObjBase::mjOBJ_BODY, "slidelink")?;
        let blue = id(&model, MjtObjBase::mjOBJ_MATERIAL, "M_slide_blue")? as i32;
        let door_geom = (0..model.ffi().ngeom as usize)
            .find(|&g| model.geom_bodyid()[g] as usize == slidelink && model.geom_matid()[g] == blue && model.geom_type()[g] == mujoco_rs::wrappers::mj_model::MjtGeomBase::mjGEOM_BOX)
            .ok_or_else(|| anyhow!("no door panel geom (box with M_slide_blue on slidelink)"))?;
        let robot_ranges = std::array::from_fn(|j| model.jnt_range()[j]);
        let distractor_geoms = (0..DISTRACTORS.len()).map(|i| id(&model, MjtObjBase::mjOBJ_GEOM, &distractor_name(i))).collect::<Result<Vec<_>>>()?;
        let objects = OBJECT_JOINTS
            .iter()
            .map(|name| {
                let j = id(&model, MjtObjBase::mjOBJ_JOINT, name)?;
                let [lo, hi] = model.jnt_range()[j];
                Ok(ObjectJoint { qpos: model.jnt_qposadr()[j] as usize, range: hi - lo })
            })
            .collect::<Result<Vec<_>>>()?;
        let kettle_qpos = model.jnt_qposadr()[id(&model, MjtObjBase::mjOBJ_JOINT, "kettle")?] as usize;
        let target_bodies = [id(&model, MjtObjBase::mjOBJ_BODY, "knob 1")?, id(&model, MjtObjBase::mjOBJ_BODY, "microwave")?];
        // mujoco-rs caches a model's layout when first asked and rebuilds a renderer's GPU copy of the
        // scene (every texture re-uploaded) for a model whose cached layout differs from its own. The
        // texture shifts rewrite `geom_matid`, part of that layout, in place, so each Kitchen's layout
        // is taken here, before any shift: every Kitchen of this scene then matches the thread's renderer.
        model.layout();
        let renderer = crate::eval::renderer::for_this_thread(xml, &model, width, height)?;
        let data = MjData::new(model);
        let mut kitchen = Self {
            data,
            renderer,
            image_size,
            frame: (width, height),
            desk_body,
            desk_pos,
            robot_ranges,
            objects,
            kettle_qpos,
            goals: Vec::new(),
            kettle_start: [0.0; 7],
            target_bodies,
            default_camera: ([0.0; 3], 0.0),
            hand_site,
            handle_site,
            task,
            task_qpos,
            task_joint_id,
            door_geom,
            door_material: blue,
            distractor_geoms,
            steps: 0,
            solved_steps: 0,
            success_step: None,
            placement: Placement::nominal(),
        };
        kitchen.reset(&Placement::nominal());
        kitchen.default_camera = kitchen.mujoco_py_default_camera();
        Ok(kitchen)
    }

    /// mujoco-py's free camera (R3M's `default` view): lookat the median of the scene's geom positions (not egossl's distractors), distance the model's extent.
    fn mujoco_py_default_camera(&self) -> ([f64; 3], f64) {
        let geoms = self.data.geom_xpos();
        let lookat = std::array::from_fn(|axis| {
            let mut v: Vec<f64> = geoms.iter().enumerate().filter(|(g, _)| !self.distractor_geoms.contains(g)).map(|(_, g)| g[axis]).collect();
            v.sort_by(f64::total_cmp);
            let n = v.len();
            if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
        });
        (lookat, self.model().ffi().stat.extent)
    }

    /// No antialiasing, shadows or reflections (~50x faster on llvmpipe), and
    /// coarser cylinders, capsules and spheres (docs/EVAL.md).
    fn make_cheap_to_render(model: &mut MjModel) {
        // SAFETY: plain numeric fields of the model, before any data or renderer exists.
        unsafe {
            let quality = &mut model.ffi_mut().vis.quality;
            quality.offsamples = 0;
            quality.numslices = PRIMITIVE_SLICES;
            quality.numstacks = PRIMITIVE_STACKS;
        }
        model.light_castshadow_mut().iter_mut().for_each(|c| *c = false);
        model.mat_reflectance_mut().iter_mut().for_each(|r| *r = 0.0);
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    /// # Safety of use
    /// Edits go to numeric fields only (positions, materials, lights); call
    /// `forward` afterwards where kinematics depend on them.
    pub fn model_mut(&mut self) -> &mut MjModel {
        // SAFETY: the data stays valid for edits that do not resize arrays.
        unsafe { self.data.model_mut() }
    }

    /// The placement of episode `seed` as R3M's env draws it: arm noise, then
    /// desk offsets until the reset state has at most 4 contacts. Leaves the
    /// env reset to it.
    pub fn placement(&mut self, seed: u64) -> Result<Placement> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6b69_7463_6865_6e00);
        let ranges = self.robot_ranges;
        let arm_noise = std::array::from_fn(|j| ARM_NOISE_FRACTION * (rng.gen::<f64>() - 0.5) * (ranges[j][1] - ranges[j][0]));
        for _ in 0..1000 {
            let desk_offset = std::array::from_fn(|_| rng.gen_range(-DESK_RANGE_M..DESK_RANGE_M));
            let placement = Placement { desk_offset, arm_noise };
            self.reset(&placement);
            if self.data.ncon() <= MAX_RESET_CONTACTS {
                return Ok(placement);
            }
        }
        bail!("no desk placement with at most {MAX_RESET_CONTACTS} contacts in 1000 draws (seed {seed})")
    }

    /// Switches to `task` (its goal, handle and state from the next reset on) and resets to the nominal placement.
    pub fn set_task(&mut self, task: Task) -> Result<()> {
        self.handle_site = id(self.model(), MjtObjBase::mjOBJ_SITE, task.site())?;
        self.task_joint_id = id(self.model(), MjtObjBase::mjOBJ_JOINT, task.joint())?;
        self.task_qpos = self.model().jnt_qposadr()[self.task_joint_id] as usize;
        self.task = task;
        self.reset(&Placement::nominal());
        Ok(())
    }

    /// New episode: desk moved, arm at its start pose plus noise, objects at rest, door closed.
    pub fn reset(&mut self, placement: &Placement) {
        self.data.reset();
        let (desk, base) = (self.desk_body, self.desk_pos);
        self.model_mut().body_pos_mut()[desk] = std::array::from_fn(|i| base[i] + placement.desk_offset[i]);
        let qpos = self.data.qpos_mut();
        for j in 0..9 {
            qpos[j] = START_QPOS[j] + placement.arm_noise[j];
        }
        self.data.forward();
        let start: Vec<f64> = self.data.qpos()[..9].to_vec();
        self.data.ctrl_mut()[..9].copy_from_slice(&start);
        let qpos = self.data.qpos();
        let (task_qpos, goal) = (self.task_qpos, self.task.goal());
        self.goals = self.objects.iter().map(|o| if o.qpos == task_qpos { goal } else { qpos[o.qpos] }).collect();
        self.kettle_start = std::array::from_fn(|i| qpos[self.kettle_qpos + i]);
        self.steps = 0;
        self.solved_steps = 0;
        self.success_step = None;
        self.placement = *placement;
    }

    /// One control step: joint velocities in [-1, 1] (x 2 pi rad/s) -> position targets clipped to the joint ranges, 40 substeps.
    pub fn step(&mut self, action: &[f64]) {
        let q: Vec<f64> = self.data.qpos()[..9].to_vec();
        let ranges = self.robot_ranges;
        let ctrl = self.data.ctrl_mut();
        for i in 0..9 {
            ctrl[i] = (q[i] + action[i].clamp(-1.0, 1.0) * MAX_JOINT_VELOCITY * DT).clamp(ranges[i][0], ranges[i][1]);
        }
        for _ in 0..FRAME_SKIP {
            self.data.step();
        }
        self.steps += 1;
        if self.solved() {
            self.solved_steps += 1;
            if self.solved_steps == SOLVED_STEPS_NEEDED + 1 {
                self.success_step = Some(self.steps);
            }
        }
    }

    /// Every object joint within 15% of its range of its goal, and the kettle within 15% of its ranges of its start.
    pub fn solved(&self) -> bool {
        let qpos = self.data.qpos();
        let objects = self.objects.iter().zip(&self.goals).all(|(o, g)| (qpos[o.qpos] - g).abs() < SOLVED_TOLERANCE * o.range);
        let k = self.kettle_qpos;
        let kettle_moved = (0..3).any(|i| (qpos[k + i] - self.kettle_start[i]).abs() >= SOLVED_TOLERANCE * KETTLE_TRANSLATION_RANGE);
        let kettle_turned = quat_angle(&qpos[k + 3..k + 7], &self.kettle_start[3..]) >= SOLVED_TOLERANCE * KETTLE_ROTATION_RANGE;
        objects && !kettle_moved && !kettle_turned
    }

    /// The 9 joint positions (arm + fingers): the proprioception.
    pub fn proprio(&self) -> [f64; 9] {
        std::array::from_fn(|i| self.data.qpos()[i])
    }

    /// The ground truth a `state` policy reads beside proprioception: the
    /// desk offset (3), the task joint's value, and the hand's position
    /// relative to the task's handle site (3) — what a frame shows directly
    /// and a policy on joint angles would otherwise have to work out through
    /// the arm's kinematics (docs/EVAL.md, "Controls").
    pub fn task_state(&self) -> TaskState {
        let (d, r) = (self.placement.desk_offset, self.hand_from_handle());
        [d[0], d[1], d[2], self.task_joint(), r[0], r[1], r[2]]
    }

    /// The hand's position minus the task's handle site's (m, world axes).
    pub fn hand_from_handle(&self) -> [f64; 3] {
        let (hand, handle) = (self.site_pos(self.hand_site), self.site_pos(self.handle_site));
        std::array::from_fn(|i| hand[i] - handle[i])
    }

    /// The task joint's value (the sliding door's opening in m, a hinge's angle in rad).
    pub fn task_joint(&self) -> f64 {
        self.data.qpos()[self.task_qpos]
    }

    /// How far the task joint has moved towards its goal (the sliding door's opening; a hinge's angle turned the goal's way).
    pub fn progress(&self) -> f64 {
        self.task_joint() * self.task.direction()
    }

    /// The task joint's anchor and axis in the world (a hinge turns about them; a slide moves along the axis).
    pub fn task_joint_frame(&self) -> ([f64; 3], [f64; 3]) {
        (self.data.xanchor()[self.task_joint_id], self.data.xaxis()[self.task_joint_id])
    }

    /// Sets the task joint to `value` and recomputes kinematics (hand-made trajectories in tests).
    pub fn set_task_joint(&mut self, value: f64) {
        let q = self.task_qpos;
        self.data.qpos_mut()[q] = value;
        self.data.forward();
    }

    /// The geoms of the task's fixture body (attention masks, segmentation).
    pub fn fixture_geoms(&self) -> Result<Vec<usize>> {
        let body = id(self.model(), MjtObjBase::mjOBJ_BODY, self.task.fixture_body())?;
        Ok((0..self.model().ffi().ngeom as usize).filter(|&g| self.model().geom_bodyid()[g] as usize == body).collect())
    }

    /// The geoms of body `name` and every body below it (an object of the scene: the arm, the kettle, a fixture).
    pub fn subtree_geoms(&self, name: &str) -> Result<Vec<usize>> {
        let root = id(self.model(), MjtObjBase::mjOBJ_BODY, name)?;
        let parents = self.model().body_parentid();
        let below = |mut b: usize| loop {
            if b == root {
                return true;
            }
            if b == 0 {
                return false;
            }
            b = parents[b] as usize;
        };
        Ok((0..self.model().ffi().ngeom as usize).filter(|&g| below(self.model().geom_bodyid()[g] as usize)).collect())
    }

    /// The episode is a success: more than 5 solved steps so far.
    pub fn success(&self) -> bool {
        self.success_step.is_some()
    }

    pub fn site_pos(&self, site: usize) -> [f64; 3] {
        self.data.site_xpos()[site]
    }

    fn camera(&self, view: View) -> MjvCamera {
        match view.target_camera() {
            Some((eye, _)) => {
                let body = self.target_bodies[if view == View::Left { 0 } else { 1 }];
                camera_looking_at(self.model(), eye, self.data.xpos()[body])
            }
            None => {
                let mut camera = MjvCamera::new_free(self.model());
                (camera.lookat, camera.distance) = self.default_camera;
                camera.azimuth = 90.0;
                camera.elevation = -45.0;
                camera
            }
        }
    }

    /// Renders one view (image_size square; mujoco-rs hands rows top to bottom).
    pub fn render(&mut self, view: View) -> Result<image::RgbImage> {
        let camera = self.camera(view);
        self.render_camera(camera)
    }

    /// Renders from a free camera at `eye` looking at `target` (no roll).
    pub fn render_from(&mut self, eye: [f64; 3], target: [f64; 3]) -> Result<image::RgbImage> {
        let camera = camera_looking_at(self.model(), eye, target);
        self.render_camera(camera)
    }

    fn render_camera(&mut self, camera: MjvCamera) -> Result<image::RgbImage> {
        let mut shared = self.renderer.borrow_mut();
        let renderer = shared.get();
        renderer.set_camera(camera);
        renderer.sync_data(&mut self.data).map_err(|e| anyhow!("render: {e:?}"))?;
        renderer.render().map_err(|e| anyhow!("render: {e:?}"))?;
        let rgb = renderer.rgb_flat().context("RGB rendering is off")?;
        let (w, h) = self.frame;
        image::RgbImage::from_raw(w, h, rgb.to_vec()).context("frame size")
    }

    /// The qpos address of joint `name`.
    pub fn joint_qpos(&self, name: &str) -> Result<usize> {
        Ok(self.model().jnt_qposadr()[id(self.model(), MjtObjBase::mjOBJ_JOINT, name)?] as usize)
    }

    /// The index of site `name`.
    pub fn site(&self, name: &str) -> Result<usize> {
        id(self.model(), MjtObjBase::mjOBJ_SITE, name)
    }

    /// The index of material `name`.
    pub fn material(&self, name: &str) -> Result<usize> {
        id(self.model(), MjtObjBase::mjOBJ_MATERIAL, name)
    }

    /// The desk's nominal position (the scene's, before placements move it).
    pub fn desk_nominal(&self) -> [f64; 3] {
        self.desk_pos
    }

    /// The desk's body index (placements and kitchen looks move it).
    pub fn desk_body(&self) -> usize {
        self.desk_body
    }
}

/// The name of distractor `i`'s geom.
pub fn distractor_name(i: usize) -> String {
    format!("egossl_distractor_{i}")
}

/// Compiles the scene with egossl's tile material (for the `tile` shift) and its hidden distractors added.
fn load_scene(xml: &Path) -> Result<MjModel> {
    use mujoco_rs::wrappers::mj_editing::MjtBuiltin;
    use mujoco_rs::wrappers::mj_model::{MjtGeomBase, MjtTexture, MjtTextureRoleBase};
    let mut spec = MjSpec::from_xml(xml).map_err(|e| anyhow!("{}: {e}", xml.display()))?;
    let meshdir = xml.parent().unwrap_or(Path::new(".")).join("../franka_assets/meshes");
    meshes::simplify_visual_meshes(&mut spec, &meshdir)?;
    let textures: [(&str, MjtBuiltin, [f64; 3], [f64; 3], f32); 4] = [
        (TILE_MATERIAL, MjtBuiltin::mjBUILTIN_CHECKER, [0.93, 0.92, 0.88], [0.45, 0.5, 0.55], 3.0),
        ("egossl_cracker", MjtBuiltin::mjBUILTIN_CHECKER, [0.85, 0.12, 0.1], [0.95, 0.8, 0.2], 2.0),
        ("egossl_can", MjtBuiltin::mjBUILTIN_GRADIENT, [0.2, 0.35, 0.85], [0.9, 0.9, 0.95], 1.0),
        ("egossl_block", MjtBuiltin::mjBUILTIN_CHECKER, [0.15, 0.6, 0.2], [0.95, 0.95, 0.9], 2.0),
    ];
    for (name, builtin, rgb1, rgb2, repeat) in textures {
        spec.add_texture().with_name(name).with_type(MjtTexture::mjTEXTURE_CUBE).with_builtin(builtin).with_rgb1(rgb1).with_rgb2(rgb2).with_width(64).with_height(64);
        let material = spec.add_material().with_name(name).with_texrepeat([repeat, repeat]);
        material.set_texture(MjtTextureRoleBase::mjTEXROLE_RGB, name);
    }
    let desk = spec.world_body_mut().child_mut("desk").ok_or_else(|| anyhow!("{}: no `desk` body under the world", xml.display()))?;
    let desk_pos = *desk.pos();
    for (i, (_, shape, size, world, material)) in DISTRACTORS.iter().enumerate() {
        let kind = match shape {
            GeomShape::Box => MjtGeomBase::mjGEOM_BOX,
            GeomShape::Cylinder => MjtGeomBase::mjGEOM_CYLINDER,
            GeomShape::Sphere => MjtGeomBase::mjGEOM_SPHERE,
        };
        let geom = desk.add_geom().with_type(kind).with_size(*size).with_pos(std::array::from_fn(|k| world[k] - desk_pos[k])).with_group(HIDDEN_GROUP).with_contype(0).with_conaffinity(0).with_mass(0.0);
        geom.set_name(&distractor_name(i)).map_err(|e| anyhow!("{e:?}"))?;
        geom.set_material(material);
    }
    spec.compile().map_err(|e| anyhow!("{}: {e}", xml.display()))
}
