//! The kitchen's shifts (`eval::shifts::Shift`), applied to its MuJoCo model
//! at run time (lights, the door geom's material, distractor geoms).
//!
//! Lighting (the scene's 3 directional lights, diffuse 0.3):
//! - `darker`: light 2 off, lights 0 and 1 pointing up ((1, 1, 1), (-1, 1, 1));
//! - `brighter`: lights 0 and 1 pointing straight down;
//! - `cast_left`: light 0 direction (1, -1, -1); `cast_right`: light 1 direction (-1, 0, -1).
//!
//! Door texture (the panel geom of `slidelink` only, not the cabinet frame
//! that shares its material), whatever the task, as the seed paper's
//! texture XMLs retexture the sliding cabinet: `wood` (the scene's
//! `M_hinge_wood`), `metal` (`M_slide_metal`), `tile` (`egossl_tile`, a
//! checker cube texture egossl adds to the scene when it loads it,
//! texrepeat 3 3).
//!
//! Distractors (`DISTRACTORS`, hidden otherwise): `cracker_box`
//! (one box), `medium` (three objects), `hard` (six, near the fixtures), as
//! the seed paper's three levels; visual only.

use super::Kitchen;
use crate::eval::shifts::Shift;

/// The material name a texture shift puts on the door.
pub fn door_material(shift: Shift) -> Option<&'static str> {
    match shift {
        Shift::Wood => Some("M_hinge_wood"),
        Shift::Metal => Some("M_slide_metal"),
        Shift::Tile => Some(super::TILE_MATERIAL),
        _ => None,
    }
}

/// `v` scaled to length 1.
pub fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

/// The unshifted lights and door, to restore before applying a shift.
#[derive(Clone, Debug)]
pub struct Baseline {
    light_dir: Vec<[f64; 3]>,
    light_active: Vec<bool>,
    door_matid: i32,
}

impl Baseline {
    pub fn of(env: &Kitchen) -> Self {
        let m = env.model();
        Self { light_dir: m.light_dir().to_vec(), light_active: m.light_active().to_vec(), door_matid: m.geom_matid()[env.door_geom] }
    }
}

/// Sets the scene to `shift` (from the baseline: shifts do not stack).
pub fn apply(env: &mut Kitchen, baseline: &Baseline, shift: Shift) -> anyhow::Result<()> {
    let door = env.door_geom;
    let env_distractors = env.distractor_geoms.clone();
    let material = match door_material(shift) {
        Some(name) => env
            .model()
            .name_to_id(mujoco_rs::wrappers::mj_model::MjtObjBase::mjOBJ_MATERIAL, name)
            .ok_or_else(|| anyhow::anyhow!("the scene has no material `{name}`"))? as i32,
        None => baseline.door_matid,
    };
    let m = env.model_mut();
    m.light_dir_mut().copy_from_slice(&baseline.light_dir);
    m.light_active_mut().copy_from_slice(&baseline.light_active);
    // SAFETY: a material index that exists in this model.
    unsafe { m.geom_matid_mut()[door] = material };
    let level = shift.distractor_level();
    for (&g, spec) in env_distractors.iter().zip(super::DISTRACTORS.iter()) {
        m.geom_group_mut()[g] = if spec.0 <= level { super::SHOWN_GROUP } else { super::HIDDEN_GROUP };
    }
    let dirs = m.light_dir_mut();
    match shift {
        Shift::Darker => {
            dirs[0] = unit([1.0, 1.0, 1.0]);
            dirs[1] = unit([-1.0, 1.0, 1.0]);
            m.light_active_mut()[2] = false;
        }
        Shift::Brighter => {
            dirs[0] = [0.0, 0.0, -1.0];
            dirs[1] = [0.0, 0.0, -1.0];
        }
        Shift::CastLeft => dirs[0] = unit([1.0, -1.0, -1.0]),
        Shift::CastRight => dirs[1] = unit([-1.0, 0.0, -1.0]),
        _ => {}
    }
    env.data.forward();
    Ok(())
}
