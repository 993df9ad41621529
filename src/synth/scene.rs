//! A scene of parry3d primitives over a ground plane, and a depth camera that ray casts it.
//!
//! World frame: z up, ground at z = 0. Camera (optical) frame as REP 103 / REFERENCE.md section 1:
//! x right, y down, z forward. A ray's direction is `R * ((u - cx) / fx, (v - cy) / fy, 1)`, so
//! its time of impact is directly the depth along the optical axis.

use parry3d::bounding_volume::Aabb;
use parry3d::math::{Pose, Real, Rotation, Vector};
use parry3d::partitioning::{Bvh, BvhBuildStrategy};
use parry3d::query::{PointQuery, Ray, RayCast};
use parry3d::shape::{Ball, Capsule, Cuboid, HalfSpace};
use rayon::prelude::*;

use crate::{DepthImage, Intrinsics};

/// One solid of a scene, in world coordinates.
#[derive(Debug, Clone)]
pub enum Primitive {
    /// Branches, trunks, poles, bars: a segment swept by a sphere (parry's exact ray cast).
    Capsule(Capsule),
    /// Boards, bars, plates, walls: a box at a pose.
    Cuboid { shape: Cuboid, pose: Pose },
    /// Boulders.
    Ball { shape: Ball, center: Vector },
}

impl Primitive {
    /// A capsule from `a` to `b` of radius `radius_m`.
    pub fn capsule(a: Vector, b: Vector, radius_m: Real) -> Self {
        Primitive::Capsule(Capsule::new(a, b, radius_m))
    }

    /// A box of the given half extents centred at `center`, turned by `rotation`.
    pub fn cuboid(center: Vector, half_extents_m: Vector, rotation: Rotation) -> Self {
        Primitive::Cuboid {
            shape: Cuboid::new(half_extents_m),
            pose: Pose::from_parts(center, rotation),
        }
    }

    pub fn ball(center: Vector, radius_m: Real) -> Self {
        Primitive::Ball {
            shape: Ball::new(radius_m),
            center,
        }
    }

    pub fn aabb(&self) -> Aabb {
        match self {
            Primitive::Capsule(c) => c.local_aabb(),
            Primitive::Cuboid { shape, pose } => shape.aabb(pose),
            Primitive::Ball { shape, center } => shape.aabb(&Pose::from_translation(*center)),
        }
    }

    /// Time of impact of `ray` (solid: a ray starting inside hits at 0), if under `max_toi`.
    #[inline]
    pub fn cast(&self, ray: &Ray, max_toi: Real) -> Option<Real> {
        match self {
            Primitive::Capsule(c) => c.cast_local_ray(ray, max_toi, true),
            Primitive::Cuboid { shape, pose } => shape.cast_ray(pose, ray, max_toi, true),
            Primitive::Ball { shape, center } => {
                shape.cast_local_ray(&Ray::new(ray.origin - *center, ray.dir), max_toi, true)
            }
        }
    }

    /// Distance from `point` to the solid (0 inside).
    pub fn distance_to(&self, point: Vector) -> Real {
        match self {
            Primitive::Capsule(c) => c.distance_to_local_point(point, true),
            Primitive::Cuboid { shape, pose } => shape.distance_to_point(pose, point, true),
            Primitive::Ball { shape, center } => {
                shape.distance_to_local_point(point - *center, true)
            }
        }
    }
}

/// Primitives in a bounding volume hierarchy, plus an optional ground plane z = 0.
#[derive(Debug, Clone)]
pub struct Scene {
    primitives: Vec<Primitive>,
    bvh: Bvh,
    ground: Option<HalfSpace>,
}

impl Scene {
    pub fn new(primitives: Vec<Primitive>, ground: bool) -> Self {
        let aabbs: Vec<Aabb> = primitives.iter().map(Primitive::aabb).collect();
        let bvh = Bvh::from_leaves(BvhBuildStrategy::Binned, &aabbs);
        Scene {
            primitives,
            bvh,
            ground: ground.then(|| HalfSpace::new(Vector::Z)),
        }
    }

    pub fn primitives(&self) -> &[Primitive] {
        &self.primitives
    }

    pub fn has_ground(&self) -> bool {
        self.ground.is_some()
    }

    /// The nearest time of impact of `ray` under `max_toi`.
    #[inline]
    pub fn cast(&self, ray: &Ray, max_toi: Real) -> Option<Real> {
        // The ground first: its hit bounds the search through the hierarchy, which prunes
        // everything behind it (most of the lower half of a view).
        let ground = self
            .ground
            .as_ref()
            .and_then(|g| g.cast_local_ray(ray, max_toi, false));
        let bound = ground.unwrap_or(max_toi);
        let hit = if self.primitives.is_empty() {
            None
        } else {
            self.bvh
                .cast_ray(ray, bound, |leaf, best| {
                    self.primitives
                        .get(leaf as usize)
                        .and_then(|p| p.cast(ray, best))
                })
                .map(|(_, toi)| toi)
        };
        match (hit, ground) {
            (Some(h), Some(g)) => Some(h.min(g)),
            (h, g) => h.or(g),
        }
    }

    /// The distance from `point` to the nearest primitive (the ground not counted).
    pub fn clearance(&self, point: Vector) -> Real {
        self.primitives
            .iter()
            .map(|p| p.distance_to(point))
            .fold(Real::INFINITY, Real::min)
    }
}

