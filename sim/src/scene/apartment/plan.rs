//! Floor plans: a footprint cut into rectangular rooms (either rooms along a corridor or a recursive
//! split), joined by doors. Planned on a 0.1 m integer grid so shared walls match exactly.

use super::{ApartmentLayout, Door, RoomKind, RoomRect};
use crate::rng::Rng;
use glam::{Vec2, Vec3};

/// Grid unit: all plan coordinates are integer decimetres.
const DM: f32 = 0.1;
/// Rooms are never narrower than this (dm).
const MIN_ROOM: i32 = 24;
const DOOR_W: i32 = 9;
/// Shortest shared wall that takes a door with margins on both sides (dm).
const MIN_SHARED: i32 = DOOR_W + 1 + 4;

#[derive(Clone, Copy, Debug, PartialEq)]
struct Rd {
    x0: i32,
    z0: i32,
    x1: i32,
    z1: i32,
}

impl Rd {
    fn new(x0: i32, z0: i32, x1: i32, z1: i32) -> Self {
        Self { x0, z0, x1, z1 }
    }
    fn area(self) -> i32 {
        (self.x1 - self.x0) * (self.z1 - self.z0)
    }
}

/// A door at grid point (px, pz) in a wall running along x (`along_x`) or along z.
#[derive(Clone, Copy, Debug)]
struct DoorDm {
    a: usize,
    b: usize,
    along_x: bool,
    px: i32,
    pz: i32,
    width: i32,
}

struct Plan {
    w: i32,
    d: i32,
    rooms: Vec<Rd>,
    kinds: Vec<RoomKind>,
    doors: Vec<DoorDm>,
}

/// Uniform integer in [lo, hi].
fn int(rng: &mut Rng, lo: i32, hi: i32) -> i32 {
    lo + rng.below((hi - lo + 1).max(1) as usize) as i32
}

/// The wall two rooms share: (runs along x, line, lo, hi) along the wall.
fn shared(a: Rd, b: Rd) -> Option<(bool, i32, i32, i32)> {
    let span = |lo0: i32, hi0: i32, lo1: i32, hi1: i32| (lo0.max(lo1), hi0.min(hi1));
    let (along_x, line, (lo, hi)) = if a.x1 == b.x0 || b.x1 == a.x0 {
        (
            false,
            if a.x1 == b.x0 { a.x1 } else { a.x0 },
            span(a.z0, a.z1, b.z0, b.z1),
        )
    } else if a.z1 == b.z0 || b.z1 == a.z0 {
        (
            true,
            if a.z1 == b.z0 { a.z1 } else { a.z0 },
            span(a.x0, a.x1, b.x0, b.x1),
        )
    } else {
        return None;
    };
    (hi > lo).then_some((along_x, line, lo, hi))
}

fn shared_len(a: Rd, b: Rd) -> i32 {
    shared(a, b).map_or(0, |s| s.3 - s.2)
}

/// A door of `width` dm between rooms a and b, kept 0.2 m (or, in tight corridors, 0.1 m) clear
/// of the walls meeting its wall.
fn door_between(rooms: &[Rd], a: usize, b: usize, width: i32, rng: &mut Rng) -> Option<DoorDm> {
    let (along_x, line, lo, hi) = shared(rooms[a], rooms[b])?;
    let half = (width + 1) / 2;
    for margin in [2, 1] {
        let (c0, c1) = (lo + half + margin, hi - half - margin);
        if c0 <= c1 {
            let c = int(rng, c0, c1);
            let (px, pz) = if along_x { (c, line) } else { (line, c) };
            return Some(DoorDm {
                a,
                b,
                along_x,
                px,
                pz,
                width,
            });
        }
    }
    None
}

/// A wide opening if it fits, otherwise a normal door.
fn wide_or_door(rooms: &[Rd], a: usize, b: usize, width: i32, rng: &mut Rng) -> Option<DoorDm> {
    door_between(rooms, a, b, width, rng).or_else(|| door_between(rooms, a, b, DOOR_W, rng))
}

