//! `reverse_axes`: a[d0][d1][d2] -> [d2][d1][d0], the layout change of the small-map
//! convolutions (`conv_pairs`, `conv_taps`): images-major to pixel-major ([n][ch][pix] ->
//! [pix][ch][n]) and back, and with d1 = 1 a plain transpose (the weights to tap-major and their
//! gradient back, the column-major weight gradients of `conv2d`).
//!
//! For each middle index j it is the transpose of a d0 x d2 matrix, done in 8 x 8 tiles: a tile
//! reads 8 runs of 8 contiguous elements (fixed i and j, 8 consecutive k) and writes 8 runs of 8
//! (fixed k and j, 8 consecutive i), with one AVX shuffle network per tile for f32, so at most 8
//! lines are open on either side (rows a multiple of 4 KB apart, as the 256-channel 2x2
//! activations' are, share one L1 set; whether the two sides also collide depends on the
//! buffers' addresses, and (32, 256, 4) still reads 0.6-2.0 ns per element). The first version, an element at a time
//! with 16 x 16 blocks, was 12% of a 64x64 training step under `perf` (1.2-1.9 ns per element,
//! 4.5 where rows aliased, timed beside training in the ninth session).

use super::im2col::{threads, written, Elem};
use rayon::prelude::*;

/// Tile side: 8 f32 lanes of an AVX register.
const TILE: usize = 8;

/// The output's base pointer, shared by tasks that write disjoint elements of it.
#[derive(Clone, Copy)]
struct Out<T>(*mut T);
// SAFETY: the tasks that share it write disjoint elements (see `reverse_axes`), and the buffer
// outlives them (rayon's for_each returns only when they are done).
unsafe impl<T: Send> Send for Out<T> {}
unsafe impl<T: Send> Sync for Out<T> {}

/// a[d0][d1][d2] -> out[d2][d1][d0]: out[(k * d1 + j) * d0 + i] = a[(i * d1 + j) * d2 + k].
pub(super) fn reverse_axes<T: Elem>(a: &[T], d0: usize, d1: usize, d2: usize) -> Vec<T> {
    assert_eq!(a.len(), d0 * d1 * d2, "reverse_axes: {d0}x{d1}x{d2}");
    if a.is_empty() {
        return Vec::new();
    }
    // Split the longer of the two transposed axes over the threads, in whole tiles; each task
    // writes the output elements of its range on that axis (all j, all of the other axis).
    let split_k = d2 >= d0;
    let long = if split_k { d2 } else { d0 };
    let per_task = long.div_ceil(TILE).div_ceil(threads()) * TILE;
    let tasks = long.div_ceil(per_task);
    written(a.len(), |out| {
        let dst = Out(out.as_mut_ptr().cast::<T>());
        (0..tasks).into_par_iter().for_each(|t| {
            let r = t * per_task..((t + 1) * per_task).min(long);
            let (ks, is) = if split_k { (r, 0..d0) } else { (0..d2, r) };
            // SAFETY: the tasks' ranges on the split axis are disjoint, so they write disjoint
            // elements; every index stays below d0 * d1 * d2 = out.len().
            unsafe { reverse_block(a, dst, (d0, d1, d2), ks, is) }
        });
    })
}

/// Writes out[(k * d1 + j) * d0 + i] for k in `ks`, i in `is`, every j. The shorter of the two
/// ranges is walked innermost, so a tile's lines are reused by its neighbour before they leave
/// the cache (the weights' 9 taps: both tiles of k over one sweep of i).
///
/// # Safety
/// `dst` must point to d0 * d1 * d2 elements that no other thread touches at these indices.
unsafe fn reverse_block<T: Elem>(
    a: &[T],
    dst: Out<T>,
    (d0, d1, d2): (usize, usize, usize),
    ks: std::ops::Range<usize>,
    is: std::ops::Range<usize>,
) {
    let tiles = |r: std::ops::Range<usize>| {
        r.clone()
            .step_by(TILE)
            .map(move |s| s..(s + TILE).min(r.end))
    };
    let one = |kt: std::ops::Range<usize>, it: std::ops::Range<usize>| {
        for j in 0..d1 {
            // SAFETY: passed on from the caller.
            unsafe { tile(a, dst, (d0, d1, d2), j, kt.clone(), it.clone()) }
        }
    };
    if is.len() <= ks.len() {
        for kt in tiles(ks) {
            for it in tiles(is.clone()) {
                one(kt.clone(), it);
            }
        }
    } else {
        for it in tiles(is) {
            for kt in tiles(ks.clone()) {
                one(kt.clone(), it.clone());
            }
        }
    }
}

