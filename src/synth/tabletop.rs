//! A small synthetic dataset in the raw Ego4D layout (`ego4d.json`,
//! `narration.json`, `v2/full_scale/{uid}.mp4`), deterministic for a seed.
//!
//! Each video is a camera drifting and turning over a textured tabletop
//! with several objects of distinct shape, colour and texture. A hand
//! reaches for one object at a time and picks it up, pushes it, or opens it
//! (boxes); every action gets a narration ("#C C picks up the red cube") at
//! the moment the hand touches the object, and the camera tends to look at
//! the object being handled. Lighting (gain, tint, gradient direction),
//! table texture and zoom vary between videos. The annotation files also
//! carry the awkward cases real Ego4D has: `#O` narrations, `#unsure` ones,
//! duplicates across the two passes, and empty ones.

use std::f32::consts::PI;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::data::video::VideoWriter;

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SynthConfig {
    pub videos: usize,
    pub seconds: f32,
    pub fps: u32,
    pub width: u32,
    pub height: u32,
    pub seed: u64,
}

impl Default for SynthConfig {
    fn default() -> Self {
        Self { videos: 6, seconds: 24.0, fps: 15, width: 384, height: 288, seed: 0 }
    }
}

pub const SHAPES: [&str; 5] = ["cube", "ball", "cone", "can", "box"];
pub const COLOURS: [(&str, [f32; 3]); 6] = [
    ("red", [0.85, 0.12, 0.10]),
    ("green", [0.15, 0.70, 0.20]),
    ("blue", [0.12, 0.25, 0.85]),
    ("yellow", [0.92, 0.82, 0.15]),
    ("purple", [0.55, 0.20, 0.70]),
    ("orange", [0.95, 0.50, 0.10]),
];

/// Table textures, by `Scene::table_kind`.
pub const TABLES: [&str; 3] = ["wood", "tiles", "mottled"];

#[derive(Clone, Copy, Debug, PartialEq)]
enum Pattern {
    Solid,
    Stripes,
    Dots,
}

impl Pattern {
    fn name(self) -> &'static str {
        match self {
            Pattern::Solid => "solid",
            Pattern::Stripes => "stripes",
            Pattern::Dots => "dots",
        }
    }
}

#[derive(Clone, Debug)]
struct Object {
    shape: usize,
    colour: usize,
    pattern: Pattern,
    pos: [f32; 2],
    angle: f32,
    size: f32,
}

#[derive(Clone, Copy, Debug, PartialEq)]
enum Verb {
    PickUp,
    Push,
    Open,
}

impl Verb {
    fn phrase(self) -> &'static str {
        match self {
            Verb::PickUp => "picks up",
            Verb::Push => "pushes",
            Verb::Open => "opens",
        }
    }
}

/// One action: reach [t0, t_touch), act [t_touch, t_release), retract to t_end.
#[derive(Clone, Debug)]
struct Action {
    object: usize,
    verb: Verb,
    t0: f32,
    t_touch: f32,
    t_release: f32,
    t_end: f32,
    from: [f32; 2],
    /// Where the object ends up (pick-up and push move it).
    to: [f32; 2],
}

/// The hidden state of one video: scene, camera path, lighting, actions.
struct Scene {
    objects: Vec<Object>,
    actions: Vec<Action>,
    table_kind: u8,
    table_colour: [f32; 3],
    light_gain: f32,
    tint: [f32; 3],
    light_dir: [f32; 2],
    zoom: f32,
    cam_phase: [f32; 4],
}

/// What is where at one instant.
struct Pose {
    objects: Vec<(usize, [f32; 2], f32, f32)>, // (object, pos, lift, lid opening 0..1)
    /// None: no hand or arm in view.
    hand: Option<[f32; 2]>,
    camera: [f32; 2],
    cam_angle: f32,
}

