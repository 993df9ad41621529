//! Procedural clutter: trees with several levels of thin branches, window frames, boxes and
//! shelves with cavities, thin poles and fences, walls with openings, boulders; and a short
//! camera path through it that the clutter keeps clear of.

use std::f32::consts::{FRAC_PI_2, PI, TAU};

use parry3d::math::{Real, Rotation, Vector};

use super::rng::SplitMix64;
use super::scene::{CameraPose, Primitive, Scene};

/// Frames rendered along one camera path through one scene.
pub const FRAMES_PER_SCENE: u64 = 8;
/// How far the camera moves between frames.
const STEP_M: Real = 0.25;
/// No solid comes nearer than this to any camera position of the path: just over the paper's
/// robot radius (0.2 m), so that some views are near misses with pixels under min range.
pub(super) const CLEARANCE_M: Real = 0.25;
/// Objects are placed out to this distance from the start of the path.
const SCENE_RADIUS_M: Real = 22.0;

/// A scene and the camera poses of its frames.
#[derive(Debug, Clone)]
pub struct Episode {
    pub scene: Scene,
    pub poses: Vec<CameraPose>,
}

/// Builds the episode that `rng` describes: first the camera path, then clutter around it.
pub fn episode(rng: &mut SplitMix64) -> Episode {
    let poses = camera_path(rng, &PathStyle::OUTDOOR);
    let positions: Vec<Vector> = poses.iter().map(|p| p.position).collect();
    let start = positions[0];
    let heading = yaw_of(&poses[0]);

    // Clutter from sparse (open space, mostly ground and sky) to dense.
    let clutter = if rng.chance(0.15) {
        rng.range(0.1, 0.35)
    } else {
        rng.range(0.4, 1.0)
    };
    let count = |rng: &mut SplitMix64, max: f32| -> u32 {
        let mean = clutter * max;
        (mean * rng.range(0.6, 1.4)).round() as u32
    };

    let mut placer = Placer::new(&positions);
    let kinds: [(Kind, f32); 7] = [
        (Kind::Tree, 9.0),
        (Kind::Pole, 10.0),
        (Kind::Frame, 4.0),
        (Kind::Box, 4.0),
        (Kind::Wall, 2.5),
        (Kind::Boulder, 5.0),
        (Kind::Fence, 1.5),
    ];
    for (kind, max) in kinds {
        for _ in 0..count(rng, max) {
            placer.place(rng, kind, start, heading, None);
        }
    }
    // Most paths start with something close in view: the views the collision images matter for.
    if rng.chance(0.7) {
        for _ in 0..rng.int(1, 3) {
            let kind = [
                Kind::Tree,
                Kind::Pole,
                Kind::Frame,
                Kind::Box,
                Kind::Boulder,
            ][rng.int(0, 4) as usize];
            let distance = rng.range(0.5, 2.2);
            placer.place(rng, kind, start, heading, Some(distance));
        }
    }
    Episode {
        scene: Scene::new(placer.primitives, true),
        poses,
    }
}

pub(super) fn yaw_of(pose: &CameraPose) -> Real {
    let f = pose.rotation * Vector::Z;
    f.y.atan2(f.x)
}

/// How a family's camera path moves: the yard's (and the outdoor families') is
/// [`PathStyle::OUTDOOR`].
#[derive(Debug, Clone, Copy)]
pub(super) struct PathStyle {
    /// Start height range, metres.
    pub height_m: (Real, Real),
    /// Largest turn per frame, radians.
    pub yaw_rate: Real,
    /// Largest climb per frame, metres.
    pub climb_m: Real,
    /// The path never goes below / above these heights.
    pub floor_m: Real,
    pub ceiling_m: Real,
}

impl PathStyle {
    pub const OUTDOOR: PathStyle = PathStyle {
        height_m: (0.4, 2.6),
        yaw_rate: 0.09,
        climb_m: 0.05,
        floor_m: 0.3,
        ceiling_m: Real::INFINITY,
    };
}

