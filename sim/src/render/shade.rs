//! The shading pass: one bilinear texture fetch per covered pixel of the visibility buffer, plus
//! the metric depth image (0 outside the sensor range or where nothing was drawn).
//!
//! Pixels are walked in runs of one triangle, in blocks of [`BLOCK`]: the float work (depth, UV,
//! mip level, texel addresses) and the blend are branch-free loops over small arrays that compile
//! to SIMD; only the four texel loads per pixel are scalar.

use super::camera::CameraSpec;
use super::raster::{Scratch, TriSetup, LANES, NO_TRIANGLE};
use super::texture::{wrap_unit, MipTexture, TexelAddress};
use super::{Renderer, MAX_DEPTH_M, MIN_DEPTH_M};

/// Pixels handled per vectorised step.
const BLOCK: usize = 64;

/// Per-block working arrays.
struct Block {
    idx: [[u32; BLOCK]; 4],
    fx: [u32; BLOCK],
    fy: [u32; BLOCK],
    texel: [[u32; BLOCK]; 4],
    out: [u32; BLOCK],
}

impl Default for Block {
    fn default() -> Self {
        Self {
            idx: [[0; BLOCK]; 4],
            fx: [0; BLOCK],
            fy: [0; BLOCK],
            texel: [[0; BLOCK]; 4],
            out: [0; BLOCK],
        }
    }
}

pub fn shade(r: &Renderer, cam: &CameraSpec, s: &Scratch, rgb: &mut [u8], depth_m: &mut [f32]) {
    let k = cam.intrinsics();
    let w = s.width;
    let mut b = Box::<Block>::default();
    for j in 0..s.height {
        let y = j as f32 + 0.5 - k.cy;
        let row = j * w;
        // To the end of the buffers: their LANES entries of padding let 8-wide reads overrun a row.
        let tri = &s.tri[row..];
        let inv_depth = &s.inv_depth[row..];
        let rgb = &mut rgb[row * 3..(row + w) * 3];
        let depth = &mut depth_m[row..row + w];
        let mut i = 0;
        while i < w {
            let t = tri[i];
            let end = run_end(tri, i, w, t);
            if t == NO_TRIANGLE {
                rgb[i * 3..end * 3].fill(0);
                depth[i..end].fill(0.0);
                i = end;
                continue;
            }
            let st = &s.setups[t as usize];
            let tex = &r.textures[st.texture as usize];
            let mut c = i;
            while c < end {
                let n = (end - c).min(BLOCK);
                addresses(
                    st,
                    tex,
                    c as f32 + 0.5 - k.cx,
                    y,
                    &inv_depth[c..c + n.div_ceil(LANES) * LANES],
                    &mut depth[c..c + n],
                    &mut b,
                );
                gather(&tex.texels, n, &mut b);
                blend(st, n, &mut b);
                // Each pixel is stored as 4 bytes; the 4th lands on the next pixel, which is
                // written afterwards. The block's last pixel is stored as 3 bytes.
                let px = &mut rgb[c * 3..(c + n) * 3];
                for m in 0..n - 1 {
                    px[3 * m..3 * m + 4].copy_from_slice(&b.out[m].to_le_bytes());
                }
                px[3 * (n - 1)..3 * n].copy_from_slice(&b.out[n - 1].to_le_bytes()[..3]);
                c += n;
            }
            i = end;
        }
    }
}

/// The end of the run of pixels drawn by triangle `t` that starts at `i` (at most `w`). `tri` must
/// extend LANES entries past `w` (the scratch buffer's padding).
#[inline(always)]
fn run_end(tri: &[u32], i: usize, w: usize, t: u32) -> usize {
    let mut j = i + 1;
    #[cfg(target_feature = "avx2")]
    // SAFETY: AVX2 is enabled at compile time; j < w and `tri` extends LANES past w, so each
    // 8-lane load stays inside `tri` (checked by the assertion).
    unsafe {
        use std::arch::x86_64::*;
        assert!(tri.len() >= w + LANES);
        let vt = _mm256_set1_epi32(t as i32);
        while j < w {
            let eq = _mm256_cmpeq_epi32(
                _mm256_loadu_si256(tri.as_ptr().add(j) as *const __m256i),
                vt,
            );
            let same = _mm256_movemask_ps(_mm256_castsi256_ps(eq)) as u32;
            if same != 0xff {
                return (j + (!same).trailing_zeros() as usize).min(w);
            }
            j += LANES;
        }
        w
    }
    #[cfg(not(target_feature = "avx2"))]
    {
        while j < w && tri[j] == t {
            j += 1;
        }
        j
    }
}

