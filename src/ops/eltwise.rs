//! The fused residual join relu(a + b) as a custom op, and the small pieces the group-norm and
//! pooling fast paths share with it: the float trait, input access and the parallel grain.

use super::im2col::Elem;
use candle_core::{bail, CpuStorage, CustomOp2, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// Elements per rayon task, roughly: below this the split costs more than it saves.
pub(super) const GRAIN: usize = 1 << 14;

/// How many blocks of `block` elements one rayon task should take at least.
pub(super) fn min_blocks(block: usize) -> usize {
    (GRAIN / block.max(1)).max(1)
}

/// What the normalisation and pooling kernels need beyond `Elem`.
pub(crate) trait Real:
    Elem
    + PartialOrd
    + std::ops::Mul<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Div<Output = Self>
{
    const NEG_INF: Self;
    fn to_f64(self) -> f64;
    fn from_f64(v: f64) -> Self;
    fn nan(self) -> bool;
    fn floor(self) -> Self;
    fn tanh(self) -> Self;
    /// self * a + b, fused (one rounding; one instruction where the target has FMA).
    fn mul_add(self, a: Self, b: Self) -> Self;
    /// 1 / (1 + e^-x).
    fn sigmoid(self) -> Self;
    /// Rounds toward zero; far-off values saturate (the warp's coordinates, outside the image
    /// either way).
    fn to_isize(self) -> isize;
    /// The whole buffer when the storage holds this type.
    fn buffer(s: &CpuStorage) -> Option<&[Self]>;
    fn storage(v: Vec<Self>) -> CpuStorage;
}

impl Real for f32 {
    const NEG_INF: f32 = f32::NEG_INFINITY;
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline(always)]
    fn from_f64(v: f64) -> f32 {
        v as f32
    }
    #[inline(always)]
    fn nan(self) -> bool {
        self.is_nan()
    }
    #[inline(always)]
    fn floor(self) -> f32 {
        f32::floor(self)
    }
    #[inline(always)]
    fn tanh(self) -> f32 {
        f32::tanh(self)
    }
    #[inline(always)]
    fn mul_add(self, a: f32, b: f32) -> f32 {
        f32::mul_add(self, a, b)
    }
    #[inline(always)]
    fn sigmoid(self) -> f32 {
        1.0 / (1.0 + (-self).exp())
    }
    #[inline(always)]
    fn to_isize(self) -> isize {
        self.clamp(-1e9, 1e9) as isize
    }
    fn buffer(s: &CpuStorage) -> Option<&[f32]> {
        match s {
            CpuStorage::F32(v) => Some(v),
            _ => None,
        }
    }
    fn storage(v: Vec<f32>) -> CpuStorage {
        CpuStorage::F32(v)
    }
}

impl Real for f64 {
    const NEG_INF: f64 = f64::NEG_INFINITY;
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline(always)]
    fn from_f64(v: f64) -> f64 {
        v
    }
    #[inline(always)]
    fn nan(self) -> bool {
        self.is_nan()
    }
    #[inline(always)]
    fn floor(self) -> f64 {
        f64::floor(self)
    }
    #[inline(always)]
    fn tanh(self) -> f64 {
        f64::tanh(self)
    }
    #[inline(always)]
    fn mul_add(self, a: f64, b: f64) -> f64 {
        f64::mul_add(self, a, b)
    }
    #[inline(always)]
    fn sigmoid(self) -> f64 {
        1.0 / (1.0 + (-self).exp())
    }
    #[inline(always)]
    fn to_isize(self) -> isize {
        self.clamp(-1e9, 1e9) as isize
    }
    fn buffer(s: &CpuStorage) -> Option<&[f64]> {
        match s {
            CpuStorage::F64(v) => Some(v),
            _ => None,
        }
    }
    fn storage(v: Vec<f64>) -> CpuStorage {
        CpuStorage::F64(v)
    }
}

/// relu that lets NaN through (so a diverging run still shows NaN, as in torch).
#[inline(always)]
pub(super) fn relu<T: Real>(v: T) -> T {
    if v < T::ZERO {
        T::ZERO
    } else {
        v
    }
}