impl Scene {
    fn random(rng: &mut ChaCha8Rng, seconds: f32) -> Self {
        let n_objects = rng.gen_range(4..=5);
        let mut shapes: Vec<usize> = (0..SHAPES.len()).collect();
        let mut colours: Vec<usize> = (0..COLOURS.len()).collect();
        shuffle(&mut shapes, rng);
        shuffle(&mut colours, rng);
        let objects: Vec<Object> = (0..n_objects)
            .map(|i| {
                let angle = i as f32 / n_objects as f32 * 2.0 * PI + rng.gen_range(-0.3..0.3);
                let radius = rng.gen_range(0.45..0.75);
                Object {
                    shape: shapes[i],
                    colour: colours[i],
                    pattern: [Pattern::Solid, Pattern::Stripes, Pattern::Dots][rng.gen_range(0..3)],
                    pos: [radius * angle.cos(), radius * angle.sin()],
                    angle: rng.gen_range(0.0..PI),
                    size: rng.gen_range(0.11..0.15),
                }
            })
            .collect();
        let mut current: Vec<[f32; 2]> = objects.iter().map(|o| o.pos).collect();
        let mut actions = Vec::new();
        let mut t = rng.gen_range(0.5..1.5);
        while t + 3.5 < seconds {
            let object = rng.gen_range(0..n_objects);
            let verb = match (SHAPES[objects[object].shape], rng.gen_range(0..3)) {
                ("box", 0 | 1) => Verb::Open,
                (_, 0) => Verb::Push,
                _ => Verb::PickUp,
            };
            let reach = rng.gen_range(0.8..1.2);
            let act = rng.gen_range(1.2..1.8);
            let from = current[object];
            let dir = rng.gen_range(0.0..2.0 * PI);
            let dist = if verb == Verb::Open { 0.0 } else { rng.gen_range(0.15..0.3) };
            let to = [(from[0] + dist * dir.cos()).clamp(-0.8, 0.8), (from[1] + dist * dir.sin()).clamp(-0.8, 0.8)];
            current[object] = to;
            let t_release = t + reach + act;
            actions.push(Action { object, verb, t0: t, t_touch: t + reach, t_release, t_end: t_release + 0.6, from, to });
            t = t_release + 0.6 + rng.gen_range(0.2..0.8);
        }
        let a = rng.gen_range(0.0..2.0 * PI);
        Self {
            objects,
            actions,
            table_kind: rng.gen_range(0..3),
            table_colour: [rng.gen_range(0.45..0.7), rng.gen_range(0.35..0.55), rng.gen_range(0.25..0.4)],
            light_gain: rng.gen_range(0.65..1.25),
            tint: [rng.gen_range(0.85..1.15), rng.gen_range(0.9..1.1), rng.gen_range(0.85..1.15)],
            light_dir: [a.cos(), a.sin()],
            zoom: rng.gen_range(0.8..1.2),
            cam_phase: std::array::from_fn(|_| rng.gen_range(0.0..6.3)),
        }
    }

    fn pose(&self, t: f32) -> Pose {
        let rest = [0.0, -0.9];
        let mut hand = rest;
        let mut focus = [0.0f32, 0.0f32];
        let mut objects = Vec::with_capacity(self.objects.len());
        for (i, object) in self.objects.iter().enumerate() {
            let last = self.actions.iter().filter(|a| a.object == i && a.t0 <= t).last();
            let (pos, lift, lid) = match last {
                None => (object.pos, 0.0, 0.0),
                Some(a) => {
                    let p = ((t - a.t_touch) / (a.t_release - a.t_touch)).clamp(0.0, 1.0);
                    let pos = lerp(a.from, a.to, smooth(p));
                    let acting = t >= a.t_touch && t < a.t_release;
                    let lift = if a.verb == Verb::PickUp && acting { (p * PI).sin() * 0.35 } else { 0.0 };
                    let lid = if a.verb == Verb::Open { smooth(p) } else { 0.0 };
                    (pos, lift, lid)
                }
            };
            objects.push((i, pos, lift, lid));
        }
        if let Some(a) = self.actions.iter().find(|a| a.t0 <= t && t < a.t_end) {
            let (_, pos, _, _) = objects[a.object];
            let contact = [pos[0], pos[1] - self.objects[a.object].size * 0.6];
            hand = if t < a.t_touch {
                lerp(rest, contact, smooth((t - a.t0) / (a.t_touch - a.t0)))
            } else if t < a.t_release {
                contact
            } else {
                lerp(contact, rest, smooth((t - a.t_release) / (a.t_end - a.t_release)))
            };
            focus = lerp([0.0, 0.0], pos, 0.6);
        }
        // Held objects are drawn last (on top).
        objects.sort_by(|a, b| a.2.total_cmp(&b.2));
        let ph = &self.cam_phase;
        let camera = [
            focus[0] + 0.25 * (0.21 * t + ph[0]).sin() + 0.05 * (0.9 * t + ph[1]).sin(),
            focus[1] + 0.2 * (0.17 * t + ph[2]).sin() + 0.05 * (1.1 * t + ph[3]).sin(),
        ];
        let cam_angle = 0.35 * (0.13 * t + ph[1]).sin() + 0.05 * (0.7 * t + ph[2]).sin();
        Pose { objects, hand: Some(hand), camera, cam_angle }
    }