/// A short, smooth path: a start height, a gentle turn, pitch and roll that vary per frame.
pub(super) fn camera_path(rng: &mut SplitMix64, style: &PathStyle) -> Vec<CameraPose> {
    let mut position = Vector::new(0.0, 0.0, rng.range(style.height_m.0, style.height_m.1));
    let mut yaw = rng.range(0.0, TAU);
    let yaw_rate = rng.range(-style.yaw_rate, style.yaw_rate);
    let climb = rng.range(-style.climb_m, style.climb_m);
    // Mostly level, some looking down at the ground, some up into the sky.
    let base_pitch = match rng.int(0, 9) {
        0 | 1 => rng.range(-0.45, -0.2),
        2 => rng.range(0.15, 0.35),
        _ => rng.range(-0.15, 0.12),
    };
    let mut poses = Vec::with_capacity(FRAMES_PER_SCENE as usize);
    for _ in 0..FRAMES_PER_SCENE {
        let pitch = base_pitch + rng.range(-0.05, 0.05);
        let roll = rng.range(-0.08, 0.08);
        poses.push(CameraPose::looking(position, yaw, pitch, roll));
        position += Vector::new(yaw.cos(), yaw.sin(), 0.0) * STEP_M + Vector::new(0.0, 0.0, climb);
        position.z = position.z.max(style.floor_m).min(style.ceiling_m);
        yaw += yaw_rate;
    }
    poses
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    Tree,
    Pole,
    Frame,
    Box,
    Wall,
    Boulder,
    Fence,
}

pub(super) struct Placer<'a> {
    positions: &'a [Vector],
    pub primitives: Vec<Primitive>,
}

impl<'a> Placer<'a> {
    pub fn new(positions: &'a [Vector]) -> Self {
        Placer {
            positions,
            primitives: Vec::new(),
        }
    }

    /// Whether every part keeps [`CLEARANCE_M`] from every camera position of the path.
    pub fn is_clear(&self, parts: &[Primitive]) -> bool {
        parts.iter().all(|p| {
            self.positions
                .iter()
                .all(|c| p.distance_to(*c) >= CLEARANCE_M)
        })
    }

    /// Adds an object's parts when all of them keep clear of the path; whether it did.
    pub fn add_if_clear(&mut self, parts: Vec<Primitive>) -> bool {
        let clear = self.is_clear(&parts);
        if clear {
            self.primitives.extend(parts);
        }
        clear
    }

    /// Adds the parts that keep clear of the path (a wall piece too near is left out).
    pub fn add_clear(&mut self, parts: Vec<Primitive>) {
        for p in parts {
            if self.is_clear(std::slice::from_ref(&p)) {
                self.primitives.push(p);
            }
        }
    }

    /// Places one object of `kind` near the path start, mostly within the view; at
    /// `distance` straight ahead when given. Tries a few spots, then gives up (the path must
    /// stay clear).
    fn place(
        &mut self,
        rng: &mut SplitMix64,
        kind: Kind,
        start: Vector,
        heading: Real,
        distance: Option<Real>,
    ) {
        self.place_with(
            rng,
            start,
            heading,
            distance,
            SCENE_RADIUS_M,
            |rng, at, out| build(rng, kind, at, heading, out),
        );
    }

    /// Places one object that `build` makes at a ground point: near the path start, mostly in
    /// view, within `radius_m`; at `distance` straight ahead when given. Tries a few spots, then
    /// gives up (the path must stay clear).
    pub fn place_with(
        &mut self,
        rng: &mut SplitMix64,
        start: Vector,
        heading: Real,
        distance: Option<Real>,
        radius_m: Real,
        mut build: impl FnMut(&mut SplitMix64, Vector, &mut Vec<Primitive>),
    ) {
        for _ in 0..4 {
            let (r, bearing) = match distance {
                Some(d) => (d, heading + rng.range(-0.35, 0.35)),
                None => {
                    // Denser near the camera; 80% inside a +-60 deg wedge ahead.
                    let r = 0.8 + (radius_m - 0.8) * rng.unit().powf(1.4);
                    let spread = if rng.chance(0.8) { PI / 3.0 } else { PI };
                    (r, heading + rng.range(-spread, spread))
                }
            };
            let at = Vector::new(
                start.x + r * bearing.cos(),
                start.y + r * bearing.sin(),
                0.0,
            );
            let mut parts = Vec::new();
            build(rng, at, &mut parts);
            if self.is_clear(&parts) {
                self.primitives.extend(parts);
                return;
            }
        }
    }
}

