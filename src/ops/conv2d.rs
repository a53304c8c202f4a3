//! CPU fast path for 2-D convolution (NCHW input, OIHW weights): im2col + `gemm` matmul for the
//! forward pass and for both gradients, wrapped as candle custom ops so autograd keeps working.

use super::eltwise::{dispatch, Kernel, Real};
use super::im2col::{
    self, col2im, col2im_ld, im2col_ld, inner_par, matmul, split_over_batch, threads, Elem, Geom,
    Reused,
};
use super::permute::reverse_axes;
use super::{conv_pairs, conv_taps};
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};
use gemm::Parallelism;
use rayon::prelude::*;
use std::cell::Cell;
use std::mem::MaybeUninit;

/// How the fast convolution lays out its matrix products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ConvStrategy {
    /// One gemm per image, images spread over the threads: best for large maps.
    PerImage,
    /// The whole batch unfolded into one [k][n*p] matrix and one gemm spread over the threads:
    /// best for the late layers' small maps, where per-image products are tiny and badly shaped.
    Batched,
    /// One product per (output pixel, input pixel) pair, the batch in the columns, taps that
    /// read only padding skipped (see `conv_pairs`): for tiny maps.
    Pairs,
    /// One product per kernel tap over all the pixel pairs it links, the pairs gathered into its
    /// columns (see `conv_taps`): for the tiniest maps.
    Taps,
    /// Taps for maps of at most `AUTO_TAPS_MAX_PIXELS` output pixels and pairs for maps of at
    /// most `AUTO_PAIRS_MAX_PIXELS` (kernels over 1x1 only); per
    /// image for maps of at least `AUTO_MIN_PIXELS` when there are at least as many images as
    /// threads; batched otherwise (small maps, or a batch too small to spread).
    Auto,
}

/// Output pixels per image from which `Auto` goes per image. From the per-shape table of
/// `cargo xtask bench train-step --detail --conv per-image|batched` (BENCHMARKS.md): of ResNet18's
/// maps, batched wins only on the 2x2 ones (the 3x3 256->256 convs: 21 -> 45 GFLOP/s), so maps
/// under 16 pixels go batched; at 4x4 and above, per-image
/// products keep their unfolding in cache and win (the 7x7 stem: 46 against 19 GFLOP/s).
pub const AUTO_MIN_PIXELS: usize = 16;

/// Output pixels per image up to which `Auto` goes by pixel pairs (kernels wider than 1x1 only;
/// a 1x1 kernel reads no padding, and its one big product is faster). On a 2x2 map 5/9 of a 3x3
/// unfolding is padding, on a 4x4 map 11/36. Measured with `cargo xtask bench train-step
/// --detail` in one window (BENCHMARKS.md): the 4x4 3x3 convolutions went from 26 to 13-14 ms
/// (64x64 frames, 128 channels) and from 172-188 to 110-115 ms (128x128, 256 channels); up to 64
/// pixels (8x8 maps) the results were mixed, so 8x8 stays unfolded.
pub const AUTO_PAIRS_MAX_PIXELS: usize = 16;

/// Output pixels per image up to which `Auto` goes by taps. Timed alone (f32, 32 images, the
/// best of 40 calls, forward / input gradient / weight gradient, ms), pairs against taps:
/// 2x2 maps of 256 channels 0.80 / 0.84 / 2.5 against 0.53-0.61 / 0.79-0.83 / 0.94-0.96, and
/// the 4x4 -> 2x2 stride-2 one (128 -> 256) 0.55-0.65 / 0.47-0.59 / 0.57-0.62 against
/// 0.36-0.49 / 0.44 / 0.56-0.66; but the 4x4 maps of 128 channels 0.77-0.83 / 0.87-0.91 /
/// 0.86-0.89 against 0.94 / 0.89-0.93 / 1.30, where the taps' gathered copies (100 pairs' worth
/// of columns instead of 16 pixels') cost more than the fewer products save.
pub const AUTO_TAPS_MAX_PIXELS: usize = 4;

thread_local! {
    static STRATEGY: Cell<ConvStrategy> = const { Cell::new(ConvStrategy::Auto) };
}

/// Sets the fast convolution's strategy (default `Auto`) for the ops this thread calls (the op
/// dispatch happens on the caller's thread); for benchmarks and tests.
pub fn set_conv_strategy(s: ConvStrategy) {
    STRATEGY.with(|c| c.set(s));
}

