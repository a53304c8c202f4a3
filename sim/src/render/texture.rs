//! Textures as the rasterizer samples them: power-of-two mip chains of packed RGBA texels, with
//! wrap-around addressing and bilinear filtering in 8-bit fixed point.

use crate::scene::Texture;

/// A square power-of-two texture with its whole mip chain in one array of `0x00BBGGRR` texels.
/// Level l (side `2^(log2_size - l)`) starts at [`level_offset`]`(log2_size, l)`: a layout whose
/// offsets are shifts, so the shading loop computes texel addresses in SIMD without table look-ups
/// (it spends half a level-0 image of padding).
pub struct MipTexture {
    pub log2_size: u32,
    /// Number of levels: log2_size + 1 (down to 1x1).
    pub levels: u32,
    pub texels: Vec<u32>,
}

/// Offset of level `l` in [`MipTexture::texels`]: `2 * 4^L - 2 * 4^(L - l)`.
#[inline(always)]
pub fn level_offset(log2_size: u32, l: u32) -> u32 {
    (2u32 << (2 * log2_size)) - (2u32 << (2 * (log2_size - l)))
}

fn pack(r: u32, g: u32, b: u32) -> u32 {
    r | (g << 8) | (b << 16)
}

/// Resamples an image to a square power-of-two size with bilinear filtering and wrap-around
/// (textures repeat), so that every texture gets cheap mask addressing.
fn resample_pow2(t: &Texture, n: usize) -> Vec<u32> {
    let (w, h) = (t.width as usize, t.height as usize);
    if w == n && h == n {
        return t
            .rgb
            .chunks_exact(3)
            .map(|p| pack(p[0] as u32, p[1] as u32, p[2] as u32))
            .collect();
    }
    let mut out = Vec::with_capacity(n * n);
    for j in 0..n {
        let y = (j as f32 + 0.5) * h as f32 / n as f32 - 0.5;
        let (y0, fy) = (y.floor(), y - y.floor());
        for i in 0..n {
            let x = (i as f32 + 0.5) * w as f32 / n as f32 - 0.5;
            let (x0, fx) = (x.floor(), x - x.floor());
            let mut acc = [0f32; 3];
            for (dy, wy) in [(0, 1.0 - fy), (1, fy)] {
                for (dx, wx) in [(0, 1.0 - fx), (1, fx)] {
                    let xi = (x0 as i64 + dx).rem_euclid(w as i64) as usize;
                    let yi = (y0 as i64 + dy).rem_euclid(h as i64) as usize;
                    let p = &t.rgb[(yi * w + xi) * 3..][..3];
                    for c in 0..3 {
                        acc[c] += wx * wy * p[c] as f32;
                    }
                }
            }
            let [r, g, b] = acc.map(|v| v.round().clamp(0.0, 255.0) as u32);
            out.push(pack(r, g, b));
        }
    }
    out
}

impl MipTexture {
    pub fn new(t: &Texture) -> Self {
        let n = (t.width.max(t.height) as usize)
            .next_power_of_two()
            .min(2048);
        let log2_size = n.trailing_zeros();
        let mut texels = vec![0u32; 2 * n * n];
        let base = resample_pow2(t, n);
        texels[..n * n].copy_from_slice(&base);
        let mut prev = base;
        for l in 1..=log2_size {
            let (pn, side) = (1usize << (log2_size - l + 1), 1usize << (log2_size - l));
            let mut next = Vec::with_capacity(side * side);
            for j in 0..side {
                for i in 0..side {
                    let mut acc = [0u32; 3];
                    for (x, y) in [
                        (2 * i, 2 * j),
                        (2 * i + 1, 2 * j),
                        (2 * i, 2 * j + 1),
                        (2 * i + 1, 2 * j + 1),
                    ] {
                        let p = prev[y * pn + x];
                        for (c, a) in acc.iter_mut().enumerate() {
                            *a += (p >> (8 * c)) & 0xff;
                        }
                    }
                    next.push(pack((acc[0] + 2) / 4, (acc[1] + 2) / 4, (acc[2] + 2) / 4));
                }
            }
            let o = level_offset(log2_size, l) as usize;
            texels[o..o + side * side].copy_from_slice(&next);
            prev = next;
        }
        Self {
            log2_size,
            levels: log2_size + 1,
            texels,
        }
    }

    /// Bilinear sample at (u, v) (texture repeats) from mip `level` (clamped), as `[r, g, b]` in
    /// 0..=255. The reference for the shading pass's SIMD version of the same arithmetic.
    pub fn sample(&self, u: f32, v: f32, level: u32) -> [u32; 3] {
        let a = TexelAddress::new(
            self.log2_size,
            level.min(self.levels - 1),
            wrap_unit(u),
            wrap_unit(v),
        );
        let t = a.idx.map(|i| self.texels[i as usize]);
        let c = bilinear(t, a.fx, a.fy);
        [c & 0xff, (c >> 8) & 0xff, (c >> 16) & 0xff]
    }
}

/// Wraps a texture coordinate into [0, 1) for repeat addressing. A NaN (from a degenerate
/// triangle) becomes 0, which `clamp` would not do.
#[inline(always)]
#[allow(clippy::manual_clamp)]
pub fn wrap_unit(x: f32) -> f32 {
    (x - x.floor()).max(0.0).min(1.0 - f32::EPSILON / 2.0)
}