fn build(rng: &mut SplitMix64, kind: Kind, at: Vector, heading: Real, out: &mut Vec<Primitive>) {
    match kind {
        Kind::Tree => tree(rng, at, out),
        Kind::Pole => pole(rng, at, out),
        Kind::Frame => frame(rng, at, out),
        Kind::Box => open_box(rng, at, out),
        Kind::Wall => wall(rng, at, heading, out),
        Kind::Boulder => boulder(rng, at, out),
        Kind::Fence => fence(rng, at, out),
    }
}

/// A unit vector at angle `tilt` from `axis`, turned by `spin` around it.
pub(super) fn tilted(axis: Vector, tilt: Real, spin: Real) -> Vector {
    let helper = if axis.z.abs() < 0.9 {
        Vector::Z
    } else {
        Vector::X
    };
    let side = axis.cross(helper).normalize();
    let side2 = axis.cross(side);
    let off = side * spin.cos() + side2 * spin.sin();
    (axis * tilt.cos() + off * tilt.sin()).normalize()
}

/// A trunk, then three levels of ever thinner branches (2-4 children each), some leaning.
pub(super) fn tree(rng: &mut SplitMix64, at: Vector, out: &mut Vec<Primitive>) {
    let height = rng.range(2.5, 8.0);
    let trunk_len = height * rng.range(0.35, 0.55);
    let trunk_r = rng.range(0.05, 0.22);
    let lean = tilted(Vector::Z, rng.range(0.0, 0.15), rng.range(0.0, TAU));
    let top = at + lean * trunk_len;
    out.push(Primitive::capsule(at, top, trunk_r));
    branch(rng, top, lean, height - trunk_len, trunk_r * 0.7, 1, out);
}

pub(super) fn branch(
    rng: &mut SplitMix64,
    from: Vector,
    parent: Vector,
    length: Real,
    radius: Real,
    level: u32,
    out: &mut Vec<Primitive>,
) {
    const LEVELS: u32 = 3;
    let children = rng.int(2, 4);
    let spin0 = rng.range(0.0, TAU);
    for i in 0..children {
        let spin = spin0 + TAU * i as Real / children as Real + rng.range(-0.4, 0.4);
        let dir = tilted(parent, rng.range(0.35, 1.0), spin);
        let len = length * rng.range(0.45, 0.75);
        // Side branches start along the last part of the parent, not only at its tip.
        let back = rng.range(0.0, 0.25);
        let start = if level > 1 {
            from - parent * (length * back)
        } else {
            from
        };
        let mut end = start + dir * len;
        end.z = end.z.max(0.05);
        let r = (radius * rng.range(0.5, 0.7)).max(0.008);
        out.push(Primitive::capsule(start, end, r));
        if level < LEVELS {
            branch(
                rng,
                end,
                (end - start).normalize_or(dir),
                len,
                r,
                level + 1,
                out,
            );
        }
    }
}

/// A thin pole, upright or leaning, sometimes with a cross bar.
pub(super) fn pole(rng: &mut SplitMix64, at: Vector, out: &mut Vec<Primitive>) {
    let height = rng.range(1.2, 5.0);
    let r = rng.range(0.012, 0.06);
    let dir = tilted(
        Vector::Z,
        if rng.chance(0.25) {
            rng.range(0.1, 0.5)
        } else {
            0.0
        },
        rng.range(0.0, TAU),
    );
    let top = at + dir * height;
    out.push(Primitive::capsule(at, top, r));
    if rng.chance(0.3) {
        let h = rng.range(0.5, 0.95) * height;
        let mid = at + dir * h;
        let yaw = rng.range(0.0, TAU);
        let arm = Vector::new(yaw.cos(), yaw.sin(), 0.0) * rng.range(0.3, 1.2);
        out.push(Primitive::capsule(mid - arm, mid + arm, r * 0.7));
    }
}

