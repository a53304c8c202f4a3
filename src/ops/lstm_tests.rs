//! Tests of the fused LSTM cell and sequence ops: against plain candle on odd shapes, gradients
//! against central finite differences, and the whole cell against torch's LSTMCell equations.

use super::test_util::{det, rel_err};
use super::{lstm_pointwise_fast, lstm_pointwise_plain, lstm_sequence_fast, lstm_sequence_plain};
use candle_core::{DType, Result, Tensor, Var};
type Pw = fn(&Tensor, &Tensor) -> Result<(Tensor, Tensor)>;

/// h, c and the gradients of sum(h * r1 + c * r2) with respect to gates and c_prev.
fn run(f: Pw, b: usize, h: usize, dtype: DType) -> Result<[Tensor; 4]> {
    // Pre-activations in [-3, 3): the gates reach well into their saturation.
    let gates = Var::from_tensor(&(det(&[b, 4 * h], 31, dtype)? * 3.0)?)?;
    let c = Var::from_tensor(&det(&[b, h], 32, dtype)?)?;
    let (hn, cn) = f(gates.as_tensor(), c.as_tensor())?;
    let (r1, r2) = (det(&[b, h], 33, dtype)?, det(&[b, h], 34, dtype)?);
    let loss = ((&hn * &r1)?.sum_all()? + (&cn * &r2)?.sum_all()?)?;
    let g = loss.backward()?;
    Ok([
        hn,
        cn,
        g.get(gates.as_tensor()).unwrap().clone(),
        g.get(c.as_tensor()).unwrap().clone(),
    ])
}

/// Odd shapes: batch 1, hidden sizes not a multiple of 8, and one large enough to split.
#[test]
fn fused_cell_matches_plain_candle() {
    for (b, h) in [(1, 5), (3, 13), (7, 300)] {
        for (dtype, tol) in [(DType::F64, 1e-12), (DType::F32, 1e-5)] {
            let fast = run(lstm_pointwise_fast, b, h, dtype).unwrap();
            let plain = run(lstm_pointwise_plain, b, h, dtype).unwrap();
            for (k, (a, p)) in fast.iter().zip(&plain).enumerate() {
                let e = rel_err(a, p).unwrap();
                assert!(e < tol, "b {b} h {h} {dtype:?} output {k}: rel err {e}");
            }
        }
    }
}

/// The fused backward against central differences of the fused forward (f64).
#[test]
fn fused_cell_gradient_matches_finite_differences() {
    let (b, h) = (2, 3);
    let [_, _, dg, dc] = run(lstm_pointwise_fast, b, h, DType::F64).unwrap();
    let gates = (det(&[b, 4 * h], 31, DType::F64).unwrap() * 3.0).unwrap();
    let c = det(&[b, h], 32, DType::F64).unwrap();
    let (r1, r2) = (
        det(&[b, h], 33, DType::F64).unwrap(),
        det(&[b, h], 34, DType::F64).unwrap(),
    );
    let loss = |g: &Tensor, c: &Tensor| -> f64 {
        let (hn, cn) = lstm_pointwise_fast(g, c).unwrap();
        let l = ((&hn * &r1).unwrap().sum_all().unwrap() + (&cn * &r2).unwrap().sum_all().unwrap())
            .unwrap();
        l.to_scalar::<f64>().unwrap()
    };
    let eps = 1e-6;
    let bump = |t: &Tensor, k: usize, by: f64| -> Tensor {
        let mut v = t.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        v[k] += by;
        Tensor::from_vec(v, t.dims(), t.device()).unwrap()
    };
    let dg = dg.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    for (k, want) in dg.iter().enumerate() {
        let fd = (loss(&bump(&gates, k, eps), &c) - loss(&bump(&gates, k, -eps), &c)) / (2.0 * eps);
        assert!((fd - want).abs() < 1e-7, "d gates[{k}]: fd {fd}, op {want}");
    }
    let dc = dc.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    for (k, want) in dc.iter().enumerate() {
        let fd = (loss(&gates, &bump(&c, k, eps)) - loss(&gates, &bump(&c, k, -eps))) / (2.0 * eps);
        assert!(
            (fd - want).abs() < 1e-7,
            "d c_prev[{k}]: fd {fd}, op {want}"
        );
    }
}

