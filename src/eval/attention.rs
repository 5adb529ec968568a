//! Attention of a ViT's last block: per-head heat maps of the CLS token's
//! attention over the patches (bilinear upsampling to the frame, optionally
//! only the patches holding the top 60% of the mass, as DINO shows them),
//! and a ranking of heads by how much of their mass falls on the task's
//! fixture (the sliding door, the microwave, ...: `Task::fixture_body`),
//! whose pixels are found by painting its geoms in the renderer (what the
//! seed paper picked by eye).

use anyhow::{bail, Context, Result};
use tch::{Device, Kind, Tensor};

use super::kitchen::{Kitchen, View};
use super::kitchen::task::Task;
use crate::encoder::Encoder;

/// The last block's CLS-to-patch attention per head: [heads, grid, grid], as the softmax gives it.
pub fn cls_patch_attention(encoder: &Encoder, frame: &image::RgbImage) -> Result<Tensor> {
    input_attention(encoder, &encoder.preprocess(std::slice::from_ref(frame)))
}

/// `cls_patch_attention` of one preprocessed input [1, 3, S, S] (a frame that is already the network's view).
pub fn input_attention(encoder: &Encoder, input: &Tensor) -> Result<Tensor> {
    let Some(vit) = encoder.backbone.vit() else { bail!("attention maps need a ViT encoder") };
    let input = input.to_device(encoder.device());
    let out = tch::no_grad(|| vit.forward_full(&input, false, true));
    let attn = out.last_attention.expect("asked for attention").to(Device::Cpu); // [1, H, 1+N, 1+N]
    let heads = attn.size()[1];
    let grid = ((attn.size()[2] - 1) as f64).sqrt() as i64;
    Ok(attn.select(0, 0).select(1, 0).narrow(1, 1, grid * grid).view([heads, grid, grid]))
}

/// CLS attention per head over the frame, upsampled: [heads, S, S], each head summing to 1.
pub fn cls_attention(encoder: &Encoder, frame: &image::RgbImage) -> Result<Tensor> {
    let size = encoder.config.model.img_size;
    let maps = cls_patch_attention(encoder, frame)?.unsqueeze(0).upsample_bilinear2d([size, size], false, None, None).squeeze_dim(0);
    let sums = maps.sum_dim_intlist([1i64, 2].as_slice(), true, Kind::Float);
    Ok(maps / sums)
}

/// Per head, the smallest set of patches holding `threshold` of its mass, nearest-upsampled to `size`: [H, size, size] in {0, 1}.
pub fn head_masks(patch_attention: &Tensor, size: i64, threshold: f64) -> Tensor {
    let (heads, grid) = (patch_attention.size()[0], patch_attention.size()[1]);
    let flat = patch_attention.view([heads, grid * grid]).to_kind(Kind::Double);
    let flat = &flat / flat.sum_dim_intlist([1i64].as_slice(), true, Kind::Double);
    let (sorted, order) = flat.sort(1, true);
    // A patch is kept while the mass ranked above it is below the threshold.
    let keep_sorted = (sorted.cumsum(1, Kind::Double) - &sorted).lt(threshold).to_kind(Kind::Float);
    let keep = Tensor::zeros([heads, grid * grid], (Kind::Float, tch::Device::Cpu)).scatter(1, &order, &keep_sorted);
    keep.view([1, heads, grid, grid]).upsample_nearest2d([size, size], None, None).squeeze_dim(0)
}

/// The void label: excluded from intersection and union.
pub const VOID: u8 = 255;

/// What a void pixel counts for. The paper's text, and egossl's score, leave
/// void out of intersection and union (`LeftOut`). The reference code
/// (`evaluate_segmentation.py`) means to, but tests `!= 255` on a boolean
/// mask, always true, so a void pixel under a head's mask counts in the union
/// (`InUnion`); `Score::void_in_union` is the score under that rule, beside.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VoidRule {
    LeftOut,
    InUnion,
}

/// Jaccard index of `predicted` (true: in the mask) against the pixels labelled `object`, `VOID` (255) pixels left out; None when both are empty.
pub fn jaccard(predicted: &[bool], labels: &[u8], object: u8) -> Option<f64> {
    jaccard_with(predicted, labels, object, VoidRule::LeftOut)
}

/// `jaccard` under a void rule: void pixels left out, or (as the reference
/// code computes it) counted in the union where the mask covers them.
pub fn jaccard_with(predicted: &[bool], labels: &[u8], object: u8, void: VoidRule) -> Option<f64> {
    let (mut inter, mut union) = (0usize, 0usize);
    for (&p, &l) in predicted.iter().zip(labels) {
        if l == VOID {
            union += usize::from(p && void == VoidRule::InUnion);
            continue;
        }
        let g = l == object;
        inter += usize::from(p && g);
        union += usize::from(p || g);
    }
    (union > 0).then(|| inter as f64 / union as f64)
}

