//! Line of sight over a grid of free cells: whether a straight segment crosses only free cells.
//! Grid coordinates put cell (i, j)'s centre at (i, j); the cell spans +-0.5 around it.

use glam::Vec2;

/// Which cells of an `nx * nz` row-major grid are free, and how far each is from a blocked one.
#[derive(Clone)]
pub(crate) struct CellMask {
    pub nx: usize,
    pub nz: usize,
    free: Vec<bool>,
    /// Chessboard distance in cells to the nearest blocked cell (outside the grid counts as
    /// blocked); 0 on blocked cells. Lets sight checks leap across open floor.
    clear: Vec<u16>,
}

/// The outcome of walking a segment cell by cell for a while.
enum Walk {
    Blocked,
    Arrived,
    /// Still on the way: how far along the segment (in cells) the walk got.
    At(f32),
}

impl CellMask {
    /// Free where the navigation grid has a floor height (NaN marks blocked cells).
    pub fn from_heights(nx: usize, nz: usize, height: &[f32]) -> Self {
        let free: Vec<bool> = height.iter().map(|h| !h.is_nan()).collect();
        let mut clear: Vec<u16> = free.iter().map(|&f| if f { u16::MAX } else { 0 }).collect();
        // Two-pass chessboard distance transform (exact for this metric).
        let at = |c: &Vec<u16>, i: i64, j: i64| {
            if i < 0 || j < 0 || i >= nx as i64 || j >= nz as i64 {
                0
            } else {
                c[j as usize * nx + i as usize]
            }
        };
        for j in 0..nz as i64 {
            for i in 0..nx as i64 {
                let k = j as usize * nx + i as usize;
                let m = [
                    at(&clear, i - 1, j),
                    at(&clear, i - 1, j - 1),
                    at(&clear, i, j - 1),
                    at(&clear, i + 1, j - 1),
                ];
                clear[k] = clear[k].min(m.iter().min().unwrap().saturating_add(1));
            }
        }
        for j in (0..nz as i64).rev() {
            for i in (0..nx as i64).rev() {
                let k = j as usize * nx + i as usize;
                let m = [
                    at(&clear, i + 1, j),
                    at(&clear, i + 1, j + 1),
                    at(&clear, i, j + 1),
                    at(&clear, i - 1, j + 1),
                ];
                clear[k] = clear[k].min(m.iter().min().unwrap().saturating_add(1));
            }
        }
        Self {
            nx,
            nz,
            free,
            clear,
        }
    }

    #[inline]
    pub fn free(&self, i: i64, j: i64) -> bool {
        i >= 0
            && j >= 0
            && (i as usize) < self.nx
            && (j as usize) < self.nz
            && self.free[j as usize * self.nx + i as usize]
    }

    fn clearance(&self, p: Vec2) -> u16 {
        let (i, j) = (p.x.round() as i64, p.y.round() as i64);
        if self.free(i, j) {
            self.clear[j as usize * self.nx + i as usize]
        } else {
            0
        }
    }

    /// True when every cell the segment `a -> b` crosses is free. The ends are taken a hair inside
    /// the segment, so an end on a cell corner counts the cell the segment actually enters.
    /// `check_start` false skips `a`'s own cell (query points slightly off the free cells).
    /// A segment through a cell corner needs both cells beside the corner free: no squeezing
    /// diagonally between two blocked cells, which keeps sight within one 4-connected island.
    pub fn line_of_sight(&self, a: Vec2, b: Vec2, check_start: bool) -> bool {
        let full = a.distance(b);
        if full < 1e-6 {
            return !check_start || self.free(a.x.round() as i64, a.y.round() as i64);
        }
        let dir = (b - a) / full;
        let eps = (1e-3f32).min(0.25 * full);
        let (a, b) = (a + dir * eps, b - dir * eps);
        let len = full - 2.0 * eps;
        if check_start && !self.free(a.x.round() as i64, a.y.round() as i64) {
            return false;
        }
        let mut t = 0.0f32;
        loop {
            let p = a + dir * t;
            // Every cell centre within chessboard distance `c` of p's cell is free, so every cell
            // the segment meets within c - 1.42 of p is free (cell half-diagonals on both ends).
            let jump = self.clearance(p) as f32 - 1.5;
            if jump >= 2.0 {
                t += jump;
                if t >= len {
                    return true;
                }
                continue;
            }
            match self.walk(p, b, 8) {
                Walk::Blocked => return false,
                Walk::Arrived => return true,
                Walk::At(dt) => t += dt.max(1e-4),
            }
        }
    }