#[test]
fn mismatched_shapes_are_rejected() {
    let g = det(&[2, 12], 1, DType::F32).unwrap();
    let c = det(&[2, 4], 2, DType::F32).unwrap();
    let e = lstm_pointwise_fast(&g, &c).unwrap_err();
    assert!(format!("{e}").contains("(B, 4H)"), "{e}");
}

type Seq = fn(&Tensor, (&Tensor, &Tensor), &Tensor) -> Result<(Tensor, Tensor)>;

/// hs, cs and the gradients of sum(hs * r1) + sum(c_T * r2) with respect to xproj, w_hh,
/// h0 and c0.
fn run_seq(f: Seq, t: usize, b: usize, h: usize, dtype: DType) -> Result<[Tensor; 6]> {
    run_seq_with(&f, t, b, h, dtype)
}

/// The fused sequence against step-by-step plain candle: one step, batch 1, odd sizes.
#[test]
fn fused_sequence_matches_plain_candle() {
    for (t, b, h) in [(1, 1, 3), (2, 1, 5), (6, 3, 7), (4, 5, 33)] {
        for (dtype, tol) in [(DType::F64, 1e-11), (DType::F32, 2e-5)] {
            let fast = run_seq(lstm_sequence_fast, t, b, h, dtype).unwrap();
            let plain = run_seq(lstm_sequence_plain, t, b, h, dtype).unwrap();
            for (k, (a, p)) in fast.iter().zip(&plain).enumerate() {
                let e = rel_err(a, p).unwrap();
                assert!(
                    e < tol,
                    "T {t} B {b} H {h} {dtype:?} output {k}: rel err {e}"
                );
            }
        }
    }
}

/// The fused sequence's weight and initial-state gradients against central differences.
#[test]
fn fused_sequence_gradient_matches_finite_differences() {
    let (t, b, h) = (3, 2, 2);
    let [_, _, _, dw, dh0, _] = run_seq(lstm_sequence_fast, t, b, h, DType::F64).unwrap();
    let xp = (det(&[t, b, 4 * h], 51, DType::F64).unwrap() * 2.0).unwrap();
    let w = (det(&[4 * h, h], 52, DType::F64).unwrap() * 0.7).unwrap();
    let h0 = det(&[b, h], 53, DType::F64).unwrap();
    let c0 = det(&[b, h], 54, DType::F64).unwrap();
    let r1 = det(&[t, b, h], 55, DType::F64).unwrap();
    let r2 = det(&[b, h], 56, DType::F64).unwrap();
    let loss = |w: &Tensor, h0: &Tensor| -> f64 {
        let (hs, cs) = lstm_sequence_fast(&xp, (h0, &c0), w).unwrap();
        ((&hs * &r1).unwrap().sum_all().unwrap()
            + (cs.get(t - 1).unwrap() * &r2).unwrap().sum_all().unwrap())
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
    };
    let bump = |x: &Tensor, k: usize, by: f64| -> Tensor {
        let mut v = x.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        v[k] += by;
        Tensor::from_vec(v, x.dims(), x.device()).unwrap()
    };
    let eps = 1e-6;
    let dw = dw.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    for (k, want) in dw.iter().enumerate() {
        let fd = (loss(&bump(&w, k, eps), &h0) - loss(&bump(&w, k, -eps), &h0)) / (2.0 * eps);
        assert!((fd - want).abs() < 1e-7, "d w_hh[{k}]: fd {fd}, op {want}");
    }
    let dh0 = dh0.flatten_all().unwrap().to_vec1::<f64>().unwrap();
    for (k, want) in dh0.iter().enumerate() {
        let fd = (loss(&w, &bump(&h0, k, eps)) - loss(&w, &bump(&h0, k, -eps))) / (2.0 * eps);
        assert!((fd - want).abs() < 1e-7, "d h0[{k}]: fd {fd}, op {want}");
    }
}

