//! PNG figures without a plotting stack: an RGB [`Canvas`] with lines, boxes and a built-in
//! bitmap font, line charts of scores against latent size ([`chart`]), and image grids like the
//! paper's figures 2 and 3 ([`grid`]) with colour maps and colour bars ([`colormap`]).

use std::io::Write;
use std::path::Path;

use crate::{Error, Result};

pub mod chart;
pub mod colormap;
pub mod font;
pub mod grid;

/// An sRGB colour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rgb(pub u8, pub u8, pub u8);

impl Rgb {
    pub const WHITE: Rgb = Rgb(255, 255, 255);
    pub const BLACK: Rgb = Rgb(0, 0, 0);
    pub const GREY: Rgb = Rgb(128, 128, 128);
    pub const LIGHT_GREY: Rgb = Rgb(225, 225, 225);
}

/// Text orientation for [`Canvas::text`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Orientation {
    Horizontal,
    /// Reads bottom to top (a y-axis label).
    Vertical,
}

/// An RGB image being drawn; everything outside it is clipped.
#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    /// Row-major RGB bytes.
    pub rgb: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with `background`.
    pub fn new(width: usize, height: usize, background: Rgb) -> Self {
        let mut rgb = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            rgb.extend_from_slice(&[background.0, background.1, background.2]);
        }
        Canvas { width, height, rgb }
    }

    /// Sets one pixel; coordinates outside the canvas are ignored.
    #[inline]
    pub fn set(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.rgb[i] = c.0;
            self.rgb[i + 1] = c.1;
            self.rgb[i + 2] = c.2;
        }
    }

    /// The colour at a pixel, `None` outside.
    pub fn get(&self, x: usize, y: usize) -> Option<Rgb> {
        (x < self.width && y < self.height).then(|| {
            let i = (y * self.width + x) * 3;
            Rgb(self.rgb[i], self.rgb[i + 1], self.rgb[i + 2])
        })
    }

    /// A filled rectangle with its top-left corner at (x, y).
    pub fn fill_rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb) {
        for yy in y.max(0)..(y + h).min(self.height as i64) {
            for xx in x.max(0)..(x + w).min(self.width as i64) {
                self.set(xx, yy, c);
            }
        }
    }

    /// A one-pixel rectangle outline.
    pub fn stroke_rect(&mut self, x: i64, y: i64, w: i64, h: i64, c: Rgb) {
        self.fill_rect(x, y, w, 1, c);
        self.fill_rect(x, y + h - 1, w, 1, c);
        self.fill_rect(x, y, 1, h, c);
        self.fill_rect(x + w - 1, y, 1, h, c);
    }

    /// A line `thickness` pixels wide from (x0, y0) to (x1, y1), optionally dashed
    /// (`dash` pixels on, `dash` off).
    pub fn line(
        &mut self,
        (x0, y0): (f64, f64),
        (x1, y1): (f64, f64),
        thickness: f64,
        dash: Option<f64>,
        c: Rgb,
    ) {
        let (dx, dy) = (x1 - x0, y1 - y0);
        let length = (dx * dx + dy * dy).sqrt();
        let steps = (length * 2.0).ceil().max(1.0) as usize;
        let r = (thickness / 2.0).max(0.5);
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            if let Some(d) = dash {
                if ((t * length) / d) as u64 % 2 == 1 {
                    continue;
                }
            }
            self.dot(x0 + t * dx, y0 + t * dy, r, c);
        }
    }

    /// A filled disc of radius `r` centred at (x, y).
    pub fn dot(&mut self, x: f64, y: f64, r: f64, c: Rgb) {
        let (xa, xb) = ((x - r).floor() as i64, (x + r).ceil() as i64);
        let (ya, yb) = ((y - r).floor() as i64, (y + r).ceil() as i64);
        for yy in ya..=yb {
            for xx in xa..=xb {
                let (ex, ey) = (xx as f64 + 0.5 - x, yy as f64 + 0.5 - y);
                if ex * ex + ey * ey <= r * r + 0.25 {
                    self.set(xx, yy, c);
                }
            }
        }
    }

    /// A filled square marker of half-size `r` centred at (x, y).
    pub fn square(&mut self, x: f64, y: f64, r: f64, c: Rgb) {
        let side = (2.0 * r).round() as i64;
        self.fill_rect(
            (x - r).round() as i64,
            (y - r).round() as i64,
            side,
            side,
            c,
        );
    }

    /// Text in the built-in 5x7 font (8-row cells), each font pixel `scale` pixels square, with its top-left
    /// corner at (x, y) (for vertical text: the bottom-left corner of the rotated text box).
    pub fn text(
        &mut self,
        x: i64,
        y: i64,
        text: &str,
        scale: usize,
        orientation: Orientation,
        c: Rgb,
    ) {
        let s = scale.max(1) as i64;
        let advance = (font::GLYPH_WIDTH as i64 + 1) * s;
        for (i, ch) in text.chars().enumerate() {
            let rows = font::glyph(ch);
            for (gy, bits) in rows.iter().enumerate() {
                for gx in 0..font::GLYPH_WIDTH {
                    if bits & (1 << (font::GLYPH_WIDTH - 1 - gx)) == 0 {
                        continue;
                    }
                    let (px, py) = match orientation {
                        Orientation::Horizontal => {
                            (x + i as i64 * advance + gx as i64 * s, y + gy as i64 * s)
                        }
                        // Rotated 90 degrees counter-clockwise about (x, y).
                        Orientation::Vertical => (
                            x + gy as i64 * s,
                            y - i as i64 * advance - (gx as i64 + 1) * s,
                        ),
                    };
                    self.fill_rect(px, py, s, s, c);
                }
            }
        }
    }

    /// Text centred horizontally on `cx`, top at `y`.
    pub fn text_centred(&mut self, cx: i64, y: i64, text: &str, scale: usize, c: Rgb) {
        let w = text_extent(text, scale) as i64;
        self.text(cx - w / 2, y, text, scale, Orientation::Horizontal, c);
    }

    /// Copies `other` with its top-left corner at (x, y), clipped.
    pub fn blit(&mut self, x: i64, y: i64, other: &Canvas) {
        for oy in 0..other.height {
            for ox in 0..other.width {
                if let Some(c) = other.get(ox, oy) {
                    self.set(x + ox as i64, y + oy as i64, c);
                }
            }
        }
    }

    /// The canvas as PNG bytes (8-bit RGB).
    pub fn encode_png(&self) -> Result<Vec<u8>> {
        let mut bytes = Vec::new();
        {
            let mut encoder = png::Encoder::new(&mut bytes, self.width as u32, self.height as u32);
            encoder.set_color(png::ColorType::Rgb);
            encoder.set_depth(png::BitDepth::Eight);
            let mut writer = encoder
                .write_header()
                .map_err(|e| Error::usage(format!("png: {e}")))?;
            writer
                .write_image_data(&self.rgb)
                .map_err(|e| Error::usage(format!("png: {e}")))?;
        }
        Ok(bytes)
    }

    /// Writes the canvas as a PNG: to a temporary file beside `path`, renamed into place.
    pub fn write_png(&self, path: &Path) -> Result<()> {
        let bytes = self.encode_png()?;
        write_atomically(path, &bytes)
    }
}

