//! Procedural, seamlessly tileable RGB8 textures (wood, tiles, plaster, brick, carpet, fabric, paint)
//! from periodic value noise, so that every apartment surface carries the detail photometric VO needs.

use super::Texture;
use crate::rng::Rng;
use std::f32::consts::TAU;

/// What a procedural texture imitates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum TextureKind {
    /// Floor planks with seams and grain.
    Wood,
    /// Wood grain without plank seams (furniture panels).
    Veneer,
    /// Square ceramic or stone tiles with grout lines.
    Tiles,
    Plaster,
    Brick,
    Carpet,
    /// Woven upholstery, plain, striped or checked.
    Fabric,
    /// Painted wall with roller stipple and mottling.
    Paint,
}

impl TextureKind {
    pub const ALL: [TextureKind; 8] = [
        TextureKind::Wood,
        TextureKind::Veneer,
        TextureKind::Tiles,
        TextureKind::Plaster,
        TextureKind::Brick,
        TextureKind::Carpet,
        TextureKind::Fabric,
        TextureKind::Paint,
    ];

    /// World size in metres covered by one repeat (1 UV unit), fixed per kind so that the sizes of
    /// planks, bricks and tiles come out realistic and texel density stays consistent.
    pub fn repeat_m(self) -> f32 {
        match self {
            TextureKind::Wood => 1.0,
            TextureKind::Veneer => 0.6,
            TextureKind::Tiles => 1.2,
            TextureKind::Plaster => 1.0,
            TextureKind::Brick => 0.9,
            TextureKind::Carpet => 0.5,
            TextureKind::Fabric => 0.5,
            TextureKind::Paint => 1.0,
        }
    }

    /// The base colours (linear 0-1) [`generate`] draws from.
    pub fn palette(self) -> &'static [[f32; 3]] {
        match self {
            TextureKind::Wood => &[
                [0.70, 0.52, 0.33],
                [0.42, 0.28, 0.17],
                [0.66, 0.60, 0.50],
                [0.60, 0.35, 0.22],
                [0.55, 0.52, 0.48],
            ],
            TextureKind::Veneer => &[
                [0.72, 0.56, 0.38],
                [0.40, 0.27, 0.16],
                [0.78, 0.70, 0.56],
                [0.55, 0.33, 0.20],
            ],
            TextureKind::Tiles => &[
                [0.90, 0.89, 0.86],
                [0.58, 0.58, 0.56],
                [0.74, 0.44, 0.30],
                [0.50, 0.64, 0.76],
                [0.82, 0.74, 0.60],
                [0.32, 0.33, 0.35],
            ],
            TextureKind::Plaster => &[[0.92, 0.91, 0.88], [0.88, 0.84, 0.76], [0.80, 0.80, 0.80]],
            TextureKind::Brick => &[
                [0.62, 0.30, 0.22],
                [0.50, 0.32, 0.24],
                [0.78, 0.66, 0.46],
                [0.88, 0.87, 0.84],
            ],
            TextureKind::Carpet => &[
                [0.55, 0.55, 0.55],
                [0.72, 0.64, 0.52],
                [0.36, 0.42, 0.55],
                [0.40, 0.50, 0.38],
                [0.50, 0.22, 0.25],
            ],
            TextureKind::Fabric => &[
                [0.50, 0.50, 0.52],
                [0.22, 0.28, 0.45],
                [0.78, 0.60, 0.22],
                [0.20, 0.48, 0.50],
                [0.62, 0.32, 0.22],
                [0.84, 0.80, 0.70],
            ],
            TextureKind::Paint => &[
                [0.93, 0.92, 0.89],
                [0.74, 0.82, 0.88],
                [0.74, 0.80, 0.70],
                [0.90, 0.82, 0.70],
                [0.94, 0.89, 0.68],
                [0.78, 0.78, 0.78],
                [0.82, 0.62, 0.52],
            ],
        }
    }
}

/// A `size` x `size` texture of `kind` (size rounded up to a power of two, 8 to 2048), its colour
/// drawn from the kind's palette.
pub fn generate(kind: TextureKind, size: u32, rng: &mut Rng) -> Texture {
    let pal = kind.palette();
    let base = pal[rng.below(pal.len())];
    generate_colored(kind, size, base, rng)
}