/// The layout this convolution runs in under the current strategy (never `Auto`).
fn layout(g: &Geom) -> ConvStrategy {
    match STRATEGY.with(|c| c.get()) {
        ConvStrategy::Auto if g.p() <= AUTO_TAPS_MAX_PIXELS && g.kh * g.kw > 1 => {
            ConvStrategy::Taps
        }
        ConvStrategy::Auto if g.p() <= AUTO_PAIRS_MAX_PIXELS && g.kh * g.kw > 1 => {
            ConvStrategy::Pairs
        }
        ConvStrategy::Auto if g.p() < AUTO_MIN_PIXELS || !split_over_batch(g.n) => {
            ConvStrategy::Batched
        }
        ConvStrategy::Auto => ConvStrategy::PerImage,
        forced => forced,
    }
}

fn all_threads() -> Parallelism {
    if threads() == 1 {
        Parallelism::None
    } else {
        Parallelism::Rayon(threads())
    }
}

/// The whole batch's unfolding, col[k][n*p], built per input channel in parallel (the rows of one
/// channel are contiguous in col).
fn im2col_batch<T: Elem>(g: &Geom, x: &[T]) -> Vec<T> {
    let (p, ld, hw, taps) = (g.p(), g.n * g.p(), g.h * g.w, g.kh * g.kw);
    let g1 = Geom { c: 1, ..*g };
    let mut col = vec![T::ZERO; g.k() * ld];
    col.par_chunks_mut(taps * ld)
        .enumerate()
        .for_each(|(c, rows)| {
            for img in 0..g.n {
                im2col_ld(
                    &g1,
                    &x[(img * g.c + c) * hw..][..hw],
                    &mut rows[img * p..],
                    ld,
                );
            }
        });
    col
}

/// dY[n][o][p] as one [o][n*p] matrix.
fn rows_by_channel<T: Elem>(g: &Geom, dy: &[T]) -> Vec<T> {
    let (p, ld) = (g.p(), g.n * g.p());
    let mut t = vec![T::ZERO; g.o * ld];
    t.par_chunks_mut(ld).enumerate().for_each(|(o, row)| {
        for img in 0..g.n {
            row[img * p..(img + 1) * p].copy_from_slice(&dy[(img * g.o + o) * p..][..p]);
        }
    });
    t
}

fn forward_batched<T: Elem>(g: &Geom, x: &[T], w: &[T]) -> Vec<T> {
    let (k, p, ld) = (g.k(), g.p(), g.n * g.p());
    let col = im2col_batch(g, x);
    let yt = im2col::written(g.o * ld, |yt| {
        matmul(
            (g.o, ld, k),
            yt,
            (ld, 1),
            false,
            w,
            (k, 1),
            &col,
            (ld, 1),
            all_threads(),
        )
    });
    let mut y = vec![T::ZERO; g.n * g.o * p];
    y.par_chunks_mut(g.o * p)
        .enumerate()
        .for_each(|(img, y_img)| {
            for o in 0..g.o {
                y_img[o * p..(o + 1) * p].copy_from_slice(&yt[o * ld + img * p..][..p]);
            }
        });
    y
}

fn grad_input_batched<T: Elem>(g: &Geom, dy: &[T], w: &[T]) -> Vec<T> {
    let (k, p, ld, hw, taps) = (g.k(), g.p(), g.n * g.p(), g.h * g.w, g.kh * g.kw);
    let dyt = rows_by_channel(g, dy);
    let dcol = im2col::written(k * ld, |dcol| {
        matmul(
            (k, ld, g.o),
            dcol,
            (ld, 1),
            false,
            w,
            (1, k),
            &dyt,
            (ld, 1),
            all_threads(),
        )
    });
    let g1 = Geom { c: 1, ..*g };
    let mut dx = vec![T::ZERO; g.n * g.c * hw];
    dx.par_chunks_mut(hw).enumerate().for_each(|(ic, plane)| {
        let (img, c) = (ic / g.c, ic % g.c);
        col2im_ld(&g1, &dcol[c * taps * ld + img * p..], plane, ld);
    });
    dx
}

fn grad_weight_batched<T: Elem>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
    let (k, ld) = (g.k(), g.n * g.p());
    let col = im2col_batch(g, x);
    let dyt = rows_by_channel(g, dy);
    let dw = im2col::written(g.o * k, |dw| {
        matmul(
            (g.o, k, ld),
            dw,
            column_major(g.o),
            false,
            &dyt,
            (ld, 1),
            &col,
            (1, ld),
            all_threads(),
        )
    });
    from_column_major(&dw, g.o, k)
}

