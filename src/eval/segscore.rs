//! The segmentation score of the full seed paper (docs/EVAL.md, "Segmentation
//! score"): how well a ViT's last-block attention heads segment objects, the
//! predictor of out-of-domain success it found. Per image and head, the
//! smallest set of patches holding `threshold` (0.9) of the head's CLS
//! attention mass (normalised over the patches) is the head's mask, upsampled
//! to pixels by nearest neighbour. For every ground-truth object (label ids
//! other than 0, background, and 255, void), the Jaccard index of the best
//! head, void pixels excluded from intersection and union; an image scores
//! the mean over its objects, a dataset the mean over its images, with a
//! percentile bootstrap interval over images. Each head's own score is the
//! same mean with that head alone.
//!
//! Images and labels come as a folder pair (VOC's `JPEGImages` and
//! `SegmentationObject`: each label PNG 8-bit indexed or grayscale, its values
//! the ids, same file stem as its image); both go through the encoder's eval
//! crop (labels resampled by nearest neighbour).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use rand::{Rng, SeedableRng};
use tch::Tensor;

use super::kitchen::{Kitchen, View};
use super::shifts::Shift;
use crate::encoder::Encoder;
pub use super::attention::{head_masks, jaccard, VoidRule, VOID};

/// The side of PASCAL VOC images as the seed paper scored them (resized, no crop).
pub const VOC_SIDE: u32 = 512;
/// The background label: not an object.
pub const BACKGROUND: u8 = 0;
/// Bootstrap resamples of the interval over images.
const RESAMPLES: usize = 2000;

/// The objects of a label map: its ids other than background and void, ascending.
pub fn objects(labels: &[u8]) -> Vec<u8> {
    let mut seen = [false; 256];
    labels.iter().for_each(|&l| seen[l as usize] = true);
    (1..255u8).filter(|&l| seen[l as usize]).collect()
}

/// One image's scores: per head, the mean Jaccard over objects; and the mean over objects of the best head's. None without objects.
pub fn image_scores(masks: &[Vec<bool>], labels: &[u8], void: VoidRule) -> Option<(Vec<f64>, f64)> {
    let objects = objects(labels);
    if objects.is_empty() {
        return None;
    }
    let per: Vec<Vec<f64>> = objects.iter().map(|&o| masks.iter().map(|m| super::attention::jaccard_with(m, labels, o, void).unwrap_or(0.0)).collect()).collect();
    let heads = (0..masks.len()).map(|h| per.iter().map(|j| j[h]).sum::<f64>() / per.len() as f64).collect();
    let best = per.iter().map(|j| j.iter().copied().fold(0.0, f64::max)).sum::<f64>() / per.len() as f64;
    Some((heads, best))
}

/// The mean of `values` and its 95% percentile bootstrap interval (resampling them, seeded).
pub fn mean_with_interval(values: &[f64]) -> (f64, (f64, f64)) {
    let n = values.len();
    let mean = values.iter().sum::<f64>() / n.max(1) as f64;
    if n < 2 {
        return (mean, (mean, mean));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0x5e95);
    let mut means: Vec<f64> = (0..RESAMPLES).map(|_| (0..n).map(|_| values[rng.gen_range(0..n)]).sum::<f64>() / n as f64).collect();
    means.sort_by(f64::total_cmp);
    (mean, (means[RESAMPLES * 25 / 1000], means[RESAMPLES * 975 / 1000 - 1]))
}

/// An image and its label map, both at the encoder's input geometry.
pub struct Sample {
    pub name: String,
    pub image: image::RgbImage,
    pub labels: Vec<u8>,
}

/// Reads an 8-bit label PNG (indexed: the palette indices; grayscale: the values) as ids.
pub fn read_labels(path: &Path) -> Result<image::GrayImage> {
    let file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut reader = png::Decoder::new(std::io::BufReader::new(file)).read_info().with_context(|| format!("{}: not a PNG", path.display()))?;
    let (color, depth) = reader.output_color_type();
    if depth != png::BitDepth::Eight || !matches!(color, png::ColorType::Indexed | png::ColorType::Grayscale) {
        bail!("{}: a label map must be an 8-bit indexed or grayscale PNG (this one is {color:?}, {depth:?})", path.display());
    }
    let mut buf = vec![0; reader.output_buffer_size().context("label map too large")?];
    let info = reader.next_frame(&mut buf).with_context(|| format!("{}: cannot decode", path.display()))?;
    buf.truncate(info.buffer_size());
    image::GrayImage::from_raw(info.width, info.height, buf).context("label map size")
}

