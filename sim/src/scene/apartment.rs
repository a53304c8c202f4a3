//! Procedural apartments: deterministic multi-room homes (walls with door openings, floors, ceilings,
//! furniture, procedural textures) and the train / val / test split of their seeds.

use super::furniture::{furnish, FurnitureMaterials, RoomPlan, SceneBuilder};
use super::texture::{self, TextureKind};
use super::{Scene, Texture};
use crate::rng::Rng;
use crate::SimError;
use glam::{Vec2, Vec3};
use rayon::prelude::*;

mod plan;

/// Which set of scenes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub const ALL: [Split; 3] = [Split::Train, Split::Val, Split::Test];

    pub fn parse(s: &str) -> Result<Split, SimError> {
        match s {
            "train" => Ok(Split::Train),
            "val" => Ok(Split::Val),
            "test" => Ok(Split::Test),
            _ => Err(SimError::Invalid(format!(
                "unknown split '{s}' (expected train, val or test)"
            ))),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }

    /// Scenes per split: the paper's Gibson-4+ counts (72 train, 14 val), and 14 for test.
    pub fn scene_count(self) -> usize {
        match self {
            Split::Train => 72,
            Split::Val | Split::Test => 14,
        }
    }
}

/// The SplitMix64 finaliser: a bijection on u64, so distinct inputs give distinct seeds.
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of scene `index` of `split`. Split and index are packed into distinct inputs of a
/// bijection, so no two (split, index) pairs ever share a seed.
pub fn scene_seed(split: Split, index: usize) -> u64 {
    let tag = match split {
        Split::Train => 1u64,
        Split::Val => 2,
        Split::Test => 3,
    };
    mix64(((tag << 32) | (index as u64 & 0xFFFF_FFFF)) ^ 0x0A9A_47E5_0000_0000)
}

/// Scene `index` of `split`, named like `val/3`.
pub fn split_scene(split: Split, index: usize) -> Result<Scene, SimError> {
    if index >= split.scene_count() {
        return Err(SimError::Invalid(format!(
            "split '{}' has {} scenes; index {index} is out of range",
            split.name(),
            split.scene_count()
        )));
    }
    Ok(generate_apartment(
        scene_seed(split, index),
        &format!("{}/{index}", split.name()),
    ))
}

/// What a room is used for; decides its floor, walls and furniture.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RoomKind {
    Living,
    Kitchen,
    Bedroom,
    Bath,
    Corridor,
}

/// A room's rectangle on the floor plane, on the wall centre lines (the free floor is inset by half
/// a wall thickness). `min.x`/`max.x` are world x, `min.y`/`max.y` are world z, metres.
#[derive(Clone, Debug, PartialEq)]
pub struct RoomRect {
    pub kind: RoomKind,
    pub min: Vec2,
    pub max: Vec2,
}

impl RoomRect {
    pub fn area_m2(&self) -> f32 {
        (self.max.x - self.min.x) * (self.max.y - self.min.y)
    }

    /// Centre on the floor (y = 0).
    pub fn center(&self) -> Vec3 {
        let c = (self.min + self.max) * 0.5;
        Vec3::new(c.x, 0.0, c.y)
    }

    /// The free floor inside the walls, as (min, max) in (x, z).
    pub fn interior(&self, wall_thickness_m: f32) -> (Vec2, Vec2) {
        (
            self.min + wall_thickness_m * 0.5,
            self.max - wall_thickness_m * 0.5,
        )
    }
}

/// A door opening in the wall between two rooms.
#[derive(Clone, Debug, PartialEq)]
pub struct Door {
    /// Centre of the opening on the wall's centre line, at floor level (y = 0).
    pub center: Vec3,
    /// Unit normal of the wall (+-X or +-Z), pointing from `rooms[0]` into `rooms[1]`.
    pub normal: Vec3,
    pub width_m: f32,
    pub height_m: f32,
    /// Indices into [`ApartmentLayout::rooms`].
    pub rooms: [usize; 2],
}

/// The floor plan of an apartment: rectangular rooms tiling the footprint and the doors joining them.
#[derive(Clone, Debug, PartialEq)]
pub struct ApartmentLayout {
    pub rooms: Vec<RoomRect>,
    pub doors: Vec<Door>,
    pub ceiling_height_m: f32,
    pub wall_thickness_m: f32,
}

