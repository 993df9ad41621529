//! Named scene families: each is one generator of its own, built around its camera path, so that
//! a family says what kind of place a robot flies through (not a mix of knobs).
//!
//! - `yard`: the original cluttered yard (trees, frames, open boxes, poles, walls, boulders, fences);
//! - `forest`: dense trees with thin branches, undergrowth, fallen logs;
//! - `indoor`: corridors and rooms with doorways, a ceiling, furniture and columns;
//! - `urban`: a street between facades with gaps and balconies, parked cars, lamps, signs,
//!   bollards, street trees and overhead wires;
//! - `wires`: power-line poles and sagging wires, chain-link mesh fences, guy wires, netting;
//! - `warehouse`: aisles between pallet racks (thin uprights, beams, loads), a high ceiling.
//!   **Held out**: no training mix draws it ([`FamilySet::TRAINING`]); it makes the shift
//!   benchmark (docs/synth.md).
//! - `scaffold`: a building site: scaffolding along an unfinished concrete frame, shoring props
//!   under its slabs, starter bars, material stacks, mesh site fences. **Held out** too, for
//!   validation (`dce train --validation`): a second unseen family to pick checkpoints on, so
//!   that the shift benchmark stays out of every choice.

use std::f32::consts::{FRAC_PI_2, PI, TAU};

use parry3d::math::{Real, Rotation, Vector};

use super::generate::{self, camera_path, yaw_of, Episode, PathStyle, Placer};
use super::rng::SplitMix64;
use super::scene::{Primitive, Scene};

/// A kind of place, with its own generator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum SceneFamily {
    Yard,
    Forest,
    Indoor,
    Urban,
    Wires,
    Warehouse,
    Scaffold,
}

impl SceneFamily {
    pub const ALL: [SceneFamily; 7] = [
        SceneFamily::Yard,
        SceneFamily::Forest,
        SceneFamily::Indoor,
        SceneFamily::Urban,
        SceneFamily::Wires,
        SceneFamily::Warehouse,
        SceneFamily::Scaffold,
    ];

    pub fn name(self) -> &'static str {
        match self {
            SceneFamily::Yard => "yard",
            SceneFamily::Forest => "forest",
            SceneFamily::Indoor => "indoor",
            SceneFamily::Urban => "urban",
            SceneFamily::Wires => "wires",
            SceneFamily::Warehouse => "warehouse",
            SceneFamily::Scaffold => "scaffold",
        }
    }

    pub fn parse(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|f| f.name() == name)
    }

    fn bit(self) -> u8 {
        1 << (self as u8)
    }

    /// Builds the episode `rng` describes for this family.
    pub fn episode(self, rng: &mut SplitMix64) -> Episode {
        match self {
            SceneFamily::Yard => generate::episode(rng),
            SceneFamily::Forest => forest(rng),
            SceneFamily::Indoor => indoor(rng),
            SceneFamily::Urban => urban(rng),
            SceneFamily::Wires => wires(rng),
            SceneFamily::Warehouse => warehouse(rng),
            SceneFamily::Scaffold => scaffold(rng),
        }
    }
}

/// A non-empty set of families; an episode draws one of them, uniformly.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct FamilySet(u8);

impl FamilySet {
    /// What `dce train --synth` draws from by default: every family but the held-out ones
    /// (warehouse for the shift benchmark, scaffold for validation).
    pub const TRAINING: FamilySet = FamilySet(0b001_1111);
    pub const ALL: FamilySet = FamilySet(0b111_1111);

    pub fn single(f: SceneFamily) -> Self {
        FamilySet(f.bit())
    }

    /// `yard`, `forest,indoor`, `training` (all but the held-out ones) or `all`.
    pub fn parse(text: &str) -> Result<Self, String> {
        match text {
            "training" => return Ok(Self::TRAINING),
            "all" => return Ok(Self::ALL),
            _ => {}
        }
        let mut bits = 0u8;
        for name in text.split(',').map(str::trim) {
            let f = SceneFamily::parse(name).ok_or_else(|| {
                format!(
                    "unknown scene family {name:?}: expected {}, training or all (comma-separated)",
                    Self::ALL.names().join(", ")
                )
            })?;
            bits |= f.bit();
        }
        Ok(FamilySet(bits))
    }

    pub fn contains(self, f: SceneFamily) -> bool {
        self.0 & f.bit() != 0
    }

    pub fn families(self) -> Vec<SceneFamily> {
        SceneFamily::ALL
            .into_iter()
            .filter(|f| self.contains(*f))
            .collect()
    }

    pub fn names(self) -> Vec<&'static str> {
        self.families().into_iter().map(SceneFamily::name).collect()
    }

    /// The family that `draw` (a uniform 64-bit word) picks.
    pub fn pick(self, draw: u64) -> SceneFamily {
        let fs = self.families();
        fs[super::rng::index_below(draw, fs.len())]
    }
}

impl std::fmt::Display for FamilySet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.names().join(","))
    }
}

/// A horizontal frame at the path start: x along the start heading, y to its left, z up.
#[derive(Clone, Copy)]
struct Local {
    origin: Vector,
    yaw: Real,
}

impl Local {
    fn of(ep_start: Vector, yaw: Real) -> Self {
        Local {
            origin: Vector::new(ep_start.x, ep_start.y, 0.0),
            yaw,
        }
    }

    fn at(&self, x: Real, y: Real, z: Real) -> Vector {
        let (s, c) = self.yaw.sin_cos();
        self.origin + Vector::new(c * x - s * y, s * x + c * y, z)
    }

    fn rot(&self, extra_yaw: Real) -> Rotation {
        Rotation::from_rotation_z(self.yaw + extra_yaw)
    }

    /// A box given in local coordinates (centre, half extents along local x, y, z), turned by
    /// `extra_yaw` about its centre.
    fn cuboid(
        &self,
        c: (Real, Real, Real),
        half: (Real, Real, Real),
        extra_yaw: Real,
    ) -> Primitive {
        Primitive::cuboid(
            self.at(c.0, c.1, c.2),
            Vector::new(half.0, half.1, half.2),
            self.rot(extra_yaw),
        )
    }