/// Keeps, per head, the smallest set of pixels holding `mass` of the attention (1 there, 0 elsewhere).
pub fn top_mass_mask(maps: &Tensor, mass: f64) -> Tensor {
    let (h, s) = (maps.size()[0], maps.size()[1]);
    let flat = maps.view([h, s * s]);
    let (sorted, order) = flat.sort(1, true);
    let keep_sorted = (sorted.cumsum(1, Kind::Float) - &sorted).lt(mass).to_kind(Kind::Float);
    Tensor::zeros_like(&flat).scatter(1, &order, &keep_sorted).view([h, s, s])
}

/// A frame-sized mask brought to the encoder's input geometry (eval crop at `size`).
pub fn mask_to_input(mask: &[bool], frame_size: u32, size: u32) -> Vec<bool> {
    let img = image::RgbImage::from_fn(frame_size, frame_size, |x, y| {
        let v = if mask[(y * frame_size + x) as usize] { 255 } else { 0 };
        image::Rgb([v, v, v])
    });
    crate::encoder::preprocess::eval_crop(&img, size).pixels().map(|p| p[0] > 127).collect()
}

/// Fraction of each head's attention on the pixels where `mask` (S x S booleans) is true.
pub fn mass_on(maps: &Tensor, mask: &[bool]) -> Vec<f64> {
    let s = maps.size()[1];
    let m = Tensor::from_slice(&mask.iter().map(|&b| b as i32 as f32).collect::<Vec<_>>()).view([1, s, s]);
    let on = (maps * m).sum_dim_intlist([1i64, 2].as_slice(), false, Kind::Float);
    Vec::<f32>::try_from(on).unwrap_or_default().into_iter().map(|v| v as f64).collect()
}

/// The task fixture's pixels in `view` (at the env's frame size): where
/// painting the fixture's geoms magenta changes the frame.
pub fn fixture_mask(env: &mut Kitchen, view: View) -> Result<Vec<bool>> {
    let geoms = env.fixture_geoms()?;
    geoms_mask(env, view, &geoms)
}

/// The pixels of `geoms` in `view`: where painting them magenta (no material) changes the frame.
pub fn geoms_mask(env: &mut Kitchen, view: View, geoms: &[usize]) -> Result<Vec<bool>> {
    let plain = env.render(view)?;
    painted_mask(env, view, geoms, &plain)
}

/// `geoms_mask` against `plain`, the frame of `view` as it is rendered now.
pub fn painted_mask(env: &mut Kitchen, view: View, geoms: &[usize], plain: &image::RgbImage) -> Result<Vec<bool>> {
    let saved: Vec<(i32, [f32; 4])> = geoms.iter().map(|&g| (env.model().geom_matid()[g], env.model().geom_rgba()[g])).collect();
    for &g in geoms {
        // SAFETY: -1 (no material) and the saved ids are valid material indices.
        unsafe { env.model_mut().geom_matid_mut()[g] = -1 };
        env.model_mut().geom_rgba_mut()[g] = [1.0, 0.0, 1.0, 1.0];
    }
    let painted = env.render(view);
    for (&g, &(matid, rgba)) in geoms.iter().zip(&saved) {
        unsafe { env.model_mut().geom_matid_mut()[g] = matid };
        env.model_mut().geom_rgba_mut()[g] = rgba;
    }
    Ok(plain.pixels().zip(painted?.pixels()).map(|(a, b)| (0..3).map(|c| (a[c] as i32 - b[c] as i32).abs()).sum::<i32>() > 24).collect())
}