/// Depth, perspective-correct UV, mip level and texel addresses for the pixels of one block,
/// `x0` being the first pixel's centred x and `y` the row's centred y. Written as lanes of 8 over
/// fixed arrays so that it compiles to SIMD even for short runs; lanes past `n` compute harmless
/// values from a padded copy of the inverse depth and are never stored.
#[inline(always)]
fn addresses(
    st: &TriSetup,
    tex: &MipTexture,
    x0: f32,
    y: f32,
    inv_depth: &[f32],
    depth: &mut [f32],
    b: &mut Block,
) {
    let (ua, va, ia) = (st.u_over_d, st.v_over_d, st.inv_depth);
    let (u_row, v_row) = (ua[1] * y + ua[2], va[1] * y + va[2]);
    let side0 = (1u32 << tex.log2_size) as f32;
    let (log2_size, max_level) = (tex.log2_size, tex.levels as i32 - 1);
    // `inv_depth` covers whole lanes; the pixels past `n` (of other triangles, or padding, maybe
    // 0 = infinitely far) yield garbage that wrap_unit and the clamps keep in range; it is never stored.
    let n = depth.len();
    let mut dep = [0.0f32; BLOCK];
    for c in 0..n.div_ceil(LANES) {
        let r = c * LANES..(c + 1) * LANES;
        let inv: &[f32; LANES] = inv_depth[r.clone()].try_into().unwrap();
        let dep: &mut [f32; LANES] = (&mut dep[r.clone()]).try_into().unwrap();
        let [i0, i1, i2, i3] = &mut b.idx;
        let i0: &mut [u32; LANES] = (&mut i0[r.clone()]).try_into().unwrap();
        let i1: &mut [u32; LANES] = (&mut i1[r.clone()]).try_into().unwrap();
        let i2: &mut [u32; LANES] = (&mut i2[r.clone()]).try_into().unwrap();
        let i3: &mut [u32; LANES] = (&mut i3[r.clone()]).try_into().unwrap();
        let fxs: &mut [u32; LANES] = (&mut b.fx[r.clone()]).try_into().unwrap();
        let fys: &mut [u32; LANES] = (&mut b.fy[r]).try_into().unwrap();
        for l in 0..LANES {
            let x = x0 + (c * LANES + l) as i32 as f32;
            let d = 1.0 / inv[l];
            dep[l] = if (MIN_DEPTH_M..=MAX_DEPTH_M).contains(&d) {
                d
            } else {
                0.0
            };
            let u = (ua[0] * x + u_row) * d;
            let v = (va[0] * x + v_row) * d;
            // Screen-space derivatives of (u, v) in level-0 texels: d(U/W)/dx = (U_x - u W_x) / W.
            let dudx = (ua[0] - u * ia[0]) * d * side0;
            let dvdx = (va[0] - v * ia[0]) * d * side0;
            let dudy = (ua[1] - u * ia[1]) * d * side0;
            let dvdy = (va[1] - v * ia[1]) * d * side0;
            let rho2 = (dudx * dudx + dvdx * dvdx).max(dudy * dudy + dvdy * dvdy);
            // Nearest mip level: round(log2(rho)) = (floor(log2 rho^2) + 1) / 2 from the float exponent.
            let e = ((rho2.to_bits() >> 23) & 0xff) as i32 - 127;
            let level = ((e + 1) >> 1).clamp(0, max_level) as u32;
            let a = TexelAddress::new(log2_size, level, wrap_unit(u), wrap_unit(v));
            i0[l] = a.idx[0];
            i1[l] = a.idx[1];
            i2[l] = a.idx[2];
            i3[l] = a.idx[3];
            fxs[l] = a.fx;
            fys[l] = a.fy;
        }
    }
    depth.copy_from_slice(&dep[..n]);
}

