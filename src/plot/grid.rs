//! Image grids like the paper's figures 2 and 3: rows of panels (depth, truth, each method's
//! reconstruction, signed error maps), each with a title, and colour bars for the depth and error
//! scales underneath.

use super::colormap::{self, Scale};
use super::{text_extent, Canvas, Orientation, Rgb};

/// One image of a grid: row-major values and how they map to colours.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub width: usize,
    pub height: usize,
    pub values: Vec<f32>,
    pub scale: Scale,
}

/// Rows of panels (a `None` leaves its cell blank); see [`ImageGrid::render`].
#[derive(Debug, Clone)]
pub struct ImageGrid {
    pub title: String,
    pub rows: Vec<Vec<Option<Panel>>>,
    /// Every panel is drawn this many pixels wide (nearest-neighbour resampled).
    pub panel_width: usize,
    /// The depth colour bar's range, 0..max metres.
    pub depth_max_m: f32,
    /// The error colour bar's range, -limit..+limit metres; no error bar when `None`.
    pub error_limit_m: Option<f32>,
}

const GAP: i64 = 12;

impl ImageGrid {
    /// Draws the grid.
    pub fn render(&self) -> Canvas {
        let columns = self.rows.iter().map(|r| r.len()).max().unwrap_or(0).max(1);
        let pw = self.panel_width.max(16);
        // Panel height from the first panel's aspect ratio (all panels share a camera).
        let ph = self
            .rows
            .iter()
            .flatten()
            .flatten()
            .next()
            .map(|p| ((pw * p.height.max(1)) as f64 / p.width.max(1) as f64).round() as usize)
            .unwrap_or(pw / 2)
            .max(8);
        let title_scale = 2;
        let label_scale = if pw >= 200 { 2 } else { 1 };
        let label_h = 8 * label_scale as i64;
        let row_h = label_h + 6 + ph as i64 + GAP;
        let bars_h = 80;
        let width = GAP + columns as i64 * (pw as i64 + GAP);
        let width = width.max(2 * 340 + 3 * GAP);
        let top = 16 + 14 + 16;
        let height = top + self.rows.len() as i64 * row_h + bars_h;
        let mut c = Canvas::new(width as usize, height as usize, Rgb::WHITE);
        c.text_centred(width / 2, 16, &self.title, title_scale, Rgb::BLACK);

        for (r, row) in self.rows.iter().enumerate() {
            let y0 = top + r as i64 * row_h;
            for (k, panel) in row.iter().enumerate() {
                let Some(panel) = panel else { continue };
                let x0 = GAP + k as i64 * (pw as i64 + GAP);
                let title = fit(&panel.title, pw, label_scale);
                c.text(
                    x0,
                    y0,
                    &title,
                    label_scale,
                    Orientation::Horizontal,
                    Rgb::BLACK,
                );
                let image = draw_panel(panel, pw, ph);
                c.blit(x0, y0 + label_h + 6, &image);
            }
        }

        // Colour bars.
        let y = top + self.rows.len() as i64 * row_h + 8;
        let bar_w = 320;
        let max = self.depth_max_m;
        colour_bar(
            &mut c,
            GAP,
            y,
            bar_w,
            "depth (m), grey = invalid",
            (0.0, max),
            colormap::viridis,
        );
        if let Some(limit) = self.error_limit_m {
            colour_bar(
                &mut c,
                GAP + bar_w + 40,
                y,
                bar_w,
                "error (m), red = claims more free space",
                (-limit, limit),
                |t| colormap::diverging(2.0 * t - 1.0),
            );
        }
        c
    }
}

/// A panel resampled (nearest neighbour) to `w` x `h`, framed.
fn draw_panel(panel: &Panel, w: usize, h: usize) -> Canvas {
    let mut c = Canvas::new(w, h, colormap::INVALID);
    if panel.width == 0 || panel.height == 0 || panel.values.len() != panel.width * panel.height {
        return c;
    }
    for y in 0..h {
        let sy = (y * panel.height / h).min(panel.height - 1);
        for x in 0..w {
            let sx = (x * panel.width / w).min(panel.width - 1);
            c.set(
                x as i64,
                y as i64,
                panel.scale.colour(panel.values[sy * panel.width + sx]),
            );
        }
    }
    c.stroke_rect(0, 0, w as i64, h as i64, Rgb::GREY);
    c
}

fn colour_bar(
    c: &mut Canvas,
    x: i64,
    y: i64,
    w: i64,
    label: &str,
    (lo, hi): (f32, f32),
    colour: impl Fn(f32) -> Rgb,
) {
    let h = 16;
    for i in 0..w {
        let t = i as f32 / (w - 1).max(1) as f32;
        c.fill_rect(x + i, y, 1, h, colour(t));
    }
    c.stroke_rect(x, y, w, h, Rgb::GREY);
    for k in 0..=4 {
        let t = k as f32 / 4.0;
        let xp = x + ((w - 1) as f32 * t).round() as i64;
        c.fill_rect(xp, y + h, 1, 5, Rgb::BLACK);
        let v = lo + (hi - lo) * t;
        let text = super::chart::format_number(v as f64, ((hi - lo) / 4.0) as f64);
        c.text_centred(xp, y + h + 8, &text, 1, Rgb::BLACK);
    }
    c.text(x, y + h + 22, label, 1, Orientation::Horizontal, Rgb::BLACK);
}

/// `text` cut with ".." to fit `width` pixels at `scale`.
fn fit(text: &str, width: usize, scale: usize) -> String {
    if text_extent(text, scale) <= width {
        return text.to_string();
    }
    let mut out: String = String::new();
    for ch in text.chars() {
        if text_extent(&format!("{out}{ch}.."), scale) > width {
            break;
        }
        out.push(ch);
    }
    out + ".."
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lays_out_rows_and_colours_panels() {
        let depth = Panel {
            title: "depth".into(),
            width: 4,
            height: 2,
            values: vec![0.0, 2.5, 5.0, 10.0, 1.0, 1.0, 1.0, 1.0],
            scale: Scale::Depth { max_m: 10.0 },
        };
        let error = Panel {
            title: "error".into(),
            scale: Scale::Error { limit_m: 1.0 },
            values: vec![1.0; 8],
            ..depth.clone()
        };
        let grid = ImageGrid {
            title: "frame 0".into(),
            rows: vec![vec![Some(depth), None, Some(error)]],
            panel_width: 120,
            depth_max_m: 10.0,
            error_limit_m: Some(1.0),
        };
        let c = grid.render();
        assert!(c.width >= 3 * 120);
        // The error panel is all +1 m: the diverging map's red end.
        let x = (GAP + 2 * (120 + GAP) + 60) as usize;
        let y = (16 + 14 + 16 + 8 + 6 + 30) as usize;
        assert_eq!(c.get(x, y), Some(colormap::diverging(1.0)));
        assert_eq!(fit("a long title indeed", 60, 1), "a long t..");
        assert_eq!(fit("short", 60, 1), "short");
    }
}