    fn capsule(&self, a: (Real, Real, Real), b: (Real, Real, Real), r: Real) -> Primitive {
        Primitive::capsule(self.at(a.0, a.1, a.2), self.at(b.0, b.1, b.2), r)
    }
}

/// The start of a path and its frame.
fn start_of(poses: &[super::CameraPose]) -> (Vector, Real, Local) {
    let start = poses[0].position;
    let heading = yaw_of(&poses[0]);
    (start, heading, Local::of(start, heading))
}

/// One to three objects that `build` makes 0.5-2.2 m straight ahead, with probability `p`: the
/// near misses the collision images matter most for.
fn near_ahead(
    rng: &mut SplitMix64,
    placer: &mut Placer,
    start: Vector,
    heading: Real,
    p: f32,
    mut build: impl FnMut(&mut SplitMix64, Vector, &mut Vec<Primitive>),
) {
    if rng.chance(p) {
        for _ in 0..rng.int(1, 3) {
            let d = rng.range(0.5, 2.2);
            placer.place_with(rng, start, heading, Some(d), 3.0, &mut build);
        }
    }
}

/// A mean count scaled by the scene's density, jittered.
fn count(rng: &mut SplitMix64, density: Real, max: Real) -> u32 {
    (density * max * rng.range(0.6, 1.4)).round() as u32
}

/// Density from sparse to dense, skewed dense.
fn density(rng: &mut SplitMix64) -> Real {
    if rng.chance(0.15) {
        rng.range(0.15, 0.4)
    } else {
        rng.range(0.45, 1.0)
    }
}

fn forest(rng: &mut SplitMix64) -> Episode {
    let poses = camera_path(
        rng,
        &PathStyle {
            height_m: (0.4, 3.0),
            ..PathStyle::OUTDOOR
        },
    );
    let positions: Vec<Vector> = poses.iter().map(|p| p.position).collect();
    let (start, heading, _) = start_of(&poses);
    let d = density(rng);
    let mut placer = Placer::new(&positions);
    for _ in 0..count(rng, d, 60.0) {
        placer.place_with(rng, start, heading, None, 16.0, generate::tree);
    }
    for _ in 0..count(rng, d, 25.0) {
        placer.place_with(rng, start, heading, None, 10.0, bush);
    }
    for _ in 0..count(rng, d, 5.0) {
        placer.place_with(rng, start, heading, None, 12.0, fallen_log);
    }
    for _ in 0..count(rng, d, 4.0) {
        placer.place_with(rng, start, heading, None, 12.0, generate::boulder);
    }
    near_ahead(rng, &mut placer, start, heading, 0.75, |rng, at, out| {
        if rng.chance(0.6) {
            generate::tree(rng, at, out)
        } else {
            bush(rng, at, out)
        }
    });
    Episode {
        scene: Scene::new(placer.primitives, true),
        poses,
    }
}

/// Undergrowth: a cluster of short thin stems fanning out from one point.
fn bush(rng: &mut SplitMix64, at: Vector, out: &mut Vec<Primitive>) {
    let stems = rng.int(5, 12);
    let height = rng.range(0.3, 1.4);
    for _ in 0..stems {
        let dir = generate::tilted(Vector::Z, rng.range(0.2, 0.9), rng.range(0.0, TAU));
        let len = height * rng.range(0.6, 1.1);
        out.push(Primitive::capsule(
            at,
            at + dir * len,
            rng.range(0.004, 0.02),
        ));
    }
}

/// A trunk lying on the ground, sometimes propped up at one end.
fn fallen_log(rng: &mut SplitMix64, at: Vector, out: &mut Vec<Primitive>) {
    let r = rng.range(0.08, 0.3);
    let len = rng.range(2.0, 6.0);
    let yaw = rng.range(0.0, TAU);
    let along = Vector::new(yaw.cos(), yaw.sin(), 0.0);
    let lift = if rng.chance(0.3) {
        rng.range(0.3, 1.0)
    } else {
        0.0
    };
    out.push(Primitive::capsule(
        at + Vector::new(0.0, 0.0, r),
        at + along * len + Vector::new(0.0, 0.0, r + lift),
        r,
    ));
}