    fn render(&self, t: f32, width: u32, height: u32) -> RgbImage {
        self.render_pose(&self.pose(t), width, height)
    }

    fn render_pose(&self, pose: &Pose, width: u32, height: u32) -> RgbImage {
        let scale = self.zoom * height as f32 / 1.6; // pixels per world unit
        let (sin, cos) = pose.cam_angle.sin_cos();
        let (cx, cy) = (width as f32 / 2.0, height as f32 / 2.0);
        // The arm enters from the bottom centre of the view.
        let shoulder = {
            let (u, v) = ((0.0) / scale, (height as f32 * 0.75) / scale);
            [pose.camera[0] + cos * u - sin * v, pose.camera[1] - (sin * u + cos * v)]
        };
        let mut img = RgbImage::new(width, height);
        for (px, py, pixel) in img.enumerate_pixels_mut() {
            let (u, v) = ((px as f32 - cx) / scale, (py as f32 - cy) / scale);
            // Image y grows downwards; world y grows "away" from the wearer.
            let w = [pose.camera[0] + cos * u - sin * v, pose.camera[1] - (sin * u + cos * v)];
            let mut c = self.table(w);
            for &(i, pos, lift, lid) in &pose.objects {
                if let Some(oc) = self.object_colour(&self.objects[i], pos, lift, lid, w) {
                    c = oc;
                }
            }
            if let Some(hc) = pose.hand.and_then(|hand| hand_colour(hand, shoulder, w)) {
                c = hc;
            }
            let shade = self.light_gain * (1.0 + 0.25 * (self.light_dir[0] * u + self.light_dir[1] * v));
            *pixel = Rgb(std::array::from_fn(|k| ((c[k] * shade * self.tint[k]).clamp(0.0, 1.0) * 255.0) as u8));
        }
        img
    }

    fn table(&self, w: [f32; 2]) -> [f32; 3] {
        let base = self.table_colour;
        let f = match self.table_kind {
            0 => 0.85 + 0.15 * (w[0] * 40.0 + 3.0 * (w[1] * 5.0).sin()).sin(), // wood grain
            1 => if ((w[0] * 5.0).floor() + (w[1] * 5.0).floor()) as i32 % 2 == 0 { 1.0 } else { 0.8 }, // tiles
            _ => 0.9 + 0.1 * ((w[0] * 13.0).sin() * (w[1] * 11.0).cos()), // mottled
        };
        let edge = if w[0].abs() > 1.1 || w[1].abs() > 1.1 { 0.45 } else { 1.0 };
        base.map(|b| b * f * edge)
    }

