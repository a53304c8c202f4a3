//! Tests of the fast conv2d: forward and gradients against plain candle on odd shapes, gradients
//! against central finite differences, the switch, and the fallbacks.

use super::conv_per_image::set_tile_entries;
use super::test_util::{det, rel_err};
use super::{
    conv2d, conv2d_fast, conv2d_plain, fast_ops, fast_ops_scope, set_conv_strategy, ConvStrategy,
};
use candle_core::{DType, Device, Result, Tensor, Var};

/// (batch, in channels, height, width, out channels, kernel h, kernel w, stride, padding).
type Case = (
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
    usize,
);

/// Odd shapes on purpose: batch 1 (threads inside gemm) and batch >= 2 (threads across images),
/// non-square 7x5 images, 3->5 and 8->13 channels, strides 1 and 2, padding 0 and 1, a
/// non-square kernel, a 1x1 kernel, and a 5x5 stride-2 kernel (whose unfolding reads the input's
/// stride phases; with sides that are multiples of the stride, whole phase planes, as the 7x7
/// stem's does); and tiny maps, which `Auto` runs by pixel pairs: a
/// 2x2 map (3x3 kernel, padding 1), a 2x1 map by a 1x1 kernel, and a 4x3 map to 2x2 with stride 2.
const CASES: [Case; 16] = [
    (1, 3, 7, 5, 5, 3, 3, 1, 0),
    (1, 3, 7, 5, 5, 3, 3, 2, 1),
    (2, 8, 7, 5, 13, 3, 3, 1, 1),
    (3, 8, 5, 7, 13, 3, 3, 2, 0),
    (2, 3, 7, 5, 5, 3, 3, 2, 1),
    (2, 3, 6, 5, 4, 2, 3, 2, 1),
    (3, 8, 7, 5, 13, 1, 1, 1, 0),
    (2, 3, 9, 8, 4, 5, 5, 2, 2),
    (3, 5, 2, 2, 7, 3, 3, 1, 1),
    (1, 4, 2, 1, 3, 1, 1, 1, 0),
    (2, 3, 4, 3, 5, 3, 3, 2, 1),
    // Stride 1 with output rows as wide as input rows, a kernel wider than the map: the
    // contiguous-run unfolding, with taps that read only padding.
    (2, 3, 3, 2, 4, 5, 5, 1, 2),
    // Strided kernels wider than 3 on sides that are multiples of the stride, with one output
    // pixel per input phase pixel: the unfolding reads whole phase planes (`split_phases`), as
    // the 7x7 stem's does; square and not, strides 2 and 3.
    (2, 3, 8, 6, 4, 7, 7, 2, 3),
    (1, 3, 6, 8, 5, 5, 5, 2, 2),
    (2, 2, 9, 6, 3, 7, 7, 3, 3),
    // A 5x8 map in a batch of 32, which `Auto` runs by pairs (the policy's layer-2 maps).
    (32, 3, 5, 8, 4, 3, 3, 1, 1),
];

/// `Auto`'s layouts at the policy's sizes: the 5x8 maps by pairs in a minibatch (32 or more
/// images) and per image in a rollout step (8), the 9x16 maps per image, a 1x1 kernel never by
/// pairs, the 3x4 maps by pairs and the 2x2 ones by taps at any batch.
#[test]
fn auto_layout_follows_map_size_and_batch() {
    use super::conv2d::layout;
    use super::im2col::Geom;
    let at = |n: usize, (h, w): (usize, usize), k: usize, stride: usize| {
        let g = Geom::new((n, 8, h, w), (8, 8, k, k), stride, k / 2).expect("valid shape");
        layout(&g)
    };
    set_conv_strategy(ConvStrategy::Auto);
    assert_eq!(at(256, (5, 8), 3, 1), ConvStrategy::Pairs);
    assert_eq!(at(32, (9, 16), 3, 2), ConvStrategy::Pairs);
    assert_eq!(at(8, (5, 8), 3, 1), ConvStrategy::PerImage);
    assert_eq!(at(256, (9, 16), 3, 1), ConvStrategy::PerImage);
    assert_ne!(at(256, (5, 8), 1, 1), ConvStrategy::Pairs);
    assert_eq!(at(8, (3, 4), 3, 1), ConvStrategy::Pairs);
    assert_eq!(at(8, (2, 2), 3, 1), ConvStrategy::Taps);
}