/// Whether the op's first input is f64 (else f32); other dtypes never reach the kernels, since
/// the public entries send them to plain candle.
pub(super) fn is_f64(name: &str, s: &CpuStorage) -> Result<bool> {
    match s {
        CpuStorage::F32(_) => Ok(false),
        CpuStorage::F64(_) => Ok(true),
        _ => bail!("{name}: only f32 or f64 inputs are supported"),
    }
}

/// The contiguous data of one input (the public entries make every input contiguous).
pub(super) fn input<'a, T: Real>(name: &str, s: &'a CpuStorage, l: &Layout) -> Result<&'a [T]> {
    let Some(all) = T::buffer(s) else {
        bail!("{name}: all inputs must share one dtype, f32 or f64")
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&all[a..b]),
        None => bail!("{name}: input is not contiguous"),
    }
}

/// A kernel over `N` inputs of one float type, written once for f32 and f64.
pub(super) trait Kernel<const N: usize> {
    fn run<T: Real>(&self, inputs: [&[T]; N]) -> Vec<T>;
}

/// Runs `k` on the inputs' contiguous f32 or f64 data (the first input's dtype decides; all must
/// share it): the dtype dispatch of a custom op's `cpu_fwd`, in one place.
/// Whether `dispatch` times each fast op (see `set_op_timing`).
static TIMING: AtomicBool = AtomicBool::new(false);
/// Per op name: calls and seconds, while `TIMING` is on.
static TIMES: Mutex<Vec<(&'static str, usize, f64)>> = Mutex::new(Vec::new());

/// Starts (clearing earlier figures) or stops timing every fast op call as it runs, inside the
/// real step rather than replayed alone (`cargo xtask bench train-step --detail`). Each call is
/// timed on the thread that makes it, from its inputs to its output.
pub fn set_op_timing(on: bool) {
    if on {
        TIMES.lock().unwrap_or_else(|e| e.into_inner()).clear();
    }
    TIMING.store(on, Ordering::Relaxed);
}

/// The fast ops' (name, calls, seconds) since `set_op_timing(true)`, in order of first call.
pub fn op_times() -> Vec<(&'static str, usize, f64)> {
    TIMES.lock().unwrap_or_else(|e| e.into_inner()).clone()
}

pub(super) fn dispatch<const N: usize, K: Kernel<N>>(
    name: &'static str,
    args: [(&CpuStorage, &Layout); N],
    k: &K,
) -> Result<CpuStorage> {
    if TIMING.load(Ordering::Relaxed) {
        let t = std::time::Instant::now();
        let out = dispatch_untimed(name, args, k);
        let dt = t.elapsed().as_secs_f64();
        let mut times = TIMES.lock().unwrap_or_else(|e| e.into_inner());
        match times.iter_mut().find(|e| e.0 == name) {
            Some(e) => {
                e.1 += 1;
                e.2 += dt;
            }
            None => times.push((name, 1, dt)),
        }
        return out;
    }
    dispatch_untimed(name, args, k)
}

fn dispatch_untimed<const N: usize, K: Kernel<N>>(
    name: &str,
    args: [(&CpuStorage, &Layout); N],
    k: &K,
) -> Result<CpuStorage> {
    fn go<T: Real, const N: usize, K: Kernel<N>>(
        name: &str,
        args: [(&CpuStorage, &Layout); N],
        k: &K,
    ) -> Result<CpuStorage> {
        let mut data: [&[T]; N] = [&[]; N];
        for (slot, (s, l)) in data.iter_mut().zip(args) {
            *slot = input::<T>(name, s, l)?;
        }
        Ok(T::storage(k.run(data)))
    }
    if is_f64(name, args[0].0)? {
        go::<f64, N, K>(name, args, k)
    } else {
        go::<f32, N, K>(name, args, k)
    }
}

/// Whether tensors can take a fast path: all on the CPU, all f32 or all f64, and not empty.
pub(super) fn fast_ok(ts: &[&Tensor]) -> bool {
    let dtype = ts[0].dtype();
    matches!(dtype, DType::F32 | DType::F64)
        && ts
            .iter()
            .all(|t| t.dtype() == dtype && t.device().is_cpu() && t.elem_count() > 0)
}

/// out[i] = f(a[i], b[i]) over equal-length slices, in parallel chunks.
fn zip_map<T: Real>(a: &[T], b: &[T], f: impl Fn(T, T) -> T + Sync) -> Vec<T> {
    assert_eq!(a.len(), b.len());
    super::im2col::written(a.len(), |out| {
        out.par_chunks_mut(GRAIN)
            .zip(a.par_chunks(GRAIN))
            .zip(b.par_chunks(GRAIN))
            .for_each(|((o, a), b)| {
                for ((o, &a), &b) in o.iter_mut().zip(a).zip(b) {
                    o.write(f(a, b));
                }
            });
    })
}

/// relu(a + b) for two tensors of one shape; backward passes the gradient where the output > 0.
pub(crate) struct AddRelu;
/// (y, dy) -> dy where y > 0, else 0: the relu gradient read off the relu's output.
struct ReluMask;

/// Checks that the two inputs of an elementwise op share a shape, then runs `k` on them.
fn binary<K: Kernel<2>>(
    name: &'static str,
    (s1, l1): (&CpuStorage, &Layout),
    (s2, l2): (&CpuStorage, &Layout),
    k: &K,
) -> Result<(CpuStorage, Shape)> {
    if l1.shape() != l2.shape() {
        bail!(
            "{name}: shapes differ, {:?} and {:?}",
            l1.shape(),
            l2.shape()
        );
    }
    Ok((dispatch(name, [(s1, l1), (s2, l2)], k)?, l1.shape().clone()))
}

impl Kernel<2> for AddRelu {
    fn run<T: Real>(&self, [a, b]: [&[T]; 2]) -> Vec<T> {
        zip_map(a, b, |a, b| relu(a + b))
    }
}

impl Kernel<2> for ReluMask {
    fn run<T: Real>(&self, [y, d]: [&[T]; 2]) -> Vec<T> {
        zip_map(y, d, |y, d| if y > T::ZERO { d } else { T::ZERO })
    }
}

impl CustomOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "fast-add-relu"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        binary(self.name(), (s1, l1), (s2, l2), self)
    }
    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let g = relu_grad(res, dy)?;
        Ok((Some(g.clone()), Some(g)))
    }
}

