//! Pinhole camera model. Pixel (u, v) sits at integer coordinates; its ray is
//! ((u - cx) / fx, (v - cy) / fy, 1); depth is the distance along the optical axis.

use nalgebra::Vector3;

/// Pinhole intrinsics in pixels, for an image of `width` x `height`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

impl Intrinsics {
    /// The camera of the paper: 480x270, fx = fy = 252.91646, cx = 240, cy = 135.
    pub fn paper() -> Self {
        Intrinsics {
            width: 480,
            height: 270,
            fx: 252.91646,
            fy: 252.91646,
            cx: 240.0,
            cy: 135.0,
        }
    }

    /// Square pixels, principal point at the image centre (w/2, h/2), horizontal field of view in degrees.
    pub fn from_hfov(width: u32, height: u32, hfov_deg: f64) -> Self {
        let f = (width as f64 / 2.0) / (hfov_deg.to_radians() / 2.0).tan();
        Intrinsics {
            width,
            height,
            fx: f,
            fy: f,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
        }
    }

    /// Horizontal field of view in degrees.
    pub fn hfov_deg(&self) -> f64 {
        2.0 * ((self.width as f64 / 2.0) / self.fx).atan().to_degrees()
    }

    /// The ray through pixel (u, v) with unit z: depth t gives the point t * ray.
    #[inline]
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        Vector3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Range (Euclidean distance) of the point at `depth_m` along pixel (u, v).
    #[inline]
    pub fn range_of_depth(&self, u: f64, v: f64, depth_m: f64) -> f64 {
        depth_m * self.ray(u, v).norm()
    }

    /// The same camera for an image resized to `width` x `height` (nearest-neighbour
    /// sampling keeps the pixel-centre convention: u' = u * width' / width).
    pub fn scaled_to(&self, width: u32, height: u32) -> Self {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Intrinsics {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
        }
    }

    /// Parses `fx,fy,cx,cy` (the `--intrinsics` option) for an image of the given size.
    pub fn parse_fx_fy_cx_cy(text: &str, width: u32, height: u32) -> crate::Result<Self> {
        let v: Vec<f64> = text
            .split(',')
            .map(|s| s.trim().parse::<f64>())
            .collect::<Result<_, _>>()
            .map_err(|_| {
                crate::Error::usage(format!(
                    "--intrinsics {text:?}: expected four numbers fx,fy,cx,cy"
                ))
            })?;
        if v.len() != 4 || v[0] <= 0.0 || v[1] <= 0.0 || v.iter().any(|x| !x.is_finite()) {
            return Err(crate::Error::usage(format!(
                "--intrinsics {text:?}: expected four finite numbers fx,fy,cx,cy with fx, fy > 0"
            )));
        }
        Ok(Intrinsics {
            width,
            height,
            fx: v[0],
            fy: v[1],
            cx: v[2],
            cy: v[3],
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_camera_has_87_degree_fov() {
        let c = Intrinsics::paper();
        assert!((c.hfov_deg() - 87.0).abs() < 0.01, "{}", c.hfov_deg());
        let h = Intrinsics::from_hfov(480, 270, 87.0);
        assert!((h.fx - c.fx).abs() < 0.01);
    }

    #[test]
    fn parse_rejects_bad_text() {
        assert!(Intrinsics::parse_fx_fy_cx_cy("1,2,3", 4, 4).is_err());
        assert!(Intrinsics::parse_fx_fy_cx_cy("a,2,3,4", 4, 4).is_err());
        let c = Intrinsics::parse_fx_fy_cx_cy("100, 101, 50, 40", 100, 80).unwrap();
        assert_eq!((c.fx, c.fy, c.cx, c.cy), (100.0, 101.0, 50.0, 40.0));
    }
}