impl ApartmentLayout {
    /// Summed room rectangles (wall centre lines), in square metres.
    pub fn floor_area_m2(&self) -> f32 {
        self.rooms.iter().map(RoomRect::area_m2).sum()
    }
}

/// The floor plan of the apartment of `seed` (what [`generate_apartment`] builds).
pub fn layout(seed: u64) -> ApartmentLayout {
    plan::layout(seed)
}

/// Textures of every apartment: (kind, size in pixels, fixed colour or one from the palette).
const TEXTURES: [(TextureKind, u32, Option<[f32; 3]>); 12] = [
    (TextureKind::Wood, 256, None),
    (TextureKind::Tiles, 256, None),
    (TextureKind::Carpet, 128, None),
    (TextureKind::Tiles, 256, None),
    (TextureKind::Paint, 256, None),
    (TextureKind::Paint, 256, None),
    (TextureKind::Plaster, 256, Some([0.93, 0.92, 0.90])),
    (TextureKind::Brick, 256, None),
    (TextureKind::Veneer, 128, None),
    (TextureKind::Fabric, 128, None),
    (TextureKind::Fabric, 128, None),
    (TextureKind::Carpet, 128, Some([0.32, 0.52, 0.26])),
];

const FLOOR_DEPTH_M: f32 = 0.05;
/// Clearance kept free of furniture in front of each door, and where the free path starts.
const DOOR_KEEP_OUT_M: f32 = 0.8;
const DOOR_ENTRY_M: f32 = 0.35;

/// The apartment of `seed`: the same seed always gives the same scene.
pub fn generate_apartment(seed: u64, name: &str) -> Scene {
    let lay = layout(seed);
    let textures: Vec<Texture> = TEXTURES
        .par_iter()
        .enumerate()
        .map(|(i, (kind, size, colour))| {
            let mut r = Rng::derive(seed, 0x7E40 + i as u64);
            match colour {
                Some(c) => texture::generate_colored(*kind, *size, *c, &mut r),
                None => texture::generate(*kind, *size, &mut r),
            }
        })
        .collect();
    let mut b = SceneBuilder::default();
    let mut mat = |name: &str, tex: usize, tint: [f32; 3]| {
        b.material(name, tex, tint, TEXTURES[tex].0.repeat_m())
    };
    let white = [1.0; 3];
    let (wood_floor, tile_floor, carpet, bath_tiles) = (
        mat("floor_wood", 0, white),
        mat("floor_tiles", 1, white),
        mat("carpet", 2, white),
        mat("bath_tiles", 3, white),
    );
    let (paint_a, paint_b, plaster, brick) = (
        mat("paint_a", 4, white),
        mat("paint_b", 5, white),
        mat("plaster", 6, [1.0, 0.97, 0.92]),
        mat("brick", 7, white),
    );
    let ceiling = mat("ceiling", 6, white);
    // Indexed by furniture::Slot: Wood, DarkWood, FabricA, FabricB, Leaves, Ceramic, Dark, Cardboard, Rug.
    let furniture = FurnitureMaterials([
        mat("wood", 8, white),
        mat("dark_wood", 8, [0.55, 0.5, 0.45]),
        mat("fabric_a", 9, white),
        mat("fabric_b", 10, white),
        mat("leaves", 11, white),
        mat("ceramic", 6, white),
        mat("dark", 6, [0.22, 0.22, 0.24]),
        mat("cardboard", 6, [0.78, 0.6, 0.42]),
        mat("rug", 10, [0.85, 0.8, 0.75]),
    ]);

    let mut look = Rng::derive(seed, 0x100C);
    let corridor_floor = if look.bernoulli(0.5) {
        wood_floor
    } else {
        tile_floor
    };
    let living_wall = [paint_a, paint_a, plaster, brick][look.below(4)];
    for (i, room) in lay.rooms.iter().enumerate() {
        let (floor, wall) = match room.kind {
            RoomKind::Living => (wood_floor, living_wall),
            RoomKind::Kitchen => (
                tile_floor,
                if look.bernoulli(0.6) {
                    paint_b
                } else {
                    plaster
                },
            ),
            RoomKind::Bedroom => (
                if look.bernoulli(0.5) {
                    carpet
                } else {
                    wood_floor
                },
                [paint_a, paint_b, plaster][look.below(3)],
            ),
            RoomKind::Bath => (bath_tiles, bath_tiles),
            RoomKind::Corridor => (
                corridor_floor,
                if look.bernoulli(0.5) {
                    living_wall
                } else {
                    plaster
                },
            ),
        };
        room_shell(&mut b, &lay, i, floor, wall, ceiling);
        let (keep_out, entries) = door_zones(&lay, i);
        let (min, max) = room.interior(lay.wall_thickness_m);
        let plan = RoomPlan {
            kind: room.kind,
            min,
            max,
            ceiling_m: lay.ceiling_height_m,
            keep_out: &keep_out,
            entries: &entries,
        };
        furnish(
            &mut b,
            &furniture,
            &plan,
            &mut Rng::derive(seed, 0xF0_0000 + i as u64),
        );
    }
    b.finish(name, textures)
}