fn inputs(case: Case, dtype: DType) -> Result<(Tensor, Tensor)> {
    let (n, c, h, w, o, kh, kw, _, _) = case;
    Ok((
        det(&[n, c, h, w], 1, dtype)?,
        det(&[o, c, kh, kw], 2, dtype)?,
    ))
}

type ConvFn = fn(&Tensor, &Tensor, usize, usize) -> Result<Tensor>;

/// Gradients of sum(conv(x, w) * r) for a fixed random r (so every output weighs differently),
/// plus of plain sum(conv) whose incoming gradient is a broadcast (non-contiguous) tensor.
fn grads(conv: ConvFn, case: Case, dtype: DType) -> Result<[Tensor; 4]> {
    let (x, w) = inputs(case, dtype)?;
    let (xv, wv) = (Var::from_tensor(&x)?, Var::from_tensor(&w)?);
    let y = conv(xv.as_tensor(), wv.as_tensor(), case.7, case.8)?;
    let r = det(y.dims(), 3, dtype)?;
    let g = (&y * &r)?.sum_all()?.backward()?;
    let g2 = y.sum_all()?.backward()?;
    let get = |g: &candle_core::backprop::GradStore, v: &Var| {
        g.get(v.as_tensor()).cloned().expect("gradient present")
    };
    Ok([get(&g, &xv), get(&g, &wv), get(&g2, &xv), get(&g2, &wv)])
}

#[test]
fn fast_forward_matches_plain_candle_on_odd_shapes() -> Result<()> {
    for strategy in [
        ConvStrategy::PerImage,
        ConvStrategy::Batched,
        ConvStrategy::Pairs,
        ConvStrategy::Taps,
    ] {
        set_conv_strategy(strategy);
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::F64, 1e-12)] {
            for case in CASES {
                let (x, w) = inputs(case, dtype)?;
                let fast = conv2d_fast(&x, &w, case.7, case.8)?;
                let plain = conv2d_plain(&x, &w, case.7, case.8)?;
                let err = rel_err(&fast, &plain)?;
                assert!(
                    err <= tol,
                    "{strategy:?} {dtype:?} case {case:?}: relative error {err}"
                );
            }
        }
    }
    set_conv_strategy(ConvStrategy::Auto);
    Ok(())
}

#[test]
fn fast_gradients_match_plain_candle_gradients() -> Result<()> {
    for strategy in [
        ConvStrategy::PerImage,
        ConvStrategy::Batched,
        ConvStrategy::Pairs,
        ConvStrategy::Taps,
    ] {
        set_conv_strategy(strategy);
        for (dtype, tol) in [(DType::F32, 1e-4), (DType::F64, 1e-12)] {
            for case in CASES {
                let fast = grads(conv2d_fast, case, dtype)?;
                let plain = grads(conv2d_plain, case, dtype)?;
                for (i, (f, p)) in fast.iter().zip(&plain).enumerate() {
                    let err = rel_err(f, p)?;
                    assert!(
                        err <= tol,
                        "{strategy:?} {dtype:?} case {case:?} gradient {i}: relative error {err}"
                    );
                }
            }
        }
    }
    set_conv_strategy(ConvStrategy::Auto);
    Ok(())
}

