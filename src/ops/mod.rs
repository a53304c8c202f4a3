//! CPU fast paths for the candle ops that dominate training time, behind ONE switch (`switch`:
//! process-wide, with a per-thread scope for tests), so models call `ops::conv2d` etc. as
//! ordinary candle code and a flag picks fast path or plain candle.

mod conv2d;
mod conv2d_op;
#[cfg(test)]
mod conv2d_tests;
mod conv_batched;
mod conv_norm;
mod conv_pairs;
mod conv_per_image;
mod conv_taps;
mod cue_l1;
mod eltwise;
mod group_norm;
mod im2col;
mod lstm;
mod lstm_kernels;
mod lstm_sequence;
#[cfg(test)]
mod lstm_tests;
#[cfg(test)]
mod norm_pool_tests;
mod permute;
mod pixel_error;
mod pool;
mod reproject;
mod runtime;
mod skinny;
mod softmax;
mod ssim;
mod switch;
#[cfg(test)]
mod test_util;
mod warp;

pub use conv2d::{
    set_conv_strategy, ConvStrategy, AUTO_MIN_PIXELS, AUTO_PAIRS_MAX_PIXELS,
    AUTO_PAIRS_WIDE_MAX_PIXELS, AUTO_PAIRS_WIDE_MIN_BATCH, AUTO_TAPS_MAX_PIXELS,
};
pub use cue_l1::{cue_l1_fast, cue_l1_plain, CueL1};
pub use eltwise::{op_times, set_op_timing};
pub use lstm::{lstm_pointwise_fast, lstm_pointwise_plain};
pub use lstm_sequence::{
    lstm_sequence_fast, lstm_sequence_fast_masked, lstm_sequence_plain, lstm_sequence_plain_masked,
};
pub use pixel_error::{pixel_error_fast, pixel_error_plain, PixelError};
pub use reproject::{reproject_fast, reproject_plain, Pinhole};
pub use runtime::{
    on_pool, tune_allocator, tune_candle_threads, CANDLE_SPIN_LIMIT, MALLOC_MMAP_THRESHOLD,
    MALLOC_TRIM_THRESHOLD,
};
pub use softmax::{softmax_expectation, softmax_expectation_fast, softmax_expectation_plain};
pub use ssim::{ssim_dissimilarity_fast, ssim_dissimilarity_plain};
pub use switch::{fast_ops, fast_ops_scope, set_fast_ops, FastOpsScope};
pub use warp::{bilinear_sample, bilinear_sample_fast, bilinear_sample_plain, inside_mask};

use candle_core::{DType, Result, Tensor};

/// One call of a dispatched op, as the benchmark replays it (shapes only).
#[derive(Clone, Debug, PartialEq)]
pub enum OpCall {
    Conv2d {
        x: Vec<usize>,
        w: Vec<usize>,
        stride: usize,
        pad: usize,
    },
    GroupNorm {
        x: Vec<usize>,
        groups: usize,
        relu: bool,
    },
    MaxPool {
        x: Vec<usize>,
        kernel: usize,
        stride: usize,
        pad: usize,
    },
    AddRelu {
        x: Vec<usize>,
    },
    Sample {
        src: Vec<usize>,
        points: usize,
    },
}

thread_local! {
    static RECORD: std::cell::RefCell<Option<Vec<OpCall>>> = const { std::cell::RefCell::new(None) };
}

/// Runs `f` and returns the op calls it made on this thread (for `cargo xtask bench train-step`).
pub fn record_calls<T>(f: impl FnOnce() -> T) -> (T, Vec<OpCall>) {
    RECORD.with(|r| *r.borrow_mut() = Some(Vec::new()));
    let out = f();
    let calls = RECORD.with(|r| r.borrow_mut().take()).unwrap_or_default();
    (out, calls)
}

fn note(c: impl FnOnce() -> OpCall) {
    RECORD.with(|r| {
        if let Some(v) = r.borrow_mut().as_mut() {
            v.push(c());
        }
    });
}

/// SSIM dissimilarity (1 - SSIM) / 2 clamped to [0, 1], per pixel and channel, 3x3 reflect-padded
/// windows, of (B, C, H, W) images.
pub fn ssim_dissimilarity(x: &Tensor, y: &Tensor) -> Result<Tensor> {
    if fast_ops() {
        ssim_dissimilarity_fast(x, y)
    } else {
        ssim_dissimilarity_plain(x, y)
    }
}