/// Like [`generate`] with a given base colour (linear 0-1).
pub fn generate_colored(kind: TextureKind, size: u32, base: [f32; 3], rng: &mut Rng) -> Texture {
    let size = size.clamp(8, 2048).next_power_of_two() as usize;
    match kind {
        TextureKind::Wood => wood(size, base, rng),
        TextureKind::Veneer => veneer(size, base, rng),
        TextureKind::Tiles => tiles(size, base, rng),
        TextureKind::Plaster => plaster(size, base, rng),
        TextureKind::Brick => brick(size, base, rng),
        TextureKind::Carpet => carpet(size, base, rng),
        TextureKind::Fabric => fabric(size, base, rng),
        TextureKind::Paint => paint(size, base, rng),
    }
}

/// Value noise on a `px` x `py` lattice that wraps, so it is periodic with period 1 in u and v.
struct Lattice {
    px: usize,
    py: usize,
    values: Vec<f32>,
}

impl Lattice {
    fn new(px: usize, py: usize, rng: &mut Rng) -> Self {
        let (px, py) = (px.max(1), py.max(1));
        Self {
            px,
            py,
            values: (0..px * py)
                .map(|_| rng.uniform() as f32 * 2.0 - 1.0)
                .collect(),
        }
    }

    /// Smoothly interpolated value in [-1, 1].
    #[inline]
    fn at(&self, u: f32, v: f32) -> f32 {
        let (x, y) = (u * self.px as f32, v * self.py as f32);
        let (xf, yf) = (x.floor(), y.floor());
        let (tx, ty) = (x - xf, y - yf);
        let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
        let (x0, y0) = (wrap(xf as i64, self.px), wrap(yf as i64, self.py));
        let x1 = if x0 + 1 == self.px { 0 } else { x0 + 1 };
        let y1 = if y0 + 1 == self.py { 0 } else { y0 + 1 };
        let (r0, r1) = (y0 * self.px, y1 * self.px);
        let top = self.values[r0 + x0] + sx * (self.values[r0 + x1] - self.values[r0 + x0]);
        let bottom = self.values[r1 + x0] + sx * (self.values[r1 + x1] - self.values[r1 + x0]);
        top + sy * (bottom - top)
    }
}

/// `i` modulo `n`; a loop rather than a division because callers stay within a few periods of
/// [0, n) and this runs several times per pixel.
#[inline]
fn wrap(mut i: i64, n: usize) -> usize {
    let n = n as i64;
    while i < 0 {
        i += n;
    }
    while i >= n {
        i -= n;
    }
    i as usize
}

/// Octaves of [`Lattice`] noise with doubling periods, normalised to [-1, 1].
struct Fbm {
    layers: Vec<(Lattice, f32)>,
}

impl Fbm {
    /// Periods never exceed half the texture size: finer lattices would only alias.
    fn new(px: usize, py: usize, octaves: usize, gain: f32, size: usize, rng: &mut Rng) -> Self {
        let mut layers = Vec::new();
        let mut amp = 1.0;
        for k in 0..octaves {
            let (qx, qy) = ((px << k).min(size / 2), (py << k).min(size / 2));
            layers.push((Lattice::new(qx, qy, rng), amp));
            amp *= gain;
        }
        let norm: f32 = layers.iter().map(|l| l.1).sum();
        layers.iter_mut().for_each(|l| l.1 /= norm);
        Self { layers }
    }

    #[inline]
    fn at(&self, u: f32, v: f32) -> f32 {
        self.layers.iter().map(|(l, a)| a * l.at(u, v)).sum()
    }
}

/// Uniform in [-1, 1).
fn sym(rng: &mut Rng) -> f32 {
    rng.uniform() as f32 * 2.0 - 1.0
}

/// Evaluates `f(u, v)` (pixel centres, u right, v down, both in [0, 1)) into an RGB8 texture.
fn fill(size: usize, mut f: impl FnMut(f32, f32) -> [f32; 3]) -> Texture {
    let mut rgb = Vec::with_capacity(size * size * 3);
    let inv = 1.0 / size as f32;
    for y in 0..size {
        let v = (y as f32 + 0.5) * inv;
        for x in 0..size {
            let c = f((x as f32 + 0.5) * inv, v);
            rgb.extend(
                c.iter()
                    .map(|ch| (ch * 255.0).round().clamp(0.0, 255.0) as u8),
            );
        }
    }
    Texture {
        width: size as u32,
        height: size as u32,
        rgb,
    }
}

