//! CPU fast paths for the candle ops that dominate training time, behind ONE global switch, so
//! models call `ops::conv2d` etc. as ordinary candle code and a flag picks fast path or plain candle.

mod conv2d;
#[cfg(test)]
mod conv2d_tests;
mod im2col;

use candle_core::{DType, Result, Tensor};
use std::sync::atomic::{AtomicBool, Ordering};

/// On by default: the fast ops are checked against plain candle in the tests, and plain candle
/// stays one call away for comparison or if a fast op is ever suspected.
static FAST_OPS: AtomicBool = AtomicBool::new(true);

/// Chooses the fast CPU ops (true) or plain candle (false) for every op in this module.
pub fn set_fast_ops(on: bool) {
    FAST_OPS.store(on, Ordering::Relaxed);
}

/// Whether the fast CPU ops are in use.
pub fn fast_ops() -> bool {
    FAST_OPS.load(Ordering::Relaxed)
}

/// 2-D convolution of `x` (N, C, H, W) with `w` (O, C, KH, KW), no dilation, one group; the same
/// result and gradients as `x.conv2d(w, padding, stride, 1, 1)`. Uses the fast path when
/// `fast_ops()` is on and the inputs are f32/f64 on the CPU; anything else goes to plain candle.
pub fn conv2d(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    if fast_ops() {
        conv2d_fast(x, w, stride, padding)
    } else {
        conv2d_plain(x, w, stride, padding)
    }
}

/// Plain candle convolution (what `conv2d` does with the switch off).
pub fn conv2d_plain(x: &Tensor, w: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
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
                .apply_op2(&w.contiguous()?, conv2d::Conv2dOp(g))
        }
        _ => conv2d_plain(x, w, stride, padding),
    }
}
