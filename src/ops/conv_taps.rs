//! The fast convolution on the tiniest maps (ResNet18's last stage at 64x64 frames: 2x2 maps),
//! as one product per kernel tap over the (output pixel, input pixel) pairs that tap links.
//! `conv_pairs` makes one product per pair instead, which wins from 4x4 maps on (see
//! `AUTO_TAPS_MAX_PIXELS`).
//!
//! On a 2x2 map a 3x3 kernel with padding 1 reads the padding in 5 of its 9 taps, so that much
//! of im2col's multiplications are by zero. Here only the pairs that read the image are
//! multiplied, and the batch rides in the products' columns. For a tap t with pairs (i_a, j_a),
//! a < A:
//! - forward: Y_t [o][a, n] = W_t [o][c] X_t [c][a, n], where X_t gathers x_{j_a} [c][n]; each
//!   y_{i_a} [o][n] then adds its block of Y_t;
//! - input gradient: DX_t [c][a, n] = W_t^T [c][o] DY_t [o][a, n], added into dx_{j_a};
//! - weight gradient: dW_t [o][c] = DY_t [o][a, n] X_t^T [a, n][c], one product whose inner
//!   dimension is A x images (per pair it was 16 products of inner dimension 32 on a 2x2 map,
//!   each reading and writing the whole 256 x 256 block: 2.5 -> 0.95 ms).
//!
//! W_t is read in place (row stride c x taps, column stride taps): gemm packs it once per
//! product, and with one product per tap nothing packs it twice, nor copies the weights to
//! tap-major first as `conv_pairs` does. x and dy are turned pixel-major ([pixel][channel]
//! [image]) once, so each gathered block is a run of `n` contiguous elements. The threads split
//! the products' rows (output channels, or input channels for the input gradient), so they write
//! disjoint blocks and none synchronises inside `gemm`.

use super::conv_pairs;
use super::im2col::{matmul, threads, written, Elem, Geom};
use super::permute::reverse_axes;
use gemm::Parallelism;
use rayon::prelude::*;
use std::ops::Range;

/// An (output pixel, input pixel) pair that one tap links.
type Pair = (usize, usize);

/// Per tap (index ki * kw + kj), the pairs it links where it reads inside the image.
fn taps(g: &Geom) -> Vec<Vec<Pair>> {
    let mut taps = vec![Vec::new(); g.kh * g.kw];
    for (i, j, t) in conv_pairs::pairs(g) {
        taps[t].push((i, j));
    }
    taps
}

/// Per tap, the pixel-major operand `pm` ([pixel][rows][n]) at the pixels `pick` takes from its
/// pairs, as one row-major [rows][a, n] matrix.
fn gather<T: Elem>(
    pm: &[T],
    (rows, n): (usize, usize),
    taps: &[Vec<Pair>],
    pick: impl Fn(&Pair) -> usize + Sync,
) -> Vec<Vec<T>> {
    taps.par_iter()
        .map(|pairs| {
            let an = pairs.len() * n;
            // Every (row, pair) run of n is copied once.
            written(rows * an, |buf| {
                for r in 0..rows {
                    for (a, q) in pairs.iter().enumerate() {
                        let src = &pm[(pick(q) * rows + r) * n..][..n];
                        for (d, &s) in buf[r * an + a * n..][..n].iter_mut().zip(src) {
                            d.write(s);
                        }
                    }
                }
            })
        })
        .collect()
}

/// Rows per thread's part of 0..m (the last part may be shorter).
fn part_len(m: usize) -> usize {
    m.div_ceil(threads()).max(1)
}

/// 0..m in one range per thread.
fn parts(m: usize) -> Vec<Range<usize>> {
    let per = part_len(m);
    (0..m.div_ceil(per))
        .map(|p| p * per..((p + 1) * per).min(m))
        .collect()
}