/// Most entries of an unfolded tile: 256K (1 MB of f32), half of one core's L2 cache here (2
/// MB), so that a tile stays there while gemm reads it instead of streaming from memory. Larger
/// per-image unfoldings (the 7x7 stem: 392 x 4096 entries at 128x128) go by bands of output rows.
/// Timed alone (f32, 32 images, best of 15, two rounds), the stem at 128x128 with 128K entries
/// (the earlier limit) against 256K: forward 30.8-31.5 against 26.6-27.3 ms, weight gradient
/// 34.2-35.3 against 28.4-30.3 (at 64x64: 8.4-8.7 against 6.2-6.8, 8.3-8.8 against 6.5-7.5);
/// 384K and 512K were no better on the forward; the 32-channel 3x3 convolutions on 32x32 maps
/// (295K entries per image, banded either way) showed no difference.
const TILE_ENTRIES: usize = 1 << 18;

thread_local! {
    static TILE_OVERRIDE: Cell<Option<usize>> = const { Cell::new(None) };
}

/// Sets the unfolded tile's size limit (entries) for this thread's ops (None: `TILE_ENTRIES`);
/// tests use tiny limits so that banding runs on small shapes.
#[cfg(test)]
pub(crate) fn set_tile_entries(n: Option<usize>) {
    TILE_OVERRIDE.with(|c| c.set(n));
}

/// Output rows per band of the per-image unfolding.
fn band_rows(g: &Geom) -> usize {
    let limit = TILE_OVERRIDE.with(|c| c.get()).unwrap_or(TILE_ENTRIES);
    (limit / (g.k() * g.ow).max(1)).clamp(1, g.oh.max(1))
}

/// Per-worker scratch of the per-image paths: the unfolded band and the input's stride phases.
type Scratch<T> = (Reused<T>, Vec<T>);

/// Calls `f(oy0, oy1, band)` for each band of `rows` output rows of image `x`, `band` holding
/// its unfolding as a [k][(oy1 - oy0) * ow] matrix.
fn for_each_band<T: Elem>(
    g: &Geom,
    rows: usize,
    x: &[T],
    (col, phases): &mut Scratch<T>,
    mut f: impl FnMut(usize, usize, &[T]),
) {
    let src = im2col::split_phases(g, x, phases);
    for oy0 in (0..g.oh).step_by(rows) {
        let oy1 = (oy0 + rows).min(g.oh);
        let tp = (oy1 - oy0) * g.ow;
        let band = &mut col[..g.k() * tp];
        im2col::im2col_rows(g, x, src, band, tp, oy0, oy1);
        f(oy0, oy1, band);
    }
}

fn scratch<T: Elem>(g: &Geom, rows: usize) -> Scratch<T> {
    (Reused::take(g.k() * rows * g.ow), Vec::new())
}

/// y[n][o][p] = W[o][k] * col_n[k][p], by bands of output rows (see `TILE_ENTRIES`).
pub(crate) fn forward<T: Elem>(g: &Geom, x: &[T], w: &[T]) -> Vec<T> {
    match layout(g) {
        ConvStrategy::Batched => return forward_batched(g, x, w),
        ConvStrategy::Pairs => return conv_pairs::forward(g, x, w),
        ConvStrategy::Taps => return conv_taps::forward(g, x, w),
        _ => {}
    }
    let (k, p, img_len) = (g.k(), g.p(), g.c * g.h * g.w);
    let batched = split_over_batch(g.n);
    // Read here, on the caller's thread (the override is thread-local), not in the workers.
    let rows = band_rows(g);
    // One scratch per worker, reused across its images (im2col writes every entry it reads).
    // The bands of output rows tile each image's output, so y is written in full.
    let one = |sc: &mut Scratch<T>, (img, y_img): (usize, &mut [MaybeUninit<T>])| {
        for_each_band(
            g,
            rows,
            &x[img * img_len..][..img_len],
            sc,
            |oy0, oy1, band| {
                let tp = (oy1 - oy0) * g.ow;
                matmul(
                    (g.o, tp, k),
                    &mut y_img[oy0 * g.ow..],
                    (p, 1),
                    false,
                    w,
                    (k, 1),
                    band,
                    (tp, 1),
                    inner_par(batched),
                );
            },
        );
    };
    im2col::written(g.n * g.o * p, |y| {
        if batched {
            y.par_chunks_mut(g.o * p)
                .enumerate()
                .for_each_init(|| scratch(g, rows), one);
        } else {
            let mut sc = scratch(g, rows);
            y.chunks_mut(g.o * p)
                .enumerate()
                .for_each(|item| one(&mut sc, item));
        }
    })
}