/// The image / label pairs of two folders (same stems), at input size `size`
/// through the eval crop; images without a label map are left out and
/// counted (VOC's JPEGImages holds many more images than its label folders).
pub fn read_folder(images: &Path, labels: &Path, size: u32) -> Result<Vec<Sample>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(images).with_context(|| format!("cannot read {}", images.display()))?.flatten().map(|e| e.path()).filter(|p| p.extension().is_some_and(|e| ["jpg", "jpeg", "png"].contains(&e.to_string_lossy().to_lowercase().as_str()))).collect();
    files.sort();
    if files.is_empty() {
        bail!("{}: no .jpg or .png images", images.display());
    }
    let (labelled, unlabelled): (Vec<PathBuf>, Vec<PathBuf>) = files.into_iter().partition(|f| labels.join(format!("{}.png", f.file_stem().unwrap_or_default().to_string_lossy())).is_file());
    if labelled.is_empty() {
        bail!("{}: no image has a label map of its name in {}", images.display(), labels.display());
    }
    if !unlabelled.is_empty() {
        println!("[segscore] {} of {} images in {} have no label map in {}: left out", unlabelled.len(), unlabelled.len() + labelled.len(), images.display(), labels.display());
    }
    let crop = |image: &image::RgbImage, map: &image::GrayImage| {
        (crate::encoder::preprocess::eval_crop(image, size), crate::encoder::preprocess::eval_crop_with(map, size, image::imageops::FilterType::Nearest).into_raw())
    };
    labelled.iter().map(|file| read_pair(file, &labels.join(format!("{}.png", file.file_stem().unwrap_or_default().to_string_lossy())), crop)).collect()
}

/// One image and its label map (the same size), through `fit` (a crop or a resize of both).
fn read_pair(image: &Path, labels: &Path, fit: impl Fn(&image::RgbImage, &image::GrayImage) -> (image::RgbImage, Vec<u8>)) -> Result<Sample> {
    let name = image.file_stem().unwrap_or_default().to_string_lossy().into_owned();
    let picture = image::open(image).with_context(|| format!("cannot read {}", image.display()))?.to_rgb8();
    let map = read_labels(labels)?;
    if map.dimensions() != picture.dimensions() {
        bail!("{}: label map {:?} is not the size of its image {:?}", labels.display(), map.dimensions(), picture.dimensions());
    }
    let (image, labels) = fit(&picture, &map);
    Ok(Sample { name, image, labels })
}

/// PASCAL VOC 2012 as the seed paper scored it: the segmentation val split
/// (`ImageSets/Segmentation/val.txt`, 1449 images), each `JPEGImages` image
/// with its `SegmentationClass` map (class ids; 255 void), both resized to
/// `VOC_SIDE` x `VOC_SIDE` without a crop (bilinear; the map by nearest).
pub fn read_voc(root: &Path) -> Result<Vec<Sample>> {
    let list = root.join("ImageSets").join("Segmentation").join("val.txt");
    let ids = std::fs::read_to_string(&list).with_context(|| format!("{}: not a VOC2012 folder (no {})", root.display(), list.display()))?;
    let ids: Vec<&str> = ids.lines().map(str::trim).filter(|l| !l.is_empty()).collect();
    if ids.is_empty() {
        bail!("{}: lists no images", list.display());
    }
    if let Some(bad) = ids.iter().find(|id| !crate::util::is_safe_name(id)) {
        bail!("{}: `{bad}` is not an image id", list.display());
    }
    let resize = |image: &image::RgbImage, map: &image::GrayImage| {
        use image::imageops::{resize, FilterType};
        (resize(image, VOC_SIDE, VOC_SIDE, FilterType::Triangle), resize(map, VOC_SIDE, VOC_SIDE, FilterType::Nearest).into_raw())
    };
    let bar = crate::progress::Progress::new(ids.len() as u64, "segscore voc", "images");
    let samples = ids.iter().map(|id| {
        let sample = read_pair(&root.join("JPEGImages").join(format!("{id}.jpg")), &root.join("SegmentationClass").join(format!("{id}.png")), resize);
        bar.inc(1);
        sample
    });
    let samples = samples.collect::<Result<Vec<_>>>();
    bar.finish();
    samples
}