/// Corridors and rooms around the path: walls with doorways, a ceiling, furniture.
fn indoor(rng: &mut SplitMix64) -> Episode {
    let ceiling = rng.range(2.4, 3.6);
    let poses = camera_path(
        rng,
        &PathStyle {
            height_m: (0.5, (ceiling - 0.6).min(1.9)),
            yaw_rate: 0.025,
            climb_m: 0.02,
            floor_m: 0.3,
            ceiling_m: ceiling - 0.35,
        },
    );
    let positions: Vec<Vector> = poses.iter().map(|p| p.position).collect();
    let (start, heading, l) = start_of(&poses);
    let mut placer = Placer::new(&positions);
    let t = rng.range(0.08, 0.25);
    // The ceiling: one slab over everything.
    placer.add_clear(vec![l.cuboid(
        (5.0, 0.0, ceiling + 0.05),
        (40.0, 40.0, 0.05),
        0.0,
    )]);
    let corridor = rng.chance(0.5);
    let (half_w, length) = if corridor {
        (rng.range(0.9, 1.6), rng.range(6.0, 25.0))
    } else {
        (rng.range(2.0, 5.0), rng.range(4.0, 10.0))
    };
    let back = -rng.range(0.6, 2.0);
    // Side walls with doorways (gaps, a lintel over each), and rooms glimpsed behind them.
    for side in [-1.0, 1.0] {
        let y = side * (half_w + t / 2.0);
        let mut x = back;
        while x < length {
            let seg = rng.range(1.5, 5.0).min(length - x);
            placer.add_clear(vec![l.cuboid(
                (x + seg / 2.0, y, ceiling / 2.0),
                (seg / 2.0, t / 2.0, ceiling / 2.0),
                0.0,
            )]);
            x += seg;
            if x >= length {
                break;
            }
            let door = rng.range(0.8, 1.6);
            let top = rng.range(2.0, 2.3).min(ceiling - 0.1);
            placer.add_clear(vec![l.cuboid(
                (x + door / 2.0, y, (top + ceiling) / 2.0),
                (door / 2.0, t / 2.0, (ceiling - top) / 2.0),
                0.0,
            )]);
            if rng.chance(0.7) {
                // The far wall of the room beyond the door.
                let beyond = side * (half_w + rng.range(2.0, 5.0));
                placer.add_clear(vec![l.cuboid(
                    (x + door / 2.0, beyond, ceiling / 2.0),
                    (rng.range(1.5, 4.0), t / 2.0, ceiling / 2.0),
                    0.0,
                )]);
            }
            x += door;
        }
    }
    // The end wall, with a door more often than not, and the wall behind the start.
    let door_at = rng.range(-half_w + 0.5, (half_w - 1.3).max(-half_w + 0.6));
    let door_w = rng.range(0.8, 1.3).min(2.0 * half_w - 0.2);
    let end = |l: &Local, x: Real, with_door: bool| -> Vec<Primitive> {
        if !with_door {
            return vec![l.cuboid(
                (x, 0.0, ceiling / 2.0),
                (t / 2.0, half_w + t, ceiling / 2.0),
                0.0,
            )];
        }
        let left = half_w + t;
        let (a, b) = (door_at, door_at + door_w);
        vec![
            l.cuboid(
                (x, (-left + a) / 2.0, ceiling / 2.0),
                (t / 2.0, (a + left) / 2.0, ceiling / 2.0),
                0.0,
            ),
            l.cuboid(
                (x, (b + left) / 2.0, ceiling / 2.0),
                (t / 2.0, (left - b) / 2.0, ceiling / 2.0),
                0.0,
            ),
            l.cuboid(
                (x, (a + b) / 2.0, (2.1 + ceiling) / 2.0),
                (t / 2.0, door_w / 2.0, (ceiling - 2.1).max(0.05) / 2.0),
                0.0,
            ),
        ]
    };
    placer.add_clear(end(&l, length, rng.chance(0.6)));
    placer.add_clear(end(&l, back, false));
    // Furniture and columns inside, kept off the path.
    let d = density(rng);
    let furniture = count(rng, d, if corridor { 4.0 } else { 10.0 });
    for _ in 0..furniture {
        let x = rng.range(0.5, length - 0.3);
        let y = rng.range(-half_w + 0.3, half_w - 0.3);
        let mut parts = Vec::new();
        match rng.int(0, 4) {
            0 => table(rng, &l, x, y, &mut parts),
            1 => chair(rng, &l, x, y, &mut parts),
            2 => generate::open_box(rng, l.at(x, y, 0.0), &mut parts),
            3 => {
                let r = rng.range(0.1, 0.35);
                if rng.chance(0.5) {
                    parts.push(l.capsule((x, y, 0.0), (x, y, ceiling), r));
                } else {
                    parts.push(l.cuboid((x, y, ceiling / 2.0), (r, r, ceiling / 2.0), 0.0));
                }
            }
            _ => {
                // A lamp hanging from the ceiling on a cable.
                let z = rng.range(1.6, ceiling - 0.3);
                parts.push(l.capsule((x, y, z), (x, y, ceiling), 0.004));
                parts.push(Primitive::ball(l.at(x, y, z), rng.range(0.08, 0.25)));
            }
        }
        placer.add_if_clear(parts);
    }
    near_ahead(rng, &mut placer, start, heading, 0.5, |rng, at, out| {
        let lo = Local::of(at, heading);
        if rng.chance(0.5) {
            table(rng, &lo, 0.0, 0.0, out)
        } else {
            chair(rng, &lo, 0.0, 0.0, out)
        }
    });
    Episode {
        scene: Scene::new(placer.primitives, true),
        poses,
    }
}

/// A table top on four thin legs.
fn table(rng: &mut SplitMix64, l: &Local, x: Real, y: Real, out: &mut Vec<Primitive>) {
    let (hx, hy) = (rng.range(0.3, 1.0), rng.range(0.3, 0.6));
    let h = rng.range(0.45, 1.1);
    let turn = rng.range(0.0, PI);
    let (s, c) = turn.sin_cos();
    out.push(l.cuboid((x, y, h), (hx, hy, 0.02), turn));
    for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
        let (lx, ly) = (sx * (hx - 0.05), sy * (hy - 0.05));
        let (px, py) = (x + c * lx - s * ly, y + s * lx + c * ly);
        out.push(l.capsule((px, py, 0.0), (px, py, h), rng.range(0.015, 0.04)));
    }
}

/// A seat on legs with a back rest.
fn chair(rng: &mut SplitMix64, l: &Local, x: Real, y: Real, out: &mut Vec<Primitive>) {
    let half = rng.range(0.2, 0.3);
    let seat = rng.range(0.4, 0.5);
    let turn = rng.range(0.0, TAU);
    let (s, c) = turn.sin_cos();
    out.push(l.cuboid((x, y, seat), (half, half, 0.02), turn));
    for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
        let (lx, ly) = (sx * (half - 0.02), sy * (half - 0.02));
        let (px, py) = (x + c * lx - s * ly, y + s * lx + c * ly);
        out.push(l.capsule((px, py, 0.0), (px, py, seat), 0.012));
    }
    let (bx, by) = (x - c * half, y - s * half);
    out.push(l.cuboid((bx, by, seat + 0.25), (0.02, half, 0.22), turn));
}