/// The sequence equals the cell applied step after step (the public entries, weights in).
#[test]
fn sequence_equals_the_cell_step_by_step() {
    let (t, b, i, h) = (5, 2, 3, 4);
    let xs = det(&[t, b, i], 61, DType::F64).unwrap();
    let h0 = det(&[b, h], 62, DType::F64).unwrap();
    let c0 = det(&[b, h], 63, DType::F64).unwrap();
    let w_ih = det(&[4 * h, i], 64, DType::F64).unwrap();
    let w_hh = det(&[4 * h, h], 65, DType::F64).unwrap();
    let bias = det(&[4 * h], 66, DType::F64).unwrap();
    let (hs, cs) = crate::ops::lstm_sequence(&xs, (&h0, &c0), &w_ih, &w_hh, &bias).unwrap();
    let (mut hh, mut cc) = (h0, c0);
    for k in 0..t {
        let x = xs.get(k).unwrap();
        (hh, cc) = crate::ops::lstm_cell(&x, (&hh, &cc), &w_ih, &w_hh, &bias).unwrap();
        assert!(rel_err(&hs.get(k).unwrap(), &hh).unwrap() < 1e-12);
        assert!(rel_err(&cs.get(k).unwrap(), &cc).unwrap() < 1e-12);
    }
}

/// The whole cell against torch's LSTMCell equations written out by hand in f64.
#[test]
fn cell_follows_torch_lstm_cell() {
    let (b, i_dim, h) = (2, 3, 4);
    let x = det(&[b, i_dim], 41, DType::F64).unwrap();
    let h0 = det(&[b, h], 42, DType::F64).unwrap();
    let c0 = det(&[b, h], 43, DType::F64).unwrap();
    let w_ih = det(&[4 * h, i_dim], 44, DType::F64).unwrap();
    let w_hh = det(&[4 * h, h], 45, DType::F64).unwrap();
    let bias = det(&[4 * h], 46, DType::F64).unwrap();
    let (hn, cn) = crate::ops::lstm_cell(&x, (&h0, &c0), &w_ih, &w_hh, &bias).unwrap();
    let v = |t: &Tensor| t.to_vec2::<f64>().unwrap();
    let (xv, hv, cv, wi, wh) = (v(&x), v(&h0), v(&c0), v(&w_ih), v(&w_hh));
    let bv = bias.to_vec1::<f64>().unwrap();
    let (hn, cn) = (v(&hn), v(&cn));
    let sigmoid = |x: f64| 1.0 / (1.0 + (-x).exp());
    for r in 0..b {
        let pre = |k: usize| -> f64 {
            bv[k]
                + (0..i_dim).map(|q| wi[k][q] * xv[r][q]).sum::<f64>()
                + (0..h).map(|q| wh[k][q] * hv[r][q]).sum::<f64>()
        };
        for j in 0..h {
            let ig = sigmoid(pre(j));
            let fg = sigmoid(pre(h + j));
            let gg = pre(2 * h + j).tanh();
            let og = sigmoid(pre(3 * h + j));
            let c = fg * cv[r][j] + ig * gg;
            assert!((cn[r][j] - c).abs() < 1e-12);
            assert!((hn[r][j] - og * c.tanh()).abs() < 1e-12);
        }
    }
}