/// Where a camera is: `rotation` turns optical-frame vectors (x right, y down, z forward) into
/// world vectors; `position` is the optical centre in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraPose {
    pub position: Vector,
    pub rotation: Rotation,
}

impl CameraPose {
    /// A camera at `position` looking along heading `yaw` (radians from world +x towards +y),
    /// `pitch` up (radians) and `roll` (radians, clockwise as seen from behind).
    pub fn looking(position: Vector, yaw: Real, pitch: Real, roll: Real) -> Self {
        // The optical frame of a level camera looking along world +x: x right = -y,
        // y down = -z, z forward = +x.
        let level = Rotation::from_mat3(&parry3d::math::Matrix::from_cols(
            -Vector::Y,
            -Vector::Z,
            Vector::X,
        ));
        // Roll about the optical axis, then pitch up (about world -y for a camera along +x), then yaw.
        let rotation = Rotation::from_rotation_z(yaw)
            * Rotation::from_rotation_y(-pitch)
            * level
            * Rotation::from_rotation_z(roll);
        CameraPose {
            position,
            rotation: rotation.normalize(),
        }
    }

    /// The world direction of pixel (u, v)'s ray, scaled so that its optical-axis component is 1.
    #[inline]
    pub fn ray_direction(&self, intrinsics: &Intrinsics, u: f64, v: f64) -> Vector {
        let x = ((u - intrinsics.cx) / intrinsics.fx) as Real;
        let y = ((v - intrinsics.cy) / intrinsics.fy) as Real;
        self.rotation * Vector::new(x, y, 1.0)
    }
}

/// Renders the depth (metres along the optical axis) of every pixel; `f32::INFINITY` where the
/// ray meets nothing nearer than `far_m`. Rows are rendered in parallel; each pixel depends only
/// on the scene, the pose and its coordinates, so the result does not depend on the thread count.
pub fn render(
    scene: &Scene,
    pose: &CameraPose,
    intrinsics: &Intrinsics,
    far_m: Real,
) -> DepthImage {
    let (w, h) = (intrinsics.width as usize, intrinsics.height as usize);
    let mut depth_m = vec![f32::INFINITY; w * h];
    if w == 0 {
        return DepthImage {
            width: intrinsics.width,
            height: intrinsics.height,
            depth_m,
        };
    }
    depth_m.par_chunks_mut(w).enumerate().for_each(|(v, row)| {
        for (u, out) in row.iter_mut().enumerate() {
            let dir = pose.ray_direction(intrinsics, u as f64, v as f64);
            let ray = Ray::new(pose.position, dir);
            if let Some(t) = scene.cast(&ray, far_m) {
                *out = t;
            }
        }
    });
    DepthImage {
        width: intrinsics.width,
        height: intrinsics.height,
        depth_m,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn level_camera_axes() {
        let pose = CameraPose::looking(Vector::ZERO, 0.0, 0.0, 0.0);
        let fwd = pose.rotation * Vector::Z;
        let right = pose.rotation * Vector::X;
        let down = pose.rotation * Vector::Y;
        assert!((fwd - Vector::X).length() < 1e-6, "{fwd:?}");
        assert!((right + Vector::Y).length() < 1e-6, "{right:?}");
        assert!((down + Vector::Z).length() < 1e-6, "{down:?}");
        let up = CameraPose::looking(Vector::ZERO, std::f32::consts::FRAC_PI_2, 0.3, 0.0);
        let fwd = up.rotation * Vector::Z;
        assert!(fwd.z > 0.29 && fwd.y > 0.9, "pitch up along +y: {fwd:?}");
    }

    #[test]
    fn box_in_front_gives_its_distance() {
        // A 2 m box whose near face is 3 m ahead of a level camera at height 1.
        let scene = Scene::new(
            vec![Primitive::cuboid(
                Vector::new(4.0, 0.0, 1.0),
                Vector::splat(1.0),
                Rotation::IDENTITY,
            )],
            true,
        );
        // Even sizes: pixel (5, 4) is the principal point (cx = w / 2).
        let k = Intrinsics::from_hfov(10, 8, 60.0);
        let pose = CameraPose::looking(Vector::new(0.0, 0.0, 1.0), 0.0, 0.0, 0.0);
        let img = render(&scene, &pose, &k, 100.0);
        let centre = img.get(5, 4);
        assert!((centre - 3.0).abs() < 1e-5, "{centre}");
        // A capsule hides the box where it passes in front.
        let scene2 = Scene::new(
            vec![
                Primitive::cuboid(
                    Vector::new(4.0, 0.0, 1.0),
                    Vector::splat(1.0),
                    Rotation::IDENTITY,
                ),
                Primitive::capsule(Vector::new(1.5, 0.0, 0.0), Vector::new(1.5, 0.0, 3.0), 0.1),
            ],
            false,
        );
        let img2 = render(&scene2, &pose, &k, 100.0);
        assert!((img2.get(5, 4) - 1.4).abs() < 1e-4, "{}", img2.get(5, 4));
        // Without a ground, the top row above the box sees nothing.
        assert_eq!(img2.get(0, 0), f32::INFINITY);
    }
}