/// A street along the path: facades with gaps, cars, lamps, signs, bollards, trees, wires.
fn urban(rng: &mut SplitMix64) -> Episode {
    let poses = camera_path(
        rng,
        &PathStyle {
            height_m: (0.8, 5.0),
            yaw_rate: 0.04,
            ..PathStyle::OUTDOOR
        },
    );
    let positions: Vec<Vector> = poses.iter().map(|p| p.position).collect();
    let (start, heading, l) = start_of(&poses);
    let mut placer = Placer::new(&positions);
    let half_street = rng.range(3.5, 10.0);
    let length = 45.0;
    let d = density(rng);
    for side in [-1.0, 1.0] {
        let mut x = -8.0;
        while x < length {
            let w = rng.range(5.0, 16.0);
            if rng.chance(0.2) {
                x += rng.range(2.0, 6.0); // an alley
                continue;
            }
            let depth = rng.range(6.0, 12.0);
            let h = rng.range(5.0, 28.0);
            let set_back = rng.range(0.0, 1.5);
            let y = side * (half_street + set_back + depth / 2.0);
            let mut parts = vec![l.cuboid(
                (x + w / 2.0, y, h / 2.0),
                (w / 2.0, depth / 2.0, h / 2.0),
                0.0,
            )];
            // Balconies: thin slabs sticking out at some floors.
            if rng.chance(0.5) {
                let floors = (h / 3.0) as u32;
                for k in 1..floors {
                    if rng.chance(0.4) {
                        let bw = rng.range(1.0, 3.0);
                        let bx = x + rng.range(bw / 2.0, (w - bw / 2.0).max(bw / 2.0 + 0.01));
                        let by = side * (half_street + set_back - 0.5);
                        parts.push(l.cuboid((bx, by, k as Real * 3.0), (bw / 2.0, 0.5, 0.05), 0.0));
                    }
                }
            }
            placer.add_clear(parts);
            x += w;
        }
    }
    // A cross street ahead now and then: a facade across the far end instead.
    if rng.chance(0.4) {
        let x = rng.range(20.0, 40.0);
        placer.add_clear(vec![l.cuboid(
            (x + 5.0, 0.0, 10.0),
            (5.0, half_street + 20.0, 10.0),
            0.0,
        )]);
    }
    let curb = |rng: &mut SplitMix64| {
        let side = if rng.chance(0.5) { -1.0 } else { 1.0 };
        side * (half_street - rng.range(0.3, 2.5).min(half_street - 0.2))
    };
    for _ in 0..count(rng, d, 10.0) {
        let (x, y) = (rng.range(-2.0, length), curb(rng));
        let mut parts = Vec::new();
        car(rng, &l, x, y, &mut parts);
        placer.add_if_clear(parts);
    }
    let mut lamp_tops = Vec::new();
    for _ in 0..count(rng, d, 8.0) {
        let (x, y) = (rng.range(-2.0, length), curb(rng));
        let h = rng.range(4.0, 8.0);
        let arm = -y.signum() * rng.range(0.5, 2.0);
        let parts = vec![
            l.capsule((x, y, 0.0), (x, y, h), rng.range(0.05, 0.12)),
            l.capsule((x, y, h), (x, y + arm, h), 0.04),
        ];
        if placer.add_if_clear(parts) {
            lamp_tops.push((x, y, h));
        }
    }
    for _ in 0..count(rng, d, 8.0) {
        let (x, y) = (rng.range(-2.0, length), curb(rng));
        let mut parts = Vec::new();
        match rng.int(0, 2) {
            0 => {
                // A sign: a pole with a plate.
                let h = rng.range(1.8, 3.2);
                parts.push(l.capsule((x, y, 0.0), (x, y, h), 0.03));
                parts.push(l.cuboid(
                    (x, y, h),
                    (0.02, rng.range(0.2, 0.6), rng.range(0.2, 0.5)),
                    rng.range(-0.3, 0.3),
                ));
            }
            1 => {
                for k in 0..rng.int(2, 6) {
                    let bx = x + k as Real * 1.2;
                    parts.push(l.capsule(
                        (bx, y, 0.0),
                        (bx, y, rng.range(0.6, 1.1)),
                        rng.range(0.06, 0.15),
                    ));
                }
            }
            _ => generate::tree(rng, l.at(x, y, 0.0), &mut parts),
        }
        placer.add_if_clear(parts);
    }
    // Overhead wires between lamp tops and across the street.
    for pair in lamp_tops.windows(2) {
        if rng.chance(0.6) {
            let (a, b) = (pair[0], pair[1]);
            placer.add_clear(sagging_wire(
                &l,
                a,
                b,
                rng.range(0.2, 1.0),
                rng.range(0.006, 0.015),
            ));
        }
    }
    for _ in 0..count(rng, d, 4.0) {
        let x = rng.range(2.0, length);
        let z = rng.range(4.0, 9.0);
        placer.add_clear(sagging_wire(
            &l,
            (x, -half_street, z),
            (
                x + rng.range(-3.0, 3.0),
                half_street,
                z + rng.range(-1.0, 1.0),
            ),
            rng.range(0.3, 1.5),
            rng.range(0.006, 0.02),
        ));
    }
    near_ahead(rng, &mut placer, start, heading, 0.5, |rng, at, out| {
        if rng.chance(0.5) {
            generate::pole(rng, at, out)
        } else {
            let lo = Local::of(at, heading);
            car(rng, &lo, 0.0, 0.0, out)
        }
    });
    Episode {
        scene: Scene::new(placer.primitives, true),
        poses,
    }
}

/// A car: a body and a smaller cabin, along the street or slightly turned.
fn car(rng: &mut SplitMix64, l: &Local, x: Real, y: Real, out: &mut Vec<Primitive>) {
    let (hl, hw) = (rng.range(1.8, 2.6), rng.range(0.8, 1.0));
    let body = rng.range(0.5, 0.8);
    let turn = if rng.chance(0.8) {
        rng.range(-0.1, 0.1)
    } else {
        rng.range(0.0, PI)
    };
    let lift = 0.2;
    out.push(l.cuboid((x, y, lift + body / 2.0), (hl, hw, body / 2.0), turn));
    let cabin = rng.range(0.4, 0.7);
    out.push(l.cuboid(
        (x, y, lift + body + cabin / 2.0),
        (hl * 0.55, hw * 0.9, cabin / 2.0),
        turn,
    ));
}