/// The reprojection loss's per-pixel error (B, 1, H, W): the L1 terms of `cue_l1` plus the
/// weighted channel mean of the SSIM dissimilarity over `op.ssim_channels` (see `pixel_error`).
pub fn pixel_error(
    src: &Tensor,
    tgt: &Tensor,
    depth_ref: &Tensor,
    op: &PixelError,
) -> Result<Tensor> {
    if fast_ops() {
        pixel_error_fast(src, tgt, depth_ref, op)
    } else {
        pixel_error_plain(src, tgt, depth_ref, op)
    }
}

/// Every target pixel of `depth` ((B, N) or (B, 1, H, W), N pixels per image) with rays `rx`,
/// `ry` (1, N) moved by the planar motion (dx, dz, dyaw), each (B,), into the source camera:
/// (u, v, source depth), each shaped as `depth`; the projection's divisor is clamped below at
/// `min_depth` (see the `reproject` module).
pub fn reproject(
    depth: &Tensor,
    rx: &Tensor,
    ry: &Tensor,
    motion: [&Tensor; 3],
    cam: Pinhole,
    min_depth: f64,
) -> Result<[Tensor; 3]> {
    if fast_ops() {
        reproject_fast(depth, rx, ry, motion, cam, min_depth)
    } else {
        reproject_plain(depth, rx, ry, motion, cam, min_depth)
    }
}

/// The reprojection loss's L1 terms in one pass: sum_c w_c |src_c - ref_c| per pixel, the
/// reference being `tgt`'s channel c, or `depth_ref` for `op.depth_channel` (see `cue_l1`).
pub fn cue_l1(src: &Tensor, tgt: &Tensor, depth_ref: &Tensor, op: &CueL1) -> Result<Tensor> {
    if fast_ops() {
        cue_l1_fast(src, tgt, depth_ref, op)
    } else {
        cue_l1_plain(src, tgt, depth_ref, op)
    }
}

/// 2-D convolution of `x` (N, C, H, W) with `w` (O, C, KH, KW), no dilation, one group; the same
/// result and gradients as `x.conv2d(w, padding, stride, 1, 1)`. Uses the fast path when
/// `fast_ops()` is on and the inputs are f32/f64 on the CPU; anything else goes to plain candle.
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    note(|| OpCall::Conv2d {
        x: x.dims().to_vec(),
        w: w.dims().to_vec(),
        stride,
        pad: padding,
    });
    if fast_ops() {
        conv2d_fast(x, w, stride, padding)
    } else {
        conv2d_plain(x, w, stride, padding)
    }
}

/// Plain candle convolution (what `conv2d` does with the switch off).
///
/// candle's conv2d backward (a transposed convolution) returns a gradient one row or column short
/// when the strided windows leave input rows unused at the far edge, e.g. a 3x3 stride-2 conv on
/// an even size. So when they do, the padded input is cut to exactly the rows and columns the
/// windows cover first (pad + narrow, both differentiable); the result is the same.
pub fn conv2d_plain(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    if let (Ok((_, _, h, wd)), Ok((_, _, kh, kw))) = (x.dims4(), w.dims4()) {
        let (hp, wp) = (h + 2 * padding, wd + 2 * padding);
        if stride > 1
            && hp >= kh
            && wp >= kw
            && ((hp - kh) % stride != 0 || (wp - kw) % stride != 0)
        {
            let used_h = (hp - kh) / stride * stride + kh;
            let used_w = (wp - kw) / stride * stride + kw;
            let xp = x
                .pad_with_zeros(2, padding, padding)?
                .pad_with_zeros(3, padding, padding)?
                .narrow(2, 0, used_h)?
                .narrow(3, 0, used_w)?;
            return xp.conv2d(w, 0, stride, 1, 1);
        }
    }
    x.conv2d(w, padding, stride, 1, 1)
}

/// The fast path regardless of the switch (for tests and timing); falls back to plain candle
/// where it does not apply, so shape errors read as candle's own.
pub fn conv2d_fast(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    let dtype_ok = matches!(x.dtype(), DType::F32 | DType::F64) && x.dtype() == w.dtype();
    let geom = match (x.dims4(), w.dims4()) {
        (Ok(xd), Ok(wd)) => im2col::Geom::new(xd, wd, stride, padding),
        _ => None,
    };
    match geom {
        Some(g) if dtype_ok && x.device().is_cpu() && w.device().is_cpu() => {
            // The kernels read plain rows; contiguous() is free for tensors that already are.
            x.contiguous()?
                .apply_op2(&w.contiguous()?, conv2d_op::Conv2dOp(g))
        }
        _ => conv2d_plain(x, w, stride, padding),
    }
}