/// The forward and the input gradient: for each tap, rows x (a, n) = lhs_t (rows x k) times
/// `operand[t]` (k x (a, n)), each (row, a) run added into out[pixel_a][row][n] (pixel-major,
/// `pixels` of them); `lhs(t, r0)` gives tap t's operand from row r0 on, with its strides. The
/// result is returned images-major, [n][rows][pixels].
fn tap_products<'a, T: Elem>(
    (rows, k, n, pixels): (usize, usize, usize, usize),
    taps: &[Vec<Pair>],
    operand: &[Vec<T>],
    out_pixel: impl Fn(&Pair) -> usize + Sync,
    lhs: impl Fn(usize, usize) -> (&'a [T], (usize, usize)) + Sync,
) -> Vec<T> {
    let blocks: Vec<(Range<usize>, Vec<T>)> = parts(rows)
        .into_par_iter()
        .map(|r| {
            let m = r.len();
            // Several taps add into one pixel, so this one accumulates: [pixel][m][n].
            let mut acc = vec![T::ZERO; pixels * m * n];
            let mut tmp = Vec::new();
            for (t, pairs) in taps.iter().enumerate() {
                let an = pairs.len() * n;
                if an == 0 {
                    continue;
                }
                tmp.resize(m * an, T::ZERO);
                let (l, ls) = lhs(t, r.start);
                let rhs = &operand[t][..];
                matmul(
                    (m, an, k),
                    &mut tmp[..],
                    (an, 1),
                    false,
                    l,
                    ls,
                    rhs,
                    (an, 1),
                    Parallelism::None,
                );
                for (a, q) in pairs.iter().enumerate() {
                    let px = out_pixel(q);
                    for row in 0..m {
                        let dst = &mut acc[(px * m + row) * n..][..n];
                        for (d, &s) in dst.iter_mut().zip(&tmp[row * an + a * n..][..n]) {
                            *d += s;
                        }
                    }
                }
            }
            (r, acc)
        })
        .collect();
    // Pixel-major [pixel][rows][n] from the parts' row blocks (every element copied once), then
    // images-major.
    let pm = written(pixels * rows * n, |pm| {
        for (r, acc) in &blocks {
            let m = r.len();
            for px in 0..pixels {
                let src = &acc[px * m * n..][..m * n];
                for (d, &s) in pm[(px * rows + r.start) * n..][..m * n].iter_mut().zip(src) {
                    d.write(s);
                }
            }
        }
    });
    reverse_axes(&pm, pixels, rows, n)
}

/// y[n][o][i] = sum over taps t and their pairs (i, j) of W[o][c][t] x[n][c][j].
pub(super) fn forward<T: Elem>(g: &Geom, x: &[T], w: &[T]) -> Vec<T> {
    let (hw, nt) = (g.h * g.w, g.kh * g.kw);
    let taps = taps(g);
    let xg = gather(&reverse_axes(x, g.n, g.c, hw), (g.c, g.n), &taps, |q| q.1);
    tap_products(
        (g.o, g.c, g.n, g.p()),
        &taps,
        &xg,
        |q| q.0,
        // W_t from row o0: element (o, c) at (o * c_in + c) * taps + t.
        |t, o0| (&w[o0 * g.c * nt + t..], (g.c * nt, nt)),
    )
}

/// dx[n][c][j] = sum over taps t and their pairs (i, j) of W[o][c][t] dy[n][o][i].
pub(super) fn grad_input<T: Elem>(g: &Geom, dy: &[T], w: &[T]) -> Vec<T> {
    let (hw, nt) = (g.h * g.w, g.kh * g.kw);
    let taps = taps(g);
    let dyg = gather(&reverse_axes(dy, g.n, g.o, g.p()), (g.o, g.n), &taps, |q| {
        q.0
    });
    tap_products(
        (g.c, g.o, g.n, hw),
        &taps,
        &dyg,
        |q| q.1,
        // W_t^T from row c0: element (c, o) at (o * c_in + c) * taps + t.
        |t, c0| (&w[c0 * nt + t..], (nt, g.c * nt)),
    )
}

/// dW[o][c][t] = sum over the pairs (i, j) of tap t and the images of dy[n][o][i] x[n][c][j].
pub(super) fn grad_weight<T: Elem>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
    let (hw, nt) = (g.h * g.w, g.kh * g.kw);
    let taps = taps(g);
    let xg = gather(&reverse_axes(x, g.n, g.c, hw), (g.c, g.n), &taps, |q| q.1);
    let dyg = gather(&reverse_axes(dy, g.n, g.o, g.p()), (g.o, g.n), &taps, |q| {
        q.0
    });
    let per = part_len(g.o);
    let row = g.c * nt;
    // Each part owns whole rows o of dW and writes each (o, c, t) once: a tap's product into a
    // contiguous block, then spread into dW's tap-interleaved rows (writing through gemm with
    // column stride 9 measured no better, within the host's noise), and a tap that reads only
    // padding zero.
    written(g.o * row, |dw| {
        dw.par_chunks_mut(per * row)
            .enumerate()
            .for_each(|(part, blk)| {
                let (o0, m) = (part * per, blk.len() / row);
                let mut tmp = vec![T::ZERO; m * g.c];
                for (t, pairs) in taps.iter().enumerate() {
                    let an = pairs.len() * g.n;
                    if an == 0 {
                        for e in blk.iter_mut().skip(t).step_by(nt) {
                            e.write(T::ZERO);
                        }
                        continue;
                    }
                    matmul(
                        (m, g.c, an),
                        &mut tmp[..],
                        (g.c, 1),
                        false,
                        &dyg[t][o0 * an..],
                        (an, 1),
                        // X_t^T: element ((a, n), c) at c * an + a * n + n.
                        &xg[t],
                        (1, an),
                        Parallelism::None,
                    );
                    for (e, &v) in blk.iter_mut().skip(t).step_by(nt).zip(&tmp) {
                        e.write(v);
                    }
                }
            });
    })
}
