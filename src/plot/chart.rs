//! Line charts of a score against latent size, one line per method: axes, ticks, grid, legend,
//! title and axis labels, in the built-in font.

use super::{text_extent, Canvas, Orientation, Rgb};

/// Line colours, in series order (Tableau 10).
pub const PALETTE: [Rgb; 8] = [
    Rgb(0x1f, 0x77, 0xb4),
    Rgb(0xff, 0x7f, 0x0e),
    Rgb(0x2c, 0xa0, 0x2c),
    Rgb(0xd6, 0x27, 0x28),
    Rgb(0x94, 0x67, 0xbd),
    Rgb(0x8c, 0x56, 0x4b),
    Rgb(0xe3, 0x77, 0xc2),
    Rgb(0x7f, 0x7f, 0x7f),
];

/// One line: a method's values at each latent size. Non-finite y values are left out.
#[derive(Debug, Clone)]
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    /// Drawn dashed (e.g. the paper's reported values next to measured ones).
    pub dashed: bool,
    /// The line's colour; `None` takes the next of [`PALETTE`] by position.
    pub colour: Option<Rgb>,
}

/// How tick labels on the y axis read.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum YFormat {
    Plain,
    /// Values are shares: labels read as percentages.
    Percent,
}

/// A line chart; [`LineChart::render`] draws it.
#[derive(Debug, Clone)]
pub struct LineChart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Log2 x axis with a tick at every x any series has (latent sizes 32, 64, ...).
    pub log2_x: bool,
    pub y_format: YFormat,
    pub width: usize,
    pub height: usize,
}

const TEXT: usize = 2;
const GLYPH_H: i64 = 8 * TEXT as i64;