/// The four texel indices and the 8-bit blend weights of one bilinear fetch.
#[derive(Clone, Copy, Debug)]
pub struct TexelAddress {
    /// (x0, y0), (x1, y0), (x0, y1), (x1, y1)
    pub idx: [u32; 4],
    pub fx: u32,
    pub fy: u32,
}

impl TexelAddress {
    /// `u`, `v` already wrapped into [0, 1).
    #[inline(always)]
    pub fn new(log2_size: u32, level: u32, u: f32, v: f32) -> Self {
        let s = log2_size - level;
        // 2^s as a float, from its exponent bits.
        let side = f32::from_bits((127 + s) << 23);
        debug_assert!(
            (0.0..1.0).contains(&u) && (0.0..1.0).contains(&v),
            "unwrapped uv ({u}, {v})"
        );
        // SAFETY: u, v in [0, 1) and side <= 2^11 keep both values inside (-2^8, 2^19): no
        // overflow, so the plain conversion (SIMD-friendly, unlike `as`) is exact.
        let (x, y): (i32, i32) = unsafe {
            (
                ((u * side - 0.5) * 256.0).to_int_unchecked(),
                ((v * side - 0.5) * 256.0).to_int_unchecked(),
            )
        };
        let mask = (1i32 << s) - 1;
        let (x0, y0) = ((x >> 8) & mask, (y >> 8) & mask);
        let (x1, y1) = ((x0 + 1) & mask, (y0 + 1) & mask);
        let off = level_offset(log2_size, level);
        let (r0, r1) = (off + ((y0 as u32) << s), off + ((y1 as u32) << s));
        Self {
            idx: [
                r0 + x0 as u32,
                r0 + x1 as u32,
                r1 + x0 as u32,
                r1 + x1 as u32,
            ],
            fx: (x & 0xff) as u32,
            fy: (y & 0xff) as u32,
        }
    }
}

/// Bilinear blend of four packed texels with 8-bit weights. Red and blue share a u32 as two 16-bit
/// lanes (each product stays below 2^16), green rides alone: two multiplies per lerp.
#[inline(always)]
pub fn bilinear(t: [u32; 4], fx: u32, fy: u32) -> u32 {
    const M: u32 = 0x00ff_00ff;
    // + 128 per lane rounds to nearest (the sums stay below 2^16 per lane).
    let lerp = |p: u32, q: u32, f: u32| ((p * (256 - f) + q * f + 0x0080_0080) >> 8) & M;
    let rb = lerp(
        lerp(t[0] & M, t[1] & M, fx),
        lerp(t[2] & M, t[3] & M, fx),
        fy,
    );
    let g = lerp(
        lerp((t[0] >> 8) & M, (t[1] >> 8) & M, fx),
        lerp((t[2] >> 8) & M, (t[3] >> 8) & M, fx),
        fy,
    );
    rb | (g << 8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mip_levels_average_and_bilinear_matches_float_interpolation() {
        let n = 8u32;
        let rgb: Vec<u8> = (0..n * n)
            .flat_map(|i| [(i * 4) as u8, (255 - i * 3) as u8, ((i * 37) % 256) as u8])
            .collect();
        let t = MipTexture::new(&Texture {
            width: n,
            height: n,
            rgb: rgb.clone(),
        });
        assert_eq!(t.levels, 4);
        // The 1x1 level is the (rounded) mean of the image.
        let top = t.texels[level_offset(3, 3) as usize];
        let mean_r = (0..n * n)
            .map(|i| rgb[(i * 3) as usize] as f32)
            .sum::<f32>()
            / 64.0;
        assert!(
            ((top & 0xff) as f32 - mean_r).abs() <= 1.5,
            "{} vs {mean_r}",
            top & 0xff
        );
        // Bilinear at level 0 against a float bilinear with wrap.
        for (u, v) in [
            (0.1f32, 0.2f32),
            (0.53, 0.97),
            (0.999, 0.001),
            (0.0625, 0.0625),
        ] {
            let got = t.sample(u, v, 0);
            let (x, y) = (u * 8.0 - 0.5, v * 8.0 - 0.5);
            let (x0, y0) = (x.floor(), y.floor());
            let (fx, fy) = (x - x0, y - y0);
            for c in 0..3 {
                let at = |i: f32, j: f32| {
                    let (i, j) = (
                        (i as i32).rem_euclid(8) as u32,
                        (j as i32).rem_euclid(8) as u32,
                    );
                    rgb[((j * n + i) * 3) as usize + c] as f32
                };
                let want = at(x0, y0) * (1.0 - fx) * (1.0 - fy)
                    + at(x0 + 1.0, y0) * fx * (1.0 - fy)
                    + at(x0, y0 + 1.0) * (1.0 - fx) * fy
                    + at(x0 + 1.0, y0 + 1.0) * fx * fy;
                assert!(
                    (got[c] as f32 - want).abs() <= 2.0,
                    "uv ({u},{v}) channel {c}: {} vs {want}",
                    got[c]
                );
            }
        }
    }
}