/// A living room across one end, a corridor along the long axis, rooms on one or both sides of it,
/// and sometimes a room across the far end.
fn corridor_plan(w: i32, d: i32, rng: &mut Rng) -> Option<Plan> {
    let xl_max = 60.min(w - 40);
    if xl_max < 35 {
        return None;
    }
    let xl = int(rng, 35, xl_max);
    let cw = int(rng, 12, 15);
    let two = d >= 2 * MIN_ROOM + cw;
    if d < MIN_ROOM + cw {
        return None;
    }
    let (zc, bands) = if two {
        let zc = int(rng, MIN_ROOM, d - cw - MIN_ROOM);
        (zc, vec![(0, zc), (zc + cw, d)])
    } else if rng.bernoulli(0.5) {
        (0, vec![(cw, d)])
    } else {
        (d - cw, vec![(0, d - cw)])
    };
    let xe = if two && w - xl >= 62 && rng.bernoulli(0.5) {
        w - int(rng, 30, 40)
    } else {
        w
    };
    let mut rooms = vec![Rd::new(0, 0, xl, d), Rd::new(xl, zc, xe, zc + cw)];
    let mut kinds = vec![RoomKind::Living, RoomKind::Corridor];
    if xe < w {
        rooms.push(Rd::new(xe, 0, w, d));
        kinds.push(RoomKind::Bedroom);
    }
    let len = xe - xl;
    let mut budget = 7 - rooms.len();
    let first_band_room = rooms.len();
    for (bi, &(z0, z1)) in bands.iter().enumerate() {
        let target = int(rng, 28, 42);
        let bands_left = bands.len() - bi;
        let mut k = ((len + target / 2) / target)
            .max(1)
            .min((budget / bands_left).max(1) as i32);
        let cuts = loop {
            let cuts: Vec<i32> = (0..=k)
                .map(|i| {
                    if i == 0 || i == k {
                        xl + len * i / k
                    } else {
                        xl + len * i / k + int(rng, -3, 3)
                    }
                })
                .collect();
            if cuts.windows(2).all(|c| c[1] - c[0] >= 22) || k == 1 {
                break cuts;
            }
            k -= 1;
        };
        if cuts[1] - cuts[0] < 22 {
            return None;
        }
        for c in cuts.windows(2) {
            rooms.push(Rd::new(c[0], z0, c[1], z1));
            kinds.push(RoomKind::Bedroom);
        }
        budget = budget.saturating_sub(k as usize);
    }
    if rooms.len() - first_band_room < 2 {
        return None;
    }
    // The band room next to the living room is the kitchen; the smallest other one the bath.
    let kitchen = first_band_room;
    kinds[kitchen] = RoomKind::Kitchen;
    let bath = (first_band_room + 1..rooms.len()).min_by_key(|&i| rooms[i].area())?;
    kinds[bath] = RoomKind::Bath;

    let mut doors = vec![door_between(&rooms, 0, 1, cw - 3, rng)?];
    for i in 2..rooms.len() {
        let to_corridor = i != kitchen || rng.bernoulli(0.5);
        if to_corridor {
            doors.push(door_between(&rooms, 1, i, DOOR_W, rng)?);
        }
        if i == kitchen && (!to_corridor || rng.bernoulli(0.5)) {
            let width = if rng.bernoulli(0.5) {
                int(rng, 12, 16)
            } else {
                DOOR_W
            };
            doors.push(wide_or_door(&rooms, 0, i, width, rng)?);
        }
    }
    Some(Plan {
        w,
        d,
        rooms,
        kinds,
        doors,
    })
}