/// For a stride-1 convolution with a square kernel, its input gradient as a forward convolution:
/// dY (o channels) convolved with the kernel flipped in space and transposed in channels
/// (W'[c][o][i][j] = W[o][c][kh-1-i][kw-1-j]), padding kh-1-pad. That runs the forward path's
/// unfolding and product layout instead of a product with the weights' transpose and `col2im`'s
/// scattered adds. None where it does not apply (stride > 1, a non-square kernel, a padding
/// wider than the kernel).
fn transposed_conv<T: Elem>(g: &Geom, w: &[T]) -> Option<(Geom, Vec<T>)> {
    if g.stride != 1 || g.kh != g.kw || g.pad >= g.kh {
        return None;
    }
    let k = g.kh;
    let gt = Geom::new((g.n, g.o, g.oh, g.ow), (g.c, g.o, k, k), 1, k - 1 - g.pad)?;
    debug_assert_eq!((gt.oh, gt.ow), (g.h, g.w));
    let mut wt = vec![T::ZERO; w.len()];
    for o in 0..g.o {
        for c in 0..g.c {
            for i in 0..k {
                for j in 0..k {
                    wt[((c * g.o + o) * k + (k - 1 - i)) * k + (k - 1 - j)] =
                        w[((o * g.c + c) * k + i) * k + j];
                }
            }
        }
    }
    Some((gt, wt))
}

/// grad_x[n] = col2im(W^T[k][o] * dY_n[o][p]), or the transposed convolution (see
/// `transposed_conv`) where that applies.
pub(crate) fn grad_input<T: Elem>(g: &Geom, dy: &[T], w: &[T]) -> Vec<T> {
    match layout(g) {
        ConvStrategy::Batched => return grad_input_batched(g, dy, w),
        ConvStrategy::Pairs => return conv_pairs::grad_input(g, dy, w),
        ConvStrategy::Taps => return conv_taps::grad_input(g, dy, w),
        _ => {}
    }
    if let Some((gt, wt)) = transposed_conv(g, w) {
        return forward(&gt, dy, &wt);
    }
    let (k, p, img_len) = (g.k(), g.p(), g.c * g.h * g.w);
    let mut dx = vec![T::ZERO; g.n * img_len];
    let batched = split_over_batch(g.n);
    // One buffer per worker, reused: the gemm below overwrites it (no accumulation).
    let one = |dcol: &mut Reused<T>, (img, dx_img): (usize, &mut [T])| {
        // W is [o][k] row-major, so W^T is the same buffer with row stride 1, column stride k.
        matmul(
            (k, p, g.o),
            &mut dcol[..],
            (p, 1),
            false,
            w,
            (1, k),
            &dy[img * g.o * p..][..g.o * p],
            (p, 1),
            inner_par(batched),
        );
        col2im(g, dcol, dx_img);
    };
    let buffer = || Reused::take(k * p);
    if batched {
        dx.par_chunks_mut(img_len)
            .enumerate()
            .for_each_init(buffer, one);
    } else {
        let mut dcol = buffer();
        dx.chunks_mut(img_len)
            .enumerate()
            .for_each(|item| one(&mut dcol, item));
    }
    dx
}

/// Destination strides of a weight gradient's (o x k) product: column-major, i.e. grad_w^T
/// [k][o] in memory, which `from_column_major` turns back. gemm runs the product 2.4x faster
/// that way (one thread, 32 x 288 x 1024 with the unfolding as the transposed right operand:
/// 0.32 -> 0.13 ms; 32 x 392 x 1024, the stem's: 0.45 -> 0.19 ms): with a row-major destination
/// it repacks the row-major unfolding column by column. The transpose back is of the small
/// result only (o x k, not k x pixels).
fn column_major(o: usize) -> (usize, usize) {
    (1, o)
}

/// grad_w [o][k] from its column-major copy [k][o] (see `column_major`).
fn from_column_major<T: Elem>(wt: &[T], o: usize, k: usize) -> Vec<T> {
    reverse_axes(wt, k, 1, o)
}