/// One tile (at most 8 x 8) of one middle index j.
///
/// # Safety
/// As `reverse_block`.
#[inline(always)]
unsafe fn tile<T: Elem>(
    a: &[T],
    dst: Out<T>,
    (d0, d1, d2): (usize, usize, usize),
    j: usize,
    kt: std::ops::Range<usize>,
    it: std::ops::Range<usize>,
) {
    // Row i of the tile starts at a[(i * d1 + j) * d2 + kt.start]; row k of the output tile at
    // out[(k * d1 + j) * d0 + it.start].
    let src = |i: usize| (i * d1 + j) * d2 + kt.start;
    let out = |k: usize| (k * d1 + j) * d0 + it.start;
    #[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>()
        && kt.len() == TILE
        && it.len() == TILE
    {
        let rows: [usize; TILE] = std::array::from_fn(|r| src(it.start + r));
        let cols: [usize; TILE] = std::array::from_fn(|r| out(kt.start + r));
        // SAFETY: T is f32 (checked above); each row read is 8 elements inside `a` (i < d0,
        // k + 7 < d2), each row written 8 elements inside the output; AVX is enabled at compile
        // time.
        unsafe { transpose8_f32(a.as_ptr().cast(), rows, dst.0.cast(), cols) };
        return;
    }
    // Four k (the 2x2 maps' pixels) by eight i: two 4 x 4 transposes.
    #[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>()
        && kt.len() == 4
        && it.len() == TILE
    {
        let rows: [usize; TILE] = std::array::from_fn(|r| src(it.start + r));
        let cols: [usize; 4] = std::array::from_fn(|r| out(kt.start + r));
        // SAFETY: as above, with rows of 4 read and 4 rows of 8 written.
        unsafe { transpose8x4_f32(a.as_ptr().cast(), rows, dst.0.cast(), cols) };
        return;
    }
    for k in kt.clone() {
        let o = out(k);
        for (di, i) in it.clone().enumerate() {
            // SAFETY: o + di < d0 * d1 * d2 (k < d2, j < d1, i < d0), owned by this task.
            unsafe { dst.0.add(o + di).write(a[src(i) + (k - kt.start)]) };
        }
    }
}

/// dst[cols[c] + r] = src[rows[r] + c] for r, c < 8: one 8 x 8 f32 transpose in registers.
///
/// # Safety
/// Each `src[rows[r]..][..8]` must be readable and each `dst[cols[c]..][..8]` writable.
#[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
#[inline(always)]
unsafe fn transpose8_f32(src: *const f32, rows: [usize; 8], dst: *mut f32, cols: [usize; 8]) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract; unaligned loads and stores.
    unsafe {
        let r: [__m256; 8] = std::array::from_fn(|i| _mm256_loadu_ps(src.add(rows[i])));
        // Each 128-bit lane's 4 x 4 blocks transposed, then the lanes' halves exchanged.
        let [u0, u1, u2, u3] = transpose_lanes4([r[0], r[1], r[2], r[3]]);
        let [u4, u5, u6, u7] = transpose_lanes4([r[4], r[5], r[6], r[7]]);
        let o = [
            _mm256_permute2f128_ps::<0x20>(u0, u4),
            _mm256_permute2f128_ps::<0x20>(u1, u5),
            _mm256_permute2f128_ps::<0x20>(u2, u6),
            _mm256_permute2f128_ps::<0x20>(u3, u7),
            _mm256_permute2f128_ps::<0x31>(u0, u4),
            _mm256_permute2f128_ps::<0x31>(u1, u5),
            _mm256_permute2f128_ps::<0x31>(u2, u6),
            _mm256_permute2f128_ps::<0x31>(u3, u7),
        ];
        for c in 0..8 {
            _mm256_storeu_ps(dst.add(cols[c]), o[c]);
        }
    }
}