/// The kitchen's objects as segmentation labels: (label id, name, the body whose subtree it is).
pub const KITCHEN_OBJECTS: [(u8, &str, &str); 7] = [
    (1, "arm", "panda0_link0"),
    (2, "kettle", "kettle"),
    (3, "sliding door", "slidelink"),
    (4, "hinge door", "hingeleftdoor"),
    (5, "light switch", "lightswitchroot"),
    (6, "knob 1", "knob 1"),
    (7, "microwave door", "microdoorroot"),
];
/// A distractor a shift shows is object `FIRST_DISTRACTOR_LABEL + i`.
pub const FIRST_DISTRACTOR_LABEL: u8 = 8;

/// `view` as rendered now and its label map: each pixel the object whose
/// geoms, painted, change it (the first such object), background elsewhere.
pub fn kitchen_labels(env: &mut Kitchen, view: View) -> Result<(image::RgbImage, Vec<u8>)> {
    let plain = env.render(view)?;
    let mut objects: Vec<(u8, Vec<usize>)> = KITCHEN_OBJECTS.iter().map(|&(label, _, body)| Ok((label, env.subtree_geoms(body)?))).collect::<Result<_>>()?;
    let shown = env.distractor_geoms.iter().enumerate().filter(|(_, &g)| env.model().geom_group()[g] == super::kitchen::SHOWN_GROUP);
    objects.extend(shown.map(|(i, &g)| (FIRST_DISTRACTOR_LABEL + i as u8, vec![g])).collect::<Vec<_>>());
    let mut labels = vec![BACKGROUND; (plain.width() * plain.height()) as usize];
    for (label, geoms) in objects {
        let mask = super::attention::painted_mask(env, view, &geoms, &plain)?;
        labels.iter_mut().zip(mask).filter(|(l, m)| *m && **l == BACKGROUND).for_each(|(l, _)| *l = label);
    }
    Ok((plain, labels))
}

/// Kitchen frames for the score: `frames` start placements (the test stream's
/// seeds) per view and shift, rendered at `render_size`, at input size `size`;
/// one list per (view, shift) condition.
pub fn kitchen_samples(views: &[View], shifts: &[Shift], frames: u64, render_size: usize, size: u32) -> Result<Vec<((View, Shift), Vec<Sample>)>> {
    let mut env = Kitchen::new(render_size)?;
    let baseline = super::kitchen::shifts::Baseline::of(&env);
    let mut out = Vec::new();
    for &view in views {
        for &shift in shifts {
            super::kitchen::shifts::apply(&mut env, &baseline, shift)?;
            let mut samples = Vec::new();
            for e in 0..frames {
                let seed = super::protocol::start_seed(super::protocol::Purpose::Test, 0, e);
                let placement = env.placement(seed)?;
                env.reset(&placement);
                let (frame, labels) = kitchen_labels(&mut env, view)?;
                let map = image::GrayImage::from_raw(frame.width(), frame.height(), labels).context("label map size")?;
                let image = crate::encoder::preprocess::eval_crop(&frame, size);
                let labels = crate::encoder::preprocess::eval_crop_with(&map, size, image::imageops::FilterType::Nearest).into_raw();
                samples.push(Sample { name: format!("{}/{}/{e}", view.name(), shift.name()), image, labels });
            }
            out.push(((view, shift), samples));
        }
    }
    super::kitchen::shifts::apply(&mut env, &baseline, Shift::None)?;
    Ok(out)
}