fn scale(c: [f32; 3], k: f32) -> [f32; 3] {
    [c[0] * k, c[1] * k, c[2] * k]
}

/// Cell index and position inside it along one axis, `cells` per repeat, shifted by half a cell so
/// that the texture edge falls mid-cell (seams stay inside the image, never at its border).
fn cell(t: f32, cells: usize, shift: f32) -> (usize, f32) {
    let f = t * cells as f32 + 0.5 + shift;
    (
        (f.floor() as i64).rem_euclid(cells as i64) as usize,
        f - f.floor(),
    )
}

fn wood(size: usize, base: [f32; 3], rng: &mut Rng) -> Texture {
    let planks = 4 + rng.below(3);
    // Plank ends stay away from v = 0 so that no seam runs along the texture border.
    let ends: Vec<f32> = (0..planks).map(|_| rng.range(0.08, 0.92) as f32).collect();
    let shade: Vec<f32> = (0..planks).map(|_| 1.0 + 0.12 * sym(rng)).collect();
    let shift: Vec<f32> = (0..planks).map(|_| rng.uniform() as f32).collect();
    let grain = Fbm::new(planks * 6, 1, 5, 0.6, size, rng);
    let figure = Fbm::new(planks * 2, 2, 3, 0.5, size, rng);
    let fine = Lattice::new(size / 2, size / 8, rng);
    let seam = 1.2 / size as f32;
    fill(size, |u, v| {
        let (col, lu) = cell(u, planks, 0.0);
        let vs = v + shift[col];
        let g = grain.at(u, vs);
        let rings = 0.5 + 0.5 * (TAU * (lu * 3.0 + 2.5 * figure.at(u, vs))).sin();
        let mut k = shade[col] * (0.80 + 0.14 * g + 0.10 * rings + 0.06 * fine.at(u, vs));
        let dv = (v - ends[col]).rem_euclid(1.0);
        if lu.min(1.0 - lu) / (planks as f32) < seam || dv.min(1.0 - dv) < seam {
            k *= 0.5;
        }
        // Grain streaks are slightly redder where darker, as in real wood.
        [
            base[0] * k * (1.0 + 0.04 * g),
            base[1] * k,
            base[2] * k * (1.0 - 0.04 * g),
        ]
    })
}

fn veneer(size: usize, base: [f32; 3], rng: &mut Rng) -> Texture {
    let grain = Fbm::new(12, 1, 5, 0.6, size, rng);
    let figure = Fbm::new(3, 2, 3, 0.5, size, rng);
    let fine = Lattice::new(size / 2, size / 8, rng);
    fill(size, |u, v| {
        let g = grain.at(u, v);
        let rings = 0.5 + 0.5 * (TAU * (u * 4.0 + 3.0 * figure.at(u, v))).sin();
        scale(base, 0.78 + 0.20 * g + 0.16 * rings + 0.08 * fine.at(u, v))
    })
}

fn tiles(size: usize, base: [f32; 3], rng: &mut Rng) -> Texture {
    let n = [2, 3, 4][rng.below(3)];
    let half_grout = (0.005 / TextureKind::Tiles.repeat_m()).max(1.0 / size as f32);
    let grout = if rng.bernoulli(0.5) {
        [0.78, 0.77, 0.74]
    } else {
        [0.30, 0.29, 0.28]
    };
    let alt = if rng.bernoulli(0.3) {
        Some(scale(base, 0.72))
    } else {
        None
    };
    let shade: Vec<f32> = (0..n * n).map(|_| 1.0 + 0.06 * sym(rng)).collect();
    let vein = Fbm::new(3, 3, 5, 0.55, size, rng);
    let fine = Lattice::new(size / 2, size / 2, rng);
    fill(size, |u, v| {
        let (iu, lu) = cell(u, n, 0.0);
        let (iv, lv) = cell(v, n, 0.0);
        let f = fine.at(u, v);
        let edge = lu.min(1.0 - lu).min(lv.min(1.0 - lv)) / n as f32;
        if edge < half_grout {
            return scale(grout, 0.9 + 0.1 * f);
        }
        let colour = match alt {
            Some(a) if (iu + iv) % 2 == 1 => a,
            _ => base,
        };
        let w = vein.at(u, v);
        let marble = (0.5 + 0.5 * (TAU * (2.0 * u + v + 1.2 * w)).sin()).powi(6);
        let mut k = shade[iv * n + iu] * (0.90 + 0.10 * w - 0.14 * marble + 0.08 * f);
        if edge < 2.5 * half_grout {
            k *= 0.92; // the bevelled tile edge catches less light
        }
        scale(colour, k)
    })
}