    fn object_colour(&self, o: &Object, pos: [f32; 2], lift: f32, lid: f32, w: [f32; 2]) -> Option<[f32; 3]> {
        let size = o.size * (1.0 + lift);
        let (s, c) = o.angle.sin_cos();
        let (dx, dy) = (w[0] - pos[0], w[1] - pos[1]);
        let (u, v) = ((c * dx + s * dy) / size, (-s * dx + c * dy) / size);
        let mut shade = 1.0;
        let inside = match SHAPES[o.shape] {
            "cube" => {
                shade = if u > 0.6 || v > 0.6 { 0.75 } else { 1.0 };
                u.abs() < 1.0 && v.abs() < 1.0
            }
            "ball" => {
                let r2 = u * u + v * v;
                shade = 1.1 - 0.5 * ((u + 0.4).powi(2) + (v + 0.4).powi(2)).sqrt();
                r2 < 1.0
            }
            "cone" => v > -1.0 && v < 1.0 && u.abs() < (v + 1.0) / 2.0,
            "can" => {
                let body = u.abs() < 0.7 && v.abs() < 1.0;
                let top = (u / 0.7).powi(2) + ((v + 1.0) / 0.3).powi(2) < 1.0;
                if top {
                    shade = 1.2;
                }
                body || top
            }
            _ => {
                // A box; opening slides its lid up and shows the dark inside.
                let body = u.abs() < 1.0 && v.abs() < 1.0;
                let lid_v = v + 1.7 * lid;
                let on_lid = u.abs() < 1.05 && lid_v.abs() < 1.0;
                if on_lid {
                    shade = 1.15;
                } else if body && lid > 0.05 {
                    shade = 0.25;
                }
                body || on_lid
            }
        };
        if !inside {
            return None;
        }
        let pattern = match o.pattern {
            Pattern::Solid => 1.0,
            Pattern::Stripes => if (u * 6.0).sin() > 0.0 { 1.0 } else { 0.6 },
            Pattern::Dots => if ((u * 3.0).fract() - 0.5).hypot((v * 3.0).fract() - 0.5) < 0.22 { 0.45 } else { 1.0 },
        };
        Some(COLOURS[o.colour].1.map(|k| k * shade * pattern))
    }
}

/// One object alone on the table, near the centre of a zoomed-in view:
/// random shape, colour, pattern, pose, size, table and lighting.
fn object_scene(rng: &mut ChaCha8Rng, shape: usize) -> (Scene, Pose) {
    let mut scene = Scene::random(rng, 0.0);
    scene.objects.truncate(1);
    let object = &mut scene.objects[0];
    object.shape = shape;
    object.colour = rng.gen_range(0..COLOURS.len());
    object.pos = [0.0, 0.0];
    scene.zoom = rng.gen_range(1.8..2.6);
    let pose = Pose {
        objects: vec![(0, [0.0, 0.0], 0.0, 0.0)],
        hand: None,
        camera: [rng.gen_range(-0.06..0.06), rng.gen_range(-0.06..0.06)],
        cam_angle: rng.gen_range(-PI..PI),
    };
    (scene, pose)
}

/// Where `synth` and the demo put the object probe set, under the raw root.
pub const PROBE_OBJECTS: &str = "probe_objects";

/// Renders per shape in the probe set: 1000 images, so the probe's test
/// split (a third, 333) has a binomial standard error of at most 2.7 points.
pub const PROBE_PER_SHAPE: usize = 200;

/// Writes the object-recognition probe set: `per_shape` PNGs of each shape
/// (`{dir}/{shape}_{i}.png`, `size` pixels square) and `labels.csv`
/// (file, shape, colour, pattern, table). Shape, colour, pattern, table
/// texture and lighting are drawn independently of each other, so each
/// label can only be predicted from its own visual property.
pub fn write_object_probe(dir: &Path, per_shape: usize, size: u32, seed: u64) -> Result<usize> {
    crate::util::create_dir_all(dir)?;
    let items: Vec<(usize, usize)> = (0..SHAPES.len()).flat_map(|s| (0..per_shape).map(move |i| (s, i))).collect();
    let rows: Vec<Result<String>> = items
        .par_iter()
        .map(|&(shape, i)| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((shape as u64) << 32 | i as u64));
            let (scene, pose) = object_scene(&mut rng, shape);
            let file = format!("{}_{i:04}.png", SHAPES[shape]);
            scene.render_pose(&pose, size, size).save(dir.join(&file)).with_context(|| format!("cannot write {file}"))?;
            let object = &scene.objects[0];
            Ok(format!("{file},{},{},{},{}", SHAPES[shape], COLOURS[object.colour].0, object.pattern.name(), TABLES[scene.table_kind as usize]))
        })
        .collect();
    let mut csv = String::from("file,shape,colour,pattern,table\n");
    for row in rows {
        csv.push_str(&row?);
        csv.push('\n');
    }
    crate::util::write_atomic(&dir.join("labels.csv"), csv.as_bytes())?;
    Ok(items.len())
}

