//! The shading pass: one texture fetch per covered pixel of the visibility buffer, plus the
//! metric depth image (0 outside the sensor range or where nothing was drawn). Pixels are walked
//! in runs of one triangle so that its constants are loaded once per run.

use super::camera::CameraSpec;
use super::raster::{Scratch, NO_TRIANGLE};
use super::raster::TriSetup;
use super::texture::MipTexture;
use super::{Renderer, MAX_DEPTH_M, MIN_DEPTH_M};

/// Pixels handled per vectorised step.
const BLOCK: usize = 64;

/// Texel addresses of a block of pixels: 24.8 fixed-point texel coordinates and the mip level.
struct Block {
    x: [i32; BLOCK],
    y: [i32; BLOCK],
    level: [u32; BLOCK],
}

impl Default for Block {
    fn default() -> Self {
        Self { x: [0; BLOCK], y: [0; BLOCK], level: [0; BLOCK] }
    }
}

/// The float part of shading for `n` pixels of one triangle starting at column `c0` of a row at
/// centred height `y`: depth, perspective-correct UV, mip level and texel address. Branch-free so
/// that it compiles to SIMD.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn texel_coords(st: &TriSetup, tex: &MipTexture, c0: usize, n: usize, y: f32, cx: f32, inv_depth: &[f32], depth: &mut [f32], b: &mut Block) {
    let (ua, va, ia) = (st.u_over_d, st.v_over_d, st.inv_depth);
    let (u_row, v_row) = (ua[1] * y + ua[2], va[1] * y + va[2]);
    let (tw, th) = (tex.levels[0].w_f, tex.levels[0].h_f);
    let max_level = (tex.levels.len() - 1) as i32;
    let x0 = c0 as f32 + 0.5 - cx;
    let (bx, by, bl) = (&mut b.x[..n], &mut b.y[..n], &mut b.level[..n]);
    for m in 0..n {
        let x = x0 + m as f32;
        let d = 1.0 / inv_depth[m];
        depth[m] = if (MIN_DEPTH_M..=MAX_DEPTH_M).contains(&d) { d } else { 0.0 };
        let u = (ua[0] * x + u_row) * d;
        let v = (va[0] * x + v_row) * d;
        // Screen-space derivatives of (u, v) in level-0 texels: d(U/W)/dx = (U_x - u W_x) / W.
        let dudx = (ua[0] - u * ia[0]) * d * tw;
        let dvdx = (va[0] - v * ia[0]) * d * th;
        let dudy = (ua[1] - u * ia[1]) * d * tw;
        let dvdy = (va[1] - v * ia[1]) * d * th;
        let rho2 = (dudx * dudx + dvdx * dvdx).max(dudy * dudy + dvdy * dvdy);
        // Nearest mip level: round(log2(rho)) = (floor(log2 rho^2) + 1) / 2 from the float exponent.
        let e = ((rho2.to_bits() >> 23) & 0xff) as i32 - 127;
        let level = ((e + 1) >> 1).clamp(0, max_level);
        // 2^-level, built from its exponent bits.
        let scale = f32::from_bits(((127 - level) as u32) << 23);
        // Wrap first so that large world-unit UVs keep their 8 fractional bits in an i32.
        let (uw, vw) = (u - u.floor(), v - v.floor());
        bx[m] = ((uw * tw * scale - 0.5) * 256.0) as i32;
        by[m] = ((vw * th * scale - 0.5) * 256.0) as i32;
        bl[m] = level as u32;
    }
}

pub fn shade(r: &Renderer, cam: &CameraSpec, s: &Scratch, rgb: &mut [u8], depth_m: &mut [f32]) {
    let k = cam.intrinsics();
    let w = s.width;
    for j in 0..s.height {
        let y = j as f32 + 0.5 - k.cy;
        let row = j * w;
        let tri = &s.tri[row..row + w];
        let inv_depth = &s.inv_depth[row..row + w];
        let rgb = &mut rgb[row * 3..(row + w) * 3];
        let depth = &mut depth_m[row..row + w];
        let mut i = 0;
        while i < w {
            let t = tri[i];
            let end = i + 1 + tri[i + 1..].iter().take_while(|&&x| x == t).count();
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
                let mut b = Block::default();
                texel_coords(st, tex, c, n, y, k.cx, &inv_depth[c..c + n], &mut depth[c..c + n], &mut b);
                let tint = st.tint.map(|c| c as u32);
                for (m, px) in rgb[c * 3..(c + n) * 3].chunks_exact_mut(3).enumerate() {
                    let texel = tex.fetch(b.x[m], b.y[m], b.level[m] as usize);
                    px[0] = ((texel[0] * tint[0]) >> 8).min(255) as u8;
                    px[1] = ((texel[1] * tint[1]) >> 8).min(255) as u8;
                    px[2] = ((texel[2] * tint[2]) >> 8).min(255) as u8;
                }
                c += n;
            }
            i = end;
        }
    }
}