/// The per-image path unfolding by bands of output rows (one row, two rows, ragged last band)
/// gives what the whole unfolding gives, forward and both gradients, in f64.
#[test]
fn banded_unfolding_matches_plain_candle() -> Result<()> {
    set_conv_strategy(ConvStrategy::PerImage);
    for case in CASES {
        let (_, c, _, w, _, kh, kw, stride, pad) = case;
        let ow = (w + 2 * pad - kw) / stride + 1;
        for rows in [1, 2] {
            // Exactly `rows` output rows of the unfolding per band.
            set_tile_entries(Some(rows * c * kh * kw * ow));
            let fast = grads(conv2d_fast, case, DType::F64)?;
            let (x, w) = inputs(case, DType::F64)?;
            let y = conv2d_fast(&x, &w, case.7, case.8)?;
            set_tile_entries(None);
            let plain = grads(conv2d_plain, case, DType::F64)?;
            let err = rel_err(&y, &conv2d_plain(&x, &w, case.7, case.8)?)?;
            assert!(
                err <= 1e-12,
                "case {case:?}, {rows} rows: forward error {err}"
            );
            for (i, (f, p)) in fast.iter().zip(&plain).enumerate() {
                let err = rel_err(f, p)?;
                assert!(
                    err <= 1e-12,
                    "case {case:?}, {rows} rows: gradient {i} error {err}"
                );
            }
        }
    }
    set_conv_strategy(ConvStrategy::Auto);
    Ok(())
}

/// Loss for the finite differences: sum(conv(x, w) * r) in f64.
fn loss(x: &Tensor, w: &Tensor, r: &Tensor, stride: usize, pad: usize) -> Result<f64> {
    (conv2d_fast(x, w, stride, pad)? * r)?
        .sum_all()?
        .to_scalar::<f64>()
}

/// Central differences of `loss` with respect to every entry of `x` (is_x) or `w`.
fn finite_diff(
    x: &Tensor,
    w: &Tensor,
    r: &Tensor,
    stride: usize,
    pad: usize,
    is_x: bool,
) -> Result<Tensor> {
    let eps = 1e-5;
    let target = if is_x { x } else { w };
    let base: Vec<f64> = target.flatten_all()?.to_vec1()?;
    let mut out = Vec::with_capacity(base.len());
    for i in 0..base.len() {
        let eval = |delta: f64| -> Result<f64> {
            let mut v = base.clone();
            v[i] += delta;
            let t = Tensor::from_vec(v, target.dims(), &Device::Cpu)?;
            if is_x {
                loss(&t, w, r, stride, pad)
            } else {
                loss(x, &t, r, stride, pad)
            }
        };
        out.push((eval(eps)? - eval(-eps)?) / (2.0 * eps));
    }
    Tensor::from_vec(out, target.dims(), &Device::Cpu)
}

#[test]
fn fast_gradients_match_central_finite_differences() -> Result<()> {
    // Tiny 1x2x4x3 input, 3 output channels; padded stride 1 and unpadded stride 2.
    for (stride, pad) in [(1, 1), (2, 0)] {
        let x = det(&[1, 2, 4, 3], 7, DType::F64)?;
        let w = det(&[3, 2, 3, 3], 8, DType::F64)?;
        let r = det(conv2d_fast(&x, &w, stride, pad)?.dims(), 9, DType::F64)?;
        let (xv, wv) = (Var::from_tensor(&x)?, Var::from_tensor(&w)?);
        let y = conv2d_fast(xv.as_tensor(), wv.as_tensor(), stride, pad)?;
        let g = (y * &r)?.sum_all()?.backward()?;
        let dx = g.get(xv.as_tensor()).expect("grad x");
        let dw = g.get(wv.as_tensor()).expect("grad w");
        // The loss is linear in each argument, so f64 central differences are exact up to rounding.
        let ex = rel_err(dx, &finite_diff(&x, &w, &r, stride, pad, true)?)?;
        let ew = rel_err(dw, &finite_diff(&x, &w, &r, stride, pad, false)?)?;
        assert!(
            ex <= 1e-6 && ew <= 1e-6,
            "stride {stride} pad {pad}: dx err {ex}, dw err {ew}"
        );
        // And the f32 path agrees with the f64 differences within f32 precision.
        let (x32, w32) = (x.to_dtype(DType::F32)?, w.to_dtype(DType::F32)?);
        let (xv, wv) = (Var::from_tensor(&x32)?, Var::from_tensor(&w32)?);
        let y = conv2d_fast(xv.as_tensor(), wv.as_tensor(), stride, pad)?;
        let g = (y * r.to_dtype(DType::F32)?)?.sum_all()?.backward()?;
        let ex = rel_err(
            g.get(xv.as_tensor()).expect("x"),
            &finite_diff(&x, &w, &r, stride, pad, true)?,
        )?;
        let ew = rel_err(
            g.get(wv.as_tensor()).expect("w"),
            &finite_diff(&x, &w, &r, stride, pad, false)?,
        )?;
        assert!(
            ex <= 1e-2 && ew <= 1e-2,
            "f32 stride {stride} pad {pad}: dx err {ex}, dw err {ew}"
        );
    }
    Ok(())
}