fn hand_colour(hand: [f32; 2], shoulder: [f32; 2], w: [f32; 2]) -> Option<[f32; 3]> {
    let skin = [0.93, 0.72, 0.58];
    if dist(w, hand) < 0.075 {
        return Some(skin);
    }
    for k in 0..4 {
        let f = [hand[0] - 0.06 + 0.04 * k as f32, hand[1] + 0.09];
        if ((w[0] - f[0]) / 0.017).powi(2) + ((w[1] - f[1]) / 0.045).powi(2) < 1.0 {
            return Some(skin.map(|c| c * 0.93));
        }
    }
    // The forearm: a thick segment from the hand towards the shoulder, in a sleeve.
    let (ax, ay) = (shoulder[0] - hand[0], shoulder[1] - hand[1]);
    let len2 = ax * ax + ay * ay;
    let tproj = (((w[0] - hand[0]) * ax + (w[1] - hand[1]) * ay) / len2).clamp(0.0, 1.0);
    let p = [hand[0] + ax * tproj, hand[1] + ay * tproj];
    if dist(w, p) < 0.06 {
        return Some(if tproj < 0.15 { skin } else { [0.2, 0.22, 0.3] });
    }
    None
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn lerp(a: [f32; 2], b: [f32; 2], t: f32) -> [f32; 2] {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t]
}