impl CustomOp2 for ReluMask {
    fn name(&self) -> &'static str {
        "fast-relu-mask"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        binary(self.name(), (s1, l1), (s2, l2), self)
    }
}

/// The gradient through a relu from its (contiguous) output `y` and the incoming gradient.
fn relu_grad(y: &Tensor, dy: &Tensor) -> Result<Tensor> {
    y.apply_op2_no_bwd(&dy.contiguous()?, &ReluMask)
}

/// Plain candle relu(a + b).
pub(crate) fn add_relu_plain(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    (a + b)?.relu()
}

/// The fast path where it applies (same shape, f32/f64, CPU), else plain candle.
pub(crate) fn add_relu_fast(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if fast_ok(&[a, b]) && a.shape() == b.shape() {
        a.contiguous()?.apply_op2(&b.contiguous()?, AddRelu)
    } else {
        add_relu_plain(a, b)
    }
}

#[cfg(test)]
mod timing_tests {
    use super::{op_times, set_op_timing};
    use candle_core::{Device, Tensor, Var};

    /// While timing is on, the table gets a row per fast op that ran, the backward's too, with
    /// its calls counted; once timing is off, calls leave the table as it was.
    #[test]
    fn op_timing_counts_fast_op_calls() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let a = Var::from_tensor(&Tensor::arange(-4f32, 4.0, &dev)?)?;
        let b = Tensor::ones(8, candle_core::DType::F32, &dev)?;
        set_op_timing(true);
        crate::ops::add_relu_fast(&a, &b)?;
        crate::ops::add_relu_fast(&a, &b)?.sum_all()?.backward()?;
        let times = op_times();
        set_op_timing(false);
        let calls = |name: &str| times.iter().find(|t| t.0 == name).map(|t| t.1);
        // The table is process-wide: tests running beside this one may add calls, never remove.
        assert!(calls("fast-add-relu").is_some_and(|n| n >= 2), "{times:?}");
        assert!(calls("fast-relu-mask").is_some_and(|n| n >= 1), "{times:?}");
        let before = op_times();
        crate::ops::add_relu_fast(&a, &b)?.sum_all()?.backward()?;
        assert_eq!(op_times(), before, "a call was timed after timing stopped");
        Ok(())
    }
}