/// One encoder's score on a set of samples.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Score {
    pub encoder: String,
    pub threshold: f64,
    /// Images with at least one object (the others do not count).
    pub images: usize,
    /// Mean over images of the best head's Jaccard per object, in [0, 1], and its 95% bootstrap interval.
    pub score: f64,
    pub interval: (f64, f64),
    /// Per head: its own mean Jaccard and interval.
    pub heads: Vec<HeadScore>,
    /// Per image (in sample order, images without objects left out): its name and best-head score.
    pub per_image: Vec<(String, f64)>,
    /// `score` with void pixels under a mask counted in the union, as the reference code does (`VoidRule`).
    pub void_in_union: f64,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct HeadScore {
    pub head: usize,
    pub score: f64,
    pub interval: (f64, f64),
    /// Its Jaccard per scored image (in `Score::per_image`'s order).
    #[serde(skip)]
    pub per_image: Vec<f64>,
}

/// The masks of every head on one sample: [H][side * side], at the sample's own side.
pub fn sample_masks(encoder: &Encoder, sample: &Sample, threshold: f64) -> Result<Vec<Vec<bool>>> {
    let side = sample.side(encoder)?;
    let masks = head_masks(&super::attention::input_attention(encoder, &sample_input(sample, side)?)?, side as i64, threshold);
    (0..masks.size()[0]).map(|h| Ok(Vec::<f32>::try_from(masks.get(h).flatten(0, -1))?.into_iter().map(|v| v > 0.5).collect())).collect()
}

impl Sample {
    /// The sample's side: square, labelled pixel for pixel, whole patches of
    /// `encoder` (the encoder's input size, or VOC's 512 px with the position
    /// embedding resized).
    pub fn side(&self, encoder: &Encoder) -> Result<u32> {
        let (w, h) = self.image.dimensions();
        let patch = encoder.config.model.patch_size as u32;
        if w != h || self.labels.len() != (w * h) as usize || w % patch != 0 {
            bail!("sample {} is {w} x {h} with {} labels: a sample is square, labelled per pixel and whole {patch}-pixel patches", self.name, self.labels.len());
        }
        Ok(w)
    }
}

/// The network's input for a sample, [1, 3, side, side]: its image is
/// already the crop (or resize) its labels went through, so it is only
/// normalised (cropping it again would zoom the image away from its labels).
pub fn sample_input(sample: &Sample, side: u32) -> Result<Tensor> {
    if sample.image.dimensions() != (side, side) || sample.labels.len() != (side * side) as usize {
        bail!("sample {} is {:?} with {} labels, not {side} x {side}", sample.name, sample.image.dimensions(), sample.labels.len());
    }
    Ok(Tensor::from_slice(&crate::encoder::preprocess::normalised(&sample.image)).view([1, 3, side as i64, side as i64]))
}

/// The score of `encoder` (named `name`) on `samples`.
pub fn score<'a>(name: &str, encoder: &Encoder, samples: impl IntoIterator<Item = &'a Sample>, threshold: f64) -> Result<Score> {
    let mut per_head: Vec<Vec<f64>> = Vec::new();
    let mut per_image = Vec::new();
    let mut void_in_union = Vec::new();
    for sample in samples {
        let masks = sample_masks(encoder, sample, threshold)?;
        let Some((heads, best)) = image_scores(&masks, &sample.labels, VoidRule::LeftOut) else { continue };
        per_head.resize(heads.len(), Vec::new());
        heads.iter().zip(per_head.iter_mut()).for_each(|(&s, all)| all.push(s));
        per_image.push((sample.name.clone(), best));
        void_in_union.extend(image_scores(&masks, &sample.labels, VoidRule::InUnion).map(|(_, best)| best));
    }
    if per_image.is_empty() {
        bail!("no image has an object (label ids other than {BACKGROUND} and {VOID})");
    }
    let (score, interval) = mean_with_interval(&per_image.iter().map(|(_, s)| *s).collect::<Vec<_>>());
    let heads = per_head.into_iter().enumerate().map(|(head, all)| {
        let (score, interval) = mean_with_interval(&all);
        HeadScore { head, score, interval, per_image: all }
    });
    let void_in_union = void_in_union.iter().sum::<f64>() / void_in_union.len() as f64;
    Ok(Score { encoder: name.to_owned(), threshold, images: per_image.len(), score, interval, heads: heads.collect(), per_image, void_in_union })
}