/// A wire from `a` to `b` (local coordinates) hanging `sag` metres at its middle, as four straight pieces.
fn sagging_wire(
    l: &Local,
    a: (Real, Real, Real),
    b: (Real, Real, Real),
    sag: Real,
    r: Real,
) -> Vec<Primitive> {
    const PIECES: usize = 4;
    let point = |s: Real| {
        (
            a.0 + (b.0 - a.0) * s,
            a.1 + (b.1 - a.1) * s,
            a.2 + (b.2 - a.2) * s - sag * 4.0 * s * (1.0 - s),
        )
    };
    (0..PIECES)
        .map(|i| {
            let (s0, s1) = (i as Real / PIECES as Real, (i + 1) as Real / PIECES as Real);
            l.capsule(point(s0), point(s1), r)
        })
        .collect()
}

/// A chain-link mesh fence centred at local `(x, y)`, turned by `turn` from across the path:
/// posts every 2.5 m at most, a grid of 3 mm wires `cell` metres apart.
fn mesh_fence(
    l: &Local,
    (x, y): (Real, Real),
    turn: Real,
    len: Real,
    h: Real,
    cell: Real,
) -> Vec<Primitive> {
    let (s, c) = turn.sin_cos();
    let along = |t: Real| (x - s * t, y + c * t);
    let mut parts = Vec::new();
    let posts = (len / 2.5).ceil() as u32;
    for k in 0..=posts {
        let (px, py) = along(-len / 2.0 + len * k as Real / posts as Real);
        parts.push(l.capsule((px, py, 0.0), (px, py, h), 0.03));
    }
    let (ax, ay) = along(-len / 2.0);
    let (bx, by) = along(len / 2.0);
    let rows = ((h / cell) as u32).min(30);
    for k in 1..=rows {
        let z = k as Real * h / rows as Real;
        parts.push(l.capsule((ax, ay, z), (bx, by, z), 0.003));
    }
    let cols = ((len / cell) as u32).min(80);
    for k in 0..=cols {
        let (px, py) = along(-len / 2.0 + len * k as Real / cols as Real);
        parts.push(l.capsule((px, py, 0.0), (px, py, h), 0.003));
    }
    parts
}

/// Thin things: power lines, chain-link mesh fences, guy wires, netting, a few poles and trees.
fn wires(rng: &mut SplitMix64) -> Episode {
    let poses = camera_path(rng, &PathStyle::OUTDOOR);
    let positions: Vec<Vector> = poses.iter().map(|p| p.position).collect();
    let (start, heading, l) = start_of(&poses);
    let mut placer = Placer::new(&positions);
    let d = density(rng);
    // Power lines crossing the path: two rows of poles, several wires between them.
    for _ in 0..count(rng, d, 3.0).max(1) {
        let x = rng.range(1.0, 18.0);
        let cross = rng.range(-0.6, 0.6);
        let span = rng.range(8.0, 25.0);
        let h = rng.range(4.0, 10.0);
        let (ya, yb) = (-span / 2.0, span / 2.0);
        let (xa, xb) = (x - cross * ya, x - cross * yb);
        let mut parts = vec![
            l.capsule((xa, ya, 0.0), (xa, ya, h), 0.12),
            l.capsule((xb, yb, 0.0), (xb, yb, h), 0.12),
        ];
        for k in 0..rng.int(2, 5) {
            let z = h - 0.4 * k as Real;
            parts.extend(sagging_wire(
                &l,
                (xa, ya, z),
                (xb, yb, z),
                rng.range(0.5, 2.5),
                rng.range(0.005, 0.015),
            ));
        }
        if rng.chance(0.5) {
            // Guy wires down to the ground.
            parts.push(l.capsule((xa, ya, h * 0.8), (xa - 2.0, ya - 1.0, 0.0), 0.008));
            parts.push(l.capsule((xb, yb, h * 0.8), (xb + 2.0, yb + 1.0, 0.0), 0.008));
        }
        placer.add_clear(parts);
    }
    // Chain-link mesh fences: posts, a grid of thin wires.
    for _ in 0..count(rng, d, 3.0) {
        let x = rng.range(1.0, 14.0);
        let y = rng.range(-8.0, 8.0);
        let turn = rng.range(-1.2, 1.2);
        let len = rng.range(3.0, 10.0);
        let h = rng.range(1.0, 2.5);
        let cell = rng.range(0.08, 0.35);
        placer.add_if_clear(mesh_fence(&l, (x, y), turn, len, h, cell));
    }
    for _ in 0..count(rng, d, 8.0) {
        placer.place_with(rng, start, heading, None, 18.0, generate::pole);
    }
    for _ in 0..count(rng, d, 4.0) {
        placer.place_with(rng, start, heading, None, 18.0, generate::tree);
    }
    for _ in 0..count(rng, d, 2.0) {
        placer.place_with(rng, start, heading, None, 15.0, generate::fence);
    }
    near_ahead(rng, &mut placer, start, heading, 0.6, |rng, at, out| {
        // A lone wire or a pole right ahead.
        if rng.chance(0.5) {
            let h = rng.range(0.5, 3.0);
            let yaw = heading + FRAC_PI_2 + rng.range(-0.5, 0.5);
            let half = Vector::new(yaw.cos(), yaw.sin(), 0.0) * rng.range(2.0, 6.0);
            let c = at + Vector::new(0.0, 0.0, h);
            out.push(Primitive::capsule(
                c - half,
                c + half,
                rng.range(0.004, 0.012),
            ));
        } else {
            generate::pole(rng, at, out)
        }
    });
    Episode {
        scene: Scene::new(placer.primitives, true),
        poses,
    }
}

