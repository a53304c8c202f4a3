//! Box geometry for the procedural apartments: [`push_box`], a per-material scene builder, and
//! furniture (sofas, tables, beds, shelves, kitchens, bath fittings, plants) placed so doors stay free.

use super::apartment::RoomKind;
use super::{Material, Mesh, Scene, Texture};
use crate::rng::Rng;
use glam::{Vec2, Vec3};

mod pieces;

/// Appends a closed axis-aligned box (12 triangles, counter-clockwise seen from outside) with UVs
/// in world units: `uv_per_m` texture repeats per metre, continuous across neighbouring boxes.
/// Boxes with no volume are skipped.
pub fn push_box(mesh: &mut Mesh, min: Vec3, max: Vec3, uv_per_m: f32) {
    let d = max - min;
    if !(d.x > 0.0 && d.y > 0.0 && d.z > 0.0) {
        return;
    }
    let (dx, dy, dz) = (Vec3::X * d.x, Vec3::Y * d.y, Vec3::Z * d.z);
    // (corner, right, up) per face as seen from outside; right x up is the outward normal.
    let faces = [
        (Vec3::new(max.x, min.y, max.z), -dz, dy),
        (min, dz, dy),
        (Vec3::new(min.x, min.y, max.z), dx, dy),
        (Vec3::new(max.x, min.y, min.z), -dx, dy),
        (Vec3::new(min.x, max.y, max.z), dx, -dz),
        (min, dx, dz),
    ];
    if mesh.uvs.len() != mesh.positions.len() {
        mesh.uvs.resize(mesh.positions.len(), Vec2::ZERO);
    }
    for (o, right, up) in faces {
        let (r, u) = (right.normalize(), up.normalize());
        let base = mesh.positions.len() as u32;
        for p in [o, o + right, o + right + up, o + up] {
            mesh.positions.push(p);
            // v runs down the image while the face's "up" runs up.
            mesh.uvs.push(Vec2::new(p.dot(r), -p.dot(u)) * uv_per_m);
        }
        mesh.indices.push([base, base + 1, base + 2]);
        mesh.indices.push([base, base + 2, base + 3]);
    }
}

/// Collects boxes into one mesh per material.
#[derive(Default)]
pub struct SceneBuilder {
    meshes: Vec<Mesh>,
    materials: Vec<Material>,
    uv_per_m: Vec<f32>,
}

impl SceneBuilder {
    /// Adds a material; `repeat_m` is the world size of one texture repeat.
    pub fn material(&mut self, name: &str, texture: usize, tint: [f32; 3], repeat_m: f32) -> usize {
        let id = self.materials.len();
        self.materials.push(Material {
            name: name.into(),
            base_color: tint,
            texture: Some(texture),
        });
        self.meshes.push(Mesh {
            name: name.into(),
            material: id,
            ..Default::default()
        });
        self.uv_per_m.push(1.0 / repeat_m);
        id
    }

    pub fn add_box(&mut self, material: usize, min: Vec3, max: Vec3) {
        push_box(
            &mut self.meshes[material],
            min,
            max,
            self.uv_per_m[material],
        );
    }

    /// The scene, without the meshes of materials nothing used.
    pub fn finish(self, name: &str, textures: Vec<Texture>) -> Scene {
        let meshes = self
            .meshes
            .into_iter()
            .filter(|m| !m.indices.is_empty())
            .collect();
        Scene {
            name: name.into(),
            meshes,
            materials: self.materials,
            textures,
        }
    }
}

/// The furniture's material roles; [`FurnitureMaterials`] maps them to scene materials.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Slot {
    Wood,
    DarkWood,
    FabricA,
    FabricB,
    Leaves,
    Ceramic,
    Dark,
    Cardboard,
    Rug,
}

/// Scene material index per [`Slot`] (indexed by `slot as usize`).
pub struct FurnitureMaterials(pub [usize; 9]);

/// One room to furnish, in world metres on the floor plane (x, z).
pub struct RoomPlan<'a> {
    pub kind: RoomKind,
    /// Free floor inside the walls.
    pub min: Vec2,
    pub max: Vec2,
    pub ceiling_m: f32,
    /// Rectangles in front of doors that must stay empty.
    pub keep_out: &'a [(Vec2, Vec2)],
    /// Points just inside each door, which must stay connected to each other.
    pub entries: &'a [Vec2],
}

