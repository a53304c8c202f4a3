//! Helpers shared by the ops tests.

use candle_core::{DType, Device, Result, Tensor};

/// Deterministic values in [-1, 1) (a small LCG), so failures reproduce exactly; distinct with
/// near certainty, so max pooling sees no ties.
pub(super) fn det(dims: &[usize], seed: u64, dtype: DType) -> Result<Tensor> {
    let count: usize = dims.iter().product();
    let mut state = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let vals: Vec<f64> = (0..count)
        .map(|_| {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(vals, dims, &Device::Cpu)?.to_dtype(dtype)
}

/// max |a - b| / max |b|: the error relative to the reference's scale.
pub(super) fn rel_err(a: &Tensor, b: &Tensor) -> Result<f64> {
    assert_eq!(a.dims(), b.dims());
    let a = a.to_dtype(DType::F64)?;
    let b = b.to_dtype(DType::F64)?;
    let diff = (&a - &b)?.abs()?.max_all()?.to_scalar::<f64>()?;
    let scale = b.abs()?.max_all()?.to_scalar::<f64>()?.max(1e-30);
    Ok(diff / scale)
}
