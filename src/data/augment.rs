//! Image augmentations for the three objectives, on `RgbImage` frames,
//! producing normalised CHW float crops.
//!
//! - DINO multi-crop: RandomResizedCrop (global/local scale ranges), flip,
//!   colour jitter (p 0.8), grayscale (p 0.2), Gaussian blur (per-crop
//!   probability), solarisation (second global crop only).
//! - MAE: RandomResizedCrop + flip.
//! - R3M `rctraj`: one RandomResizedCrop shared by all frames of an item
//!   (the loader shares the `CropBox`).
//!
//! Resizing is bicubic (Catmull-Rom) by default, bilinear on request.
//! Crops are sampled as torchvision's RandomResizedCrop does: up to 10 tries
//! of an area fraction in `scale` and a log-uniform aspect ratio in `ratio`,
//! falling back to the largest centred crop of allowed ratio.

use fast_image_resize as fir;
use image::imageops;
use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Interpolation {
    Bicubic,
    Bilinear,
}

/// How one crop of a frame is made.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct CropSpec {
    pub size: u32,
    /// Area fraction of the source frame.
    pub scale: [f32; 2],
    /// Aspect ratio range (w / h).
    pub ratio: [f32; 2],
    pub flip_p: f32,
    pub jitter_p: f32,
    /// Brightness, contrast, saturation, hue strengths.
    pub jitter: [f32; 4],
    pub gray_p: f32,
    pub blur_p: f32,
    pub blur_sigma: [f32; 2],
    pub solarize_p: f32,
    pub interpolation: Interpolation,
}

impl CropSpec {
    /// Crop + resize only.
    pub fn plain(size: u32, scale: [f32; 2]) -> Self {
        Self {
            size,
            scale,
            ratio: [3.0 / 4.0, 4.0 / 3.0],
            flip_p: 0.0,
            jitter_p: 0.0,
            jitter: [0.4, 0.4, 0.2, 0.1],
            gray_p: 0.0,
            blur_p: 0.0,
            blur_sigma: [0.1, 2.0],
            solarize_p: 0.0,
            interpolation: Interpolation::Bicubic,
        }
    }
}

/// A crop rectangle in source pixels, plus whether it is mirrored.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CropBox {
    pub x: u32,
    pub y: u32,
    pub w: u32,
    pub h: u32,
    pub flip: bool,
}

impl CropBox {
    pub fn area_fraction(&self, width: u32, height: u32) -> f32 {
        (self.w * self.h) as f32 / (width * height) as f32
    }
}

/// torchvision's RandomResizedCrop parameters (plus the flip draw).
pub fn sample_crop(rng: &mut impl Rng, width: u32, height: u32, spec: &CropSpec) -> CropBox {
    let area = (width * height) as f32;
    let (log_lo, log_hi) = (spec.ratio[0].ln(), spec.ratio[1].ln());
    let flip = spec.flip_p > 0.0 && rng.gen::<f32>() < spec.flip_p;
    for _ in 0..10 {
        let target = area * uniform(rng, spec.scale[0], spec.scale[1]);
        let aspect = uniform(rng, log_lo, log_hi).exp();
        let w = (target * aspect).sqrt().round() as u32;
        let h = (target / aspect).sqrt().round() as u32;
        if w > 0 && h > 0 && w <= width && h <= height {
            let x = rng.gen_range(0..=width - w);
            let y = rng.gen_range(0..=height - h);
            return CropBox { x, y, w, h, flip };
        }
    }
    let in_ratio = width as f32 / height as f32;
    let (w, h) = if in_ratio < spec.ratio[0] {
        (width, (width as f32 / spec.ratio[0]).round() as u32)
    } else if in_ratio > spec.ratio[1] {
        ((height as f32 * spec.ratio[1]).round() as u32, height)
    } else {
        (width, height)
    };
    CropBox { x: (width - w) / 2, y: (height - h) / 2, w, h, flip }
}

fn uniform(rng: &mut impl Rng, lo: f32, hi: f32) -> f32 {
    if hi > lo { rng.gen_range(lo..hi) } else { lo }
}