fn plaster(size: usize, base: [f32; 3], rng: &mut Rng) -> Texture {
    let low = Fbm::new(3, 3, 6, 0.6, size, rng);
    let trowel = Fbm::new(6, 6, 3, 0.5, size, rng);
    let fine = Lattice::new(size / 2, size / 2, rng);
    fill(size, |u, v| {
        let ridge = 1.0 - 2.0 * trowel.at(u, v).abs();
        scale(
            base,
            0.86 + 0.10 * low.at(u, v) + 0.05 * ridge + 0.06 * fine.at(u, v),
        )
    })
}

fn brick(size: usize, base: [f32; 3], rng: &mut Rng) -> Texture {
    // 12 rows of 7.5 cm and 4 bricks of 22.5 cm per 0.9 m repeat; an even row count keeps the
    // running bond periodic.
    let (rows, per_row) = (12, 4);
    let half_mortar = (0.005 / TextureKind::Brick.repeat_m()).max(1.0 / size as f32);
    let tone: Vec<[f32; 3]> = (0..rows * per_row)
        .map(|_| {
            let k = 1.0 + 0.14 * sym(rng);
            [k * (1.0 + 0.05 * sym(rng)), k, k * (1.0 + 0.05 * sym(rng))]
        })
        .collect();
    let mortar = [0.72, 0.70, 0.66];
    let surface = Fbm::new(8, 8, 4, 0.55, size, rng);
    let fine = Lattice::new(size / 2, size / 2, rng);
    fill(size, |u, v| {
        let (row, lv) = cell(v, rows, 0.0);
        let (col, lu) = cell(u, per_row, if row % 2 == 1 { 0.5 } else { 0.0 });
        let f = fine.at(u, v);
        let du = lu.min(1.0 - lu) / per_row as f32;
        let dv = lv.min(1.0 - lv) / rows as f32;
        if du.min(dv) < half_mortar {
            return scale(mortar, 0.85 + 0.15 * f);
        }
        let t = tone[row * per_row + col];
        let mut k = 0.86 + 0.10 * surface.at(u, v) + 0.08 * f;
        if du.min(dv) < 2.0 * half_mortar {
            k *= 0.9;
        }
        [base[0] * t[0] * k, base[1] * t[1] * k, base[2] * t[2] * k]
    })
}

fn carpet(size: usize, base: [f32; 3], rng: &mut Rng) -> Texture {
    let low = Fbm::new(4, 4, 3, 0.5, size, rng);
    let fibre = Fbm::new(size / 8, size / 8, 3, 0.7, size, rng);
    let loops = rng.bernoulli(0.4);
    fill(size, |u, v| {
        let mut k = 0.80 + 0.12 * low.at(u, v) + 0.28 * fibre.at(u, v);
        if loops {
            k += 0.06 * (TAU * v * (size / 8) as f32).sin();
        }
        scale(base, k)
    })
}

fn fabric(size: usize, base: [f32; 3], rng: &mut Rng) -> Texture {
    let threads = (size / 8) as f32;
    let pattern = rng.below(3); // plain, stripes, checks
    let stripes = [4.0, 6.0, 8.0][rng.below(3)];
    let second = scale(base, 0.65);
    let low = Fbm::new(4, 4, 3, 0.5, size, rng);
    let fine = Lattice::new(size / 2, size / 2, rng);
    fill(size, |u, v| {
        let weave = (TAU * u * threads).sin() * (TAU * v * threads).sin();
        let su = (TAU * u * stripes).sin() > 0.3;
        let sv = (TAU * v * stripes).sin() > 0.3;
        let colour = match pattern {
            1 if su => second,
            2 if su != sv => second,
            _ => base,
        };
        scale(
            colour,
            0.80 + 0.12 * weave + 0.10 * low.at(u, v) + 0.08 * fine.at(u, v),
        )
    })
}