type LocalBox = (Slot, Vec3, Vec3);

/// A piece in its own frame: x in [0, w] across, back at z = 0, front towards +z, floor at y = 0.
struct Piece {
    w: f32,
    d: f32,
    boxes: Vec<LocalBox>,
}

impl Piece {
    fn new(w: f32, d: f32) -> Self {
        Self {
            w,
            d,
            boxes: Vec::new(),
        }
    }
    fn add(&mut self, slot: Slot, min: [f32; 3], max: [f32; 3]) {
        self.boxes.push((slot, Vec3::from(min), Vec3::from(max)));
    }
}

#[derive(Clone, Copy)]
enum Anchor {
    /// Back against a wall, anywhere along it.
    Wall,
    /// Back against a wall, in a corner.
    Corner,
    /// Anywhere, away from the walls.
    Free,
}

/// Clearance the agent needs around obstacles on the planning grid (its radius plus a margin).
const AGENT_R_M: f32 = 0.2;
const GRID_M: f32 = 0.1;
/// Boxes whose bottom is above the agent's height never block it (upper cabinets, mirrors).
const AGENT_TOP_M: f32 = 0.88;

fn overlap2(a: (Vec2, Vec2), b: (Vec2, Vec2)) -> bool {
    a.0.x < b.1.x - 1e-4 && b.0.x < a.1.x - 1e-4 && a.0.y < b.1.y - 1e-4 && b.0.y < a.1.y - 1e-4
}

fn xz(b: &(Vec3, Vec3)) -> (Vec2, Vec2) {
    (Vec2::new(b.0.x, b.0.z), Vec2::new(b.1.x, b.1.z))
}

struct Planner<'a> {
    room: &'a RoomPlan<'a>,
    placed: Vec<(Vec3, Vec3)>,
    blocking: Vec<(Vec2, Vec2)>,
    out: Vec<LocalBox>,
    free_when_empty: usize,
    min_reachable: f32,
}

impl<'a> Planner<'a> {
    fn new(room: &'a RoomPlan<'a>) -> Self {
        let mut p = Self {
            room,
            placed: vec![],
            blocking: vec![],
            out: vec![],
            free_when_empty: 0,
            min_reachable: 0.0,
        };
        p.free_when_empty = p.reachable(&[]).1;
        p.min_reachable = if room.kind == RoomKind::Bath {
            0.35
        } else {
            0.5
        };
        p
    }

    /// Grid flood fill from the first entry: (all entries reached, cells reached).
    fn reachable(&self, blocking: &[(Vec2, Vec2)]) -> (bool, usize) {
        let (lo, hi) = (self.room.min, self.room.max);
        let nx = ((hi.x - lo.x) / GRID_M).floor().max(0.0) as usize;
        let nz = ((hi.y - lo.y) / GRID_M).floor().max(0.0) as usize;
        let centre = |i: usize, j: usize| {
            lo + Vec2::new((i as f32 + 0.5) * GRID_M, (j as f32 + 0.5) * GRID_M)
        };
        let free: Vec<bool> = (0..nx * nz)
            .map(|k| {
                let p = centre(k % nx, k / nx);
                let inside = p.cmpge(lo + AGENT_R_M).all() && p.cmple(hi - AGENT_R_M).all();
                inside
                    && blocking
                        .iter()
                        .all(|(a, b)| p.clamp(*a, *b).distance(p) >= AGENT_R_M)
            })
            .collect();
        let cell_of = |p: Vec2| {
            let i = (((p.x - lo.x) / GRID_M) as usize).min(nx.saturating_sub(1));
            let j = (((p.y - lo.y) / GRID_M) as usize).min(nz.saturating_sub(1));
            j * nx + i
        };
        let Some(&start) = self.room.entries.first() else {
            return (true, free.iter().filter(|f| **f).count());
        };
        let mut seen = vec![false; nx * nz];
        let mut stack = vec![cell_of(start)];
        let mut count = 0;
        while let Some(k) = stack.pop() {
            if k >= free.len() || seen[k] || !free[k] {
                continue;
            }
            seen[k] = true;
            count += 1;
            let (i, j) = (k % nx, k / nx);
            if i > 0 {
                stack.push(k - 1)
            }
            if i + 1 < nx {
                stack.push(k + 1)
            }
            if j > 0 {
                stack.push(k - nx)
            }
            if j + 1 < nz {
                stack.push(k + nx)
            }
        }
        let all = self
            .room
            .entries
            .iter()
            .all(|e| seen.get(cell_of(*e)).copied().unwrap_or(false));
        (all, count)
    }