/// A sample with each head's mask over it (tinted) and the objects outlined: one figure row.
fn figure_row(encoder: &Encoder, sample: &Sample, threshold: f64) -> Result<crate::figure::Row> {
    let size = sample.side(encoder)?;
    let masks = sample_masks(encoder, sample, threshold)?;
    let at = |x: u32, y: u32| sample.labels[(y * size + x) as usize];
    let edge = |x: u32, y: u32| {
        let l = at(x, y);
        l != BACKGROUND && l != VOID && [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)].iter().any(|(dx, dy)| {
            let (nx, ny) = (x as i64 + dx, y as i64 + dy);
            nx < 0 || ny < 0 || nx >= size as i64 || ny >= size as i64 || at(nx as u32, ny as u32) != l
        })
    };
    let mut outlined = sample.image.clone();
    for (x, y, p) in outlined.enumerate_pixels_mut() {
        if edge(x, y) {
            *p = image::Rgb([0, 255, 255]);
        }
    }
    let mut tiles = vec![outlined.clone()];
    for mask in &masks {
        tiles.push(image::RgbImage::from_fn(size, size, |x, y| {
            let p = outlined.get_pixel(x, y);
            let on = mask[(y * size + x) as usize];
            let mix = |c: u8, t: f64| (if on { 0.45 * c as f64 + 0.55 * t } else { 0.35 * c as f64 }).round() as u8;
            image::Rgb([mix(p[0], 255.0), mix(p[1], 170.0), mix(p[2], 0.0)])
        }));
    }
    Ok(crate::figure::Row { label: sample.name.clone(), tiles })
}

/// The kitchen segmentation score while pretraining (`log.segscore_every_steps`):
/// fixed held-out frames (the test stream's first `log.segscore_frames`
/// placements, left and right views, no shift), rendered once, scored on the
/// run's evaluated network (DINO's teacher) at every measurement.
pub struct KitchenProbe {
    recipe: crate::config::Recipe,
    samples: Vec<Sample>,
}

impl KitchenProbe {
    /// The probe `recipe` asks for, or None (off, or not a ViT: the recipe check refuses that).
    pub fn for_recipe(recipe: &crate::config::Recipe) -> Result<Option<std::sync::Arc<dyn crate::train::StepProbe>>> {
        if recipe.log.segscore_every_steps == 0 {
            return Ok(None);
        }
        let samples = held_out_samples(recipe.log.segscore_frames, PROBE_RENDER_SIZE, recipe.model.img_size as u32)?;
        Ok(Some(std::sync::Arc::new(Self { recipe: recipe.clone(), samples })))
    }
}

/// The held-out kitchen frames both the pretraining probe and the study
/// report score: the test stream's first `frames` placements, left and right
/// views, no shift, rendered at `render_size`, at input size `size`.
pub fn held_out_samples(frames: u64, render_size: usize, size: u32) -> Result<Vec<Sample>> {
    let conditions = kitchen_samples(&[View::Left, View::Right], &[Shift::None], frames, render_size, size)?;
    Ok(conditions.into_iter().flat_map(|(_, s)| s).collect())
}

/// The frame side the pretraining probe renders at (the encoder resizes to its input).
const PROBE_RENDER_SIZE: usize = 128;

impl crate::train::StepProbe for KitchenProbe {
    fn measure(&self, step: u64, weights: &[(String, Tensor)]) -> Result<std::collections::BTreeMap<String, f64>> {
        let started = std::time::Instant::now();
        let encoder = Encoder::of_live_run(weights, &self.recipe, step, crate::objectives::Network::Teacher)?;
        let s = score(&self.recipe.run.name, &encoder, &self.samples, 0.9)?;
        let best = s.heads.iter().map(|h| h.score).fold(0.0, f64::max);
        Ok(std::collections::BTreeMap::from([
            ("segscore/kitchen".to_owned(), s.score),
            ("segscore/kitchen_low".to_owned(), s.interval.0),
            ("segscore/kitchen_high".to_owned(), s.interval.1),
            ("segscore/best_single_head".to_owned(), best),
            ("segscore/seconds".to_owned(), started.elapsed().as_secs_f64()),
        ]))
    }
}

