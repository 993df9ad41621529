//! Colour maps: viridis (sequential, for depth: dark = near, yellow = far) and a blue-white-red
//! diverging map (for signed errors: red = the method claims more free space than the truth).
//! Both interpolate linearly between published control colours (matplotlib's viridis at ten
//! stops, ColorBrewer RdBu at seven).

use super::Rgb;

/// Invalid pixels draw in this colour in every map.
pub const INVALID: Rgb = Rgb(40, 40, 40);

const VIRIDIS: [Rgb; 10] = [
    Rgb(0x44, 0x01, 0x54),
    Rgb(0x48, 0x28, 0x78),
    Rgb(0x3e, 0x49, 0x89),
    Rgb(0x31, 0x68, 0x8e),
    Rgb(0x26, 0x82, 0x8e),
    Rgb(0x1f, 0x9e, 0x89),
    Rgb(0x35, 0xb7, 0x79),
    Rgb(0x6e, 0xce, 0x58),
    Rgb(0xb5, 0xde, 0x2b),
    Rgb(0xfd, 0xe7, 0x25),
];

/// Blue (negative) through white to red (positive).
const BLUE_WHITE_RED: [Rgb; 7] = [
    Rgb(0x21, 0x66, 0xac),
    Rgb(0x67, 0xa9, 0xcf),
    Rgb(0xd1, 0xe5, 0xf0),
    Rgb(0xf7, 0xf7, 0xf7),
    Rgb(0xfd, 0xdb, 0xc7),
    Rgb(0xef, 0x8a, 0x62),
    Rgb(0xb2, 0x18, 0x2b),
];

fn interpolate(stops: &[Rgb], t: f32) -> Rgb {
    let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
    let x = t * (stops.len() - 1) as f32;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f32;
    let mix = |a: u8, b: u8| (a as f32 + (b as f32 - a as f32) * f).round() as u8;
    let (a, b) = (stops[i], stops[i + 1]);
    Rgb(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Viridis at `t` in [0, 1] (clamped).
pub fn viridis(t: f32) -> Rgb {
    interpolate(&VIRIDIS, t)
}

/// The diverging map at `t` in [-1, 1] (clamped): -1 blue, 0 white, +1 red.
pub fn diverging(t: f32) -> Rgb {
    interpolate(&BLUE_WHITE_RED, 0.5 + 0.5 * t)
}

/// How the values of an image panel become colours.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Scale {
    /// Metres 0..max on viridis; values <= 0 (invalid) draw as [`INVALID`].
    Depth { max_m: f32 },
    /// Signed metres -limit..+limit on the diverging map; NaN (not scored) draws as [`INVALID`].
    Error { limit_m: f32 },
}

impl Scale {
    /// The colour of one value.
    pub fn colour(&self, value: f32) -> Rgb {
        match *self {
            Scale::Depth { max_m } => {
                if value.is_nan() || value <= 0.0 {
                    INVALID
                } else {
                    viridis(value / max_m)
                }
            }
            Scale::Error { limit_m } => {
                if value.is_nan() {
                    INVALID
                } else {
                    diverging(value / limit_m)
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ends_and_middle() {
        assert_eq!(viridis(0.0), VIRIDIS[0]);
        assert_eq!(viridis(1.0), VIRIDIS[9]);
        assert_eq!(viridis(7.0), VIRIDIS[9]);
        assert_eq!(diverging(0.0), Rgb(0xf7, 0xf7, 0xf7));
        assert_eq!(diverging(-1.0), BLUE_WHITE_RED[0]);
        assert_eq!(Scale::Depth { max_m: 10.0 }.colour(0.0), INVALID);
        assert_eq!(Scale::Error { limit_m: 1.0 }.colour(5.0), BLUE_WHITE_RED[6]);
    }
}