/// Crops, resizes and flips `img` to an RGB float image in [0, 1], HWC.
/// The resampling is fast_image_resize's SIMD convolution (Catmull-Rom or
/// bilinear, support widened by the downscale factor), which matches
/// torchvision's resized_crop on PIL images to one level of 255
/// (tests/pytorch_parity.rs).
pub fn crop_resize(img: &RgbImage, b: &CropBox, size: u32, interpolation: Interpolation) -> Vec<f32> {
    let filter = match interpolation {
        Interpolation::Bicubic => fir::FilterType::CatmullRom,
        Interpolation::Bilinear => fir::FilterType::Bilinear,
    };
    // A cropped view, not a crop option: like torchvision (crop, then
    // resize), the filter sees no pixels outside the box at its edges.
    let view = fir::images::CroppedImage::new(img, b.x, b.y, b.w, b.h).expect("the crop box lies inside the frame");
    let options = fir::ResizeOptions::new().resize_alg(fir::ResizeAlg::Convolution(filter));
    let mut out = RgbImage::new(size, size);
    RESIZER
        .with_borrow_mut(|resizer| resizer.resize(&view, &mut out, &options))
        .expect("an RGB8 view resizes into RGB8");
    if b.flip {
        imageops::flip_horizontal_in_place(&mut out);
    }
    out.as_raw().iter().map(|&v| v as f32 * (1.0 / 255.0)).collect()
}

thread_local! {
    /// One resizer per loader thread: it keeps its scratch buffers between crops.
    static RESIZER: std::cell::RefCell<fir::Resizer> = std::cell::RefCell::new(fir::Resizer::new());
}

/// The photometric part of a crop spec, applied in place to HWC [0, 1] pixels.
pub fn photometric(pixels: &mut [f32], size: usize, spec: &CropSpec, rng: &mut impl Rng) {
    if spec.jitter_p > 0.0 && rng.gen::<f32>() < spec.jitter_p {
        colour_jitter(pixels, spec.jitter, rng);
    }
    if spec.gray_p > 0.0 && rng.gen::<f32>() < spec.gray_p {
        grayscale(pixels);
    }
    if spec.blur_p > 0.0 && rng.gen::<f32>() < spec.blur_p {
        let sigma = uniform(rng, spec.blur_sigma[0], spec.blur_sigma[1]);
        gaussian_blur(pixels, size, size, sigma);
    }
    if spec.solarize_p > 0.0 && rng.gen::<f32>() < spec.solarize_p {
        for v in pixels.iter_mut() {
            if *v >= 0.5 {
                *v = 1.0 - *v;
            }
        }
    }
}

/// HWC [0, 1] -> CHW, ImageNet-normalised, into `out` (3 x H x W floats).
pub fn normalise_into(pixels: &[f32], out: &mut [f32]) {
    let plane = pixels.len() / 3;
    assert_eq!(out.len(), 3 * plane, "output holds one CHW image");
    let (r, rest) = out.split_at_mut(plane);
    let (g, b) = rest.split_at_mut(plane);
    let scale = IMAGENET_STD.map(|s| 1.0 / s);
    for (i, p) in pixels.chunks_exact(3).enumerate() {
        r[i] = (p[0] - IMAGENET_MEAN[0]) * scale[0];
        g[i] = (p[1] - IMAGENET_MEAN[1]) * scale[1];
        b[i] = (p[2] - IMAGENET_MEAN[2]) * scale[2];
    }
}

fn luma(p: &[f32]) -> f32 {
    0.299 * p[0] + 0.587 * p[1] + 0.114 * p[2]
}

/// Undo the ImageNet normalisation of one CHW crop into an RGB image.
pub fn denormalise(chw: &[f32], size: u32) -> RgbImage {
    let plane = (size * size) as usize;
    RgbImage::from_fn(size, size, |x, y| {
        let i = (y * size + x) as usize;
        image::Rgb(std::array::from_fn(|c| ((chw[c * plane + i] * IMAGENET_STD[c] + IMAGENET_MEAN[c]).clamp(0.0, 1.0) * 255.0) as u8))
    })
}