/// The fused sequence with resets inside it (a row's state zeroed before some steps, also the
/// first) against step-by-step plain candle, outputs and every gradient.
#[test]
fn fused_sequence_with_resets_matches_plain_candle() {
    use super::{lstm_sequence_fast_masked, lstm_sequence_plain_masked};
    let (t, b, h) = (5, 3, 6);
    let mut keep = vec![true; t * b];
    keep[0] = false; // row 0 before step 0
    keep[2 * b + 1] = false; // row 1 before step 2
    keep[4 * b + 1] = false; // and again before step 4
    keep[3 * b + 2] = false; // row 2 before step 3
    for (dtype, tol) in [(DType::F64, 1e-11), (DType::F32, 2e-5)] {
        let m = keep.clone();
        let fast = run_seq_with(
            &move |x, s, w| lstm_sequence_fast_masked(x, s, w, Some(&m)),
            t,
            b,
            h,
            dtype,
        )
        .unwrap();
        let m = keep.clone();
        let plain = run_seq_with(
            &move |x, s, w| lstm_sequence_plain_masked(x, s, w, Some(&m)),
            t,
            b,
            h,
            dtype,
        )
        .unwrap();
        let unmasked = run_seq(lstm_sequence_plain, t, b, h, dtype).unwrap();
        for (k, (a, p)) in fast.iter().zip(&plain).enumerate() {
            let e = rel_err(a, p).unwrap();
            assert!(e < tol, "{dtype:?} output {k}: rel err {e}");
        }
        // The resets change the result (the mask is not ignored).
        assert!(rel_err(&fast[0], &unmasked[0]).unwrap() > 1e-3);
    }
}

type SeqFn<'a> = dyn Fn(&Tensor, (&Tensor, &Tensor), &Tensor) -> Result<(Tensor, Tensor)> + 'a;

/// [`run_seq`] for any sequence function (closures included).
fn run_seq_with(f: &SeqFn, t: usize, b: usize, h: usize, dtype: DType) -> Result<[Tensor; 6]> {
    let xp = Var::from_tensor(&(det(&[t, b, 4 * h], 51, dtype)? * 2.0)?)?;
    let w = Var::from_tensor(&(det(&[4 * h, h], 52, dtype)? * 0.7)?)?;
    let h0 = Var::from_tensor(&det(&[b, h], 53, dtype)?)?;
    let c0 = Var::from_tensor(&det(&[b, h], 54, dtype)?)?;
    let (hs, cs) = f(
        xp.as_tensor(),
        (h0.as_tensor(), c0.as_tensor()),
        w.as_tensor(),
    )?;
    let r1 = det(&[t, b, h], 55, dtype)?;
    let r2 = det(&[b, h], 56, dtype)?;
    let loss = ((&hs * &r1)?.sum_all()? + (cs.get(t - 1)? * &r2)?.sum_all()?)?;
    let g = loss.backward()?;
    let get = |v: &Var| g.get(v.as_tensor()).unwrap().clone();
    Ok([hs, cs, get(&xp), get(&w), get(&h0), get(&c0)])
}

/// At the policy's hidden size (512) the per-step products split their columns over two threads:
/// still the same as plain candle, resets included.
#[test]
fn fused_sequence_at_the_policys_size_matches_plain_candle() {
    use super::{lstm_sequence_fast_masked, lstm_sequence_plain_masked};
    let (t, b, h) = (3, 2, 512);
    let mut keep = vec![true; t * b];
    keep[b + 1] = false;
    let m = keep.clone();
    let fast = run_seq_with(
        &move |x, s, w| lstm_sequence_fast_masked(x, s, w, Some(&m)),
        t,
        b,
        h,
        DType::F32,
    )
    .unwrap();
    let plain = run_seq_with(
        &move |x, s, w| lstm_sequence_plain_masked(x, s, w, Some(&keep)),
        t,
        b,
        h,
        DType::F32,
    )
    .unwrap();
    for (k, (a, p)) in fast.iter().zip(&plain).enumerate() {
        let e = rel_err(a, p).unwrap();
        assert!(e < 1e-4, "output {k}: rel err {e}");
    }
}