/// Where `egossl segscore` takes its labelled images from.
pub enum Images {
    /// A folder of images and one of label maps (VOC's layout).
    Folder { images: PathBuf, labels: PathBuf },
    /// FrankaKitchen frames labelled by painting each object (`KITCHEN_OBJECTS`, shown distractors).
    Kitchen { views: Vec<View>, shifts: Vec<Shift>, frames: u64, render_size: usize },
    /// PASCAL VOC 2012's segmentation val split, as the seed paper scored it (`read_voc`).
    Voc { root: PathBuf },
}

impl Images {
    /// The samples at input size `size`, by condition (one unnamed condition for a folder).
    fn samples(&self, size: u32) -> Result<Vec<(String, Vec<Sample>)>> {
        Ok(match self {
            Images::Folder { images, labels } => vec![(String::new(), read_folder(images, labels, size)?)],
            Images::Voc { root } => vec![(String::new(), read_voc(root)?)],
            Images::Kitchen { views, shifts, frames, render_size } => kitchen_samples(views, shifts, *frames, *render_size, size)?.into_iter().map(|((v, s), samples)| (format!("{}/{}", v.name(), s.name()), samples)).collect(),
        })
    }

    fn describe(&self) -> serde_json::Value {
        match self {
            Images::Folder { images, labels } => serde_json::json!({"images": images, "labels": labels}),
            Images::Voc { root } => serde_json::json!({"voc": root, "split": "ImageSets/Segmentation/val.txt", "labels": "SegmentationClass", "side": VOC_SIDE, "crop": false}),
            Images::Kitchen { views, shifts, frames, render_size } => serde_json::json!({"kitchen": {"views": views, "shifts": shifts, "frames_per_condition": frames, "render_size": render_size, "objects": KITCHEN_OBJECTS.iter().map(|(l, n, _)| (l, n)).collect::<Vec<_>>()}}),
        }
    }
}

