//! The FrankaKitchen sliding-door task on real MuJoCo (mujoco-rs, libmujoco
//! of PyPI `mujoco==3.17.0`), with the scene of PyPI
//! `gymnasium-robotics==1.4.2` located by the bootstrap (`.deps/kitchen`).
//!
//! - Control as gymnasium's FrankaKitchen: an action in [-1, 1]^9 is a joint
//!   velocity x 2 rad/s; the 9 position actuators get target = observed
//!   qpos + velocity x dt, dt = 40 substeps x 2 ms = 0.08 s.
//! - Task: the `slide_cabinet` joint (0 closed .. 0.44 m). Success: the door
//!   reaches `SUCCESS_OPENING` = 0.33 m (75% of 0.44 m) within `HORIZON`
//!   = 200 steps (16 s); the episode ends at success. The expert needs
//!   112-180 steps (median 133) over 100 randomised starts.
//! - Each episode shifts the whole kitchen (`desk` body) relative to the
//!   robot by U(+-6 cm) in x and U(+-4 cm) in y and adds U(+-0.1 rad) to
//!   the arm's start joints, so replaying a demo does not succeed.
//! - Rendering through EGL (Mesa llvmpipe, no X): antialiasing, shadows and
//!   reflections are switched off before the renderer exists (~25 fps at
//!   224 x 224 on 2 cores instead of ~0.5). Three free cameras frame the door
//!   and the arm: `front`, `left`, `right`.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;
use mujoco_rs::wrappers::mj_model::MjtObjBase;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub const SLIDE_GOAL: f64 = 0.44;
pub const SUCCESS_OPENING: f64 = 0.75 * SLIDE_GOAL;
pub const FRAME_SKIP: usize = 40;
/// Control period: 40 substeps of the XML's 2 ms.
pub const DT: f64 = 0.08;
pub const MAX_JOINT_VELOCITY: f64 = 2.0;
/// Joint index of `slide_cabinet` in qpos.
const SLIDE_QPOS: usize = 19;
/// The arm's start pose (7 joints) and fingers (2), as the FrankaKitchen env starts.
pub const START_QPOS: [f64; 9] = [0.148, -1.768, 1.844, -2.477, 0.260, 0.713, 1.595, 0.048, 0.037];
pub const PLACEMENT_RANGE_M: [f64; 2] = [0.06, 0.04];
pub const ARM_NOISE_RAD: f64 = 0.1;
pub const HORIZON: usize = 200;

/// The three camera views.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum View {
    Front,
    Left,
    Right,
}

impl View {
    pub const ALL: [View; 3] = [View::Front, View::Left, View::Right];

