//! The furniture pieces, each a handful of boxes in its own frame (x across, back at z = 0, front
//! towards +z, metres): realistic sizes drawn at random, shapes kept to what a depth camera notices.

use super::{Piece, Slot};
use crate::rng::Rng;

fn rf(rng: &mut Rng, lo: f32, hi: f32) -> f32 {
    rng.range(lo as f64, hi as f64) as f32
}

/// Four square legs under the rectangle `[x0, z0, x1, z1]`, from the floor to `top`.
fn legs(p: &mut Piece, slot: Slot, [x0, z0, x1, z1]: [f32; 4], top: f32, leg: f32) {
    for (x, z) in [
        (x0, z0),
        (x1 - leg, z0),
        (x0, z1 - leg),
        (x1 - leg, z1 - leg),
    ] {
        p.add(slot, [x, 0.0, z], [x + leg, top, z + leg]);
    }
}

/// A chair whose seat spans `[x0, x0 + 0.44] x [z0, z0 + 0.44]`, backrest on the far side from the
/// table (`back_at_far_z`: the backrest is at the larger z).
fn chair(p: &mut Piece, x0: f32, z0: f32, back_at_far_z: bool) {
    let s = 0.44;
    legs(p, Slot::DarkWood, [x0, z0, x0 + s, z0 + s], 0.43, 0.035);
    p.add(Slot::Wood, [x0, 0.43, z0], [x0 + s, 0.47, z0 + s]);
    let (b0, b1) = if back_at_far_z {
        (z0 + s - 0.04, z0 + s)
    } else {
        (z0, z0 + 0.04)
    };
    p.add(Slot::Wood, [x0, 0.47, b0], [x0 + s, 0.9, b1]);
}

fn sofa_body(p: &mut Piece, w: f32, d: f32, seats: usize) {
    p.add(Slot::FabricA, [0.0, 0.08, 0.0], [w, 0.42, d]);
    p.add(Slot::FabricA, [0.0, 0.42, 0.0], [w, 0.85, 0.22]);
    p.add(Slot::FabricA, [0.0, 0.42, 0.22], [0.18, 0.62, d]);
    p.add(Slot::FabricA, [w - 0.18, 0.42, 0.22], [w, 0.62, d]);
    legs(p, Slot::Dark, [0.05, 0.05, w - 0.05, d - 0.05], 0.08, 0.05);
    let cw = (w - 0.36) / seats as f32;
    for i in 0..seats {
        let x = 0.18 + i as f32 * cw;
        p.add(
            Slot::FabricB,
            [x + 0.01, 0.42, 0.23],
            [x + cw - 0.01, 0.53, d - 0.02],
        );
    }
}

/// A sofa with a coffee table in front of it.
pub fn sofa_with_table(rng: &mut Rng) -> Piece {
    let (w, d) = (rf(rng, 1.7, 2.3), rf(rng, 0.85, 0.95));
    let (tw, td, gap) = (rf(rng, 0.9, 1.2), rf(rng, 0.5, 0.65), rf(rng, 0.4, 0.5));
    let mut p = Piece::new(w, d + gap + td);
    sofa_body(&mut p, w, d, 2 + rng.below(2));
    let (x0, z0) = ((w - tw) / 2.0, d + gap);
    p.add(Slot::Wood, [x0, 0.38, z0], [x0 + tw, 0.42, z0 + td]);
    legs(
        &mut p,
        Slot::Wood,
        [x0 + 0.03, z0 + 0.03, x0 + tw - 0.03, z0 + td - 0.03],
        0.38,
        0.05,
    );
    p
}

pub fn armchair(rng: &mut Rng) -> Piece {
    let (w, d) = (rf(rng, 0.8, 0.95), rf(rng, 0.8, 0.9));
    let mut p = Piece::new(w, d);
    sofa_body(&mut p, w, d, 1);
    p
}

/// A low cabinet with a television on a foot.
pub fn tv_stand(rng: &mut Rng) -> Piece {
    let (w, d) = (rf(rng, 1.2, 1.8), 0.42);
    let mut p = Piece::new(w, d);
    p.add(Slot::DarkWood, [0.0, 0.0, 0.0], [w, 0.5, d]);
    let (tw, th) = (rf(rng, 0.9, w.min(1.4)), rf(rng, 0.55, 0.8));
    let x0 = (w - tw) / 2.0;
    p.add(
        Slot::Dark,
        [w / 2.0 - 0.15, 0.5, 0.1],
        [w / 2.0 + 0.15, 0.52, 0.3],
    );
    p.add(
        Slot::Dark,
        [w / 2.0 - 0.03, 0.52, 0.12],
        [w / 2.0 + 0.03, 0.66, 0.16],
    );
    p.add(Slot::Dark, [x0, 0.66, 0.08], [x0 + tw, 0.66 + th, 0.13]);
    p
}

