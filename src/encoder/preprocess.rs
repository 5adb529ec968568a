//! Eval preprocessing, the one path from frames to an encoder's input:
//! resize the short side to floor(size / 0.875) (256 at 224), centre-crop
//! size x size, ImageNet-normalise: R3M's eval transform at any size, and
//! what timm's `create_transform` builds from an exported folder's
//! `pretrained_cfg` (`crop_pct` 0.875, `crop_mode` center).

use image::imageops::{self, FilterType};
use tch::Tensor;

use crate::data::augment::normalise_into;

/// Resize so the short side is `resize_short_side(size)`, centre-crop size
/// (the R3M eval protocol at any size), normalise: [3, size, size] floats.
pub fn eval_preprocess(img: &image::RgbImage, size: u32) -> Vec<f32> {
    normalised(&eval_crop(img, size))
}

/// An image already at the encoder's input size (an `eval_crop`), normalised: [3, H, W] floats.
pub fn normalised(crop: &image::RgbImage) -> Vec<f32> {
    let pixels: Vec<f32> = crop.as_raw().iter().map(|&v| v as f32 / 255.0).collect();
    let mut out = vec![0.0; pixels.len()];
    normalise_into(&pixels, &mut out);
    out
}

/// The short side eval resizes to before the centre crop: timm's
/// `floor(size / crop_pct)` with crop_pct 0.875 (256 at 224, 73 at 64).
pub fn resize_short_side(size: u32) -> u32 {
    (size as f64 / super::EVAL_CROP_PCT).floor() as u32
}

/// The geometric part of eval preprocessing: resize the short side to
/// `resize_short_side(size)`, centre-crop size x size.
pub fn eval_crop(img: &image::RgbImage, size: u32) -> image::RgbImage {
    eval_crop_with(img, size, FilterType::CatmullRom)
}

/// `eval_crop`'s geometry for any image, resampled with `filter` (`Nearest` for label maps, so ids stay ids).
pub fn eval_crop_with<P: image::Pixel + 'static>(img: &image::ImageBuffer<P, Vec<P::Subpixel>>, size: u32, filter: FilterType) -> image::ImageBuffer<P, Vec<P::Subpixel>> {
    let short = resize_short_side(size);
    let (w, h) = img.dimensions();
    let scale = short as f32 / w.min(h) as f32;
    let (rw, rh) = (((w as f32 * scale).round() as u32).max(size), ((h as f32 * scale).round() as u32).max(size));
    let resized = imageops::resize(img, rw, rh, filter);
    imageops::crop_imm(&resized, (rw - size) / 2, (rh - size) / 2, size, size).to_image()
}

/// Frames preprocessed at `size`: [N, 3, size, size] floats on the CPU.
pub fn batch(images: &[image::RgbImage], size: u32) -> Tensor {
    let inputs: Vec<f32> = images.iter().flat_map(|img| eval_preprocess(img, size)).collect();
    Tensor::from_slice(&inputs).view([images.len() as i64, 3, size as i64, size as i64])
}
