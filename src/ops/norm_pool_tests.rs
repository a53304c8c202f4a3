//! Tests of the fast group norm, max pooling and add-relu: forward and every gradient against
//! plain candle on odd shapes in f32 and f64, the fast gradients against central finite
//! differences, non-contiguous inputs, and the fallbacks. None touches the global switch.

use super::test_util::{det, rel_err};
use super::{
    add_relu, add_relu_fast, add_relu_plain, group_norm, group_norm_fast, group_norm_plain,
    max_pool2d, max_pool2d_fast, max_pool2d_plain,
};
use candle_core::{DType, Device, Result, Tensor, Var};

/// An op under test, over its list of differentiable inputs.
type Op<'a> = &'a dyn Fn(&[Tensor]) -> Result<Tensor>;

/// The output, then the gradients of sum(y * r) for a fixed random r (every output weighs
/// differently) and of sum(y^T * r2) for a transpose y^T (whose incoming gradient reaches the op
/// as a transposed, non-contiguous tensor).
fn outputs_and_grads(op: Op, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
    let vars = inputs
        .iter()
        .map(Var::from_tensor)
        .collect::<Result<Vec<_>>>()?;
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let y = op(&ts)?;
    let r = det(y.dims(), 99, y.dtype())?;
    let g = (&y * &r)?.sum_all()?.backward()?;
    let yt = y.transpose(0, y.rank() - 1)?;
    let r2 = det(yt.dims(), 98, y.dtype())?;
    let g2 = (yt * r2)?.sum_all()?.backward()?;
    let mut out = vec![y.detach()];
    for store in [&g, &g2] {
        for t in &ts {
            out.push(store.get(t).cloned().expect("gradient present"));
        }
    }
    Ok(out)
}

/// Fast and plain agree on the output and every gradient, within `tol` relative.
fn check_against_plain(what: &str, fast: Op, plain: Op, inputs: &[Tensor], tol: f64) -> Result<()> {
    let f = outputs_and_grads(fast, inputs)?;
    let p = outputs_and_grads(plain, inputs)?;
    for (i, (f, p)) in f.iter().zip(&p).enumerate() {
        let err = rel_err(f, p)?;
        let part = if i == 0 {
            "output".to_string()
        } else {
            format!("gradient {i}")
        };
        assert!(err <= tol, "{what} {part}: relative error {err}");
    }
    Ok(())
}

/// Central differences of sum(op(inputs) * r) with respect to every entry of inputs[which], in f64.
fn finite_diff(op: Op, inputs: &[Tensor], which: usize, r: &Tensor) -> Result<Tensor> {
    let eps = 1e-5;
    let target = &inputs[which];
    let base: Vec<f64> = target.flatten_all()?.to_vec1()?;
    let mut out = Vec::with_capacity(base.len());
    for i in 0..base.len() {
        let eval = |delta: f64| -> Result<f64> {
            let mut v = base.clone();
            v[i] += delta;
            let mut args = inputs.to_vec();
            args[which] = Tensor::from_vec(v, target.dims(), &Device::Cpu)?;
            (op(&args)? * r)?.sum_all()?.to_scalar::<f64>()
        };
        out.push((eval(eps)? - eval(-eps)?) / (2.0 * eps));
    }
    Tensor::from_vec(out, target.dims(), &Device::Cpu)
}

/// The fast backward (f64) against central differences for every input.
fn check_finite_diff(what: &str, op: Op, inputs: &[Tensor], tol: f64) -> Result<()> {
    let vars = inputs
        .iter()
        .map(Var::from_tensor)
        .collect::<Result<Vec<_>>>()?;
    let ts: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().clone()).collect();
    let y = op(&ts)?;
    let r = det(y.dims(), 77, DType::F64)?;
    let g = (&y * &r)?.sum_all()?.backward()?;
    for (i, t) in ts.iter().enumerate() {
        let err = rel_err(
            g.get(t).expect("gradient"),
            &finite_diff(op, inputs, i, &r)?,
        )?;
        assert!(
            err <= tol,
            "{what} input {i}: relative error {err} vs finite differences"
        );
    }
    Ok(())
}

const TOLS: [(DType, f64); 2] = [(DType::F32, 1e-4), (DType::F64, 1e-10)];