pub fn grayscale(pixels: &mut [f32]) {
    for p in pixels.chunks_exact_mut(3) {
        let g = luma(p);
        p.fill(g);
    }
}

/// torchvision ColorJitter: brightness, contrast, saturation and hue with
/// factors drawn uniformly, applied in a random order.
pub fn colour_jitter(pixels: &mut [f32], strength: [f32; 4], rng: &mut impl Rng) {
    let mut order = [0usize, 1, 2, 3];
    for i in (1..4).rev() {
        order.swap(i, rng.gen_range(0..=i));
    }
    for op in order {
        let s = strength[op];
        if s <= 0.0 {
            continue;
        }
        match op {
            0 => {
                let f = uniform(rng, (1.0 - s).max(0.0), 1.0 + s);
                pixels.iter_mut().for_each(|v| *v = (*v * f).clamp(0.0, 1.0));
            }
            1 => {
                let f = uniform(rng, (1.0 - s).max(0.0), 1.0 + s);
                let mean = pixels.chunks_exact(3).map(luma).sum::<f32>() / (pixels.len() / 3) as f32;
                pixels.iter_mut().for_each(|v| *v = ((*v - mean) * f + mean).clamp(0.0, 1.0));
            }
            2 => {
                let f = uniform(rng, (1.0 - s).max(0.0), 1.0 + s);
                for p in pixels.chunks_exact_mut(3) {
                    let g = luma(p);
                    p.iter_mut().for_each(|v| *v = ((*v - g) * f + g).clamp(0.0, 1.0));
                }
            }
            _ => {
                let shift = uniform(rng, -s, s);
                for p in pixels.chunks_exact_mut(3) {
                    let (h, sat, val) = rgb_to_hsv(p[0], p[1], p[2]);
                    let (r, g, b) = hsv_to_rgb((h + shift).rem_euclid(1.0), sat, val);
                    p.copy_from_slice(&[r, g, b]);
                }
            }
        }
    }
}

/// Hue in [0, 1).
pub fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    let h = if d == 0.0 {
        0.0
    } else if max == r {
        ((g - b) / d).rem_euclid(6.0) / 6.0
    } else if max == g {
        ((b - r) / d + 2.0) / 6.0
    } else {
        ((r - g) / d + 4.0) / 6.0
    };
    let s = if max == 0.0 { 0.0 } else { d / max };
    (h, s, max)
}

pub fn hsv_to_rgb(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let i = (h * 6.0).floor();
    let f = h * 6.0 - i;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i as i32 % 6 {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}

/// Separable Gaussian blur of an HWC image (kernel radius ceil(3 sigma), edges clamped).
pub fn gaussian_blur(pixels: &mut [f32], width: usize, height: usize, sigma: f32) {
    let radius = (3.0 * sigma).ceil() as isize;
    let kernel: Vec<f32> = (-radius..=radius).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
    let norm: f32 = kernel.iter().sum();
    let kernel: Vec<f32> = kernel.iter().map(|k| k / norm).collect();
    let mut tmp = vec![0.0f32; pixels.len()];
    let pass = |src: &[f32], dst: &mut [f32], horizontal: bool| {
        for y in 0..height {
            for x in 0..width {
                let mut acc = [0.0f32; 3];
                for (k, w) in kernel.iter().enumerate() {
                    let o = k as isize - radius;
                    let (sx, sy) = if horizontal {
                        ((x as isize + o).clamp(0, width as isize - 1) as usize, y)
                    } else {
                        (x, (y as isize + o).clamp(0, height as isize - 1) as usize)
                    };
                    let i = (sy * width + sx) * 3;
                    for c in 0..3 {
                        acc[c] += w * src[i + c];
                    }
                }
                dst[(y * width + x) * 3..(y * width + x) * 3 + 3].copy_from_slice(&acc);
            }
        }
    };
    pass(pixels, &mut tmp, true);
    pass(&tmp, pixels, false);
}
