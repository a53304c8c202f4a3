//! Textures as the rasterizer samples them: power-of-two mip chains of packed RGBA texels, with
//! wrap-around addressing and bilinear filtering in 8-bit fixed point.

use crate::scene::Texture;

/// One mip level: `1 << log2_w` by `1 << log2_h` texels, each `0x00BBGGRR`.
pub struct MipLevel {
    pub log2_w: u32,
    pub log2_h: u32,
    /// Width and height as floats (scale from UV to texels).
    pub w_f: f32,
    pub h_f: f32,
    pub texels: Vec<u32>,
}

impl MipLevel {
    fn new(log2_w: u32, log2_h: u32, texels: Vec<u32>) -> Self {
        assert_eq!(texels.len(), 1 << (log2_w + log2_h));
        Self { log2_w, log2_h, w_f: (1u32 << log2_w) as f32, h_f: (1u32 << log2_h) as f32, texels }
    }
}

pub struct MipTexture {
    /// Level 0 is the largest.
    pub levels: Vec<MipLevel>,
}

fn pack(r: u32, g: u32, b: u32) -> u32 {
    r | (g << 8) | (b << 16)
}

/// Resamples an image to the given power-of-two size with bilinear filtering and wrap-around
/// (textures repeat), so arbitrary loaded textures get cheap mask addressing.
fn resample_pow2(t: &Texture, w2: usize, h2: usize) -> Vec<u32> {
    let (w, h) = (t.width as usize, t.height as usize);
    if w == w2 && h == h2 {
        return t.rgb.chunks_exact(3).map(|p| pack(p[0] as u32, p[1] as u32, p[2] as u32)).collect();
    }
    let mut out = Vec::with_capacity(w2 * h2);
    for j in 0..h2 {
        let y = (j as f32 + 0.5) * h as f32 / h2 as f32 - 0.5;
        let (y0, fy) = (y.floor(), y - y.floor());
        for i in 0..w2 {
            let x = (i as f32 + 0.5) * w as f32 / w2 as f32 - 0.5;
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
        let w2 = (t.width as usize).next_power_of_two().min(2048);
        let h2 = (t.height as usize).next_power_of_two().min(2048);
        let mut levels = vec![MipLevel::new(w2.trailing_zeros(), h2.trailing_zeros(), resample_pow2(t, w2, h2))];
        while let Some(prev) = levels.last().filter(|l| l.log2_w > 0 || l.log2_h > 0) {
            let (lw, lh) = (prev.log2_w.saturating_sub(1), prev.log2_h.saturating_sub(1));
            let (pw, ph) = (1usize << prev.log2_w, 1usize << prev.log2_h);
            let (w, h) = (1usize << lw, 1usize << lh);
            let mut texels = Vec::with_capacity(w * h);
            for j in 0..h {
                for i in 0..w {
                    let mut acc = [0u32; 3];
                    for (x, y) in [(2 * i, 2 * j), (2 * i + 1, 2 * j), (2 * i, 2 * j + 1), (2 * i + 1, 2 * j + 1)] {
                        let p = prev.texels[(y % ph) * pw + (x % pw)];
                        for (c, a) in acc.iter_mut().enumerate() {
                            *a += (p >> (8 * c)) & 0xff;
                        }
                    }
                    texels.push(pack((acc[0] + 2) / 4, (acc[1] + 2) / 4, (acc[2] + 2) / 4));
                }
            }
            levels.push(MipLevel::new(lw, lh, texels));
        }
        Self { levels }
    }

    /// Bilinear sample at (u, v) (texture repeats) from mip `level` (clamped), as `[r, g, b]` in 0..=255.
    pub fn sample(&self, u: f32, v: f32, level: usize) -> [u32; 3] {
        let level = level.min(self.levels.len() - 1);
        let l = &self.levels[level];
        let (u, v) = (u - u.floor(), v - v.floor());
        self.fetch(((u * l.w_f - 0.5) * 256.0) as i32, ((v * l.h_f - 0.5) * 256.0) as i32, level)
    }

    /// Bilinear fetch at texel coordinates in 24.8 fixed point (any integer part: it wraps) of
    /// `level`, which must exist.
    #[inline(always)]
    pub fn fetch(&self, x: i32, y: i32, level: usize) -> [u32; 3] {
        let l = &self.levels[level];
        let (fx, fy) = ((x & 0xff) as u32, (y & 0xff) as u32);
        let (mw, mh) = ((1i32 << l.log2_w) - 1, (1i32 << l.log2_h) - 1);
        let (x0, y0) = ((x >> 8) & mw, (y >> 8) & mh);
        let (x1, y1) = ((x0 + 1) & mw, (y0 + 1) & mh);
        let row0 = (y0 << l.log2_w) as usize;
        let row1 = (y1 << l.log2_w) as usize;
        let t = &l.texels;
        // SAFETY: x0, x1 < 2^log2_w and y0, y1 < 2^log2_h by the masks, and `texels` holds exactly
        // 2^(log2_w + log2_h) entries (asserted in MipLevel::new).
        let (a, b, c, d) = unsafe {
            (*t.get_unchecked(row0 + x0 as usize), *t.get_unchecked(row0 + x1 as usize), *t.get_unchecked(row1 + x0 as usize), *t.get_unchecked(row1 + x1 as usize))
        };
        // Blend red and blue together in two 32-bit lanes of a u64 (each sum < 2^24), green alone.
        let rb = |p: u32| (p as u64 & 0xff) | ((p as u64 & 0x00ff_0000) << 16);
        let g = |p: u32| (p >> 8) & 0xff;
        let (wa, wb, wc, wd) = ((256 - fx) * (256 - fy), fx * (256 - fy), (256 - fx) * fy, fx * fy);
        let s = rb(a) * wa as u64 + rb(b) * wb as u64 + rb(c) * wc as u64 + rb(d) * wd as u64;
        let sg = g(a) * wa + g(b) * wb + g(c) * wc + g(d) * wd;
        [((s >> 16) & 0xff) as u32, sg >> 16, ((s >> 48) & 0xff) as u32]
    }
}