/// Four registers' 4 x 4 blocks transposed within each 128-bit lane: lane l of output c holds
/// element c of lane l of inputs 0..4 (pairs of rows interleaved, then pairs of pairs).
#[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
#[inline(always)]
fn transpose_lanes4(r: [std::arch::x86_64::__m256; 4]) -> [std::arch::x86_64::__m256; 4] {
    use std::arch::x86_64::*;
    // SAFETY: register-only shuffles; AVX is enabled at compile time.
    unsafe {
        let t0 = _mm256_unpacklo_ps(r[0], r[1]);
        let t1 = _mm256_unpackhi_ps(r[0], r[1]);
        let t2 = _mm256_unpacklo_ps(r[2], r[3]);
        let t3 = _mm256_unpackhi_ps(r[2], r[3]);
        [
            _mm256_shuffle_ps::<0x44>(t0, t2),
            _mm256_shuffle_ps::<0xEE>(t0, t2),
            _mm256_shuffle_ps::<0x44>(t1, t3),
            _mm256_shuffle_ps::<0xEE>(t1, t3),
        ]
    }
}

/// dst[cols[c] + r] = src[rows[r] + c] for r < 8, c < 4.
///
/// # Safety
/// Each `src[rows[r]..][..4]` must be readable and each `dst[cols[c]..][..8]` writable.
#[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
#[inline(always)]
unsafe fn transpose8x4_f32(src: *const f32, rows: [usize; 8], dst: *mut f32, cols: [usize; 4]) {
    use std::arch::x86_64::*;
    // SAFETY: the caller's contract; unaligned loads and stores.
    unsafe {
        let r: [__m128; 8] = std::array::from_fn(|i| _mm_loadu_ps(src.add(rows[i])));
        // Rows i and i + 4 side by side in one register, then one 8-lane shuffle network:
        // lanes 0-3 hold the first four rows' transpose, lanes 4-7 the last four's.
        let v: [__m256; 4] = std::array::from_fn(|i| _mm256_set_m128(r[i + 4], r[i]));
        let o = transpose_lanes4(v);
        for c in 0..4 {
            _mm256_storeu_ps(dst.add(cols[c]), o[c]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive<T: Copy>(a: &[T], d0: usize, d1: usize, d2: usize) -> Vec<T> {
        let mut out = Vec::with_capacity(a.len());
        for k in 0..d2 {
            for j in 0..d1 {
                for i in 0..d0 {
                    out.push(a[(i * d1 + j) * d2 + k]);
                }
            }
        }
        out
    }

    /// Odd shapes (edge tiles on either axis, either axis split), the step's shapes, and
    /// degenerate ones; f32 takes the shuffle tiles, f64 the element loop.
    #[test]
    fn reverse_axes_matches_the_definition() {
        let shapes = [
            (1, 1, 1),
            (0, 3, 4),
            (3, 5, 7),
            (8, 1, 8),
            (9, 1, 17),
            (17, 3, 9),
            (16, 2, 24),
            (32, 256, 4),
            (4, 256, 32),
            (19, 5, 4),
            (24, 3, 12),
            (65, 2, 10),
            (1000, 1, 9),
            (9, 1, 1000),
        ];
        for (d0, d1, d2) in shapes {
            let n = d0 * d1 * d2;
            let a32: Vec<f32> = (0..n).map(|v| v as f32).collect();
            assert_eq!(
                reverse_axes(&a32, d0, d1, d2),
                naive(&a32, d0, d1, d2),
                "f32 {d0}x{d1}x{d2}"
            );
            let a64: Vec<f64> = (0..n).map(|v| v as f64 * 0.5).collect();
            assert_eq!(
                reverse_axes(&a64, d0, d1, d2),
                naive(&a64, d0, d1, d2),
                "f64 {d0}x{d1}x{d2}"
            );
            // Reversing twice is the identity.
            assert_eq!(
                reverse_axes(&reverse_axes(&a32, d0, d1, d2), d2, d1, d0),
                a32
            );
        }
    }
}