/// The frame (eval crop; the door outlined in cyan when `door` is given)
/// and one heat map per head (`figure::heat_colour` over the frame in
/// grey), each headed with its head and, with `door`, its mass on the door.
pub fn heatmap_grid(title: &str, frame: &image::RgbImage, maps: &Tensor, threshold: Option<f64>, door: Option<&[bool]>) -> crate::figure::Grid {
    use crate::figure::{heat_colour, Grid, Row};
    let (h, s) = (maps.size()[0], maps.size()[1] as u32);
    let base = crate::encoder::preprocess::eval_crop(frame, s);
    let shown = match threshold {
        Some(mass) => maps * top_mass_mask(maps, mass),
        None => maps.shallow_clone(),
    };
    let grey = |p: &image::Rgb<u8>| (0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64) / 255.0;
    let mut outlined = base.clone();
    if let Some(mask) = door {
        let inside = |x: i64, y: i64| x >= 0 && y >= 0 && x < s as i64 && y < s as i64 && mask[(y * s as i64 + x) as usize];
        for (x, y, p) in outlined.enumerate_pixels_mut() {
            let (x, y) = (x as i64, y as i64);
            if inside(x, y) && [(1, 0), (-1, 0), (0, 1), (0, -1)].iter().any(|(dx, dy)| !inside(x + dx, y + dy)) {
                *p = image::Rgb([0, 255, 255]);
            }
        }
    }
    let masses = door.map(|mask| mass_on(maps, mask));
    let mut tiles = vec![outlined];
    let mut headings = vec![match door {
        Some(mask) => format!("frame, door outlined ({:.1}% of pixels)", 100.0 * mask.iter().filter(|&&m| m).count() as f64 / mask.len() as f64),
        None => "frame".to_owned(),
    }];
    for head in 0..h {
        let m = shown.get(head);
        let peak = m.max().double_value(&[]).max(1e-12);
        let values = Vec::<f32>::try_from(m.flatten(0, -1)).unwrap_or_default();
        tiles.push(image::RgbImage::from_fn(s, s, |x, y| {
            let a = (values[(y * s + x) as usize] as f64 / peak).clamp(0.0, 1.0);
            let heat = heat_colour(a);
            let g = 255.0 * grey(base.get_pixel(x, y));
            let mix = |c: u8| (0.35 * g + 0.65 * c as f64).round() as u8;
            image::Rgb([mix(heat[0]), mix(heat[1]), mix(heat[2])])
        }));
        headings.push(match &masses {
            Some(m) => format!("head {head}: {:.1}% on door", 100.0 * m[head as usize]),
            None => format!("head {head}"),
        });
    }
    Grid { title: title.to_owned(), headings, rows: vec![Row { label: String::new(), tiles }], min_cell: 160 }
}

/// Heads ranked by attention mass on the task's fixture in `view` of the current scene, best first.
pub fn rank_heads_on_fixture(encoder: &Encoder, env: &mut Kitchen, view: View) -> Result<Vec<(usize, f64)>> {
    let size = encoder.config.model.img_size as u32;
    let mask = mask_to_input(&fixture_mask(env, view)?, env.image_size as u32, size);
    Ok(rank_by_mass(&cls_attention(encoder, &env.render(view)?)?, &mask))
}

/// Heads ordered by how well they segment `mask` (the seed paper's measure:
/// the Jaccard index of each head's smallest patch set holding 90% of its
/// CLS attention, `head_masks`), best first: (head, Jaccard in [0, 1]).
pub fn rank_by_jaccard(encoder: &Encoder, frame: &image::RgbImage, mask: &[bool]) -> Result<Vec<(usize, f64)>> {
    let size = encoder.config.model.img_size;
    let masks = head_masks(&cls_patch_attention(encoder, frame)?, size, 0.9);
    let fixture: Vec<u8> = mask.iter().map(|&m| u8::from(m)).collect();
    let mut ranked = Vec::new();
    for h in 0..masks.size()[0] {
        let head: Vec<bool> = Vec::<f32>::try_from(masks.get(h).flatten(0, -1))?.into_iter().map(|v| v > 0.5).collect();
        ranked.push((h as usize, jaccard(&head, &fixture, 1).unwrap_or(0.0)));
    }
    ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
    Ok(ranked)
}

/// Heads ordered by their attention mass on `mask`, best first: (head, mass).
pub fn rank_by_mass(maps: &Tensor, mask: &[bool]) -> Vec<(usize, f64)> {
    let mut ranked: Vec<(usize, f64)> = mass_on(maps, mask).into_iter().enumerate().collect();
    ranked.sort_by(|a, b| b.1.total_cmp(&a.1));
    ranked
}

/// The heads Figure 3 keeps: the last-block head with the most attention
/// mass on the task's fixture, the head that segments the fixture best
/// (`rank_by_jaccard`), both ranked on `view` of placement 0, and one head
/// other than the first at random (seeded). None for a ResNet.
pub fn masking_heads(encoder: &Encoder, image_size: usize, view: View, task: Task) -> Result<Option<MaskingHeads>> {
    use rand::{Rng, SeedableRng};
    let Some(heads) = encoder.heads() else { return Ok(None) };
    let mut env = Kitchen::new(image_size)?;
    env.set_task(task)?;
    let placement = env.placement(0)?;
    env.reset(&placement);
    let size = encoder.config.model.img_size as u32;
    let mask = mask_to_input(&fixture_mask(&mut env, view)?, env.image_size as u32, size);
    let frame = env.render(view)?;
    let by_mass = rank_by_mass(&cls_attention(encoder, &frame)?, &mask);
    let by_jaccard = rank_by_jaccard(encoder, &frame, &mask)?;
    let fixture = by_mass[0].0 as i64;
    let others: Vec<i64> = (0..heads).filter(|h| *h != fixture).collect();
    let other = others[rand_chacha::ChaCha8Rng::seed_from_u64(0).gen_range(0..others.len())];
    Ok(Some(MaskingHeads { fixture, fixture_mass: by_mass[0].1, segmenting: by_jaccard[0].0 as i64, segmenting_jaccard: by_jaccard[0].1, other }))
}