/// An aisle between pallet racks: uprights, beams, loads; a high ceiling with trusses.
fn warehouse(rng: &mut SplitMix64) -> Episode {
    let ceiling = rng.range(7.0, 12.0);
    let poses = camera_path(
        rng,
        &PathStyle {
            height_m: (0.5, 3.5),
            yaw_rate: 0.02,
            climb_m: 0.05,
            floor_m: 0.3,
            ceiling_m: ceiling - 1.0,
        },
    );
    let positions: Vec<Vector> = poses.iter().map(|p| p.position).collect();
    let (start, heading, l) = start_of(&poses);
    let mut placer = Placer::new(&positions);
    let half_aisle = rng.range(1.1, 2.2);
    let rack_depth = rng.range(0.9, 1.3);
    let bay = rng.range(1.8, 2.9);
    let levels = rng.int(3, 6);
    let level_h = rng.range(1.2, 1.8);
    let length = rng.range(15.0, 40.0);
    let fill = rng.range(0.4, 0.95);
    for side in [-1.0, 1.0] {
        // Two rows of racks back to back beyond the aisle, and the next aisle's racks behind.
        for row in 0..2 {
            let y_front = side * (half_aisle + row as Real * (2.0 * rack_depth + 2.0 * half_aisle));
            let y_back = y_front + side * rack_depth;
            let bays = (length / bay) as u32;
            let mut parts = Vec::new();
            for k in 0..=bays {
                let x = -2.0 + k as Real * bay;
                for y in [y_front, y_back] {
                    parts.push(l.cuboid(
                        (x, y, levels as Real * level_h / 2.0),
                        (0.04, 0.04, levels as Real * level_h / 2.0),
                        0.0,
                    ));
                }
                // Diagonal bracing between the uprights of a frame.
                if rng.chance(0.5) {
                    parts.push(l.capsule((x, y_front, 0.2), (x, y_back, level_h), 0.012));
                }
            }
            for j in 0..levels {
                let z = 0.15 + j as Real * level_h;
                let xa = -2.0;
                let xb = -2.0 + bays as Real * bay;
                for y in [y_front, y_back] {
                    parts.push(l.cuboid(
                        ((xa + xb) / 2.0, y, z),
                        ((xb - xa) / 2.0, 0.03, 0.06),
                        0.0,
                    ));
                }
                for k in 0..bays {
                    if rng.chance(fill) {
                        // A pallet with a load, not quite flush with the front.
                        let x = -2.0 + (k as Real + 0.5) * bay;
                        let hx = bay / 2.0 - rng.range(0.1, 0.4);
                        let hz = rng.range(0.3, level_h / 2.0 - 0.1);
                        let inset = rng.range(0.0, 0.25);
                        let yc = (y_front + y_back) / 2.0 + side * inset;
                        parts.push(l.cuboid(
                            (x, yc, z + 0.1 + hz),
                            (hx, rack_depth / 2.0 - 0.05, hz),
                            0.0,
                        ));
                    }
                }
            }
            placer.add_clear(parts);
        }
    }
    // Ceiling and its trusses, the end wall.
    let mut parts = vec![l.cuboid(
        (length / 2.0, 0.0, ceiling + 0.1),
        (length + 20.0, 40.0, 0.1),
        0.0,
    )];
    let mut x = -2.0;
    while x < length {
        parts.push(l.cuboid((x, 0.0, ceiling - 0.4), (0.06, 30.0, 0.3), 0.0));
        x += rng.range(4.0, 8.0);
    }
    parts.push(l.cuboid(
        (length + 2.0, 0.0, ceiling / 2.0),
        (0.2, 40.0, ceiling / 2.0),
        0.0,
    ));
    placer.add_clear(parts);
    // Things left in the aisle: a stacked load, a cart, a column.
    for _ in 0..rng.int(0, 3) {
        let x = rng.range(1.0, length);
        let y = rng.range(-half_aisle + 0.4, half_aisle - 0.4);
        let mut parts = Vec::new();
        if rng.chance(0.5) {
            let h = rng.range(0.4, 2.0);
            parts.push(l.cuboid(
                (x, y, h / 2.0),
                (rng.range(0.3, 0.6), rng.range(0.3, 0.6), h / 2.0),
                rng.range(0.0, PI),
            ));
        } else {
            parts.push(l.cuboid((x, y, 0.9), (0.5, 0.3, 0.02), 0.0));
            for (sx, sy) in [(-1.0, -1.0), (-1.0, 1.0), (1.0, -1.0), (1.0, 1.0)] {
                parts.push(l.capsule(
                    (x + sx * 0.45, y + sy * 0.25, 0.0),
                    (x + sx * 0.45, y + sy * 0.25, 1.0),
                    0.015,
                ));
            }
        }
        placer.add_if_clear(parts);
    }
    near_ahead(rng, &mut placer, start, heading, 0.4, generate::open_box);
    Episode {
        scene: Scene::new(placer.primitives, true),
        poses,
    }
}