/// `egossl segscore`: each encoder's score (over all samples, and per kitchen
/// condition), `OUT/segscore.json` and one picture per encoder.
pub fn command(sources: &[PathBuf], images: &Images, threshold: f64, out: &Path) -> Result<()> {
    if sources.is_empty() {
        bail!("give the encoders to score");
    }
    crate::util::check_output_dir(out)?;
    let names = super::row_names(sources)?;
    let mut encoders = Vec::new();
    for source in sources {
        let encoder = Encoder::load(source, crate::config::parse_device("auto").unwrap_or(tch::Device::Cpu), crate::objectives::Network::Teacher, None)?;
        if encoder.heads().is_none() {
            bail!("{}: the segmentation score reads attention heads: give a ViT", source.display());
        }
        encoders.push(encoder);
    }
    let mut results = Vec::new();
    let mut figures = Vec::new();
    // Read or rendered once per input size, whatever the number of encoders of that size.
    let mut by_size: std::collections::BTreeMap<u32, Vec<(String, Vec<Sample>)>> = std::collections::BTreeMap::new();
    for (name, encoder) in names.iter().zip(&encoders) {
        // VOC's samples are one size for every encoder.
        let size = if matches!(images, Images::Voc { .. }) { VOC_SIDE } else { encoder.config.model.img_size as u32 };
        if !by_size.contains_key(&size) {
            by_size.insert(size, images.samples(size)?);
        }
        let conditions = &by_size[&size];
        let all = || conditions.iter().flat_map(|(_, s)| s);
        let s = score(name, encoder, all(), threshold)?;
        println!("{name}: segmentation score {:.1} [{:.1}, {:.1}] (Jaccard x 100, best head per object, {} images, threshold {threshold}); with void counted in the union as the reference code does: {:.1}", 100.0 * s.score, 100.0 * s.interval.0, 100.0 * s.interval.1, s.images, 100.0 * s.void_in_union);
        for h in &s.heads {
            println!("  head {}: {:.1} [{:.1}, {:.1}]", h.head, 100.0 * h.score, 100.0 * h.interval.0, 100.0 * h.interval.1);
        }
        let mut per_condition = Vec::new();
        for (condition, samples) in conditions.iter().filter(|(c, _)| !c.is_empty()) {
            let c = score(name, encoder, samples, threshold)?;
            println!("  {condition}: {:.1} [{:.1}, {:.1}]", 100.0 * c.score, 100.0 * c.interval.0, 100.0 * c.interval.1);
            per_condition.push(serde_json::json!({"condition": condition, "score": c.score, "interval": c.interval, "images": c.images}));
        }
        let rows = all().take(4).map(|sample| figure_row(encoder, sample, threshold)).collect::<Result<Vec<_>>>()?;
        let mut headings = vec!["image, objects outlined".to_owned()];
        headings.extend(s.heads.iter().map(|h| format!("head {}: {:.1}", h.head, 100.0 * h.score)));
        figures.push((name.clone(), crate::figure::Grid { title: format!("{name}: head masks ({}% of the attention mass); score {:.1}", (100.0 * threshold).round(), 100.0 * s.score), headings, rows, min_cell: 96 }));
        let mut value = serde_json::to_value(&s)?;
        value["conditions"] = serde_json::Value::Array(per_condition);
        results.push(value);
    }
    crate::util::create_dir_all(out)?;
    let json = serde_json::json!({"source": images.describe(), "threshold": threshold, "encoders": results});
    crate::util::write_atomic(&out.join("segscore.json"), serde_json::to_string_pretty(&json)?.as_bytes())?;
    for (name, grid) in figures {
        grid.save(&out.join(format!("segscore_{name}.png")))?;
    }
    println!("wrote {}/segscore.json and one segscore_<encoder>.png per encoder", out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn head_masks_keep_the_smallest_set_of_patches_reaching_the_mass_and_upsample_by_nearest() {
        // One head on a 2 x 2 grid (unnormalised: the mask normalises over patches).
        let attention = Tensor::from_slice(&[5.0f32, 3.0, 1.5, 0.5]).view([1, 2, 2]);
        let mask = |t: f64| Vec::<f32>::try_from(head_masks(&attention, 4, t).flatten(0, -1)).unwrap();
        // 0.9: 0.5 + 0.3 = 0.8 < 0.9, so the third patch (0.15) is kept too; the last is not.
        #[rustfmt::skip]
        let expected = [1., 1., 1., 1.,  1., 1., 1., 1.,  1., 1., 0., 0.,  1., 1., 0., 0.];
        assert_eq!(mask(0.9), expected);
        // 0.5: the first patch alone holds it.
        #[rustfmt::skip]
        let expected = [1., 1., 0., 0.,  1., 1., 0., 0.,  0., 0., 0., 0.,  0., 0., 0., 0.];
        assert_eq!(mask(0.5), expected);
    }

    #[test]
    fn a_samples_network_input_shows_its_objects_where_its_labels_put_them() {
        // A 73 x 73 image (eval's resize side at 64, so its eval crop is a plain centre crop
        // offset by 4 pixels) with two objects off-centre at the borders, and its label map.
        const RED: [(u32, u32, u32, u32); 2] = [(5, 60, 10, 13), (62, 2, 11, 9)]; // x, y, w, h in the file
        let inside = |x: u32, y: u32| RED.iter().position(|&(x0, y0, w, h)| x >= x0 && x < x0 + w && y >= y0 && y < y0 + h);
        let dir = tempfile::tempdir().unwrap();
        let (images, labels) = (dir.path().join("images"), dir.path().join("labels"));
        std::fs::create_dir_all(&images).unwrap();
        std::fs::create_dir_all(&labels).unwrap();
        image::RgbImage::from_fn(73, 73, |x, y| image::Rgb(if inside(x, y).is_some() { [230, 20, 20] } else { [20, 20, 230] })).save(images.join("a.png")).unwrap();
        image::GrayImage::from_fn(73, 73, |x, y| image::Luma([inside(x, y).map_or(0, |i| i as u8 + 1)])).save(labels.join("a.png")).unwrap();
        let samples = read_folder(&images, &labels, 64).unwrap();
        // Where each object must be at the network's input, worked out from the geometry alone.
        let expected: Vec<u8> = (0..64 * 64).map(|p| inside(p % 64 + 4, p / 64 + 4).map_or(0, |i| i as u8 + 1)).collect();
        assert_eq!(samples[0].labels, expected);
        let input = Vec::<f32>::try_from(sample_input(&samples[0], 64).unwrap().flatten(0, -1)).unwrap();
        // Normalised red minus blue: positive on an object, negative on the background.
        let red: Vec<u8> = (0..64 * 64).map(|p| u8::from(input[p] > input[2 * 64 * 64 + p])).collect();
        let object_pixels: Vec<u8> = expected.iter().map(|&l| u8::from(l > 0)).collect();
        assert_eq!(red, object_pixels, "the network sees the objects elsewhere than their labels");
        assert!(sample_input(&samples[0], 32).is_err(), "a sample at another size must be refused");
    }

    #[test]
    fn jaccard_leaves_void_out_and_the_best_head_wins_per_object() {
        // Pixels 0..4: labels object 1, void, object 1, background.
        let labels = [1, VOID, 1, BACKGROUND];
        // Non-void pixels 0, 2, 3: predicted {0}, object {0, 2}: I = 1, U = 2.
        assert_eq!(jaccard(&[true, true, false, false], &labels, 1), Some(0.5));
        assert_eq!(jaccard(&[false; 4], &[0, 0, 0, VOID], 1), None);
        // The reference code's rule: the covered void pixel 1 joins the union, I = 1, U = 3.
        assert_eq!(super::super::attention::jaccard_with(&[true, true, false, false], &labels, 1, VoidRule::InUnion), Some(1.0 / 3.0));
        assert_eq!(super::super::attention::jaccard_with(&[true, false, false, false], &labels, 1, VoidRule::InUnion), Some(0.5), "void not covered: not in the union");
        // Two objects (1 on pixels 0-1, 2 on pixels 2-3), two heads.
        let labels = [1, 1, 2, 2, 0, 0];
        let head_a = vec![true, true, false, false, false, false]; // object 1: 1; object 2: 0
        let head_b = vec![true, false, true, true, true, false]; // object 1: 1/5; object 2: 2/4
        let (heads, best) = image_scores(&[head_a, head_b], &labels, VoidRule::LeftOut).unwrap();
        assert!((heads[0] - 0.5).abs() < 1e-12 && (heads[1] - (0.2 + 0.5) / 2.0).abs() < 1e-12, "{heads:?}");
        assert!((best - (1.0 + 0.5) / 2.0).abs() < 1e-12);
        assert!(image_scores(&[vec![true; 3]], &[0, 0, VOID], VoidRule::LeftOut).is_none(), "no objects: the image does not count");
        assert_eq!(objects(&[0, 3, 255, 1, 3]), [1, 3]);
    }

    #[test]
    fn the_interval_brackets_the_mean_and_collapses_for_constant_values() {
        let (mean, (lo, hi)) = mean_with_interval(&[0.2, 0.4, 0.6, 0.8]);
        assert!((mean - 0.5).abs() < 1e-12 && lo < mean && mean < hi && lo >= 0.2 && hi <= 0.8, "{lo} {mean} {hi}");
        assert_eq!(mean_with_interval(&[0.3; 5]), (0.3, (0.3, 0.3)));
    }

    #[test]
    fn indexed_label_pngs_read_as_their_indices() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("l.png");
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(std::fs::File::create(&path).unwrap()), 3, 1);
        encoder.set_color(png::ColorType::Indexed);
        encoder.set_depth(png::BitDepth::Eight);
        let mut palette = vec![0u8; 256 * 3];
        palette[3..6].copy_from_slice(&[128, 0, 0]);
        encoder.set_palette(palette);
        encoder.write_header().unwrap().write_image_data(&[0, 1, 255]).unwrap();
        assert_eq!(read_labels(&path).unwrap().into_raw(), [0, 1, 255]);
        image::RgbImage::new(3, 1).save(dir.path().join("rgb.png")).unwrap();
        assert!(read_labels(&dir.path().join("rgb.png")).unwrap_err().to_string().contains("8-bit indexed or grayscale"));
    }
}