/// Floor, ceiling and the four walls of room `i`, each wall a closed box occupying the room's half
/// of the wall thickness, cut at the doors with a lintel above each opening.
fn room_shell(
    b: &mut SceneBuilder,
    lay: &ApartmentLayout,
    i: usize,
    floor: usize,
    wall: usize,
    ceiling: usize,
) {
    let r = &lay.rooms[i];
    let (h, top) = (lay.wall_thickness_m * 0.5, lay.ceiling_height_m);
    b.add_box(
        floor,
        Vec3::new(r.min.x, -FLOOR_DEPTH_M, r.min.y),
        Vec3::new(r.max.x, 0.0, r.max.y),
    );
    b.add_box(
        ceiling,
        Vec3::new(r.min.x, top, r.min.y),
        Vec3::new(r.max.x, top + FLOOR_DEPTH_M, r.max.y),
    );
    // (wall runs along x, its centre line, its inward thickness range)
    let edges = [
        (true, r.min.y, r.min.y, r.min.y + h),
        (true, r.max.y, r.max.y - h, r.max.y),
        (false, r.min.x, r.min.x, r.min.x + h),
        (false, r.max.x, r.max.x - h, r.max.x),
    ];
    for (along_x, line, t0, t1) in edges {
        let (s0, s1) = if along_x {
            (r.min.x, r.max.x)
        } else {
            (r.min.y, r.max.y)
        };
        let mut cuts: Vec<(f32, f32, f32)> = lay
            .doors
            .iter()
            .filter(|d| d.rooms.contains(&i) && (d.normal.z != 0.0) == along_x)
            .filter_map(|d| {
                let (l, c) = if along_x {
                    (d.center.z, d.center.x)
                } else {
                    (d.center.x, d.center.z)
                };
                ((l - line).abs() < 1e-3 && c > s0 && c < s1).then_some((
                    c - d.width_m / 2.0,
                    c + d.width_m / 2.0,
                    d.height_m,
                ))
            })
            .collect();
        cuts.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut piece = |a: f32, c: f32, y0: f32| {
            let (lo, hi) = if along_x {
                (Vec3::new(a, y0, t0), Vec3::new(c, top, t1))
            } else {
                (Vec3::new(t0, y0, a), Vec3::new(t1, top, c))
            };
            b.add_box(wall, lo, hi);
        };
        let mut s = s0;
        for (c0, c1, door_h) in cuts {
            piece(s, c0, 0.0);
            piece(c0, c1, door_h);
            s = c1;
        }
        piece(s, s1, 0.0);
    }
}

/// For room `i`: the rectangles in front of its doors that furniture must leave free, and the points
/// just inside each door that must stay connected.
fn door_zones(lay: &ApartmentLayout, i: usize) -> (Vec<(Vec2, Vec2)>, Vec<Vec2>) {
    let (mut keep_out, mut entries) = (vec![], vec![]);
    let h = lay.wall_thickness_m * 0.5;
    for d in lay.doors.iter().filter(|d| d.rooms.contains(&i)) {
        // Into room i: the normal points from rooms[0] into rooms[1].
        let into = if d.rooms[1] == i { d.normal } else { -d.normal };
        let (n, c) = (Vec2::new(into.x, into.z), Vec2::new(d.center.x, d.center.z));
        let along = Vec2::new(n.y.abs(), n.x.abs()) * (d.width_m * 0.5 + 0.2);
        let far = c + n * (h + DOOR_KEEP_OUT_M);
        keep_out.push(((c - along).min(far + along), (c - along).max(far + along)));
        entries.push(c + n * (h + DOOR_ENTRY_M));
    }
    (keep_out, entries)
}

#[cfg(test)]
mod tests;