    /// Amanatides-Woo traversal from `a` towards `b` over at most `max_cells` cells, checking each
    /// cell entered (not `a`'s own).
    fn walk(&self, a: Vec2, b: Vec2, max_cells: usize) -> Walk {
        let (ua, ub) = (a + 0.5, b + 0.5);
        let (mut i, mut j) = (ua.x.floor() as i64, ua.y.floor() as i64);
        let (ie, je) = (ub.x.floor() as i64, ub.y.floor() as i64);
        let (mut ri, mut rj) = ((ie - i).abs(), (je - j).abs());
        let d = ub - ua;
        let (si, sj) = (
            if d.x > 0.0 { 1 } else { -1 },
            if d.y > 0.0 { 1 } else { -1 },
        );
        let tdx = if d.x != 0.0 {
            1.0 / d.x.abs()
        } else {
            f32::INFINITY
        };
        let tdy = if d.y != 0.0 {
            1.0 / d.y.abs()
        } else {
            f32::INFINITY
        };
        let mut tmx = if d.x > 0.0 {
            (i as f32 + 1.0 - ua.x) * tdx
        } else {
            (ua.x - i as f32) * tdx
        };
        let mut tmy = if d.y > 0.0 {
            (j as f32 + 1.0 - ua.y) * tdy
        } else {
            (ua.y - j as f32) * tdy
        };
        let mut crossed = 0.0f32;
        for _ in 0..max_cells {
            if ri == 0 && rj == 0 {
                return Walk::Arrived;
            }
            if ri > 0 && rj > 0 && (tmx - tmy).abs() <= 1e-5 * tmx.max(tmy).max(1e-3) {
                if !self.free(i + si, j) || !self.free(i, j + sj) {
                    return Walk::Blocked;
                }
                crossed = tmx.max(tmy);
                i += si;
                j += sj;
                ri -= 1;
                rj -= 1;
                tmx += tdx;
                tmy += tdy;
            } else if rj == 0 || (ri > 0 && tmx < tmy) {
                crossed = tmx;
                i += si;
                ri -= 1;
                tmx += tdx;
            } else {
                crossed = tmy;
                j += sj;
                rj -= 1;
                tmy += tdy;
            }
            if !self.free(i, j) {
                return Walk::Blocked;
            }
        }
        if ri == 0 && rj == 0 {
            Walk::Arrived
        } else {
            Walk::At(crossed.min(1.0) * d.length())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mask(rows: &[&str]) -> CellMask {
        let nz = rows.len();
        let nx = rows[0].len();
        let h: Vec<f32> = rows
            .iter()
            .flat_map(|r| r.chars().map(|c| if c == '#' { f32::NAN } else { 0.0 }))
            .collect();
        CellMask::from_heights(nx, nz, &h)
    }

    #[test]
    fn sight_is_blocked_by_walls_and_diagonal_squeezes_but_not_by_open_cells() {
        let m = mask(&["....", ".#..", "....", "...."]);
        assert!(m.line_of_sight(Vec2::new(0.0, 0.0), Vec2::new(3.0, 0.0), true));
        assert!(
            !m.line_of_sight(Vec2::new(0.0, 1.0), Vec2::new(3.0, 1.0), true),
            "wall in the row"
        );
        assert!(
            !m.line_of_sight(Vec2::new(0.0, 0.0), Vec2::new(2.0, 2.0), true),
            "diagonal through the wall"
        );
        assert!(
            !m.line_of_sight(Vec2::new(0.0, 3.0), Vec2::new(3.0, 0.0), true),
            "grazing the wall's corner"
        );
        assert!(
            m.line_of_sight(Vec2::new(0.0, 3.0), Vec2::new(3.0, 1.6), true),
            "below the wall is open"
        );
        let squeeze = mask(&[".#", "#."]);
        assert!(!squeeze.line_of_sight(Vec2::new(0.0, 0.0), Vec2::new(1.0, 1.0), true));
        assert!(
            !m.line_of_sight(Vec2::new(0.0, 0.0), Vec2::new(4.0, 0.0), true),
            "off the grid is blocked"
        );
    }
}