/// `group_norm(conv2d(x, w, stride, padding), groups, gamma, beta, eps, relu)`: with the switch
/// on, one fused op (see `conv_norm`: the convolution's output is not a graph node, which saves
/// its gradient's zero-fill and add in candle's backward), else the two plain ops.
pub fn conv2d_group_norm(
    x: &Tensor,
    w: &Tensor,
    (stride, padding): (usize, usize),
    (groups, gamma, beta): (usize, &Tensor, &Tensor),
    eps: f64,
    relu: bool,
) -> Result<Tensor> {
    note(|| OpCall::Conv2d {
        x: x.dims().to_vec(),
        w: w.dims().to_vec(),
        stride,
        pad: padding,
    });
    let y = if fast_ops() {
        let affine = (groups, gamma, beta);
        match conv_norm::fast(x, w, (stride, padding), affine, eps, relu)? {
            Some(y) => y,
            None => {
                let c = conv2d_fast(x, w, stride, padding)?;
                group_norm_fast(&c, groups, gamma, beta, eps, relu)?
            }
        }
    } else {
        let c = conv2d_plain(x, w, stride, padding)?;
        group_norm_plain(&c, groups, gamma, beta, eps, relu)?
    };
    note(|| OpCall::GroupNorm {
        x: y.dims().to_vec(),
        groups,
        relu,
    });
    Ok(y)
}

/// Group normalisation of `x` (N, C, H, W) over `groups` groups of C/groups channels, with
/// per-channel `gamma` and `beta` of shape (C,): torch's GroupNorm (biased variance), then ReLU
/// when `relu`. Fast fused op for f32/f64 on the CPU when `fast_ops()` is on, else plain candle.
pub fn group_norm(
    x: &Tensor,
    groups: usize,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    relu: bool,
) -> Result<Tensor> {
    note(|| OpCall::GroupNorm {
        x: x.dims().to_vec(),
        groups,
        relu,
    });
    if fast_ops() {
        group_norm_fast(x, groups, gamma, beta, eps, relu)
    } else {
        group_norm_plain(x, groups, gamma, beta, eps, relu)
    }
}

/// Plain candle group norm (+ relu), what `group_norm` does with the switch off.
pub fn group_norm_plain(
    x: &Tensor,
    groups: usize,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    relu: bool,
) -> Result<Tensor> {
    group_norm::plain(x, groups, gamma, beta, eps, relu)
}

/// The fused group norm regardless of the switch; falls back to plain candle where it does not
/// apply (other dtypes or devices, gamma/beta not of shape (C,), C not divisible by groups).
pub fn group_norm_fast(
    x: &Tensor,
    groups: usize,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    relu: bool,
) -> Result<Tensor> {
    group_norm::fast(x, groups, gamma, beta, eps, relu)
}

/// Max pooling of `x` (N, C, H, W) like torch's MaxPool2d(kernel, stride, padding=pad): padding
/// acts as -inf, output size floor((H + 2 pad - kernel) / stride) + 1. Unlike candle's own
/// max_pool2d it has a backward pass for every stride and padding.
pub fn max_pool2d(x: &Tensor, kernel: usize, stride: usize, pad: usize) -> Result<Tensor> {
    note(|| OpCall::MaxPool {
        x: x.dims().to_vec(),
        kernel,
        stride,
        pad,
    });
    if fast_ops() {
        max_pool2d_fast(x, kernel, stride, pad)
    } else {
        max_pool2d_plain(x, kernel, stride, pad)
    }
}

/// Plain candle max pooling (a differentiable composition; ties split the gradient).
pub fn max_pool2d_plain(x: &Tensor, kernel: usize, stride: usize, pad: usize) -> Result<Tensor> {
    pool::plain(x, kernel, stride, pad)
}

/// The fast max pooling regardless of the switch (gradient to the first maximum of a window);
/// falls back to plain candle where it does not apply.
pub fn max_pool2d_fast(x: &Tensor, kernel: usize, stride: usize, pad: usize) -> Result<Tensor> {
    pool::fast(x, kernel, stride, pad)
}