    /// Tries `tries` random poses of freshly drawn pieces; keeps the first that fits.
    fn place(
        &mut self,
        rng: &mut Rng,
        tries: usize,
        anchor: Anchor,
        make: impl Fn(&mut Rng) -> Piece,
    ) -> bool {
        let (lo, hi) = (self.room.min, self.room.max);
        let size = hi - lo;
        for _ in 0..tries {
            let piece = make(rng);
            const GAP_M: f32 = 0.02; // off the wall, so back faces never touch the wall's face
            let side = rng.below(4);
            let along = if side < 2 { size.x } else { size.y };
            let (w, d) = (piece.w, piece.d + GAP_M);
            let map: Box<dyn Fn(Vec3) -> Vec3> = match anchor {
                Anchor::Free => {
                    let swap = rng.bernoulli(0.5);
                    let (fw, fd) = if swap { (d, w) } else { (w, d) };
                    let margin = 0.35;
                    if fw + 2.0 * margin > size.x || fd + 2.0 * margin > size.y {
                        continue;
                    }
                    let o = lo
                        + Vec2::new(
                            rng.range(margin as f64, (size.x - fw - margin) as f64) as f32,
                            rng.range(margin as f64, (size.y - fd - margin) as f64) as f32,
                        );
                    Box::new(move |p: Vec3| {
                        if swap {
                            Vec3::new(o.x + p.z, p.y, o.y + p.x)
                        } else {
                            Vec3::new(o.x + p.x, p.y, o.y + p.z)
                        }
                    })
                }
                Anchor::Wall | Anchor::Corner => {
                    let depth_room = if side < 2 { size.y } else { size.x };
                    if w + 2.0 * GAP_M > along || d > depth_room {
                        continue;
                    }
                    let a = match anchor {
                        Anchor::Corner if rng.bernoulli(0.5) => GAP_M,
                        Anchor::Corner => along - w - GAP_M,
                        _ => rng.range(GAP_M as f64, (along - w - GAP_M) as f64) as f32,
                    };
                    // Reflections as well as rotations: a box stays a box either way.
                    Box::new(move |p: Vec3| {
                        let z = p.z + GAP_M;
                        match side {
                            0 => Vec3::new(lo.x + a + p.x, p.y, lo.y + z),
                            1 => Vec3::new(lo.x + a + (w - p.x), p.y, hi.y - z),
                            2 => Vec3::new(lo.x + z, p.y, lo.y + a + (w - p.x)),
                            _ => Vec3::new(hi.x - z, p.y, lo.y + a + p.x),
                        }
                    })
                }
            };
            let world: Vec<LocalBox> = piece
                .boxes
                .iter()
                .map(|(s, a, b)| {
                    let (pa, pb) = (map(*a), map(*b));
                    (*s, pa.min(pb), pa.max(pb))
                })
                .collect();
            if self.fits(&world) {
                for (_, a, b) in &world {
                    self.placed.push((*a, *b));
                    if a.y < AGENT_TOP_M {
                        self.blocking.push(xz(&(*a, *b)));
                    }
                }
                self.out.extend(world);
                return true;
            }
        }
        false
    }