impl LineChart {
    /// A chart of `width` x `height` pixels with a log2 x axis and no series yet.
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        LineChart {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            log2_x: true,
            y_format: YFormat::Plain,
            width: 900,
            height: 540,
        }
    }

    /// Draws the chart.
    pub fn render(&self) -> Canvas {
        let mut c = Canvas::new(self.width, self.height, Rgb::WHITE);
        let points: Vec<(f64, f64)> = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().copied())
            .filter(|(x, y)| x.is_finite() && y.is_finite() && (!self.log2_x || *x > 0.0))
            .collect();

        // Axis ranges.
        let fx = |x: f64| if self.log2_x { x.log2() } else { x };
        let (mut x_min, mut x_max) = points
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
                (a.min(fx(p.0)), b.max(fx(p.0)))
            });
        if !x_min.is_finite() {
            (x_min, x_max) = (0.0, 1.0);
        }
        if x_max - x_min < 1e-9 {
            x_min -= 0.5;
            x_max += 0.5;
        }
        let pad = 0.06 * (x_max - x_min);
        let (x_lo, x_hi) = (x_min - pad, x_max + pad);
        let y_data_max = points.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
        let y_data_min = points.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
        let (y_lo, y_hi, y_step) = nice_range(
            if y_data_min.is_finite() {
                y_data_min.min(0.0)
            } else {
                0.0
            },
            if y_data_max.is_finite() {
                y_data_max
            } else {
                1.0
            },
        );

        // Plot area: room for tick labels and the axis label on the left, the legend on the right.
        let y_tick_labels: Vec<(f64, String)> = ticks(y_lo, y_hi, y_step)
            .map(|v| (v, self.format_y(v, y_step)))
            .collect();
        let widest_y = y_tick_labels
            .iter()
            .map(|(_, t)| text_extent(t, TEXT))
            .max()
            .unwrap_or(0) as i64;
        let legend_w = self
            .series
            .iter()
            .map(|s| text_extent(&s.name, TEXT))
            .max()
            .unwrap_or(0) as i64
            + 50;
        let left = 16 + GLYPH_H + 12 + widest_y + 10;
        let right = self.width as i64 - legend_w - 24;
        let top = 16 + GLYPH_H + 18;
        let bottom = self.height as i64 - (GLYPH_H * 2 + 36);
        let (pw, ph) = ((right - left).max(10) as f64, (bottom - top).max(10) as f64);
        let px = |x: f64| left as f64 + (fx(x) - x_lo) / (x_hi - x_lo) * pw;
        let py = |y: f64| bottom as f64 - (y - y_lo) / (y_hi - y_lo) * ph;

        // Grid and y ticks.
        for (v, label) in &y_tick_labels {
            let y = py(*v).round() as i64;
            c.fill_rect(left, y, right - left, 1, Rgb::LIGHT_GREY);
            c.fill_rect(left - 6, y, 6, 1, Rgb::BLACK);
            let w = text_extent(label, TEXT) as i64;
            c.text(
                left - 10 - w,
                y - GLYPH_H / 2,
                label,
                TEXT,
                Orientation::Horizontal,
                Rgb::BLACK,
            );
        }
        // X ticks: every data x on a log2 axis, else nice steps.
        let mut x_ticks: Vec<f64> = if self.log2_x {
            let mut xs: Vec<f64> = points.iter().map(|p| p.0).collect();
            xs.sort_by(|a, b| a.total_cmp(b));
            xs.dedup();
            xs
        } else {
            let (lo, hi, step) = nice_range(x_lo, x_hi);
            ticks(lo, hi, step)
                .filter(|x| *x >= x_lo && *x <= x_hi)
                .collect()
        };
        x_ticks.retain(|x| x.is_finite());
        for x in &x_ticks {
            let xp = px(*x).round() as i64;
            c.fill_rect(xp, top, 1, bottom - top, Rgb::LIGHT_GREY);
            c.fill_rect(xp, bottom, 1, 6, Rgb::BLACK);
            c.text_centred(xp, bottom + 10, &format_number(*x, 1.0), TEXT, Rgb::BLACK);
        }
        // Axes.
        c.fill_rect(left, top, 1, bottom - top + 1, Rgb::BLACK);
        c.fill_rect(left, bottom, right - left + 1, 1, Rgb::BLACK);

        // Series.
        for (i, s) in self.series.iter().enumerate() {
            let colour = s.colour.unwrap_or(PALETTE[i % PALETTE.len()]);
            let mut pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .copied()
                .filter(|(x, y)| x.is_finite() && y.is_finite() && (!self.log2_x || *x > 0.0))
                .collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            let dash = s.dashed.then_some(7.0);
            for w in pts.windows(2) {
                c.line(
                    (px(w[0].0), py(w[0].1)),
                    (px(w[1].0), py(w[1].1)),
                    2.5,
                    dash,
                    colour,
                );
            }
            for (x, y) in &pts {
                if s.dashed {
                    c.square(px(*x), py(*y), 4.0, colour);
                } else {
                    c.dot(px(*x), py(*y), 4.5, colour);
                }
            }
        }

        // Legend, right of the plot.
        let lx = right + 16;
        let mut ly = top + 4;
        for (i, s) in self.series.iter().enumerate() {
            let colour = s.colour.unwrap_or(PALETTE[i % PALETTE.len()]);
            let mid = (ly + GLYPH_H / 2) as f64;
            c.line(
                (lx as f64, mid),
                ((lx + 30) as f64, mid),
                2.5,
                s.dashed.then_some(5.0),
                colour,
            );
            if s.dashed {
                c.square((lx + 15) as f64, mid, 4.0, colour);
            } else {
                c.dot((lx + 15) as f64, mid, 4.5, colour);
            }
            c.text(
                lx + 38,
                ly,
                &s.name,
                TEXT,
                Orientation::Horizontal,
                Rgb::BLACK,
            );
            ly += GLYPH_H + 12;
        }

        // Title and axis labels.
        // The title centred on the canvas, smaller if it would not fit.
        let title_scale = if text_extent(&self.title, TEXT) + 20 <= self.width {
            TEXT
        } else {
            1
        };
        c.text_centred(
            self.width as i64 / 2,
            16,
            &self.title,
            title_scale,
            Rgb::BLACK,
        );
        c.text_centred(
            (left + right) / 2,
            bottom + 10 + GLYPH_H + 14,
            &self.x_label,
            TEXT,
            Rgb::BLACK,
        );
        let label_w = text_extent(&self.y_label, TEXT) as i64;
        c.text(
            16,
            (top + bottom) / 2 + label_w / 2,
            &self.y_label,
            TEXT,
            Orientation::Vertical,
            Rgb::BLACK,
        );
        c
    }

    fn format_y(&self, v: f64, step: f64) -> String {
        match self.y_format {
            YFormat::Plain => format_number(v, step),
            YFormat::Percent => format!("{}%", format_number(v * 100.0, step * 100.0)),
        }
    }
}