/// A bookcase with shelves and rows of books.
pub fn bookshelf(rng: &mut Rng, max_h: f32) -> Piece {
    let (w, d, h) = (rf(rng, 0.8, 1.6), 0.34, rf(rng, 1.7, 2.1).min(max_h));
    let mut p = Piece::new(w, d);
    p.add(Slot::Wood, [0.0, 0.0, 0.0], [0.03, h, d]);
    p.add(Slot::Wood, [w - 0.03, 0.0, 0.0], [w, h, d]);
    p.add(Slot::Wood, [0.03, 0.0, 0.0], [w - 0.03, h, 0.02]);
    let shelves = 4 + rng.below(2);
    let step = (h - 0.03) / shelves as f32;
    let book_slots = [
        Slot::FabricA,
        Slot::FabricB,
        Slot::Cardboard,
        Slot::DarkWood,
        Slot::Ceramic,
    ];
    for k in 0..=shelves {
        let y = k as f32 * step;
        p.add(Slot::Wood, [0.03, y, 0.02], [w - 0.03, y + 0.03, d]);
        if k == shelves {
            break;
        }
        let mut x = 0.03 + rf(rng, 0.0, 0.15);
        while x < w - 0.25 {
            let (bw, bh) = (
                rf(rng, 0.08, 0.35).min(w - 0.03 - x),
                rf(rng, 0.5, 0.9) * (step - 0.05),
            );
            let slot = book_slots[rng.below(book_slots.len())];
            p.add(
                slot,
                [x, y + 0.03, 0.04],
                [x + bw, y + 0.03 + bh, d - rf(rng, 0.04, 0.1)],
            );
            x += bw + rf(rng, 0.0, 0.2);
        }
    }
    p
}

/// Base cabinets with a worktop, sink and hob, wall cabinets above, and a fridge at one end.
pub fn kitchen_run(rng: &mut Rng, max_h: f32) -> Piece {
    let units = 2 + rng.below(4);
    let uw = 0.6;
    let run = units as f32 * uw;
    let (fw, w) = (0.66, run + 0.68);
    let mut p = Piece::new(w, 0.65);
    let front = if rng.bernoulli(0.5) {
        Slot::Wood
    } else {
        Slot::Ceramic
    };
    p.add(Slot::Dark, [0.0, 0.0, 0.0], [run, 0.1, 0.52]);
    let upper_top = 2.15f32.min(max_h);
    for i in 0..units {
        let x = i as f32 * uw;
        p.add(front, [x + 0.005, 0.1, 0.0], [x + uw - 0.005, 0.88, 0.58]);
        p.add(
            Slot::Dark,
            [x + uw / 2.0 - 0.1, 0.78, 0.58],
            [x + uw / 2.0 + 0.1, 0.8, 0.6],
        );
        if upper_top > 1.7 {
            p.add(
                front,
                [x + 0.005, 1.45, 0.0],
                [x + uw - 0.005, upper_top, 0.35],
            );
        }
    }
    p.add(Slot::DarkWood, [0.0, 0.88, 0.0], [run, 0.92, 0.62]);
    let sink = rng.below(units) as f32 * uw;
    p.add(
        Slot::Ceramic,
        [sink + 0.08, 0.92, 0.1],
        [sink + uw - 0.08, 0.935, 0.5],
    );
    let hob = (sink + uw) % run;
    p.add(
        Slot::Dark,
        [hob + 0.03, 0.92, 0.06],
        [hob + uw - 0.03, 0.93, 0.56],
    );
    p.add(
        Slot::Ceramic,
        [run + 0.02, 0.0, 0.0],
        [run + 0.02 + fw, 1.85f32.min(max_h), 0.65],
    );
    p.add(Slot::Dark, [run + 0.06, 1.0, 0.65], [run + 0.09, 1.5, 0.67]);
    p
}