/// (batch, channels, height, width, groups, relu): batch 1 and more, C = 12 in 3 and 4 groups,
/// C = 6 (not a multiple of 8) in 2 groups, one group (layer norm) and one channel per group
/// (instance norm), non-square 7x5, 9x6 and 1x3 planes.
const GN_CASES: [(usize, usize, usize, usize, usize, bool); 8] = [
    (1, 12, 7, 5, 3, false),
    (1, 12, 7, 5, 4, true),
    (2, 12, 9, 6, 3, true),
    (2, 6, 9, 6, 2, false),
    (3, 6, 7, 5, 2, true),
    (2, 5, 4, 3, 1, true),
    (2, 6, 3, 4, 6, false),
    (2, 4, 1, 3, 2, true),
];

fn gn_inputs(case: (usize, usize, usize, usize, usize, bool), dtype: DType) -> Result<Vec<Tensor>> {
    let (n, c, h, w, _, _) = case;
    // Offset and scaled data (mean 0.5, spread 3), gamma around 1 with both signs present.
    let x = ((det(&[n, c, h, w], 1, dtype)? * 3.0)? + 0.5)?;
    let gamma = ((det(&[c], 2, dtype)? * 1.5)? + 0.5)?;
    let beta = (det(&[c], 3, dtype)? * 0.5)?;
    Ok(vec![x, gamma, beta])
}

#[test]
fn group_norm_fast_matches_plain_forward_and_gradients() -> Result<()> {
    for (dtype, tol) in TOLS {
        for case in GN_CASES {
            let (groups, relu) = (case.4, case.5);
            let fast = |t: &[Tensor]| group_norm_fast(&t[0], groups, &t[1], &t[2], 1e-5, relu);
            let plain = |t: &[Tensor]| group_norm_plain(&t[0], groups, &t[1], &t[2], 1e-5, relu);
            let what = format!("group_norm {dtype:?} {case:?}");
            check_against_plain(&what, &fast, &plain, &gn_inputs(case, dtype)?, tol)?;
        }
    }
    Ok(())
}

#[test]
fn group_norm_fast_gradients_match_finite_differences() -> Result<()> {
    for case in [
        (1, 4, 3, 2, 2, false),
        (2, 6, 3, 3, 3, true),
        (1, 3, 2, 3, 1, true),
    ] {
        let (groups, relu) = (case.4, case.5);
        let fast = |t: &[Tensor]| group_norm_fast(&t[0], groups, &t[1], &t[2], 1e-5, relu);
        let what = format!("group_norm {case:?}");
        check_finite_diff(&what, &fast, &gn_inputs(case, DType::F64)?, 1e-6)?;
    }
    Ok(())
}

#[test]
fn group_norm_normalises_each_group() -> Result<()> {
    // gamma 1, beta 0: every (image, group) block has mean 0 and variance var / (var + eps).
    let (n, c, h, w, groups) = (2, 6, 5, 3, 3);
    let x = ((det(&[n, c, h, w], 4, DType::F64)? * 2.0)? + 1.0)?;
    let ones = Tensor::ones(c, DType::F64, &Device::Cpu)?;
    let zeros = Tensor::zeros(c, DType::F64, &Device::Cpu)?;
    let eps = 1e-3;
    let y = group_norm_fast(&x, groups, &ones, &zeros, eps, false)?;
    let yg = y.reshape((n, groups, (c / groups) * h * w))?;
    let xg = x.reshape((n, groups, (c / groups) * h * w))?;
    let mean: Vec<Vec<f64>> = yg.mean(2)?.to_vec2()?;
    let var_y: Vec<Vec<f64>> = yg.sqr()?.mean(2)?.to_vec2()?;
    let xc = xg.broadcast_sub(&xg.mean_keepdim(2)?)?;
    let var_x: Vec<Vec<f64>> = xc.sqr()?.mean(2)?.to_vec2()?;
    for i in 0..n {
        for j in 0..groups {
            assert!(mean[i][j].abs() < 1e-12, "mean {}", mean[i][j]);
            let want = var_x[i][j] / (var_x[i][j] + eps);
            assert!(
                (var_y[i][j] - want).abs() < 1e-12,
                "var {} vs {want}",
                var_y[i][j]
            );
        }
    }
    Ok(())
}