    fn fits(&self, world: &[LocalBox]) -> bool {
        let (lo, hi) = (self.room.min - 1e-3, self.room.max + 1e-3);
        for (_, a, b) in world {
            let r = xz(&(*a, *b));
            if r.0.cmplt(lo).any()
                || r.1.cmpgt(hi).any()
                || self.room.keep_out.iter().any(|k| overlap2(r, *k))
            {
                return false;
            }
            let hit3 =
                |p: &(Vec3, Vec3)| overlap2(r, xz(p)) && a.y < p.1.y - 1e-4 && p.0.y < b.y - 1e-4;
            if self.placed.iter().any(hit3) {
                return false;
            }
        }
        let mut blocking = self.blocking.clone();
        blocking.extend(
            world
                .iter()
                .filter(|(_, a, _)| a.y < AGENT_TOP_M)
                .map(|(_, a, b)| xz(&(*a, *b))),
        );
        let (all, count) = self.reachable(&blocking);
        all && count as f32 >= self.min_reachable * self.free_when_empty as f32
    }
}

/// Furnishes one room according to its kind and appends the boxes to the builder.
pub fn furnish(b: &mut SceneBuilder, mats: &FurnitureMaterials, room: &RoomPlan, rng: &mut Rng) {
    use pieces as fp;
    let mut p = Planner::new(room);
    let top = room.ceiling_m - 0.15;
    let mut rug = None;
    match room.kind {
        RoomKind::Living => {
            if rng.bernoulli(0.6) {
                rug = Some(fp::rug(rng));
            }
            p.place(rng, 40, Anchor::Wall, fp::sofa_with_table);
            p.place(rng, 30, Anchor::Wall, fp::tv_stand);
            p.place(rng, 30, Anchor::Wall, |r| fp::bookshelf(r, top));
            if rng.bernoulli(0.6) {
                p.place(rng, 20, Anchor::Wall, fp::armchair);
            }
            for _ in 0..1 + rng.below(2) {
                p.place(rng, 15, Anchor::Corner, fp::plant);
            }
        }
        RoomKind::Kitchen => {
            p.place(rng, 40, Anchor::Wall, |r| fp::kitchen_run(r, top));
            p.place(rng, 40, Anchor::Free, fp::dining_set);
            if rng.bernoulli(0.5) {
                p.place(rng, 15, Anchor::Corner, fp::plant);
            }
        }
        RoomKind::Bedroom => {
            if rng.bernoulli(0.4) {
                rug = Some(fp::rug(rng));
            }
            p.place(rng, 40, Anchor::Wall, fp::bed);
            p.place(rng, 30, Anchor::Wall, |r| fp::wardrobe(r, top));
            for _ in 0..rng.below(3) {
                p.place(rng, 15, Anchor::Wall, fp::nightstand);
            }
            if rng.bernoulli(0.5) {
                p.place(rng, 20, Anchor::Wall, fp::desk_with_chair);
            }
            if rng.bernoulli(0.4) {
                p.place(rng, 20, Anchor::Wall, |r| fp::bookshelf(r, top));
            }
        }
        RoomKind::Bath => {
            p.place(rng, 40, Anchor::Corner, fp::bathtub);
            p.place(rng, 30, Anchor::Wall, fp::toilet);
            p.place(rng, 30, Anchor::Wall, fp::sink);
        }
        RoomKind::Corridor => {
            if rng.bernoulli(0.5) {
                p.place(rng, 15, Anchor::Wall, fp::sideboard);
            }
        }
    }
    if rng.bernoulli(0.5) {
        p.place(rng, 15, Anchor::Corner, fp::plant);
    }
    if rng.bernoulli(0.5) && room.kind != RoomKind::Bath {
        p.place(rng, 15, Anchor::Wall, fp::box_stack);
    }
    if let Some(r) = rug {
        // Rugs are thinner than the agent's clearance, so they neither block nor get blocked.
        let (w, d) = (
            r.w.min(room.max.x - room.min.x - 1.0),
            r.d.min(room.max.y - room.min.y - 1.0),
        );
        if w > 0.6 && d > 0.6 {
            let c = (room.min + room.max) * 0.5;
            b.add_box(
                mats.0[Slot::Rug as usize],
                Vec3::new(c.x - w / 2.0, 0.0, c.y - d / 2.0),
                Vec3::new(c.x + w / 2.0, 0.012, c.y + d / 2.0),
            );
        }
    }
    for (slot, a, c) in p.out {
        b.add_box(mats.0[slot as usize], a, c);
    }
}