/// A dining table with chairs on both long sides.
pub fn dining_set(rng: &mut Rng) -> Piece {
    let (tw, td) = (rf(rng, 1.1, 1.7), rf(rng, 0.8, 0.95));
    let out = 0.34; // how far a chair sticks out from under the table
    let mut p = Piece::new(tw, td + 2.0 * out);
    p.add(Slot::Wood, [0.0, 0.71, out], [tw, 0.75, out + td]);
    legs(
        &mut p,
        Slot::Wood,
        [0.04, out + 0.04, tw - 0.04, out + td - 0.04],
        0.71,
        0.06,
    );
    let per_side = if tw > 1.4 { 2 } else { 1 };
    for i in 0..per_side {
        let x = (i as f32 + 0.5) * tw / per_side as f32 - 0.22;
        chair(&mut p, x, 0.0, false);
        chair(&mut p, x, out + td + out - 0.44, true);
    }
    p
}

pub fn bed(rng: &mut Rng) -> Piece {
    let w = if rng.bernoulli(0.6) {
        rf(rng, 1.4, 1.8)
    } else {
        rf(rng, 0.9, 1.0)
    };
    let l = rf(rng, 2.0, 2.1);
    let mut p = Piece::new(w, l);
    p.add(Slot::DarkWood, [0.0, 0.0, 0.0], [w, 0.3, l]);
    p.add(
        Slot::DarkWood,
        [0.0, 0.0, 0.0],
        [w, rf(rng, 0.8, 1.1), 0.06],
    );
    p.add(Slot::Ceramic, [0.03, 0.3, 0.08], [w - 0.03, 0.52, l - 0.03]);
    p.add(
        Slot::FabricA,
        [0.02, 0.4, rf(rng, 0.6, 0.9)],
        [w - 0.02, 0.56, l - 0.01],
    );
    let pillows = if w > 1.2 { 2 } else { 1 };
    let pw = (w - 0.1) / pillows as f32;
    for i in 0..pillows {
        let x = 0.05 + i as f32 * pw;
        p.add(
            Slot::FabricB,
            [x + 0.03, 0.52, 0.1],
            [x + pw - 0.03, 0.64, 0.45],
        );
    }
    p
}

/// A bedside table with a lamp.
pub fn nightstand(rng: &mut Rng) -> Piece {
    let (w, d) = (rf(rng, 0.4, 0.5), 0.4);
    let mut p = Piece::new(w, d);
    p.add(Slot::Wood, [0.0, 0.0, 0.0], [w, 0.5, d]);
    p.add(
        Slot::Dark,
        [w / 2.0 - 0.08, 0.35, d],
        [w / 2.0 + 0.08, 0.37, d + 0.02],
    );
    p.add(
        Slot::Dark,
        [w / 2.0 - 0.02, 0.5, 0.18],
        [w / 2.0 + 0.02, 0.75, 0.22],
    );
    p.add(
        Slot::FabricB,
        [w / 2.0 - 0.12, 0.72, 0.08],
        [w / 2.0 + 0.12, 0.9, 0.32],
    );
    p
}

pub fn wardrobe(rng: &mut Rng, max_h: f32) -> Piece {
    let (w, h) = (rf(rng, 1.0, 2.0), rf(rng, 1.9, 2.2).min(max_h));
    let mut p = Piece::new(w, 0.62);
    p.add(Slot::Wood, [0.0, 0.0, 0.0], [w, h, 0.58]);
    let doors = if w > 1.4 { 3 } else { 2 };
    let dw = w / doors as f32;
    for i in 0..doors {
        let x = i as f32 * dw;
        p.add(
            Slot::Wood,
            [x + 0.005, 0.03, 0.58],
            [x + dw - 0.005, h - 0.03, 0.6],
        );
        let hx = if i % 2 == 0 { x + dw - 0.06 } else { x + 0.04 };
        p.add(Slot::Dark, [hx, 0.9, 0.6], [hx + 0.02, 1.2, 0.62]);
    }
    p
}

pub fn desk_with_chair(rng: &mut Rng) -> Piece {
    let w = rf(rng, 1.0, 1.4);
    let mut p = Piece::new(w, 0.95);
    p.add(Slot::Wood, [0.0, 0.72, 0.0], [w, 0.75, 0.6]);
    p.add(Slot::Wood, [0.0, 0.0, 0.0], [0.03, 0.72, 0.6]);
    p.add(Slot::Wood, [w - 0.03, 0.0, 0.0], [w, 0.72, 0.6]);
    p.add(
        Slot::Dark,
        [w * 0.3, 0.75, 0.1],
        [w * 0.3 + 0.4, 0.77, 0.35],
    );
    chair(&mut p, w / 2.0 - 0.22, 0.51, true);
    p
}