#[test]
fn non_contiguous_input_gives_the_same_result() -> Result<()> {
    // An NHWC buffer viewed as NCHW: strided, as a permute inside a model would give.
    let nhwc = det(&[2, 7, 5, 3], 4, DType::F32)?;
    let x = nhwc.permute((0, 3, 1, 2))?;
    assert!(!x.is_contiguous());
    let w = det(&[5, 3, 3, 3], 5, DType::F32)?;
    let err = rel_err(&conv2d_fast(&x, &w, 2, 1)?, &conv2d_plain(&x, &w, 2, 1)?)?;
    assert!(err <= 1e-4, "relative error {err}");
    Ok(())
}

#[test]
fn mismatched_channels_are_an_error_not_a_panic() -> Result<()> {
    let x = det(&[1, 3, 7, 5], 1, DType::F32)?;
    let w = det(&[5, 4, 3, 3], 2, DType::F32)?;
    assert!(conv2d_fast(&x, &w, 1, 1).is_err());
    Ok(())
}

#[test]
fn switch_defaults_on_and_off_gives_plain_candle() -> Result<()> {
    // Through this thread's scope, not the process-wide setting, so the tests running beside
    // this one keep the default (see `ops::switch`); the others call the two paths directly.
    assert!(fast_ops(), "fast ops are on by default");
    let (x, w) = inputs(CASES[2], DType::F32)?;
    let off = {
        let _plain = fast_ops_scope(false);
        assert!(!fast_ops());
        conv2d(&x, &w, 1, 1)
    };
    assert!(fast_ops(), "the scope restored the default");
    let plain = conv2d_plain(&x, &w, 1, 1)?;
    assert_eq!(
        off?.flatten_all()?.to_vec1::<f32>()?,
        plain.flatten_all()?.to_vec1::<f32>()?
    );
    let err = rel_err(&conv2d(&x, &w, 1, 1)?, &plain)?;
    assert!(err <= 1e-4, "relative error {err}");
    Ok(())
}

/// A data input (not a variable, as the first layer's frames) gets no gradient, and the weight's
/// gradient is the same as when the input is tracked.
#[test]
fn untracked_input_skips_its_gradient_only() -> Result<()> {
    let case = CASES[3];
    let (x, w) = inputs(case, DType::F64)?;
    let wv = Var::from_tensor(&w)?;
    let y = conv2d_fast(&x, wv.as_tensor(), case.7, case.8)?;
    let r = det(y.dims(), 3, DType::F64)?;
    let g = (&y * &r)?.sum_all()?.backward()?;
    assert!(g.get(&x).is_none());
    let tracked = grads(conv2d_plain, case, DType::F64)?;
    let err = rel_err(g.get(wv.as_tensor()).expect("weight gradient"), &tracked[1])?;
    assert!(err <= 1e-12, "relative error {err}");
    Ok(())
}