/// A rectangular window frame of four bars, standing or raised, sometimes with a mullion.
pub(super) fn frame(rng: &mut SplitMix64, at: Vector, out: &mut Vec<Primitive>) {
    let w = rng.range(0.8, 3.0);
    let h = rng.range(0.8, 2.8);
    let t = rng.range(0.03, 0.12);
    let depth = rng.range(0.03, 0.15);
    let lift = if rng.chance(0.5) {
        rng.range(0.2, 1.5)
    } else {
        0.0
    };
    let rot = Rotation::from_rotation_z(rng.range(0.0, PI))
        * Rotation::from_rotation_x(rng.range(-0.15, 0.15));
    let c = at + Vector::new(0.0, 0.0, lift + h / 2.0);
    let bar = |local: Vector, half: Vector| Primitive::cuboid(c + rot * local, half, rot);
    // Local frame: x along the width, y through the frame, z up.
    out.push(bar(
        Vector::new(0.0, 0.0, h / 2.0 - t / 2.0),
        Vector::new(w / 2.0, depth / 2.0, t / 2.0),
    ));
    out.push(bar(
        Vector::new(0.0, 0.0, -h / 2.0 + t / 2.0),
        Vector::new(w / 2.0, depth / 2.0, t / 2.0),
    ));
    out.push(bar(
        Vector::new(w / 2.0 - t / 2.0, 0.0, 0.0),
        Vector::new(t / 2.0, depth / 2.0, h / 2.0),
    ));
    out.push(bar(
        Vector::new(-w / 2.0 + t / 2.0, 0.0, 0.0),
        Vector::new(t / 2.0, depth / 2.0, h / 2.0),
    ));
    if rng.chance(0.35) {
        out.push(bar(
            Vector::ZERO,
            Vector::new(t / 3.0, depth / 2.0, h / 2.0),
        ));
    }
    if lift > 0.0 {
        // Legs down to the ground.
        for s in [-1.0, 1.0] {
            let leg = c + rot * Vector::new(s * (w / 2.0 - t / 2.0), 0.0, -h / 2.0);
            out.push(Primitive::capsule(
                Vector::new(leg.x, leg.y, 0.0),
                leg,
                t / 2.0,
            ));
        }
    }
}

/// A box of five plates open on one side (a crate or a shelf with a board inside), on the ground or raised.
pub(super) fn open_box(rng: &mut SplitMix64, at: Vector, out: &mut Vec<Primitive>) {
    let half = Vector::new(
        rng.range(0.25, 1.0),
        rng.range(0.25, 1.0),
        rng.range(0.25, 1.0),
    );
    let t = rng.range(0.015, 0.05);
    let lift = if rng.chance(0.3) {
        rng.range(0.3, 1.2)
    } else {
        0.0
    };
    let rot = Rotation::from_rotation_z(rng.range(0.0, TAU));
    let c = at + Vector::new(0.0, 0.0, lift + half.z);
    let open = rng.int(0, 4); // 0..=3: a side, 4: the top.
    let plate = |local: Vector, h: Vector| Primitive::cuboid(c + rot * local, h, rot);
    let faces = [
        (
            Vector::new(half.x - t, 0.0, 0.0),
            Vector::new(t, half.y, half.z),
        ),
        (
            Vector::new(-half.x + t, 0.0, 0.0),
            Vector::new(t, half.y, half.z),
        ),
        (
            Vector::new(0.0, half.y - t, 0.0),
            Vector::new(half.x, t, half.z),
        ),
        (
            Vector::new(0.0, -half.y + t, 0.0),
            Vector::new(half.x, t, half.z),
        ),
        (
            Vector::new(0.0, 0.0, half.z - t),
            Vector::new(half.x, half.y, t),
        ),
        (
            Vector::new(0.0, 0.0, -half.z + t),
            Vector::new(half.x, half.y, t),
        ),
    ];
    for (i, (local, h)) in faces.iter().enumerate() {
        if i as u32 != open {
            out.push(plate(*local, *h));
        }
    }
    if open < 4 && rng.chance(0.5) {
        // A shelf board inside the cavity.
        out.push(plate(
            Vector::new(0.0, 0.0, rng.range(-0.4, 0.4) * half.z),
            Vector::new(half.x - 2.0 * t, half.y - 2.0 * t, t),
        ));
    }
    if lift > 0.0 {
        for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
            let corner = c + rot * Vector::new(sx * (half.x - t), sy * (half.y - t), -half.z);
            out.push(Primitive::capsule(
                Vector::new(corner.x, corner.y, 0.0),
                corner,
                t,
            ));
        }
    }
}