/// relu(a + b) for two tensors of the same shape (the residual join).
pub fn add_relu(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    note(|| OpCall::AddRelu {
        x: a.dims().to_vec(),
    });
    if fast_ops() {
        add_relu_fast(a, b)
    } else {
        add_relu_plain(a, b)
    }
}

/// Plain candle relu(a + b).
pub fn add_relu_plain(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    eltwise::add_relu_plain(a, b)
}

/// The fused relu(a + b) regardless of the switch; falls back to plain candle where it does not
/// apply (shapes differ, other dtypes or devices).
pub fn add_relu_fast(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    eltwise::add_relu_fast(a, b)
}

/// One step of an LSTM cell, as torch's `LSTMCell`: gates = x w_ih^T + h w_hh^T + bias in the
/// order [i, f, g, o], then c' = sigmoid(f) c + sigmoid(i) tanh(g) and h' = sigmoid(o) tanh(c').
/// `x` (B, I), `h` and `c` (B, H), `w_ih` (4H, I), `w_hh` (4H, H), `bias` (4H) (torch's b_ih +
/// b_hh). Returns (h', c'). The matmuls are candle's; the pointwise part is fused when
/// `fast_ops()` is on.
pub fn lstm_cell(
    x: &Tensor,
    (h, c): (&Tensor, &Tensor),
    w_ih: &Tensor,
    w_hh: &Tensor,
    bias: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let gates = (x.matmul(&w_ih.t()?)? + h.matmul(&w_hh.t()?)?)?.broadcast_add(bias)?;
    if fast_ops() {
        lstm_pointwise_fast(&gates, c)
    } else {
        lstm_pointwise_plain(&gates, c)
    }
}

/// An LSTM over a whole sequence, the same as `lstm_cell` step after step: `xs` (T, B, I), the
/// initial state `h0`, `c0` (B, H), weights as in `lstm_cell`. Returns (hs, cs), each (T, B, H):
/// the hidden and cell state after every step. The input projection of all steps is one matmul;
/// with `fast_ops()` on, the recurrence and its backpropagation through time are one fused op.
pub fn lstm_sequence(
    xs: &Tensor,
    (h0, c0): (&Tensor, &Tensor),
    w_ih: &Tensor,
    w_hh: &Tensor,
    bias: &Tensor,
) -> Result<(Tensor, Tensor)> {
    lstm_sequence_masked(xs, (h0, c0), w_ih, w_hh, bias, None)
}

/// `x W^T (+ b)` of a linear layer (W: out x in) on a batch x (rows x in): the few-rows product
/// (`skinny`) where a rollout step's handful of rows meets a weight layout gemm packs badly,
/// candle's matmul otherwise (and with the fast ops off).
pub fn linear(x: &Tensor, w: &Tensor, b: Option<&Tensor>) -> Result<Tensor> {
    let few = if fast_ops() {
        skinny::linear(x, w)?
    } else {
        None
    };
    let y = match few {
        Some(y) => y,
        None => x.matmul(&w.t()?)?,
    };
    match b {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

/// [`lstm_sequence`] with the state reset to zero where `keep[k * B + r]` is false (row r before
/// step k, e.g. where an episode starts inside a rollout).
pub fn lstm_sequence_masked(
    xs: &Tensor,
    (h0, c0): (&Tensor, &Tensor),
    w_ih: &Tensor,
    w_hh: &Tensor,
    bias: &Tensor,
    keep: Option<&[bool]>,
) -> Result<(Tensor, Tensor)> {
    let (t, b, i) = xs.dims3()?;
    let xproj = linear(&xs.reshape((t * b, i))?, w_ih, Some(bias))?;
    let xproj = xproj.reshape((t, b, xproj.dim(1)?))?;
    if fast_ops() {
        lstm_sequence_fast_masked(&xproj, (h0, c0), w_hh, keep)
    } else {
        lstm_sequence_plain_masked(&xproj, (h0, c0), w_hh, keep)
    }
}

/// The largest absolute difference between two tensors of one shape (tests compare results
/// with it).
#[cfg(test)]
pub(crate) fn max_abs_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b)
        .and_then(|d| d.abs())
        .and_then(|d| d.max_all())
        .and_then(|d| d.to_dtype(candle_core::DType::F32))
        .and_then(|d| d.to_scalar::<f32>())
        .expect("two tensors of one shape")
}
