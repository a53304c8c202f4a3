//! The fast convolution on tiny maps (4x4 outputs: ResNet18's third stage at 64x64 frames, its
//! last at 128x128), as one small product per (output pixel, input pixel) pair instead of an
//! unfolding. On the tiniest maps (2x2) `conv_taps` is faster (see `AUTO_TAPS_MAX_PIXELS`).
//!
//! On a 4x4 map a 3x3 kernel with padding 1 reads the padding in 11 of its 36 (pixel, tap)
//! pairs, so that much of im2col's multiplications are by zero. Here the batch rides in the
//! products' columns: for each output pixel i and each input pixel j that a tap t links, y_i
//! [o][n] += W_t [o][c] x_j [c][n], with x and y transposed once to pixel-major [pixel][channel]
//! [image] so every operand is a plain row-major matrix. The three passes spread over output
//! pixels, input pixels and taps respectively, so threads write disjoint blocks and none
//! synchronises inside `gemm`.

use super::im2col::{matmul, Elem, Geom};
use super::permute::reverse_axes;
use gemm::Parallelism;
use rayon::prelude::*;

/// (output pixel, input pixel, tap) for every tap that reads inside the image.
pub(super) fn pairs(g: &Geom) -> Vec<Pair> {
    let mut v = Vec::new();
    for oy in 0..g.oh {
        for ox in 0..g.ow {
            for ki in 0..g.kh {
                for kj in 0..g.kw {
                    let iy = (oy * g.stride + ki) as isize - g.pad as isize;
                    let ix = (ox * g.stride + kj) as isize - g.pad as isize;
                    if (0..g.h as isize).contains(&iy) && (0..g.w as isize).contains(&ix) {
                        let j = iy as usize * g.w + ix as usize;
                        v.push((oy * g.ow + ox, j, ki * g.kw + kj));
                    }
                }
            }
        }
    }
    v
}

/// One product's operands: (lhs, its (row, column) strides), (rhs, its strides).
type Term<'a, T> = ((&'a [T], (usize, usize)), (&'a [T], (usize, usize)));

/// Sums `terms` (lhs, rhs) products of shape (m, n, k) into `dst` (m x n, row-major); zeros
/// when there are none.
fn sum_products<'a, T: Elem>(
    (m, n, k): (usize, usize, usize),
    dst: &mut [T],
    terms: impl Iterator<Item = Term<'a, T>>,
) {
    let mut first = true;
    for ((lhs, ls), (rhs, rs)) in terms {
        matmul(
            (m, n, k),
            dst,
            (n, 1),
            !first,
            lhs,
            ls,
            rhs,
            rs,
            Parallelism::None,
        );
        first = false;
    }
    if first {
        dst.fill(T::ZERO);
    }
}

/// A pixel pair: (output pixel, input pixel, tap).
type Pair = (usize, usize, usize);

/// Fills each `block`-long chunk b of `out` with the sum of the (m, n, k) products `term(q)` over
/// the pairs q of `pairs` whose `key(q)` is b; the chunks spread over the threads.
fn sum_blocks<'a, T: Elem>(
    out: &mut [T],
    block: usize,
    mnk: (usize, usize, usize),
    pairs: &[Pair],
    key: impl Fn(&Pair) -> usize + Sync,
    term: impl Fn(&Pair) -> Term<'a, T> + Sync,
) {
    out.par_chunks_mut(block).enumerate().for_each(|(b, dst)| {
        let terms = pairs.iter().filter(|q| key(q) == b).map(&term);
        sum_products(mnk, dst, terms)
    });
}

/// W[o][c][t] as [t][o][c]: each tap's [o][c] block contiguous, so that the products read it (or
/// its transpose) as a plain matrix. Read in place with the tap's stride instead, gemm gathered
/// the block anew for every pair: per (256 x 256, 32 columns) product 0.150 -> 0.105 ms for the
/// forward's W_t and 0.156 -> 0.081 ms for the input gradient's W_t^T, one thread.
fn tap_major<T: Elem>(g: &Geom, w: &[T]) -> Vec<T> {
    reverse_axes(w, g.o * g.c, 1, g.kh * g.kw)
}

/// y[n][o][i] = sum over pairs (i, j, t) of W[o][c][t] x[n][c][j].
pub(super) fn forward<T: Elem>(g: &Geom, x: &[T], w: &[T]) -> Vec<T> {
    let (hw, p) = (g.h * g.w, g.p());
    let xt = reverse_axes(x, g.n, g.c, hw);
    let wt = tap_major(g, w);
    let oc = g.o * g.c;
    let pr = pairs(g);
    let mut yt = vec![T::ZERO; p * g.o * g.n];
    sum_blocks(
        &mut yt,
        g.o * g.n,
        (g.o, g.n, g.c),
        &pr,
        |q| q.0,
        |&(_, j, t)| {
            (
                (&wt[t * oc..][..oc], (g.c, 1)),
                (&xt[j * g.c * g.n..][..g.c * g.n], (g.n, 1)),
            )
        },
    );
    reverse_axes(&yt, p, g.o, g.n)
}

/// dx[n][c][j] = sum over pairs (i, j, t) of W[o][c][t] dy[n][o][i].
pub(super) fn grad_input<T: Elem>(g: &Geom, dy: &[T], w: &[T]) -> Vec<T> {
    let (hw, p) = (g.h * g.w, g.p());
    let dyt = reverse_axes(dy, g.n, g.o, p);
    let wt = tap_major(g, w);
    let oc = g.o * g.c;
    let pr = pairs(g);
    let mut dxt = vec![T::ZERO; hw * g.c * g.n];
    sum_blocks(
        &mut dxt,
        g.c * g.n,
        (g.c, g.n, g.o),
        &pr,
        |q| q.1,
        |&(i, _, t)| {
            (
                // W_t^T: element (c, o) of the tap's [o][c] block.
                (&wt[t * oc..][..oc], (1, g.c)),
                (&dyt[i * g.o * g.n..][..g.o * g.n], (g.n, 1)),
            )
        },
    );
    reverse_axes(&dxt, hw, g.c, g.n)
}

/// dW[o][c][t] = sum over pairs (i, j, t) and images of dy[n][o][i] x[n][c][j].
pub(super) fn grad_weight<T: Elem>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
    let (taps, hw, p) = (g.kh * g.kw, g.h * g.w, g.p());
    let xt = reverse_axes(x, g.n, g.c, hw);
    let dyt = reverse_axes(dy, g.n, g.o, p);
    let pr = pairs(g);
    let mut dwt = vec![T::ZERO; taps * g.o * g.c];
    sum_blocks(
        &mut dwt,
        g.o * g.c,
        (g.o, g.c, g.n),
        &pr,
        |q| q.2,
        |&(i, j, _)| {
            (
                (&dyt[i * g.o * g.n..][..g.o * g.n], (g.n, 1)),
                // x_j^T: element (n, c) at c * n_images + n.
                (&xt[j * g.c * g.n..][..g.c * g.n], (1, g.n)),
            )
        },
    );
    // [t][o][c] -> [o][c][t].
    reverse_axes(&dwt, taps, 1, g.o * g.c)
}
