//! Contact sheets: a grid of (groups of) RGB frames with captions and highlight borders.

use std::path::Path;

use plotters::prelude::*;

use crate::font::{ensure_font, FAMILY};
use crate::output::{write_rgb_png, MAX_SIDE};
use crate::{PlotError, Rgb};

/// One RGB8 image, row-major, `rgb.len() == width * height * 3`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameImage {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Pixels, row-major RGB8.
    pub rgb: Vec<u8>,
}

/// One tile: one or several images side by side (e.g. the camera views of one
/// time step), caption lines below them and an optional coloured border.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Tile {
    /// Images, left to right (top-aligned).
    pub images: Vec<FrameImage>,
    /// Caption lines drawn below the images (cut to the tile width).
    pub caption: Vec<String>,
    /// Border colour, e.g. [`Rgb::RED`] inside an error segment, [`Rgb::ORANGE`] under intervention.
    pub highlight: Option<Rgb>,
}

/// A grid of tiles under a title.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ContactSheet {
    /// Title at the top.
    pub title: String,
    /// The tiles, row by row.
    pub tiles: Vec<Tile>,
    /// Tiles per row (at least 1).
    pub columns: usize,
    /// Integer nearest-neighbour scale factor; 0 picks one so that the tallest
    /// image is at least 128 px high (64x64 frames are scaled by 2), at most 4.
    pub scale: u32,
    /// What the highlight colours mean, drawn beside the title.
    pub highlight_legend: Vec<(Rgb, String)>,
}

impl ContactSheet {
    /// A sheet with automatic scale and no legend.
    pub fn new(title: impl Into<String>, columns: usize, tiles: Vec<Tile>) -> Self {
        ContactSheet {
            title: title.into(),
            tiles,
            columns,
            scale: 0,
            highlight_legend: Vec::new(),
        }
    }
}

const PAD: usize = 10;
const BORDER: usize = 4;
const GAP: usize = 2;
const LINE_H: usize = 17;
const TITLE_H: usize = 40;
const CAPTION_SIZE: f64 = 13.0;

fn invalid(path: &Path, reason: String) -> PlotError {
    PlotError::InvalidFigure {
        path: path.to_path_buf(),
        reason,
    }
}