/// A building site: scaffolding (tubes of 24 mm radius, ledgers, transoms, braces, boards,
/// guardrails) along an unfinished concrete frame (columns, slabs open at the sides, starter
/// bars on top), shoring props under the slabs, material stacks, mesh site fences. The path
/// runs along the scaffold, heads at it, or flies in under the first slab among the props.
fn scaffold(rng: &mut SplitMix64) -> Episode {
    let storey = rng.range(2.8, 3.6);
    let storeys = rng.int(1, 4);
    let path = match rng.int(0, 2) {
        0 => SitePath::Along,
        1 => SitePath::HeadingAt,
        _ => SitePath::UnderSlab,
    };
    let under = path == SitePath::UnderSlab;
    let poses = camera_path(
        rng,
        &PathStyle {
            height_m: if under {
                (0.5, storey - 0.9)
            } else {
                (0.5, 3.0)
            },
            yaw_rate: 0.05,
            climb_m: 0.05,
            floor_m: 0.3,
            ceiling_m: if under { storey - 0.6 } else { Real::INFINITY },
        },
    );
    let positions: Vec<Vector> = poses.iter().map(|p| p.position).collect();
    let (start, heading, l) = start_of(&poses);
    let mut placer = Placer::new(&positions);
    let d = density(rng);
    // The site's own frame: x along the facade, y from the facade's near side into the frame.
    // Heading at it, the site turns a quarter so that its y runs along the path.
    let jitter = rng.range(-0.4, 0.4);
    let (site_yaw, side) = match path {
        SitePath::HeadingAt => (heading - FRAC_PI_2 + jitter * 0.5, 1.0),
        _ => (heading + jitter, if rng.chance(0.5) { 1.0 } else { -1.0 }),
    };
    let site = Local::of(start, site_yaw);
    let (x0, x1) = match path {
        SitePath::HeadingAt => {
            let half = rng.range(8.0, 18.0);
            (-half, half)
        }
        _ => (-4.0, rng.range(15.0, 35.0)),
    };
    let gap = rng.range(0.8, 3.5);
    let width = rng.range(0.7, 1.1);
    let (frame_y0, frame_y1) = match path {
        SitePath::UnderSlab => (-rng.range(4.0, 10.0), rng.range(4.0, 10.0)),
        _ => {
            let near = gap + width + 0.3;
            (near, near + rng.range(8.0, 16.0))
        }
    };
    let y = |v: Real| side * v;
    // The concrete frame: columns on a grid, one slab per storey, starter bars on top.
    let mut parts = Vec::new();
    let (sx, sy) = (rng.range(4.0, 6.5), rng.range(4.0, 6.5));
    let top = storeys as Real * storey;
    let mut cx = x0 + 0.5;
    while cx < x1 {
        let mut cy = frame_y0 + 0.2;
        while cy < frame_y1 {
            parts.push(site.cuboid((cx, y(cy), top / 2.0), (0.15, 0.15, top / 2.0), 0.0));
            if rng.chance(0.6) {
                for (bx, by) in [(-0.1, -0.1), (-0.1, 0.1), (0.1, -0.1), (0.1, 0.1)] {
                    let h = rng.range(0.5, 1.2);
                    parts.push(site.capsule(
                        (cx + bx, y(cy + by), top),
                        (cx + bx, y(cy + by), top + h),
                        0.006,
                    ));
                }
            }
            cy += sy;
        }
        cx += sx;
    }
    for k in 1..=storeys {
        parts.push(site.cuboid(
            (
                (x0 + x1) / 2.0,
                y((frame_y0 + frame_y1) / 2.0),
                k as Real * storey - 0.125,
            ),
            ((x1 - x0) / 2.0, (frame_y1 - frame_y0) / 2.0, 0.125),
            0.0,
        ));
    }
    placer.add_clear(parts);
    // Shoring props under the first slab: a forest of thin tubes, each kept clear of the path.
    for _ in 0..count(rng, d, if under { 60.0 } else { 25.0 }) {
        let px = rng.range(x0, x1);
        let py = rng.range(frame_y0, frame_y1);
        let r = rng.range(0.02, 0.03);
        placer.add_if_clear(vec![site.capsule(
            (px, y(py), 0.0),
            (px, y(py), storey - 0.25),
            r,
        )]);
    }
    // The scaffold between the path and the frame: two rows of standards, a lift every 2 m.
    if !under {
        let bay = rng.range(2.0, 2.6);
        let lifts = ((top + 1.0) / 2.0).ceil() as u32;
        let height = lifts as Real * 2.0 + 1.0;
        let (y_near, y_far) = (gap, gap + width);
        let tube = 0.024;
        let mut parts = Vec::new();
        let bays = ((x1 - x0) / bay) as u32;
        let x_end = x0 + bays as Real * bay;
        for b in 0..=bays {
            let x = x0 + b as Real * bay;
            for row in [y_near, y_far] {
                parts.push(site.capsule((x, y(row), 0.0), (x, y(row), height), tube));
            }
            for k in 1..=lifts {
                let z = k as Real * 2.0;
                parts.push(site.capsule((x, y(y_near), z), (x, y(y_far), z), tube));
            }
            // Face braces on the path's side, zig-zag, on some bays.
            if b < bays && rng.chance(0.5) {
                for k in 0..lifts {
                    let z = k as Real * 2.0;
                    let (xa, xb) = if k % 2 == 0 {
                        (x, x + bay)
                    } else {
                        (x + bay, x)
                    };
                    parts.push(site.capsule((xa, y(y_near), z), (xb, y(y_near), z + 2.0), tube));
                }
            }
        }
        for k in 1..=lifts {
            let z = k as Real * 2.0;
            for row in [y_near, y_far] {
                parts.push(site.capsule((x0, y(row), z), (x_end, y(row), z), tube));
            }
            // Guardrails at the path's side; boards on most lifts.
            for rail in [0.5, 1.0] {
                parts.push(site.capsule(
                    (x0, y(y_near), z + rail),
                    (x_end, y(y_near), z + rail),
                    tube,
                ));
            }
            if rng.chance(0.7) {
                parts.push(site.cuboid(
                    ((x0 + x_end) / 2.0, y(gap + width / 2.0), z + 0.05),
                    ((x_end - x0) / 2.0, width / 2.0, 0.025),
                    0.0,
                ));
            }
        }
        placer.add_clear(parts);
    }
    // On the ground: material stacks, pipe bundles, site fences.
    for _ in 0..count(rng, d, 8.0) {
        placer.place_with(rng, start, heading, None, 14.0, material_stack);
    }
    for _ in 0..count(rng, d, 2.0) {
        let x = rng.range(2.0, 14.0);
        let fy = rng.range(-8.0, 8.0);
        let turn = rng.range(-1.2, 1.2);
        let len = rng.range(3.5, 10.5);
        let h = rng.range(1.8, 2.2);
        let cell = rng.range(0.1, 0.3);
        placer.add_if_clear(mesh_fence(&l, (x, fy), turn, len, h, cell));
    }
    near_ahead(rng, &mut placer, start, heading, 0.6, |rng, at, out| {
        if rng.chance(0.5) {
            // A lone prop or standard, floor to head height and beyond.
            let h = rng.range(2.0, 4.0);
            out.push(Primitive::capsule(at, at + Vector::new(0.0, 0.0, h), 0.024));
        } else {
            material_stack(rng, at, out)
        }
    });
    Episode {
        scene: Scene::new(placer.primitives, true),
        poses,
    }
}

