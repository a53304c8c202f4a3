//! CPU fast path for 2-D convolution (NCHW input, OIHW weights): which layout a convolution's
//! matrix products take (`ConvStrategy`), and the three passes (forward, input gradient, weight
//! gradient) dispatched to that layout: `conv_per_image`, `conv_batched`, `conv_pairs` or
//! `conv_taps`. The candle custom ops that wrap the passes, so autograd keeps working, are in
//! `conv2d_op`.

use super::im2col::{split_over_batch, Elem, Geom};
use super::permute::reverse_axes;
use super::{conv_batched, conv_pairs, conv_per_image, conv_taps};
use std::cell::Cell;

/// How the fast convolution lays out its matrix products. Also a flag's closed set of values
/// (`cargo xtask bench train-step --conv per-image`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum ConvStrategy {
    /// One gemm per image, images spread over the threads: best for large maps.
    #[value(help = "one product per image (large maps)")]
    PerImage,
    /// The whole batch unfolded into one [k][n*p] matrix and one gemm spread over the threads:
    /// best for the late layers' small maps, where per-image products are tiny and badly shaped.
    #[value(help = "the whole batch in one product (small maps)")]
    Batched,
    /// One product per (output pixel, input pixel) pair, the batch in the columns, taps that
    /// read only padding skipped (see `conv_pairs`): for tiny maps.
    #[value(help = "one product per pair of output and input pixels (tiny maps)")]
    Pairs,
    /// One product per kernel tap over all the pixel pairs it links, the pairs gathered into its
    /// columns (see `conv_taps`): for the tiniest maps.
    #[value(help = "one product per kernel tap (the tiniest maps)")]
    Taps,
    /// Taps for maps of at most `AUTO_TAPS_MAX_PIXELS` output pixels and pairs for maps of at
    /// most `AUTO_PAIRS_MAX_PIXELS` (kernels over 1x1 only; `AUTO_PAIRS_WIDE_MAX_PIXELS` in
    /// batches of at least `AUTO_PAIRS_WIDE_MIN_BATCH`); per
    /// image for maps of at least `AUTO_MIN_PIXELS` when there are at least as many images as
    /// threads; batched otherwise (small maps, or a batch too small to spread).
    #[value(help = "by map size, as measured in BENCHMARKS.md")]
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

/// Output pixels per image up to which `Auto` also goes by pixel pairs when the batch holds at
/// least `AUTO_PAIRS_WIDE_MIN_BATCH` images (kernels wider than 1x1): the policy's 5x8 maps
/// (128 x 72 depth, layer 2) in a PPO minibatch. `cargo xtask bench conv2d --shape
/// N,C,5,8,C,3,1 --conv per-image,pairs` (forward + backward, ms, 2-vCPU AMD EPYC, 2026-12-25):
/// 256 images of 64 channels 17.8-28.5 by pairs against 26.3-41.0 per image in four runs (a
/// fifth, the first, 34.1 against 27.2), 32 channels 5.3 against 10.6; 32 and 64 images 0.8-3.7 against 1.7-5.4 (64 channels, 64
/// images: 8.3 and 8.3 once); 8 images (a rollout step) 1.05 against 1.08 and 0.38 against 0.33,
/// a tie, so small batches stay per image. On the 9x16 maps (144 pixels) per image wins (30-36
/// against 35-43 ms, 256 x 32 channels, four runs).
pub const AUTO_PAIRS_WIDE_MAX_PIXELS: usize = 40;
/// See `AUTO_PAIRS_WIDE_MAX_PIXELS`.
pub const AUTO_PAIRS_WIDE_MIN_BATCH: usize = 32;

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
pub(super) fn layout(g: &Geom) -> ConvStrategy {
    match STRATEGY.with(|c| c.get()) {
        ConvStrategy::Auto if g.p() <= AUTO_TAPS_MAX_PIXELS && g.kh * g.kw > 1 => {
            ConvStrategy::Taps
        }
        ConvStrategy::Auto
            if g.kh * g.kw > 1
                && (g.p() <= AUTO_PAIRS_MAX_PIXELS
                    || (g.p() <= AUTO_PAIRS_WIDE_MAX_PIXELS
                        && g.n >= AUTO_PAIRS_WIDE_MIN_BATCH)) =>
        {
            ConvStrategy::Pairs
        }
        ConvStrategy::Auto if g.p() < AUTO_MIN_PIXELS || !split_over_batch(g.n) => {
            ConvStrategy::Batched
        }
        ConvStrategy::Auto => ConvStrategy::PerImage,
        forced => forced,
    }
}

/// y[n][o][p] = W[o][k] * col_n[k][p], in the current layout.
pub(crate) fn forward<T: Elem>(g: &Geom, x: &[T], w: &[T]) -> Vec<T> {
    match layout(g) {
        ConvStrategy::Batched => conv_batched::forward(g, x, w),
        ConvStrategy::Pairs => conv_pairs::forward(g, x, w),
        ConvStrategy::Taps => conv_taps::forward(g, x, w),
        _ => conv_per_image::forward(g, x, w),
    }
}

/// grad_x[n] = col2im(W^T[k][o] * dY_n[o][p]), in the current layout.
pub(crate) fn grad_input<T: Elem>(g: &Geom, dy: &[T], w: &[T]) -> Vec<T> {
    match layout(g) {
        ConvStrategy::Batched => conv_batched::grad_input(g, dy, w),
        ConvStrategy::Pairs => conv_pairs::grad_input(g, dy, w),
        ConvStrategy::Taps => conv_taps::grad_input(g, dy, w),
        _ => conv_per_image::grad_input(g, dy, w),
    }
}

/// grad_w[o][k] = sum_n dY_n[o][p] * col_n^T[p][k], in the current layout.
pub(crate) fn grad_weight<T: Elem>(g: &Geom, x: &[T], dy: &[T]) -> Vec<T> {
    match layout(g) {
        ConvStrategy::Batched => conv_batched::grad_weight(g, x, dy),
        ConvStrategy::Pairs => conv_pairs::grad_weight(g, x, dy),
        ConvStrategy::Taps => conv_taps::grad_weight(g, x, dy),
        _ => conv_per_image::grad_weight(g, x, dy),
    }
}

/// Destination strides of a weight gradient's (o x k) product: column-major, i.e. grad_w^T
/// [k][o] in memory, which `from_column_major` turns back. gemm runs the product 2.4x faster
/// that way (one thread, 32 x 288 x 1024 with the unfolding as the transposed right operand:
/// 0.32 -> 0.13 ms; 32 x 392 x 1024, the stem's: 0.45 -> 0.19 ms): with a row-major destination
/// it repacks the row-major unfolding column by column. The transpose back is of the small
/// result only (o x k, not k x pixels).
pub(super) fn column_major(o: usize) -> (usize, usize) {
    (1, o)
}

/// grad_w [o][k] from its column-major copy [k][o] (see `column_major`).
pub(super) fn from_column_major<T: Elem>(wt: &[T], o: usize, k: usize) -> Vec<T> {
    reverse_axes(wt, k, 1, o)
}