fn validate(path: &Path, sheet: &ContactSheet) -> Result<(), PlotError> {
    if sheet.tiles.is_empty() {
        return Err(invalid(path, "the contact sheet has no tiles".into()));
    }
    if sheet.columns == 0 {
        return Err(invalid(path, "columns must be at least 1".into()));
    }
    for (t, tile) in sheet.tiles.iter().enumerate() {
        if tile.images.is_empty() {
            return Err(invalid(path, format!("tile {t} has no image")));
        }
        for (i, im) in tile.images.iter().enumerate() {
            if im.width == 0 || im.height == 0 || im.width > MAX_SIDE || im.height > MAX_SIDE {
                return Err(invalid(
                    path,
                    format!(
                        "tile {t} image {i}: size {}x{} is not usable",
                        im.width, im.height
                    ),
                ));
            }
            let need = im.width as usize * im.height as usize * 3;
            if im.rgb.len() != need {
                return Err(invalid(
                    path,
                    format!(
                        "tile {t} image {i}: {} bytes of RGB data, {}x{}x3 needs {need}",
                        im.rgb.len(),
                        im.width,
                        im.height
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// Draws a [`ContactSheet`] and writes it as a PNG at `path` (atomically).
///
/// Errors (naming `path`, and the tile and image where relevant) when there are
/// no tiles, a tile has no image, an image's buffer does not match its size,
/// the sheet would exceed 16384 pixels per side, or the file cannot be written.
pub fn contact_sheet_png(path: &Path, sheet: &ContactSheet) -> Result<(), PlotError> {
    ensure_font(path)?;
    validate(path, sheet)?;
    let max_h = sheet
        .tiles
        .iter()
        .flat_map(|t| t.images.iter())
        .map(|i| i.height)
        .max()
        .unwrap_or(1);
    let scale = if sheet.scale == 0 {
        128u32.div_ceil(max_h).clamp(1, 4)
    } else {
        sheet.scale.min(16)
    } as usize;
    let content_w = |t: &Tile| {
        t.images
            .iter()
            .map(|i| i.width as usize * scale)
            .sum::<usize>()
            + GAP * (t.images.len() - 1)
    };
    let content_h = |t: &Tile| {
        t.images
            .iter()
            .map(|i| i.height as usize * scale)
            .max()
            .unwrap_or(0)
    };
    let img_w = sheet.tiles.iter().map(content_w).max().unwrap_or(1);
    let img_h = sheet.tiles.iter().map(content_h).max().unwrap_or(1);
    let lines = sheet
        .tiles
        .iter()
        .map(|t| t.caption.len())
        .max()
        .unwrap_or(0);
    let cell_w = img_w + 2 * BORDER;
    let cell_h = img_h + 2 * BORDER + lines * LINE_H + if lines > 0 { 4 } else { 0 };
    let cols = sheet.columns.min(sheet.tiles.len());
    let rows = sheet.tiles.len().div_ceil(cols);
    let width = (PAD + cols * (cell_w + PAD)).max(360);
    let height = TITLE_H + rows * (cell_h + PAD) + PAD;
    if width > MAX_SIDE as usize || height > MAX_SIDE as usize {
        return Err(invalid(
            path,
            format!("the sheet would be {width}x{height} pixels, more than {MAX_SIDE} per side; use fewer tiles or columns"),
        ));
    }
    let mut buf = vec![255u8; width * height * 3];
    let put = |buf: &mut [u8], x: usize, y: usize, c: [u8; 3]| {
        let o = (y * width + x) * 3;
        buf[o..o + 3].copy_from_slice(&c);
    };
    let mut caption_at = Vec::new();
    for (k, tile) in sheet.tiles.iter().enumerate() {
        let cx = PAD + (k % cols) * (cell_w + PAD);
        let cy = TITLE_H + (k / cols) * (cell_h + PAD);
        let frame_w = content_w(tile) + 2 * BORDER;
        let frame_h = content_h(tile) + 2 * BORDER;
        if let Some(Rgb(r, g, b)) = tile.highlight {
            for y in cy..cy + frame_h {
                for x in cx..cx + frame_w {
                    put(&mut buf, x, y, [r, g, b]);
                }
            }
        } else {
            // a hairline frame so tiles stay apart
            for y in cy..cy + frame_h {
                for x in cx..cx + frame_w {
                    if x == cx || y == cy || x + 1 == cx + frame_w || y + 1 == cy + frame_h {
                        put(&mut buf, x, y, [200, 200, 200]);
                    }
                }
            }
        }
        let mut x0 = cx + BORDER;
        for im in &tile.images {
            let (w, h) = (im.width as usize, im.height as usize);
            for y in 0..h * scale {
                for x in 0..w * scale {
                    let s = ((y / scale) * w + x / scale) * 3;
                    put(
                        &mut buf,
                        x0 + x,
                        cy + BORDER + y,
                        [im.rgb[s], im.rgb[s + 1], im.rgb[s + 2]],
                    );
                }
            }
            x0 += w * scale + GAP;
        }
        caption_at.push((cx, cy + frame_h + 2, cell_w));
    }

    {
        let dims = (width as u32, height as u32);
        let root = BitMapBackend::with_buffer(&mut buf, dims).into_drawing_area();
        let e = |err: DrawingAreaErrorKind<_>| PlotError::Draw {
            path: path.to_path_buf(),
            message: err.to_string(),
        };
        let title_style = TextStyle::from((FAMILY, 20).into_font()).color(&BLACK);
        root.draw(&Text::new(
            sheet.title.clone(),
            (PAD as i32, 10),
            title_style.clone(),
        ))
        .map_err(e)?;
        let (tw, _) = root
            .estimate_text_size(&sheet.title, &title_style)
            .map_err(e)?;
        let mut lx = PAD as i32 + tw as i32 + 24;
        for (c, label) in &sheet.highlight_legend {
            let color: RGBColor = (*c).into();
            root.draw(&Rectangle::new([(lx, 14), (lx + 14, 28)], color.filled()))
                .map_err(e)?;
            let st = TextStyle::from((FAMILY, 14).into_font()).color(&BLACK);
            root.draw(&Text::new(label.clone(), (lx + 18, 14), st.clone()))
                .map_err(e)?;
            let (w, _) = root.estimate_text_size(label, &st).map_err(e)?;
            lx += 18 + w as i32 + 16;
        }
        let cap_style = TextStyle::from((FAMILY, CAPTION_SIZE).into_font()).color(&BLACK);
        for (tile, &(x, y, w)) in sheet.tiles.iter().zip(&caption_at) {
            for (l, line) in tile.caption.iter().enumerate() {
                let text = fit_text(&root, line, &cap_style, w as u32).map_err(e)?;
                root.draw(&Text::new(
                    text,
                    (x as i32, (y + l * LINE_H) as i32),
                    cap_style.clone(),
                ))
                .map_err(e)?;
            }
        }
        root.present().map_err(e)?;
    }
    write_rgb_png(path, width as u32, height as u32, &buf)
}

/// Cuts `text` (adding "…") until it fits `max_w` pixels.
fn fit_text<DB: DrawingBackend>(
    root: &DrawingArea<DB, plotters::coord::Shift>,
    text: &str,
    style: &TextStyle<'_>,
    max_w: u32,
) -> Result<String, DrawingAreaErrorKind<DB::ErrorType>> {
    let (w, _) = root.estimate_text_size(text, style)?;
    if w <= max_w {
        return Ok(text.to_string());
    }
    let mut chars: Vec<char> = text.chars().collect();
    while !chars.is_empty() {
        chars.pop();
        let s: String = chars.iter().collect::<String>() + "…";
        if root.estimate_text_size(&s, style)?.0 <= max_w {
            return Ok(s);
        }
    }
    Ok(String::new())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_captions_are_cut_to_fit() {
        ensure_font(Path::new("t.png")).unwrap();
        let mut buf = vec![255u8; 300 * 50 * 3];
        let root = BitMapBackend::with_buffer(&mut buf, (300, 50)).into_drawing_area();
        let style = TextStyle::from((FAMILY, CAPTION_SIZE).into_font());
        assert_eq!(fit_text(&root, "short", &style, 200).unwrap(), "short");
        let long = "a caption far too long for a narrow tile of 128 pixels";
        let cut = fit_text(&root, long, &style, 128).unwrap();
        assert!(cut.ends_with('…') && cut.len() < long.len(), "{cut}");
        assert!(root.estimate_text_size(&cut, &style).unwrap().0 <= 128);
    }
}