fn paint(size: usize, base: [f32; 3], rng: &mut Rng) -> Texture {
    let mottle = Fbm::new(4, 4, 5, 0.55, size, rng);
    let stipple = Fbm::new(size / 8, size / 8, 3, 0.6, size, rng);
    fill(size, |u, v| {
        scale(
            base,
            0.88 + 0.11 * mottle.at(u, v) + 0.08 * stipple.at(u, v),
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn luminance(t: &Texture) -> Vec<f32> {
        t.rgb
            .chunks(3)
            .map(|c| 0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32)
            .collect()
    }

    /// Mean |difference| between two columns (`step` 1) or rows (`step` n) of an n x n image.
    fn line_diff(l: &[f32], n: usize, a: usize, b: usize, rows: bool) -> f32 {
        let px = |line: usize, i: usize| {
            if rows {
                l[line * n + i]
            } else {
                l[i * n + line]
            }
        };
        (0..n).map(|i| (px(a, i) - px(b, i)).abs()).sum::<f32>() / n as f32
    }

    #[test]
    fn every_kind_wraps_around_like_its_interior_neighbours() {
        for kind in TextureKind::ALL {
            for seed in 0..3 {
                let t = generate(kind, 128, &mut Rng::new(seed));
                let (n, l) = (t.width as usize, luminance(&t));
                for rows in [false, true] {
                    let mut inner: Vec<f32> = (0..n - 1)
                        .map(|i| line_diff(&l, n, i, i + 1, rows))
                        .collect();
                    inner.sort_by(f32::total_cmp);
                    // The seam between the last and the first line must look like any pair of
                    // neighbouring lines inside (periodic patterns make the distribution bimodal).
                    let p90 = inner[inner.len() * 9 / 10];
                    let wrap = line_diff(&l, n, n - 1, 0, rows);
                    assert!(
                        wrap <= p90 + 1.0,
                        "{kind:?} seed {seed} rows {rows}: wrap {wrap}, 90th percentile {p90}"
                    );
                }
            }
        }
    }

    #[test]
    fn every_kind_has_detail_everywhere() {
        for (kind, colour) in TextureKind::ALL
            .iter()
            .flat_map(|k| k.palette().iter().map(move |c| (*k, *c)))
        {
            let t = generate_colored(kind, 128, colour, &mut Rng::new(11));
            let (n, l) = (t.width as usize, luminance(&t));
            let mean = l.iter().sum::<f32>() / l.len() as f32;
            let std = (l.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / l.len() as f32).sqrt();
            assert!(std > 4.0, "{kind:?} {colour:?}: luminance std {std}");
            // No flat patches: nearly every 8x8 block must vary on its own.
            let mut flat = 0;
            for by in 0..n / 8 {
                for bx in 0..n / 8 {
                    let block: Vec<f32> = (0..64)
                        .map(|i| l[(by * 8 + i / 8) * n + bx * 8 + i % 8])
                        .collect();
                    let m = block.iter().sum::<f32>() / 64.0;
                    let s = (block.iter().map(|x| (x - m).powi(2)).sum::<f32>() / 64.0).sqrt();
                    flat += (s < 1.0) as usize;
                }
            }
            assert!(
                flat * 20 < (n / 8) * (n / 8),
                "{kind:?} {colour:?}: {flat} flat 8x8 blocks"
            );
        }
    }

    #[test]
    fn same_seed_same_texture_and_sizes_are_powers_of_two() {
        for kind in TextureKind::ALL {
            let a = generate(kind, 64, &mut Rng::new(5));
            assert_eq!(a, generate(kind, 64, &mut Rng::new(5)));
            assert_ne!(a, generate(kind, 64, &mut Rng::new(6)));
            assert_eq!((a.width, a.height, a.rgb.len()), (64, 64, 64 * 64 * 3));
        }
        assert_eq!(
            generate(TextureKind::Paint, 100, &mut Rng::new(1)).width,
            128
        );
    }
}