/// Loads the four texels of each pixel of a block: AVX2 gathers of 8 where available.
#[inline(always)]
fn gather(texels: &[u32], n: usize, b: &mut Block) {
    #[cfg(target_feature = "avx2")]
    {
        use std::arch::x86_64::{
            __m256i, _mm256_i32gather_epi32, _mm256_loadu_si256, _mm256_storeu_si256,
        };
        for q in 0..4 {
            for m in (0..n.div_ceil(LANES) * LANES).step_by(LANES) {
                // SAFETY: AVX2 is enabled at compile time; m + 8 <= BLOCK, so the loads and stores
                // stay inside the block arrays; every index, padding lanes included, was written
                // by `addresses` for this texture and lies inside `texels` (MipTexture's layout).
                unsafe {
                    let idx = _mm256_loadu_si256(b.idx[q].as_ptr().add(m) as *const __m256i);
                    let t = _mm256_i32gather_epi32::<4>(texels.as_ptr() as *const i32, idx);
                    _mm256_storeu_si256(b.texel[q].as_mut_ptr().add(m) as *mut __m256i, t);
                }
            }
        }
    }
    #[cfg(not(target_feature = "avx2"))]
    for q in 0..4 {
        for m in 0..n.div_ceil(LANES) * LANES {
            b.texel[q][m] = texels[b.idx[q][m] as usize];
        }
    }
}

/// Bilinear blend and light/colour tint of a block's fetched texels into packed RGB, 8 pixels at
/// a time. The AVX2 path works in 16-bit lanes (red and blue share a 32-bit texel slot, green
/// has its own), the same arithmetic as [`super::texture::bilinear`], which the fallback calls.
#[inline(always)]
fn blend(st: &TriSetup, n: usize, b: &mut Block) {
    let [tr, tg, tb] = st.tint.map(|c| c as u32);
    #[cfg(target_feature = "avx2")]
    // SAFETY: AVX2 is enabled at compile time; each 8-lane load and store covers m..m + 8 <= BLOCK
    // inside the block arrays.
    unsafe {
        use std::arch::x86_64::*;
        let m8 = _mm256_set1_epi32(0x00ff_00ff);
        let round = _mm256_set1_epi16(0x80);
        let w256 = _mm256_set1_epi32(0x0100_0100);
        let tint_rb = _mm256_set1_epi32((tr | (tb << 16)) as i32);
        let tint_g = _mm256_set1_epi32(tg as i32);
        let ld =
            |a: &[u32; BLOCK], m: usize| _mm256_loadu_si256(a.as_ptr().add(m) as *const __m256i);
        // (p (256 - f) + q f + 128) >> 8 per 16-bit lane; every product and sum stays below 2^16.
        let lerp = |p: __m256i, q: __m256i, f: __m256i| {
            let nf = _mm256_sub_epi16(w256, f);
            _mm256_srli_epi16::<8>(_mm256_add_epi16(
                _mm256_add_epi16(_mm256_mullo_epi16(p, nf), _mm256_mullo_epi16(q, f)),
                round,
            ))
        };
        for m in (0..n.div_ceil(LANES) * LANES).step_by(LANES) {
            let t = [0, 1, 2, 3].map(|q| ld(&b.texel[q], m));
            // Weights replicated into both 16-bit halves of each lane.
            let spread = |f: __m256i| _mm256_or_si256(f, _mm256_slli_epi32::<16>(f));
            let (fx, fy) = (spread(ld(&b.fx, m)), spread(ld(&b.fy, m)));
            let rb = |x: __m256i| _mm256_and_si256(x, m8);
            let g = |x: __m256i| _mm256_and_si256(_mm256_srli_epi32::<8>(x), m8);
            let c_rb = lerp(
                lerp(rb(t[0]), rb(t[1]), fx),
                lerp(rb(t[2]), rb(t[3]), fx),
                fy,
            );
            let c_g = lerp(lerp(g(t[0]), g(t[1]), fx), lerp(g(t[2]), g(t[3]), fx), fy);
            // Tint: per-channel 8.8 multipliers <= 256 keep each result <= 255.
            let o_rb = _mm256_srli_epi16::<8>(_mm256_mullo_epi16(c_rb, tint_rb));
            let o_g = _mm256_srli_epi16::<8>(_mm256_mullo_epi16(c_g, tint_g));
            _mm256_storeu_si256(
                b.out.as_mut_ptr().add(m) as *mut __m256i,
                _mm256_or_si256(o_rb, _mm256_slli_epi32::<8>(o_g)),
            );
        }
    }
    #[cfg(not(target_feature = "avx2"))]
    for m in 0..n {
        let c = super::texture::bilinear(
            [b.texel[0][m], b.texel[1][m], b.texel[2][m], b.texel[3][m]],
            b.fx[m],
            b.fy[m],
        );
        let r = ((c & 0xff) * tr) >> 8;
        let g = (((c >> 8) & 0xff) * tg) >> 8;
        let bl = (((c >> 16) & 0xff) * tb) >> 8;
        b.out[m] = r.min(255) | (g.min(255) << 8) | (bl.min(255) << 16);
    }
}
