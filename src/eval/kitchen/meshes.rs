//! Cheaper Franka visual meshes for CPU rendering. 134k of the kitchen's
//! 142k triangles are the arm's visual STL meshes, and on Mesa llvmpipe
//! the frame time is vertex work. Each visual mesh is re-meshed by vertex
//! clustering (vertices snapped to a grid of `CELLS` cells along the mesh's
//! longest side, merged, degenerate and repeated triangles dropped) and
//! handed to MuJoCo as user vertices and faces in the file's own frame, so
//! the compiler places it exactly where the file would have been. Collision
//! meshes are untouched: the physics is the scene's.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};

/// Grid cells along a mesh's longest side (1 cm or less on the Franka's links).
pub const CELLS: f32 = 40.0;

/// Triangles of a binary STL file, 9 floats each.
pub fn read_stl(path: &Path) -> Result<Vec<[f32; 9]>> {
    let bytes = std::fs::read(path).with_context(|| path.display().to_string())?;
    let count = bytes.get(80..84).map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize).context("STL shorter than its header")?;
    if bytes.len() < 84 + 50 * count {
        bail!("{}: not a binary STL of {count} triangles ({} bytes)", path.display(), bytes.len());
    }
    Ok((0..count)
        .map(|t| {
            let base = 84 + 50 * t + 12;
            std::array::from_fn(|i| {
                let o = base + 4 * i;
                f32::from_le_bytes([bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]])
            })
        })
        .collect())
}

/// Vertex clustering: (vertices [x y z]..., faces [a b c]...).
pub fn cluster(triangles: &[[f32; 9]], cells: f32) -> (Vec<f32>, Vec<i32>) {
    let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
    for t in triangles {
        for v in 0..3 {
            for a in 0..3 {
                lo[a] = lo[a].min(t[3 * v + a]);
                hi[a] = hi[a].max(t[3 * v + a]);
            }
        }
    }
    let cell = (0..3).map(|a| hi[a] - lo[a]).fold(0.0f32, f32::max) / cells;
    let cell = if cell > 0.0 { cell } else { 1.0 };
    // Each grid cell's vertex is the mean of the vertices that fall in it.
    let mut index: HashMap<[i32; 3], usize> = HashMap::new();
    let mut sums: Vec<([f32; 3], f32)> = Vec::new();
    let mut corner = |p: [f32; 3]| -> usize {
        let key = std::array::from_fn(|a| ((p[a] - lo[a]) / cell).floor() as i32);
        let id = *index.entry(key).or_insert_with(|| {
            sums.push(([0.0; 3], 0.0));
            sums.len() - 1
        });
        let s = &mut sums[id];
        (0..3).for_each(|a| s.0[a] += p[a]);
        s.1 += 1.0;
        id
    };
    let mut faces = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for t in triangles {
        let ids: [usize; 3] = std::array::from_fn(|v| corner([t[3 * v], t[3 * v + 1], t[3 * v + 2]]));
        if ids[0] == ids[1] || ids[1] == ids[2] || ids[0] == ids[2] {
            continue;
        }
        let mut key = ids;
        key.sort();
        if seen.insert(key) {
            faces.extend(ids.iter().map(|&i| i as i32));
        }
    }
    let verts = sums.iter().flat_map(|(s, n)| s.map(|c| c / n)).collect();
    (verts, faces)
}

/// Replaces the scene's Franka visual STL meshes (`.../visual/*.stl` under
/// `meshdir`) by their clustered versions; returns (triangles before, after).
pub fn simplify_visual_meshes(spec: &mut mujoco_rs::prelude::MjSpec, meshdir: &Path) -> Result<(usize, usize)> {
    let (mut before, mut after) = (0, 0);
    for mesh in spec.mesh_iter_mut() {
        let file = mesh.file().to_owned();
        if !(file.contains("visual/") && file.ends_with(".stl")) {
            continue;
        }
        let triangles = read_stl(&meshdir.join(&file))?;
        let (verts, faces) = cluster(&triangles, CELLS);
        before += triangles.len();
        after += faces.len() / 3;
        mesh.set_file("");
        mesh.set_uservert(&verts);
        mesh.set_userface(&faces);
    }
    Ok((before, after))
}