fn smooth(t: f32) -> f32 {
    let t = t.clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

fn shuffle<T>(v: &mut [T], rng: &mut ChaCha8Rng) {
    for i in (1..v.len()).rev() {
        v.swap(i, rng.gen_range(0..=i));
    }
}

/// What `synth` wrote.
#[derive(Debug)]
pub struct SynthOutput {
    pub root: PathBuf,
    pub video_uids: Vec<String>,
    /// Narrations a default `prepare` keeps (not #unsure, empty or duplicate).
    pub clean_narrations: usize,
}

pub fn uid(rng: &mut ChaCha8Rng) -> String {
    let b: [u8; 16] = rng.gen();
    let h: String = b.iter().map(|x| format!("{x:02x}")).collect();
    format!("{}-{}-{}-{}-{}", &h[0..8], &h[8..12], &h[12..16], &h[16..20], &h[20..32])
}

/// Writes the dataset under `root` (created if missing).
pub fn synthesize(root: &Path, cfg: &SynthConfig) -> Result<SynthOutput> {
    let video_dir = root.join("v2").join("full_scale");
    crate::util::create_dir_all(&video_dir)?;
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let plans: Vec<(String, u64)> = (0..cfg.videos).map(|_| (uid(&mut rng), rng.gen())).collect();

    let bar = crate::progress::Progress::new(plans.len() as u64, "synth", "videos");
    let results: Vec<Result<(serde_json::Value, serde_json::Value, usize)>> = plans
        .par_iter()
        .map(|(video_uid, seed)| {
            let mut rng = ChaCha8Rng::seed_from_u64(*seed);
            let scene = Scene::random(&mut rng, cfg.seconds);
            write_video(&video_dir.join(format!("{video_uid}.mp4")), &scene, cfg)?;
            bar.inc(1);
            let (passes, clean) = narrations(&scene, cfg, &mut rng);
            Ok((video_meta(video_uid, cfg), passes, clean))
        })
        .collect();
    bar.finish();
    let mut videos = Vec::new();
    let mut narration_map = serde_json::Map::new();
    let mut clean_narrations = 0;
    for ((video_uid, _), result) in plans.iter().zip(results) {
        let (meta, passes, clean) = result?;
        videos.push(meta);
        narration_map.insert(video_uid.clone(), passes);
        clean_narrations += clean;
    }
    write_annotations(root, videos, narration_map)?;
    Ok(SynthOutput { root: root.to_owned(), video_uids: plans.into_iter().map(|p| p.0).collect(), clean_narrations })
}

/// A video's entry in `ego4d.json`.
pub fn video_meta(video_uid: &str, cfg: &SynthConfig) -> serde_json::Value {
    json!({
        "video_uid": video_uid,
        "duration_sec": cfg.seconds,
        "video_metadata": {
            "fps": cfg.fps as f64,
            "display_resolution_width": cfg.width,
            "display_resolution_height": cfg.height,
        },
    })
}

/// `ego4d.json` (the videos) and `narration.json` (both passes per video), written atomically.
pub fn write_annotations(root: &Path, videos: Vec<serde_json::Value>, narrations: serde_json::Map<String, serde_json::Value>) -> Result<()> {
    let ego4d = json!({ "version": "synthetic", "date": "2026-12-12", "videos": videos });
    crate::util::write_atomic(&root.join("ego4d.json"), serde_json::to_string_pretty(&ego4d)?.as_bytes())?;
    crate::util::write_atomic(&root.join("narration.json"), serde_json::to_string_pretty(&narrations)?.as_bytes())
}

fn write_video(path: &Path, scene: &Scene, cfg: &SynthConfig) -> Result<()> {
    let tmp = path.with_extension("partial.mp4");
    let mut writer = VideoWriter::create(&tmp, cfg.width, cfg.height, cfg.fps, cfg.fps * 2)?;
    let frames = (cfg.seconds * cfg.fps as f32).round() as u32;
    for i in 0..frames {
        writer.push(&scene.render(i as f32 / cfg.fps as f32, cfg.width, cfg.height))?;
    }
    writer.finish()?;
    std::fs::rename(&tmp, path)?;
    Ok(())
}

/// Both narration passes for a scene. Pass 1 narrates every action; pass 2
/// repeats some of them a moment later (duplicates), and the file also gets
/// one `#O`, one `#unsure` and one empty narration per video. Returns the
/// passes and how many narrations survive the default cleaning rules.
fn narrations(scene: &Scene, cfg: &SynthConfig, rng: &mut ChaCha8Rng) -> (serde_json::Value, usize) {
    let actions: Vec<(f32, String)> = scene
        .actions
        .iter()
        .map(|a| {
            let o = &scene.objects[a.object];
            (a.t_touch, format!("#C C {} the {} {}", a.verb.phrase(), COLOURS[o.colour].0, SHAPES[o.shape]))
        })
        .collect();
    narration_passes(&actions, "#O a man walks past the table", cfg, rng)
}

/// Ego4D's two narration passes for `actions` (time, `#C C ...` text):
/// pass 1 has each; pass 2 repeats 30% of them 0.3 s later (duplicates)
/// and adds `other` (a `#O` narration, kept by default), a `#C C looks
/// around #unsure` and an empty one. Returns the passes and how many
/// narrations survive the default cleaning rules.
pub fn narration_passes(actions: &[(f32, String)], other: &str, cfg: &SynthConfig, rng: &mut ChaCha8Rng) -> (serde_json::Value, usize) {
    let entry = |t: f32, text: String, rng: &mut ChaCha8Rng| {
        json!({
            "timestamp_sec": t,
            "timestamp_frame": (t * cfg.fps as f32).round() as i64,
            "narration_text": text,
            "annotation_uid": uid(rng),
        })
    };
    let mut pass1 = Vec::new();
    let mut pass2 = Vec::new();
    for (t, text) in actions {
        pass1.push(entry(*t, text.clone(), rng));
        if rng.gen_bool(0.3) {
            pass2.push(entry(t + 0.3, text.clone(), rng));
        }
    }
    let mut clean = pass1.len();
    let extra_t = |k: f32| (cfg.seconds * k).min(cfg.seconds - 0.5);
    pass2.push(entry(extra_t(0.31), other.into(), rng));
    clean += 1; // #O narrations are kept by default
    pass2.push(entry(extra_t(0.53), "#C C looks around #unsure".into(), rng));
    pass2.push(entry(extra_t(0.77), "".into(), rng));
    let passes = json!({
        "narration_pass_1": { "narrations": pass1, "summaries": [] },
        "narration_pass_2": { "narrations": pass2, "summaries": [] },
    });
    (passes, clean)
}

/// The object label a caption names ("picks up the red cube" -> "red cube"),
/// used by the learning checks as the property the data controls.
pub fn caption_object(caption: &str) -> Option<String> {
    let words: Vec<&str> = caption.split_whitespace().collect();
    let i = words.iter().position(|w| *w == "the")?;
    let colour = words.get(i + 1)?;
    let shape = words.get(i + 2)?;
    (COLOURS.iter().any(|c| c.0 == *colour) && SHAPES.contains(shape)).then(|| format!("{colour} {shape}"))
}