/// (batch, channels, height, width, kernel, stride, padding): the ResNet stem (3, 2, 1) on odd,
/// even and non-square sizes, stride 1 and kernel = stride, a 2x2 kernel with padding 1.
const POOL_CASES: [(usize, usize, usize, usize, usize, usize, usize); 8] = [
    (1, 3, 7, 5, 3, 2, 1),
    (2, 2, 9, 6, 3, 2, 1),
    (2, 3, 8, 8, 3, 2, 1),
    (1, 2, 8, 6, 2, 2, 0),
    (2, 3, 7, 5, 3, 1, 1),
    (1, 2, 6, 9, 3, 3, 0),
    (2, 1, 5, 7, 2, 1, 1),
    (1, 2, 3, 3, 3, 2, 1),
];

#[test]
fn max_pool_fast_matches_plain_forward_and_gradients() -> Result<()> {
    for (dtype, tol) in TOLS {
        for case in POOL_CASES {
            let (n, c, h, w, k, s, p) = case;
            let fast = |t: &[Tensor]| max_pool2d_fast(&t[0], k, s, p);
            let plain = |t: &[Tensor]| max_pool2d_plain(&t[0], k, s, p);
            let x = det(&[n, c, h, w], 5, dtype)?;
            let what = format!("max_pool2d {dtype:?} {case:?}");
            check_against_plain(&what, &fast, &plain, &[x], tol)?;
        }
    }
    Ok(())
}

#[test]
fn max_pool_output_sizes_and_values_match_a_direct_loop() -> Result<()> {
    // An independent reference for the forward: windows clipped to the input (-inf padding).
    for (n, c, h, w, k, s, p) in POOL_CASES {
        let x = det(&[n, c, h, w], 6, DType::F64)?;
        let y = max_pool2d_fast(&x, k, s, p)?;
        let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);
        assert_eq!(y.dims(), [n, c, oh, ow]);
        let xv: Vec<f64> = x.flatten_all()?.to_vec1()?;
        let yv: Vec<f64> = y.flatten_all()?.to_vec1()?;
        for plane in 0..n * c {
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut best = f64::NEG_INFINITY;
                    for iy in (oy * s) as isize - p as isize..(oy * s + k) as isize - p as isize {
                        for ix in (ox * s) as isize - p as isize..(ox * s + k) as isize - p as isize
                        {
                            if iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w {
                                best = best.max(xv[plane * h * w + iy as usize * w + ix as usize]);
                            }
                        }
                    }
                    assert_eq!(yv[(plane * oh + oy) * ow + ox], best);
                }
            }
        }
    }
    Ok(())
}

#[test]
fn max_pool_fast_gradient_matches_finite_differences() -> Result<()> {
    for (n, c, h, w, k, s, p) in [(1, 2, 5, 4, 3, 2, 1), (2, 1, 4, 5, 2, 1, 0)] {
        let fast = |t: &[Tensor]| max_pool2d_fast(&t[0], k, s, p);
        let x = det(&[n, c, h, w], 7, DType::F64)?;
        check_finite_diff("max_pool2d", &fast, &[x], 1e-6)?;
    }
    Ok(())
}