    /// Free camera: lookat, distance, azimuth, elevation.
    fn camera(self) -> ([f64; 3], f64, f64, f64) {
        let lookat = [0.1, 0.7, 2.35];
        match self {
            View::Front => (lookat, 2.2, 90.0, -12.0),
            View::Left => (lookat, 2.3, 125.0, -18.0),
            View::Right => (lookat, 2.3, 55.0, -18.0),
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

/// Where the kitchen scene XML is: `$EGOSSL_KITCHEN` or `.deps/kitchen` (the bootstrap's link into the venv).
pub fn scene_xml() -> Result<PathBuf> {
    let dir = std::env::var("EGOSSL_KITCHEN").map(PathBuf::from).unwrap_or_else(|_| PathBuf::from(".deps/kitchen"));
    let xml = dir.join("kitchen_env_model.xml");
    if !xml.is_file() {
        bail!("no FrankaKitchen scene at {} (run scripts/bootstrap.sh, or set EGOSSL_KITCHEN)", xml.display());
    }
    // The scene includes `../franka_assets`: resolve the link so that is the venv's folder.
    std::fs::canonicalize(&xml).with_context(|| xml.display().to_string())
}

/// Per-episode randomisation, reproducible from a seed.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Placement {
    /// Kitchen offset relative to the robot (m).
    pub kitchen_xy: [f64; 2],
    /// Added to the arm's 7 start joints (rad).
    pub arm_noise: [f64; 7],
}

impl Placement {
    pub fn sample(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6b69_7463_6865_6e00);
        let kitchen_xy = [rng.gen_range(-1.0..1.0) * PLACEMENT_RANGE_M[0], rng.gen_range(-1.0..1.0) * PLACEMENT_RANGE_M[1]];
        let arm_noise = std::array::from_fn(|_| rng.gen_range(-1.0..1.0) * ARM_NOISE_RAD);
        Self { kitchen_xy, arm_noise }
    }

    pub fn nominal() -> Self {
        Self { kitchen_xy: [0.0, 0.0], arm_noise: [0.0; 7] }
    }
}

/// The simulation plus an offscreen renderer.
pub struct Kitchen {
    pub data: MjData<Box<MjModel>>,
    renderer: MjRenderer,
    pub image_size: usize,
    desk_body: usize,
    desk_pos: [f64; 3],
    pub hand_site: usize,
    pub handle_site: usize,
    /// The door panel geom (retextured by the texture shifts).
    pub door_geom: usize,
    pub door_material: i32,
    pub steps: usize,
}

fn id(model: &MjModel, kind: MjtObjBase, name: &str) -> Result<usize> {
    model.name_to_id(kind, name).ok_or_else(|| anyhow!("the kitchen scene has no {kind:?} `{name}`"))
}

impl Kitchen {
    pub fn new(image_size: usize) -> Result<Self> {
        Self::from_xml(&scene_xml()?, image_size)
    }

    pub fn from_xml(xml: &Path, image_size: usize) -> Result<Self> {
        let mut model = Box::new(load_scene(xml)?);
        Self::make_cheap_to_render(&mut model);
        let desk_body = id(&model, MjtObjBase::mjOBJ_BODY, "desk")?;
        let desk_pos = model.body_pos()[desk_body];
        let hand_site = id(&model, MjtObjBase::mjOBJ_SITE, "end_effector")?;
        let handle_site = id(&model, MjtObjBase::mjOBJ_SITE, "slide_site")?;
        let slidelink = id(&model, MjtObjBase::mjOBJ_BODY, "slidelink")?;
        let blue = id(&model, MjtObjBase::mjOBJ_MATERIAL, "M_slide_blue")? as i32;
        let door_geom = (0..model.ffi().ngeom as usize)
            .find(|&g| model.geom_bodyid()[g] as usize == slidelink && model.geom_matid()[g] == blue && model.geom_type()[g] == mujoco_rs::wrappers::mj_model::MjtGeomBase::mjGEOM_BOX)
            .ok_or_else(|| anyhow!("no door panel geom (box with M_slide_blue on slidelink)"))?;
        let renderer = MjRenderer::builder()
            .width(image_size as u32)
            .height(image_size as u32)
            .build(&model)
            .map_err(|e| anyhow!("cannot create the offscreen renderer (EGL): {e:?}"))?;
        let data = MjData::new(model);
        let mut kitchen = Self { data, renderer, image_size, desk_body, desk_pos, hand_site, handle_site, door_geom, door_material: blue, steps: 0 };
        kitchen.reset(&Placement::nominal());
        Ok(kitchen)
    }