/// A bathtub: a floor and four rims, open at the top.
pub fn bathtub(rng: &mut Rng) -> Piece {
    let (l, d, h, t) = (rf(rng, 1.5, 1.7), rf(rng, 0.7, 0.75), 0.55, 0.08);
    let mut p = Piece::new(l, d);
    p.add(Slot::Ceramic, [0.0, 0.0, 0.0], [l, 0.12, d]);
    p.add(Slot::Ceramic, [0.0, 0.12, 0.0], [l, h, t]);
    p.add(Slot::Ceramic, [0.0, 0.12, d - t], [l, h, d]);
    p.add(Slot::Ceramic, [0.0, 0.12, t], [t, h, d - t]);
    p.add(Slot::Ceramic, [l - t, 0.12, t], [l, h, d - t]);
    p
}

pub fn toilet(_rng: &mut Rng) -> Piece {
    let mut p = Piece::new(0.4, 0.7);
    p.add(Slot::Ceramic, [0.0, 0.0, 0.0], [0.4, 0.8, 0.18]);
    p.add(Slot::Ceramic, [0.06, 0.0, 0.18], [0.34, 0.38, 0.66]);
    p.add(Slot::Ceramic, [0.04, 0.38, 0.2], [0.36, 0.42, 0.7]);
    p
}

/// A vanity unit with a basin and a mirror above.
pub fn sink(rng: &mut Rng) -> Piece {
    let w = rf(rng, 0.6, 0.9);
    let mut p = Piece::new(w, 0.47);
    p.add(Slot::Wood, [0.0, 0.0, 0.0], [w, 0.8, 0.45]);
    p.add(Slot::Ceramic, [0.03, 0.8, 0.03], [w - 0.03, 0.88, 0.47]);
    p.add(Slot::Dark, [0.05, 1.15, 0.0], [w - 0.05, 1.85, 0.02]);
    p
}

/// A shallow cabinet for a corridor.
pub fn sideboard(rng: &mut Rng) -> Piece {
    let (w, h) = (rf(rng, 0.6, 1.2), rf(rng, 0.8, 1.0));
    let mut p = Piece::new(w, 0.3);
    p.add(Slot::DarkWood, [0.0, 0.0, 0.0], [w, h, 0.3]);
    p.add(
        Slot::Ceramic,
        [w * 0.2, h, 0.1],
        [w * 0.2 + 0.12, h + 0.25, 0.22],
    );
    p
}

/// A pot with crossed leaf blades and a tuft on top.
pub fn plant(rng: &mut Rng) -> Piece {
    let (s, h) = (rf(rng, 0.4, 0.6), rf(rng, 0.7, 1.5));
    let c = s / 2.0;
    let mut p = Piece::new(s, s);
    let pot = if rng.bernoulli(0.5) {
        Slot::Ceramic
    } else {
        Slot::Dark
    };
    p.add(pot, [c - 0.15, 0.0, c - 0.15], [c + 0.15, 0.32, c + 0.15]);
    p.add(Slot::Leaves, [0.0, 0.32, c - 0.015], [s, h, c + 0.015]);
    p.add(Slot::Leaves, [c - 0.015, 0.32, 0.0], [c + 0.015, h, s]);
    p.add(
        Slot::Leaves,
        [c - 0.12, h * 0.75, c - 0.12],
        [c + 0.12, h + 0.15, c + 0.12],
    );
    p
}

/// One to three stacked cardboard boxes.
pub fn box_stack(rng: &mut Rng) -> Piece {
    let (w, d) = (rf(rng, 0.35, 0.7), rf(rng, 0.3, 0.5));
    let mut p = Piece::new(w, d);
    let (mut y, mut bw, mut bd) = (0.0, w, d);
    for _ in 0..1 + rng.below(3) {
        let h = rf(rng, 0.2, 0.45);
        let (dx, dz) = ((w - bw) / 2.0, (d - bd) / 2.0);
        p.add(Slot::Cardboard, [dx, y, dz], [dx + bw, y + h, dz + bd]);
        y += h;
        bw *= rf(rng, 0.7, 0.95);
        bd *= rf(rng, 0.7, 0.95);
    }
    p
}

/// A rug's size only (it is placed centrally by the caller, see `furnish`).
pub fn rug(rng: &mut Rng) -> Piece {
    Piece::new(rf(rng, 1.4, 2.6), rf(rng, 1.0, 1.8))
}
