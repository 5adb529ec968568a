//! Labelled image grids, the one way egossl writes pictures of images
//! (contact sheets of augmented crops, MAE reconstructions, attention
//! maps): a title, a heading over each column and a label over each row,
//! so a PNG says what it shows without the command that wrote it. Tiles are
//! scaled to at least `min_cell` pixels (nearest neighbour, so a 16-pixel
//! patch grid stays visible); text is measured and drawn with plotters on
//! the composed bitmap, wrapped or cut with an ellipsis to fit.

use std::path::Path;

use anyhow::{Context, Result};
use image::{imageops, Rgb, RgbImage};

const PAD: u32 = 4;
const TITLE_PT: u32 = 16;
const TEXT_PT: u32 = 12;
const FONT: &str = "sans-serif";

/// One row of tiles and the label written above it (may be empty).
pub struct Row {
    pub label: String,
    pub tiles: Vec<RgbImage>,
}

/// A grid of equally sized tiles.
pub struct Grid {
    pub title: String,
    /// One per column; the grid has as many columns as its longest row.
    pub headings: Vec<String>,
    pub rows: Vec<Row>,
    /// The side tiles are drawn at: the tiles' own size times the smallest integer reaching this.
    pub min_cell: u32,
}

/// A text to draw: the string, its size in points, its top-left corner, its colour.
struct Label {
    text: String,
    pt: u32,
    at: (u32, u32),
    grey: u8,
}

impl Grid {
    fn cell(&self) -> u32 {
        let native = self.rows.iter().flat_map(|r| r.tiles.iter()).map(|t| t.width().max(t.height())).max().unwrap_or(1);
        native * self.min_cell.div_ceil(native).max(1)
    }

    fn columns(&self) -> usize {
        self.rows.iter().map(|r| r.tiles.len()).max().unwrap_or(0).max(self.headings.len())
    }

    fn row_label_h(&self) -> u32 {
        if self.rows.iter().any(|r| !r.label.is_empty()) {
            line_h(TEXT_PT)
        } else {
            0
        }
    }

    /// The composed picture.
    pub fn render(&self) -> Result<RgbImage> {
        let (cell, cols) = (self.cell(), self.columns() as u32);
        let width = PAD + cols * (cell + PAD);
        let title = wrap(&self.title, TITLE_PT, width - 2 * PAD, 2);
        let headings: Vec<Vec<String>> = self.headings.iter().map(|h| wrap(h, TEXT_PT, cell, 2)).collect();
        let heading_lines = headings.iter().map(Vec::len).max().unwrap_or(0) as u32;
        let title_h = 6 + title.len() as u32 * line_h(TITLE_PT);
        let top = title_h + heading_lines * line_h(TEXT_PT) + PAD;
        let row_h = self.row_label_h() + cell + PAD;
        let height = top + self.rows.len() as u32 * row_h + PAD;
        let mut sheet = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
        let mut labels = Vec::new();
        for (i, text) in title.into_iter().enumerate() {
            labels.push(Label { text, pt: TITLE_PT, at: (PAD, 4 + i as u32 * line_h(TITLE_PT)), grey: 0 });
        }
        for (c, lines) in headings.into_iter().enumerate() {
            for (i, text) in lines.into_iter().enumerate() {
                labels.push(Label { text, pt: TEXT_PT, at: (PAD + c as u32 * (cell + PAD), title_h + i as u32 * line_h(TEXT_PT)), grey: 0 });
            }
        }
        for (r, row) in self.rows.iter().enumerate() {
            let y = top + r as u32 * row_h;
            if !row.label.is_empty() {
                labels.push(Label { text: wrap(&row.label, TEXT_PT, width - 2 * PAD, 1).remove(0), pt: TEXT_PT, at: (PAD, y + 1), grey: 60 });
            }
            for (c, tile) in row.tiles.iter().enumerate() {
                let scaled = imageops::resize(tile, cell, cell, imageops::FilterType::Nearest);
                imageops::replace(&mut sheet, &scaled, (PAD + c as u32 * (cell + PAD)) as i64, (y + self.row_label_h()) as i64);
            }
        }
        draw(&mut sheet, &labels)?;
        Ok(sheet)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        self.render()?.save(path).with_context(|| format!("cannot write {}", path.display()))
    }
}

/// Line height in pixels of text at `pt`.
fn line_h(pt: u32) -> u32 {
    pt + 5
}

fn text_width(text: &str, pt: u32) -> u32 {
    use plotters::style::IntoFont;
    (FONT, pt as f64).into_font().box_size(text).map(|(w, _)| w).unwrap_or(text.chars().count() as u32 * pt)
}

/// `text` broken at spaces into at most `max_lines` lines no wider than
/// `width` pixels; a line that still does not fit ends with an ellipsis.
pub fn wrap(text: &str, pt: u32, width: u32, max_lines: usize) -> Vec<String> {
    let mut lines: Vec<String> = vec![String::new()];
    for word in text.split(' ') {
        let full = lines.len() == max_lines;
        let last = lines.last_mut().expect("one line at least");
        let candidate = if last.is_empty() { word.to_owned() } else { format!("{last} {word}") };
        if last.is_empty() || text_width(&candidate, pt) <= width || full {
            *last = candidate;
        } else {
            lines.push(word.to_owned());
        }
    }
    for line in lines.iter_mut() {
        if text_width(line, pt) <= width {
            continue;
        }
        while line.chars().count() > 1 && text_width(&format!("{line}…"), pt) > width {
            line.pop();
        }
        line.push('…');
    }
    lines
}

fn draw(sheet: &mut RgbImage, labels: &[Label]) -> Result<()> {
    use plotters::prelude::*;
    let (w, h) = sheet.dimensions();
    let root = BitMapBackend::with_buffer(sheet.as_mut(), (w, h)).into_drawing_area();
    for l in labels {
        let colour = RGBColor(l.grey, l.grey, l.grey);
        root.draw(&Text::new(l.text.as_str(), (l.at.0 as i32, l.at.1 as i32), (FONT, l.pt as f64).into_font().color(&colour)))?;
    }
    root.present()?;
    Ok(())
}

/// A perceptual colour map for values in [0, 1] (black, purple, red,
/// orange, pale yellow: five stops of matplotlib's `inferno`, linearly
/// interpolated), for heat maps whose order reads the same in greyscale.
pub fn heat_colour(v: f64) -> Rgb<u8> {
    const STOPS: [[f64; 3]; 5] = [[0.0, 0.0, 4.0], [87.0, 16.0, 110.0], [188.0, 55.0, 84.0], [249.0, 142.0, 9.0], [252.0, 255.0, 164.0]];
    let x = v.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let t = x - i as f64;
    let c = |k: usize| (STOPS[i][k] * (1.0 - t) + STOPS[i + 1][k] * t).round() as u8;
    Rgb([c(0), c(1), c(2)])
}