    /// No antialiasing, shadows or reflections: ~50x faster on llvmpipe.
    fn make_cheap_to_render(model: &mut MjModel) {
        // SAFETY: plain numeric fields of the model, before any data or renderer exists.
        unsafe { model.ffi_mut().vis.quality.offsamples = 0 };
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

    /// New episode: kitchen moved, arm at its start pose plus noise, door closed.
    pub fn reset(&mut self, placement: &Placement) {
        self.data.reset();
        let (desk, base) = (self.desk_body, self.desk_pos);
        self.model_mut().body_pos_mut()[desk] = [base[0] + placement.kitchen_xy[0], base[1] + placement.kitchen_xy[1], base[2]];
        let qpos = self.data.qpos_mut();
        qpos[..9].copy_from_slice(&START_QPOS);
        for (q, n) in qpos[..7].iter_mut().zip(placement.arm_noise) {
            *q += n;
        }
        self.data.forward();
        let start: Vec<f64> = self.data.qpos()[..9].to_vec();
        self.data.ctrl_mut()[..9].copy_from_slice(&start);
        self.steps = 0;
    }

    /// One control step: joint velocities in [-1, 1] (x 2 rad/s) -> position targets, 40 substeps.
    pub fn step(&mut self, action: &[f64]) {
        let q: Vec<f64> = self.data.qpos()[..9].to_vec();
        let ctrl = self.data.ctrl_mut();
        for i in 0..9 {
            ctrl[i] = q[i] + action[i].clamp(-1.0, 1.0) * MAX_JOINT_VELOCITY * DT;
        }
        for _ in 0..FRAME_SKIP {
            self.data.step();
        }
        self.steps += 1;
    }

    /// The 9 joint positions (arm + fingers): the proprioception.
    pub fn proprio(&self) -> [f64; 9] {
        std::array::from_fn(|i| self.data.qpos()[i])
    }

    /// How far the sliding door is open (m).
    pub fn door_opening(&self) -> f64 {
        self.data.qpos()[SLIDE_QPOS]
    }

    pub fn success(&self) -> bool {
        is_success(self.door_opening())
    }

    pub fn site_pos(&self, site: usize) -> [f64; 3] {
        self.data.site_xpos()[site]
    }

    /// Renders one view (image_size square; mujoco-rs hands rows top to bottom).
    pub fn render(&mut self, view: View) -> Result<image::RgbImage> {
        let (lookat, distance, azimuth, elevation) = view.camera();
        let mut camera = MjvCamera::new_free(self.data.model());
        camera.lookat = lookat;
        camera.distance = distance;
        camera.azimuth = azimuth;
        camera.elevation = elevation;
        self.renderer.set_camera(camera);
        self.renderer.sync_data(&mut self.data).map_err(|e| anyhow!("render: {e:?}"))?;
        self.renderer.render().map_err(|e| anyhow!("render: {e:?}"))?;
        let rgb = self.renderer.rgb_flat().context("RGB rendering is off")?;
        let size = self.image_size as u32;
        image::RgbImage::from_raw(size, size, rgb.to_vec()).context("frame size")
    }
}

/// Compiles the scene with egossl's tile material added (for the `tile` shift).
fn load_scene(xml: &Path) -> Result<MjModel> {
    use mujoco_rs::wrappers::mj_editing::MjtBuiltin;
    use mujoco_rs::wrappers::mj_model::{MjtTexture, MjtTextureRoleBase};
    let mut spec = MjSpec::from_xml(xml).map_err(|e| anyhow!("{}: {e}", xml.display()))?;
    spec.add_texture()
        .with_name(super::shifts::TILE_MATERIAL)
        .with_type(MjtTexture::mjTEXTURE_CUBE)
        .with_builtin(MjtBuiltin::mjBUILTIN_CHECKER)
        .with_rgb1([0.93, 0.92, 0.88])
        .with_rgb2([0.45, 0.5, 0.55])
        .with_width(64)
        .with_height(64);
    let material = spec.add_material().with_name(super::shifts::TILE_MATERIAL).with_texrepeat([3.0, 3.0]);
    material.set_texture(MjtTextureRoleBase::mjTEXROLE_RGB, super::shifts::TILE_MATERIAL);
    spec.compile().map_err(|e| anyhow!("{}: {e}", xml.display()))
}

/// The success rule: the door at least 75% of the way to 0.44 m.
pub fn is_success(opening: f64) -> bool {
    opening >= SUCCESS_OPENING
}