/// Figure 3's choice of heads (`masking_heads`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaskingHeads {
    pub fixture: i64,
    pub fixture_mass: f64,
    pub segmenting: i64,
    pub segmenting_jaccard: f64,
    pub other: i64,
}

impl MaskingHeads {
    /// The variants' name suffixes (`report::FIXTURE_HEAD` / `SEGMENTING_HEAD` / `RANDOM_HEAD`) with the head each keeps.
    pub fn labelled(&self) -> [(i64, &'static str); 3] {
        [(self.fixture, super::report::FIXTURE_HEAD), (self.segmenting, super::report::SEGMENTING_HEAD), (self.other, super::report::RANDOM_HEAD)]
    }
}

/// A head-masked variant's row name: the encoder's, the suffix, the kept head.
pub fn variant_name(name: &str, label: &str, keep: i64) -> String {
    format!("{name}{label}{keep}")
}

/// Figure 3's masked variants of a ViT (`masking_heads`): named `name`, the
/// suffix and the head; empty for a ResNet. `load` gives a fresh copy of the encoder.
pub fn head_masking_variants(name: &str, load: impl Fn() -> Result<Encoder>, image_size: usize, view: View, task: Task) -> Result<Vec<(String, Encoder)>> {
    let Some(chosen) = masking_heads(&load()?, image_size, view, task)? else { return Ok(Vec::new()) };
    println!(
        "[eval] {name} on {task}: fixture-attending head {} ({:.1}% of its mass on {}), best-segmenting head {} (Jaccard {:.1}), random other head {}",
        chosen.fixture,
        100.0 * chosen.fixture_mass,
        task.fixture_body(),
        chosen.segmenting,
        100.0 * chosen.segmenting_jaccard,
        chosen.other
    );
    let mut variants = Vec::new();
    for (keep, label) in chosen.labelled() {
        let mut masked = load()?;
        masked.keep_last_block_heads(&[keep])?;
        variants.push((variant_name(name, label, keep), masked));
    }
    Ok(variants)
}

/// `egossl attention`: per-head CLS attention over a frame (a file, or a kitchen render), and the heads ranked by their mass on the task's fixture.
#[allow(clippy::too_many_arguments)]
pub fn command(source: &std::path::Path, image: Option<&std::path::Path>, task: Task, view: View, shift: super::shifts::Shift, seed: u64, threshold: Option<f64>, out: &std::path::Path) -> Result<()> {
    use super::kitchen::{self, shifts};
    let encoder = crate::encoder::Encoder::load(source, tch::Device::Cpu, crate::objectives::Network::Teacher, None)?;
    let size = encoder.config.model.img_size as u32;
    let (frame, door, scene) = match image {
        Some(path) => (image::open(path).with_context(|| path.display().to_string())?.to_rgb8(), None, path.display().to_string()),
        None => {
            let mut env = kitchen::Kitchen::new(224)?;
            env.set_task(task)?;
            let placement = env.placement(seed)?;
            env.reset(&placement);
            let baseline = shifts::Baseline::of(&env);
            shifts::apply(&mut env, &baseline, shift)?;
            let mask = fixture_mask(&mut env, view)?;
            (env.render(view)?, Some(mask_to_input(&mask, 224, size)), format!("kitchen, {} view, placement {seed}, shift {}, {task}'s fixture outlined", view.name(), shift.name()))
        }
    };
    let maps = cls_attention(&encoder, &frame)?;
    let shown = threshold.map(|t| format!(", patches holding the top {:.0}% of each head's mass", 100.0 * t)).unwrap_or_default();
    let title = format!("{}: last-block CLS attention per head on {scene}{shown}", source.display());
    heatmap_grid(&title, &frame, &maps, threshold, door.as_deref()).save(out)?;
    println!("wrote {} (frame, then heads 0..{})", out.display(), maps.size()[0] - 1);
    if let Some(mask) = door {
        let ranked = rank_by_mass(&maps, &mask);
        let door_share = mask.iter().filter(|&&m| m).count() as f64 / mask.len() as f64;
        println!("heads by attention mass on {} ({:.1}% of the pixels):", task.fixture_body(), 100.0 * door_share);
        // Beside the mass: each head's segmentation of the fixture, the seed paper's measure (its 90% patch set's Jaccard).
        let jaccards: std::collections::BTreeMap<usize, f64> = rank_by_jaccard(&encoder, &frame, &mask)?.into_iter().collect();
        ranked.iter().for_each(|&(h, m)| println!("  head {h}: {:.1}% of its mass; Jaccard of its 90% patch set with the fixture {:.1}", 100.0 * m, 100.0 * jaccards[&h]));
    }
    Ok(())
}