/// An axis range from below `lo` to above `hi` in about five steps of 1, 2 or 5 x 10^k.
pub fn nice_range(lo: f64, hi: f64) -> (f64, f64, f64) {
    let span = if hi - lo > 0.0 {
        hi - lo
    } else {
        hi.abs().max(1.0)
    };
    let raw = span / 5.0;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 2.5, 5.0, 10.0]
        .iter()
        .map(|m| m * magnitude)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * magnitude);
    let lo = (lo / step).floor() * step;
    let mut hi_n = (hi / step).ceil() * step;
    if hi_n <= lo {
        hi_n = lo + step;
    }
    (lo, hi_n, step)
}

fn ticks(lo: f64, hi: f64, step: f64) -> impl Iterator<Item = f64> {
    let n = ((hi - lo) / step).round().clamp(0.0, 1000.0) as usize;
    (0..=n).map(move |i| lo + i as f64 * step)
}

/// A number with as many decimals as `step` needs.
pub fn format_number(v: f64, step: f64) -> String {
    // The fewest decimals that write every multiple of `step` exactly.
    let decimals = if step > 0.0 && step.is_finite() {
        (0..=6usize)
            .find(|d| {
                let scaled = step * 10f64.powi(*d as i32);
                (scaled - scaled.round()).abs() <= 1e-6 * scaled.max(1.0)
            })
            .unwrap_or(6)
    } else {
        0
    };
    let v = if v.abs() < step.abs() * 1e-9 { 0.0 } else { v };
    format!("{v:.decimals$}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nice_ranges_and_labels() {
        assert_eq!(nice_range(0.0, 4828.5), (0.0, 5000.0, 1000.0));
        let (lo, hi, step) = nice_range(0.0, 0.17);
        assert_eq!((lo, step), (0.0, 0.05));
        assert!((hi - 0.2).abs() < 1e-12);
        assert_eq!(format_number(0.25, 0.05), "0.25");
        assert_eq!(format_number(2500.0, 500.0), "2500");
        assert_eq!(format_number(0.5, 0.25), "0.50");
        assert_eq!(format_number(7.5, 2.5), "7.5");
    }

    #[test]
    fn renders_lines_of_the_series_colour() {
        let mut chart = LineChart::new("MSE", "latent size", "MSE");
        chart.series.push(Series {
            name: "dce".into(),
            points: vec![(32.0, 800.0), (64.0, 500.0), (256.0, 400.0)],
            dashed: false,
            colour: None,
        });
        chart.series.push(Series {
            name: "fft".into(),
            points: vec![(32.0, f64::NAN), (64.0, 1600.0)],
            dashed: true,
            colour: None,
        });
        let c = chart.render();
        assert_eq!((c.width, c.height), (900, 540));
        let blue = c.rgb.chunks(3).filter(|p| p == &[0x1f, 0x77, 0xb4]).count();
        let orange = c.rgb.chunks(3).filter(|p| p == &[0xff, 0x7f, 0x0e]).count();
        assert!(blue > 200, "{blue}");
        assert!(orange > 20, "{orange}");
    }
}