/// Recursive splits of the largest room, doors along a random spanning tree grown from the living
/// room, and a few extra doors that make loops.
fn split_plan(w: i32, d: i32, rng: &mut Rng) -> Option<Plan> {
    let n = ((w * d) as f32 / 1600.0).round().clamp(3.0, 6.0) as usize;
    let mut rooms = vec![Rd::new(0, 0, w, d)];
    while rooms.len() < n {
        let splittable = |r: &Rd| (r.x1 - r.x0).max(r.z1 - r.z0) >= 2 * MIN_ROOM;
        let Some(i) = (0..rooms.len())
            .filter(|&i| splittable(&rooms[i]))
            .max_by_key(|&i| (rooms[i].area(), usize::MAX - i))
        else {
            break;
        };
        let r = rooms[i];
        let along_x = r.x1 - r.x0 >= r.z1 - r.z0;
        let len = if along_x { r.x1 - r.x0 } else { r.z1 - r.z0 };
        // Mean of two uniforms: splits near the middle are likelier.
        let pos =
            MIN_ROOM + (int(rng, 0, len - 2 * MIN_ROOM) + int(rng, 0, len - 2 * MIN_ROOM)) / 2;
        let (a, b) = if along_x {
            (
                Rd::new(r.x0, r.z0, r.x0 + pos, r.z1),
                Rd::new(r.x0 + pos, r.z0, r.x1, r.z1),
            )
        } else {
            (
                Rd::new(r.x0, r.z0, r.x1, r.z0 + pos),
                Rd::new(r.x0, r.z0 + pos, r.x1, r.z1),
            )
        };
        rooms[i] = a;
        rooms.push(b);
    }
    if rooms.len() < 3 {
        return None;
    }
    let m = rooms.len();
    let living = (0..m).max_by_key(|&i| (rooms[i].area(), usize::MAX - i))?;
    let mut visited = vec![false; m];
    visited[living] = true;
    let mut tree = vec![];
    while visited.iter().any(|v| !v) {
        let cands: Vec<(usize, usize)> = (0..m)
            .flat_map(|a| (0..m).map(move |b| (a, b)))
            .filter(|&(a, b)| {
                visited[a] && !visited[b] && shared_len(rooms[a], rooms[b]) >= MIN_SHARED
            })
            .collect();
        if cands.is_empty() {
            return None;
        }
        // Homes open mostly onto the living room: its doors weigh three times as much.
        let weights: Vec<usize> = cands
            .iter()
            .map(|&(a, _)| if a == living { 3 } else { 1 })
            .collect();
        let mut pick = rng.below(weights.iter().sum());
        let k = weights.iter().position(|&wt| {
            if pick < wt {
                true
            } else {
                pick -= wt;
                false
            }
        })?;
        visited[cands[k].1] = true;
        tree.push(cands[k]);
    }
    let degree = |i: usize| tree.iter().filter(|&&(a, b)| a == i || b == i).count();
    let mut kinds = vec![RoomKind::Bedroom; m];
    kinds[living] = RoomKind::Living;
    let others = (0..m).filter(|&i| i != living);
    let bath = others
        .clone()
        .filter(|&i| degree(i) == 1)
        .min_by_key(|&i| rooms[i].area());
    let bath = bath.or_else(|| others.clone().min_by_key(|&i| rooms[i].area()))?;
    kinds[bath] = RoomKind::Bath;
    if m >= 4 {
        let near: Vec<usize> = tree
            .iter()
            .filter_map(|&(a, b)| {
                if a == living {
                    Some(b)
                } else if b == living {
                    Some(a)
                } else {
                    None
                }
            })
            .filter(|&i| i != bath)
            .collect();
        let pool: Vec<usize> = if near.is_empty() {
            others.filter(|&i| i != bath).collect()
        } else {
            near
        };
        kinds[pool[rng.below(pool.len())]] = RoomKind::Kitchen;
    }
    for a in 0..m {
        for b in a + 1..m {
            let in_tree = tree.contains(&(a, b)) || tree.contains(&(b, a));
            let extra =
                !in_tree && a != bath && b != bath && shared_len(rooms[a], rooms[b]) >= MIN_SHARED;
            if extra && rng.bernoulli(0.12) {
                tree.push((a, b));
            }
        }
    }
    let mut doors = vec![];
    for &(a, b) in &tree {
        let open = kinds[a] == RoomKind::Kitchen || kinds[b] == RoomKind::Kitchen;
        let width = if open && rng.bernoulli(0.5) {
            int(rng, 12, 16)
        } else {
            DOOR_W
        };
        doors.push(wide_or_door(&rooms, a, b, width, rng)?);
    }
    Some(Plan {
        w,
        d,
        rooms,
        kinds,
        doors,
    })
}