/// Where a building site's camera path runs.
#[derive(Clone, Copy, PartialEq, Eq)]
enum SitePath {
    /// Beside the scaffold, along the facade.
    Along,
    /// Towards the scaffold, head on.
    HeadingAt,
    /// Under the first slab, among the shoring props.
    UnderSlab,
}

/// A pallet with a stacked load, or a bundle of pipes lying on timber bearers.
fn material_stack(rng: &mut SplitMix64, at: Vector, out: &mut Vec<Primitive>) {
    let yaw = rng.range(0.0, PI);
    let l = Local::of(at, yaw);
    if rng.chance(0.5) {
        let (hx, hy) = (rng.range(0.4, 0.6), rng.range(0.4, 0.6));
        let h = rng.range(0.3, 1.5);
        out.push(l.cuboid((0.0, 0.0, 0.07), (hx, hy, 0.07), 0.0));
        out.push(l.cuboid(
            (0.0, 0.0, 0.14 + h / 2.0),
            (hx * 0.95, hy * 0.95, h / 2.0),
            0.0,
        ));
    } else {
        let r = rng.range(0.03, 0.12);
        let len = rng.range(2.0, 6.0);
        for bx in [-len / 3.0, len / 3.0] {
            out.push(l.cuboid((bx, 0.0, 0.05), (0.05, 0.6, 0.05), 0.0));
        }
        let per_row = rng.int(3, 7);
        for row in 0..rng.int(1, 3) {
            for k in 0..per_row.saturating_sub(row) {
                let py = (k as Real - (per_row - row) as Real / 2.0 + 0.5) * 2.0 * r;
                let pz = 0.1 + r + row as Real * 1.7 * r;
                out.push(l.capsule((-len / 2.0, py, pz), (len / 2.0, py, pz), r));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::scene::render;
    use crate::Intrinsics;

    fn valid_share(ep: &Episode) -> f64 {
        let k = Intrinsics::from_hfov(96, 54, 87.0);
        let img = render(&ep.scene, &ep.poses[0], &k, 100.0);
        img.depth_m.iter().filter(|d| d.is_finite()).count() as f64 / img.depth_m.len() as f64
    }

    #[test]
    fn every_family_keeps_its_path_clear_and_puts_something_in_view() {
        for family in SceneFamily::ALL {
            let mut seen = 0.0;
            for i in 0..12 {
                let mut rng = SplitMix64::new(7000 + i);
                let ep = family.episode(&mut rng);
                assert_eq!(ep.poses.len(), generate::FRAMES_PER_SCENE as usize);
                assert!(
                    ep.scene.primitives().len() > 3,
                    "{} episode {i}",
                    family.name()
                );
                for p in &ep.poses {
                    let c = ep.scene.clearance(p.position);
                    assert!(
                        c >= generate::CLEARANCE_M - 1e-4,
                        "{} episode {i}: clearance {c}",
                        family.name()
                    );
                }
                seen += valid_share(&ep);
            }
            assert!(
                seen / 12.0 > 0.3,
                "{}: {:.2} of pixels hit something",
                family.name(),
                seen / 12.0
            );
        }
    }

    #[test]
    fn indoor_and_warehouse_have_a_roof_and_the_outdoor_families_and_the_site_see_sky() {
        let sky = |family: SceneFamily| {
            (0..8)
                .map(|i| {
                    let ep = family.episode(&mut SplitMix64::new(100 + i));
                    1.0 - valid_share(&ep)
                })
                .sum::<f64>()
                / 8.0
        };
        assert!(
            sky(SceneFamily::Indoor) < 0.02,
            "indoor sky {}",
            sky(SceneFamily::Indoor)
        );
        assert!(
            sky(SceneFamily::Warehouse) < 0.05,
            "warehouse sky {}",
            sky(SceneFamily::Warehouse)
        );
        assert!(
            sky(SceneFamily::Wires) > 0.1,
            "wires sky {}",
            sky(SceneFamily::Wires)
        );
        // The building site is open to the sky, under its slabs too (open sides).
        let site = sky(SceneFamily::Scaffold);
        assert!((0.05..0.7).contains(&site), "scaffold sky {site}");
    }

    #[test]
    fn the_building_site_is_a_lattice_of_thin_tubes() {
        // What makes it a validation family for thin-obstacle risk: every episode has tubes of
        // scaffold or prop size (radius at most 3 cm), dozens of them.
        for i in 0..12 {
            let ep = SceneFamily::Scaffold.episode(&mut SplitMix64::new(900 + i));
            let tubes = ep
                .scene
                .primitives()
                .iter()
                .filter(|p| matches!(p, Primitive::Capsule(c) if c.radius <= 0.03))
                .count();
            assert!(tubes >= 20, "episode {i}: {tubes} thin tubes");
        }
    }

    #[test]
    fn families_parse_and_the_held_out_one_is_not_in_training() {
        assert_eq!(
            FamilySet::parse("yard").unwrap(),
            FamilySet::single(SceneFamily::Yard)
        );
        let s = FamilySet::parse("forest, indoor").unwrap();
        assert_eq!(s.names(), vec!["forest", "indoor"]);
        assert!(!FamilySet::TRAINING.contains(SceneFamily::Warehouse));
        assert!(!FamilySet::TRAINING.contains(SceneFamily::Scaffold));
        assert_eq!(FamilySet::ALL.families().len(), 7);
        let e = FamilySet::parse("moon").unwrap_err();
        assert!(e.contains("moon") && e.contains("warehouse"), "{e}");
        // pick is uniform over the members.
        let mut counts = [0u32; 7];
        let mut rng = SplitMix64::new(1);
        for _ in 0..6000 {
            counts[FamilySet::TRAINING.pick(rng.next_u64()) as usize] += 1;
        }
        assert_eq!(counts[SceneFamily::Warehouse as usize], 0);
        assert_eq!(counts[SceneFamily::Scaffold as usize], 0);
        assert!(
            counts[..5].iter().all(|c| (1000..1400).contains(c)),
            "{counts:?}"
        );
    }
}