/// Width in pixels of `text` in the built-in font at `scale`.
pub fn text_extent(text: &str, scale: usize) -> usize {
    font::text_width(text) * scale.max(1)
}

/// Writes `bytes` to a temporary file in `path`'s folder and renames it into place.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    let mut file = tempfile::NamedTempFile::new_in(dir).map_err(|e| Error::io(dir, e))?;
    file.write_all(bytes).map_err(|e| Error::io(path, e))?;
    // Temporary files are private (0600); a report or a plot is for reading like any file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        file.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))
            .map_err(|e| Error::io(path, e))?;
    }
    file.persist(path).map_err(|e| Error::io(path, e.error))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_clipped_and_encodes() {
        let mut c = Canvas::new(20, 10, Rgb::WHITE);
        c.fill_rect(-5, -5, 8, 8, Rgb::BLACK);
        assert_eq!(c.get(2, 2), Some(Rgb::BLACK));
        assert_eq!(c.get(3, 3), Some(Rgb::WHITE));
        c.text(0, 0, "Hi", 1, Orientation::Horizontal, Rgb(255, 0, 0));
        c.line((0.0, 9.0), (19.0, 9.0), 1.0, None, Rgb(0, 0, 255));
        assert_eq!(c.get(10, 9), Some(Rgb(0, 0, 255)));
        let png = c.encode_png().unwrap();
        let decoder = png::Decoder::new(std::io::Cursor::new(png));
        let reader = decoder.read_info().unwrap();
        assert_eq!((reader.info().width, reader.info().height), (20, 10));
    }

    #[test]
    fn vertical_text_runs_upwards() {
        let mut c = Canvas::new(10, 20, Rgb::WHITE);
        c.text(0, 19, "-", 1, Orientation::Vertical, Rgb::BLACK);
        // '-' is the middle row: rotated it becomes a vertical bar at x = 3, rows 14..19.
        assert_eq!(c.get(3, 16), Some(Rgb::BLACK));
        assert_eq!(c.get(1, 16), Some(Rgb::WHITE));
    }
}