/// A plain three-room flat, for the (never yet seen) case where no random plan works out.
fn fallback_plan() -> Plan {
    let rooms = vec![
        Rd::new(0, 0, 50, 60),
        Rd::new(50, 0, 90, 35),
        Rd::new(50, 35, 90, 60),
    ];
    let kinds = vec![RoomKind::Living, RoomKind::Bedroom, RoomKind::Bath];
    let doors = vec![
        DoorDm {
            a: 0,
            b: 1,
            along_x: false,
            px: 50,
            pz: 15,
            width: DOOR_W,
        },
        DoorDm {
            a: 0,
            b: 2,
            along_x: false,
            px: 50,
            pz: 48,
            width: DOOR_W,
        },
    ];
    Plan {
        w: 90,
        d: 60,
        rooms,
        kinds,
        doors,
    }
}

/// Mirrors and/or transposes the plan (so corridors and living rooms face every way) and centres
/// the footprint on the origin.
fn orient(p: &mut Plan, rng: &mut Rng) {
    let (w, d) = (p.w, p.d);
    if rng.bernoulli(0.5) {
        p.rooms
            .iter_mut()
            .for_each(|r| *r = Rd::new(w - r.x1, r.z0, w - r.x0, r.z1));
        p.doors.iter_mut().for_each(|dr| dr.px = w - dr.px);
    }
    if rng.bernoulli(0.5) {
        p.rooms
            .iter_mut()
            .for_each(|r| *r = Rd::new(r.x0, d - r.z1, r.x1, d - r.z0));
        p.doors.iter_mut().for_each(|dr| dr.pz = d - dr.pz);
    }
    if rng.bernoulli(0.5) {
        p.rooms
            .iter_mut()
            .for_each(|r| *r = Rd::new(r.z0, r.x0, r.z1, r.x1));
        p.doors.iter_mut().for_each(|dr| {
            (dr.px, dr.pz, dr.along_x) = (dr.pz, dr.px, !dr.along_x);
        });
        (p.w, p.d) = (d, w);
    }
    let (ox, oz) = (p.w / 2, p.d / 2);
    p.rooms
        .iter_mut()
        .for_each(|r| *r = Rd::new(r.x0 - ox, r.z0 - oz, r.x1 - ox, r.z1 - oz));
    p.doors
        .iter_mut()
        .for_each(|dr| (dr.px, dr.pz) = (dr.px - ox, dr.pz - oz));
}

pub(super) fn layout(seed: u64) -> ApartmentLayout {
    let mut rng = Rng::derive(seed, 0x1A40);
    let ceiling_height_m = (rng.range(2.5, 2.8) * 100.0).round() as f32 / 100.0;
    let door_height_m = (rng.range(2.0, 2.1) * 100.0).round() as f32 / 100.0;
    let mut plan = None;
    for _ in 0..64 {
        let (mut w, mut d) = (int(&mut rng, 65, 160), int(&mut rng, 55, 110));
        if w < d {
            std::mem::swap(&mut w, &mut d);
        }
        // 45-140 m^2, in dm^2.
        if !(4500..=14000).contains(&(w * d)) {
            continue;
        }
        plan = if w >= 95 && rng.bernoulli(0.6) {
            corridor_plan(w, d, &mut rng)
        } else {
            split_plan(w, d, &mut rng)
        };
        if plan.is_some() {
            break;
        }
    }
    let mut plan = plan.unwrap_or_else(fallback_plan);
    orient(&mut plan, &mut rng);
    let rooms: Vec<RoomRect> = plan
        .rooms
        .iter()
        .zip(&plan.kinds)
        .map(|(r, &kind)| RoomRect {
            kind,
            min: Vec2::new(r.x0 as f32, r.z0 as f32) * DM,
            max: Vec2::new(r.x1 as f32, r.z1 as f32) * DM,
        })
        .collect();
    let doors = plan
        .doors
        .iter()
        .map(|dr| {
            let (ca, cb) = (rooms[dr.a].center(), rooms[dr.b].center());
            let normal = if dr.along_x {
                Vec3::Z * (cb.z - ca.z).signum()
            } else {
                Vec3::X * (cb.x - ca.x).signum()
            };
            Door {
                center: Vec3::new(dr.px as f32 * DM, 0.0, dr.pz as f32 * DM),
                normal,
                width_m: dr.width as f32 * DM,
                height_m: door_height_m,
                rooms: [dr.a, dr.b],
            }
        })
        .collect();
    ApartmentLayout {
        rooms,
        doors,
        ceiling_height_m,
        wall_thickness_m: 0.1,
    }
}
