//! The LSTM over a whole sequence as one candle op: the entries (plain candle and fused) and
//! the custom-op wiring; the forward and backpropagation-through-time kernels are in
//! `lstm_kernels`.

use super::eltwise::{dispatch, fast_ok};
use super::lstm::lstm_pointwise_plain;
use super::lstm_kernels::{SequenceFwd, SequenceGrad, SEQ_ROW};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Result, Shape, Tensor};

/// Checks (xproj (T, B, 4H), w_hh (4H, H), h0 and c0 (B, H)) and returns (T, B, H).
fn seq_dims(
    xproj: &Tensor,
    w_hh: &Tensor,
    h0: &Tensor,
    c0: &Tensor,
) -> Result<(usize, usize, usize)> {
    let (t, b, g) = xproj.dims3()?;
    let (gw, h) = w_hh.dims2()?;
    if g != 4 * h || gw != g || h0.dims() != [b, h] || c0.dims() != [b, h] || t == 0 {
        bail!(
            "lstm sequence: shapes xproj {:?}, w_hh {:?}, h0 {:?}, c0 {:?} do not match (T >= 1, B, 4H), (4H, H), (B, H), (B, H)",
            xproj.dims(),
            w_hh.dims(),
            h0.dims(),
            c0.dims()
        );
    }
    Ok((t, b, h))
}

/// The plain candle composition: one `lstm_pointwise_plain` per step. Returns (hs, cs), each
/// (T, B, H): the hidden and cell state after every step.
pub fn lstm_sequence_plain(
    xproj: &Tensor,
    (h0, c0): (&Tensor, &Tensor),
    w_hh: &Tensor,
) -> Result<(Tensor, Tensor)> {
    lstm_sequence_plain_masked(xproj, (h0, c0), w_hh, None)
}

/// [`lstm_sequence_plain`] with the state reset to zero where `keep[k * B + r]` is false (row r
/// before step k).
pub fn lstm_sequence_plain_masked(
    xproj: &Tensor,
    (h0, c0): (&Tensor, &Tensor),
    w_hh: &Tensor,
    keep: Option<&[bool]>,
) -> Result<(Tensor, Tensor)> {
    let (t, b, _) = seq_dims(xproj, w_hh, h0, c0)?;
    check_keep(keep, t, b)?;
    let (mut h, mut c) = (h0.clone(), c0.clone());
    let (mut hs, mut cs) = (Vec::with_capacity(t), Vec::with_capacity(t));
    for k in 0..t {
        if let Some(m) = keep {
            let row: Vec<f64> = m[k * b..(k + 1) * b]
                .iter()
                .map(|&x| x as u8 as f64)
                .collect();
            let mask = Tensor::from_vec(row, (b, 1), h.device())?.to_dtype(h.dtype())?;
            (h, c) = (h.broadcast_mul(&mask)?, c.broadcast_mul(&mask)?);
        }
        let gates = (xproj.get(k)? + h.matmul(&w_hh.t()?)?)?;
        (h, c) = lstm_pointwise_plain(&gates, &c)?;
        hs.push(h.clone());
        cs.push(c.clone());
    }
    Ok((Tensor::stack(&hs, 0)?, Tensor::stack(&cs, 0)?))
}

/// The whole recurrence as one op (forward over all steps, then backpropagation through time in
/// one backward): per step one (B x H) x (H x 4H) product and the fused pointwise part; the
/// weight gradient is ONE product over all T x B rows instead of T small ones summed.
pub fn lstm_sequence_fast(
    xproj: &Tensor,
    (h0, c0): (&Tensor, &Tensor),
    w_hh: &Tensor,
) -> Result<(Tensor, Tensor)> {
    lstm_sequence_fast_masked(xproj, (h0, c0), w_hh, None)
}

fn check_keep(keep: Option<&[bool]>, t: usize, b: usize) -> Result<()> {
    match keep {
        Some(m) if m.len() != t * b => {
            bail!(
                "lstm sequence: reset mask of {} entries for T x B = {t} x {b}",
                m.len()
            )
        }
        _ => Ok(()),
    }
}

/// [`lstm_sequence_fast`] with the state reset to zero where `keep[k * B + r]` is false (row r
/// before step k): still one op when episodes end inside the sequence.
pub fn lstm_sequence_fast_masked(
    xproj: &Tensor,
    (h0, c0): (&Tensor, &Tensor),
    w_hh: &Tensor,
    keep: Option<&[bool]>,
) -> Result<(Tensor, Tensor)> {
    let (t, b, h) = seq_dims(xproj, w_hh, h0, c0)?;
    check_keep(keep, t, b)?;
    if !fast_ok(&[xproj, w_hh, h0, c0]) {
        return lstm_sequence_plain_masked(xproj, (h0, c0), w_hh, keep);
    }
    let state0 = Tensor::cat(&[h0, c0], 1)?;
    let keep = keep.filter(|m| m.iter().any(|&x| !x)).map(|m| m.to_vec());
    let out = xproj
        .contiguous()?
        .apply_op3(&w_hh.contiguous()?, &state0, Sequence(keep))?;
    Ok((out.narrow(2, 0, h)?, out.narrow(2, h, h)?))
}

/// (xproj (T, B, 4H), w_hh (4H, H), [h0 | c0] (B, 2H)) -> (T, B, 7H): per step and row
/// [h | c | the four gates' activations | tanh(c)], the last five kept for the backward.
struct Sequence(Option<Vec<bool>>);

impl CustomOp3 for Sequence {
    fn name(&self) -> &'static str {
        "fast-lstm-sequence"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (t, b, _) = l1.shape().dims3()?;
        let (_, h) = l2.shape().dims2()?;
        let k = SequenceFwd((t, b, h), self.0.clone());
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], &k)?;
        Ok((out, Shape::from((t, b, SEQ_ROW * h))))
    }
    fn bwd(
        &self,
        _xproj: &Tensor,
        w_hh: &Tensor,
        state0: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (t, b, _) = res.dims3()?;
        let h = w_hh.dim(1)?;
        let op = SequenceGrad {
            state0: state0
                .to_dtype(candle_core::DType::F64)?
                .flatten_all()?
                .to_vec1::<f64>()?,
            dims: (t, b, h),
            keep: self.0.clone(),
        };
        let packed = res.apply_op3_no_bwd(&grad.contiguous()?, w_hh, &op)?;
        let n_x = t * b * 4 * h;
        let dx = packed.narrow(0, 0, n_x)?.reshape((t, b, 4 * h))?;
        let dw = packed.narrow(0, n_x, 4 * h * h)?.reshape((4 * h, h))?;
        let ds = packed
            .narrow(0, n_x + 4 * h * h, b * 2 * h)?
            .reshape((b, 2 * h))?;
        Ok((Some(dx), Some(dw), Some(ds)))
    }
}

impl CustomOp3 for SequenceGrad {
    fn name(&self) -> &'static str {
        "fast-lstm-sequence-grad"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (t, b, h) = self.dims;
        let out = dispatch(self.name(), [(s1, l1), (s2, l2), (s3, l3)], self)?;
        Ok((out, Shape::from(t * b * 4 * h + 4 * h * h + b * 2 * h)))
    }
}