/// grad_w[o][k] = sum_n dY_n[o][p] * col_n^T[p][k]; each thread sums its share of the batch into
/// its own buffer, and the buffers are added at the end (so no locking on the shared result).
pub(crate) fn grad_weight<T: Elem>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
    match layout(g) {
        ConvStrategy::Batched => return grad_weight_batched(g, x, dy),
        ConvStrategy::Pairs => return conv_pairs::grad_weight(g, x, dy),
        ConvStrategy::Taps => return conv_taps::grad_weight(g, x, dy),
        _ => {}
    }
    let (k, p, img_len) = (g.k(), g.p(), g.c * g.h * g.w);
    let batched = split_over_batch(g.n);
    let chunks = if batched { threads() } else { 1 };
    let per_chunk = g.n.div_ceil(chunks);
    let rows = band_rows(g);
    let partial = |chunk: usize| {
        let mut dw = vec![T::ZERO; g.o * k];
        let mut sc = scratch(g, rows);
        let mut first = true;
        for img in chunk * per_chunk..((chunk + 1) * per_chunk).min(g.n) {
            let dy_img = &dy[img * g.o * p..][..g.o * p];
            for_each_band(
                g,
                rows,
                &x[img * img_len..][..img_len],
                &mut sc,
                |oy0, oy1, band| {
                    let tp = (oy1 - oy0) * g.ow;
                    // The band's transpose is the band read with row stride 1 and column stride tp.
                    matmul(
                        (g.o, k, tp),
                        &mut dw[..],
                        column_major(g.o),
                        !first,
                        &dy_img[oy0 * g.ow..],
                        (p, 1),
                        band,
                        (1, tp),
                        inner_par(batched),
                    );
                    first = false;
                },
            );
        }
        dw
    };
    let parts: Vec<Vec<T>> = if batched {
        (0..chunks).into_par_iter().map(partial).collect()
    } else {
        vec![partial(0)]
    };
    let mut parts = parts.into_iter();
    let mut dw = parts.next().unwrap_or_else(|| vec![T::ZERO; g.o * k]);
    for part in parts {
        for (a, b) in dw.iter_mut().zip(part) {
            *a += b;
        }
    }
    from_column_major(&dw, g.o, k)
}

/// conv2d(x, w) as a custom op whose backward is two more fast ops.
pub(crate) struct Conv2dOp(pub Geom);
/// grad_x from (dY, W); no backward of its own (no second-order training here).
struct Conv2dGradInput(Geom);
/// grad_w from (x, dY); no backward of its own.
struct Conv2dGradWeight(Geom);

impl Kernel<2> for Conv2dOp {
    fn run<T: Real>(&self, [x, w]: [&[T]; 2]) -> Vec<T> {
        forward(&self.0, x, w)
    }
}

impl Kernel<2> for Conv2dGradInput {
    fn run<T: Real>(&self, [dy, w]: [&[T]; 2]) -> Vec<T> {
        grad_input(&self.0, dy, w)
    }
}

impl Kernel<2> for Conv2dGradWeight {
    fn run<T: Real>(&self, [x, dy]: [&[T]; 2]) -> Vec<T> {
        grad_weight(&self.0, x, dy)
    }
}

impl CustomOp2 for Conv2dOp {
    fn name(&self) -> &'static str {
        "fast-conv2d"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let out = dispatch(self.name(), [(s1, l1), (s2, l2)], self)?;
        Ok((out, Shape::from((g.n, g.o, g.oh, g.ow))))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // The incoming gradient may be a broadcast or a transposed view; the kernels want rows.
        let dy = dy.contiguous()?;
        // The first layer's input is data: nothing upstream wants its gradient, so skip it.
        let dx = if x.track_op() {
            Some(dy.apply_op2_no_bwd(w, &Conv2dGradInput(self.0))?)
        } else {
            None
        };
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(&dy, &Conv2dGradWeight(self.0))?)
        } else {
            None
        };
        Ok((dx, dw))
    }
}

impl CustomOp2 for Conv2dGradInput {
    fn name(&self) -> &'static str {
        "fast-conv2d-grad-input"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let out = dispatch(self.name(), [(s1, l1), (s2, l2)], self)?;
        Ok((out, Shape::from((g.n, g.c, g.h, g.w))))
    }
}

impl CustomOp2 for Conv2dGradWeight {
    fn name(&self) -> &'static str {
        "fast-conv2d-grad-weight"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = self.0;
        let out = dispatch(self.name(), [(s1, l1), (s2, l2)], self)?;
        Ok((out, Shape::from((g.o, g.c, g.kh, g.kw))))
    }
}