#[test]
fn max_pool_ties_send_the_gradient_to_the_first_maximum() -> Result<()> {
    // A constant 1x1x3x3 plane, one 3x3 window: all of the gradient lands on element 0.
    let x = Var::from_tensor(&Tensor::ones((1, 1, 3, 3), DType::F32, &Device::Cpu)?)?;
    let g = max_pool2d_fast(x.as_tensor(), 3, 1, 0)?
        .sum_all()?
        .backward()?;
    let dx: Vec<f32> = g
        .get(x.as_tensor())
        .expect("grad")
        .flatten_all()?
        .to_vec1()?;
    assert_eq!(dx, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    Ok(())
}

#[test]
fn add_relu_fast_matches_plain_and_finite_differences() -> Result<()> {
    let fast = |t: &[Tensor]| add_relu_fast(&t[0], &t[1]);
    let plain = |t: &[Tensor]| add_relu_plain(&t[0], &t[1]);
    for (dtype, tol) in TOLS {
        for dims in [&[1, 3, 7, 5][..], &[2, 6, 9, 6], &[3, 5]] {
            let inputs = [det(dims, 8, dtype)?, det(dims, 9, dtype)?];
            let what = format!("add_relu {dtype:?} {dims:?}");
            check_against_plain(&what, &fast, &plain, &inputs, tol)?;
        }
    }
    let inputs = [
        det(&[2, 3, 4, 3], 10, DType::F64)?,
        det(&[2, 3, 4, 3], 11, DType::F64)?,
    ];
    check_finite_diff("add_relu", &fast, &inputs, 1e-6)?;
    // The same tensor on both sides: both gradients accumulate on it.
    let same = |t: &[Tensor]| add_relu_fast(&t[0], &t[0]);
    let same_plain = |t: &[Tensor]| add_relu_plain(&t[0], &t[0]);
    check_against_plain("add_relu(a, a)", &same, &same_plain, &inputs[..1], 1e-10)?;
    Ok(())
}

#[test]
fn non_contiguous_inputs_give_the_same_results() -> Result<()> {
    // NHWC buffers viewed as NCHW, and gamma/beta as every second entry of a longer vector.
    let x = det(&[2, 7, 5, 12], 12, DType::F32)?.permute((0, 3, 1, 2))?;
    assert!(!x.is_contiguous());
    let gamma = det(&[12, 2], 13, DType::F32)?.narrow(1, 0, 1)?.squeeze(1)?;
    let beta = det(&[12, 2], 14, DType::F32)?.narrow(1, 1, 1)?.squeeze(1)?;
    assert!(!gamma.is_contiguous());
    let gn = |t: &[Tensor]| group_norm_fast(&t[0], 4, &t[1], &t[2], 1e-5, true);
    let gn_plain = |t: &[Tensor]| group_norm_plain(&t[0], 4, &t[1], &t[2], 1e-5, true);
    let f = gn(&[x.clone(), gamma.clone(), beta.clone()])?;
    let p = gn_plain(&[x.clone(), gamma, beta])?;
    assert!(rel_err(&f, &p)? <= 1e-4);
    let err = rel_err(
        &max_pool2d_fast(&x, 3, 2, 1)?,
        &max_pool2d_plain(&x, 3, 2, 1)?,
    )?;
    assert!(err <= 1e-6, "pool relative error {err}");
    let b = det(&[2, 12, 7, 5], 15, DType::F32)?;
    let err = rel_err(&add_relu_fast(&x, &b)?, &add_relu_plain(&x, &b)?)?;
    assert!(err <= 1e-6, "add_relu relative error {err}");
    Ok(())
}

#[test]
fn invalid_calls_are_errors_and_other_dtypes_fall_back() -> Result<()> {
    let x = det(&[1, 12, 3, 3], 16, DType::F32)?;
    let gamma = det(&[12], 17, DType::F32)?;
    assert!(group_norm_fast(&x, 5, &gamma, &gamma, 1e-5, false).is_err());
    assert!(group_norm_fast(&x, 0, &gamma, &gamma, 1e-5, false).is_err());
    assert!(max_pool2d_fast(&x, 0, 1, 0).is_err());
    assert!(max_pool2d_fast(&x, 6, 1, 1).is_err());
    assert!(add_relu_fast(&x, &gamma).is_err());
    // bf16 takes plain candle and gives plain candle's answer.
    let xb = x.to_dtype(DType::BF16)?;
    let yb = det(&[1, 12, 3, 3], 18, DType::BF16)?;
    let fast: Vec<f32> = add_relu_fast(&xb, &yb)?
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    let plain: Vec<f32> = add_relu_plain(&xb, &yb)?
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    assert_eq!(fast, plain);
    Ok(())
}

#[test]
fn dispatchers_agree_with_plain_candle() -> Result<()> {
    // Whichever way the switch stands (another test may flip it), the result is the same.
    let t = gn_inputs((2, 12, 5, 4, 4, true), DType::F32)?;
    let err = rel_err(
        &group_norm(&t[0], 4, &t[1], &t[2], 1e-5, true)?,
        &group_norm_plain(&t[0], 4, &t[1], &t[2], 1e-5, true)?,
    )?;
    assert!(err <= 1e-4, "group_norm relative error {err}");
    let err = rel_err(
        &max_pool2d(&t[0], 3, 2, 1)?,
        &max_pool2d_plain(&t[0], 3, 2, 1)?,
    )?;
    assert!(err <= 1e-6, "max_pool2d relative error {err}");
    let b = det(t[0].dims(), 19, DType::F32)?;
    let err = rel_err(&add_relu(&t[0], &b)?, &add_relu_plain(&t[0], &b)?)?;
    assert!(err <= 1e-6, "add_relu relative error {err}");
    Ok(())
}