/// A wall 3-12 m long, facing the camera more or less, sometimes with a door or window opening.
pub(super) fn wall(rng: &mut SplitMix64, at: Vector, heading: Real, out: &mut Vec<Primitive>) {
    let len = rng.range(3.0, 12.0);
    let h = rng.range(1.5, 4.0);
    let t = rng.range(0.08, 0.3);
    let yaw = heading + FRAC_PI_2 + rng.range(-0.8, 0.8);
    let rot = Rotation::from_rotation_z(yaw);
    let along = rot * Vector::X;
    let piece = |x0: Real, x1: Real, z0: Real, z1: Real| {
        let c = at + along * ((x0 + x1) / 2.0) + Vector::new(0.0, 0.0, (z0 + z1) / 2.0);
        Primitive::cuboid(
            c,
            Vector::new((x1 - x0) / 2.0, t / 2.0, (z1 - z0) / 2.0),
            rot,
        )
    };
    if rng.chance(0.5) {
        let ow = rng.range(0.8, 1.8).min(len * 0.5);
        let ox = rng.range(-len / 2.0 + 0.5, len / 2.0 - 0.5 - ow);
        let (oz0, oz1) = if rng.chance(0.5) {
            (0.0, (h - 0.3).min(2.2))
        } else {
            (0.8, (h - 0.3).max(1.2))
        };
        out.push(piece(-len / 2.0, ox, 0.0, h));
        out.push(piece(ox + ow, len / 2.0, 0.0, h));
        out.push(piece(ox, ox + ow, oz1, h));
        if oz0 > 0.0 {
            out.push(piece(ox, ox + ow, 0.0, oz0));
        }
    } else {
        out.push(piece(-len / 2.0, len / 2.0, 0.0, h));
    }
}

/// A ball or a tumbled block lying on the ground.
pub(super) fn boulder(rng: &mut SplitMix64, at: Vector, out: &mut Vec<Primitive>) {
    let r = rng.range(0.15, 0.8);
    if rng.chance(0.5) {
        out.push(Primitive::ball(
            at + Vector::new(0.0, 0.0, r * rng.range(0.5, 1.0)),
            r,
        ));
    } else {
        let rot = Rotation::from_rotation_z(rng.range(0.0, TAU))
            * Rotation::from_rotation_x(rng.range(0.0, 0.6));
        let half = Vector::new(r, r * rng.range(0.5, 1.0), r * rng.range(0.4, 1.0));
        out.push(Primitive::cuboid(
            at + Vector::new(0.0, 0.0, half.z * 0.8),
            half,
            rot,
        ));
    }
}

/// Posts joined by thin rails or wires.
pub(super) fn fence(rng: &mut SplitMix64, at: Vector, out: &mut Vec<Primitive>) {
    let posts = rng.int(2, 5);
    let gap = rng.range(1.0, 2.5);
    let yaw = rng.range(0.0, PI);
    let along = Vector::new(yaw.cos(), yaw.sin(), 0.0);
    let h = rng.range(0.8, 1.8);
    let post_r = rng.range(0.02, 0.06);
    let rails = rng.int(1, 3);
    let rail_r = rng.range(0.005, 0.03);
    for i in 0..posts {
        let p = at + along * (gap * i as Real);
        out.push(Primitive::capsule(p, p + Vector::new(0.0, 0.0, h), post_r));
    }
    let end = at + along * (gap * (posts - 1) as Real);
    for k in 0..rails {
        let z = h * (k + 1) as Real / (rails + 1) as Real;
        out.push(Primitive::capsule(
            at + Vector::new(0.0, 0.0, z),
            end + Vector::new(0.0, 0.0, z),
            rail_r,
        ));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn path_stays_clear_of_clutter() {
        for i in 0..20 {
            let mut rng = SplitMix64::new(1000 + i);
            let ep = episode(&mut rng);
            assert_eq!(ep.poses.len(), FRAMES_PER_SCENE as usize);
            assert!(
                ep.scene.primitives().len() > 5,
                "episode {i}: {}",
                ep.scene.primitives().len()
            );
            for p in &ep.poses {
                assert!(ep.scene.clearance(p.position) >= CLEARANCE_M - 1e-4);
                assert!(p.position.z >= 0.3);
            }
        }
    }
}
