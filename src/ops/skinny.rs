//! Products with few left-hand rows (a batch of 4-16 recurrent states against a weight matrix),
//! without packing.
//!
//! A general matrix product copies ("packs") its operands into blocks before it multiplies, which
//! pays for itself when each packed element is used many times. With only a few rows on the
//! left, every element of the weight matrix is used just `m` times, and the packing of the whole
//! matrix on every call cost more than the arithmetic, the more so where the weight matrix is
//! read transposed (each output column's weights contiguous, as `h W^T` reads an LSTM's `W_hh`)
//! with a power-of-two row length: its packing gathers with a stride that maps onto few cache
//! sets. Profiled in `cargo xtask bench policy` (width 16, 8 environments), gemm's operand
//! packing was 55% of the policy's rollout step and 35% of its PPO update, most of it in the
//! LSTM's per-step products; a 8 x 2048 x 512 product of that layout took gemm 1.1-1.8 ms on one
//! thread, against 0.2 ms with the weights in the other layout. Here each output is the dot
//! product of a left-hand row with a weight row, both contiguous: the weights are read once, in
//! the order they lie in memory, and the few rows stay in the first-level cache. (The other
//! layout, rows of output columns contiguous, is left to gemm, which handles it well: over a
//! whole sequence the LSTM lays `W_hh^T` out once and takes that path, `lstm_kernels`; this
//! module serves a rollout's single steps and the policy's linear layers on them.) Measured
//! with 8 rows on this 2-core machine (2026-12-25): 2048 x 512 weights 0.75 ms here against
//! 1.0-1.8 ms in gemm, 512 x 2048 0.33 ms against 2.2 ms.

use super::eltwise::{dispatch, fast_ok, Kernel, Real};
use super::im2col::threads;
use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

/// The most left-hand rows [`product`] takes; above it the packing of a general product pays.
pub(super) const MAX_ROWS: usize = 16;

/// Lanes of each row's partial sums: two 256-bit vectors of f32, so that four rows give eight
/// independent chains of fused multiply-adds.
const LANES: usize = 16;

/// Rows of the left-hand side that share one load of the right-hand side.
const ROW_BLOCK: usize = 4;

/// `dst (m x n, row stride dst_rs) (+)= lhs (m x k, row stride lhs_rs) rhs (k x n)` for
/// `m <= MAX_ROWS`, where `rhs` has the contraction contiguous for each output column
/// (`rhs_rs == 1`: rhs(q, c) = rhs[c * rhs_cs + q], a weight matrix used transposed). `None`
/// (nothing written) for any other layout or for more rows. The output columns are split over
/// two threads where the product is large enough.
#[allow(clippy::too_many_arguments)]
pub(super) fn product<T: Real>(
    (m, n, k): (usize, usize, usize),
    dst: &mut [T],
    dst_rs: usize,
    accumulate: bool,
    lhs: &[T],
    lhs_rs: usize,
    rhs: &[T],
    (rhs_rs, rhs_cs): (usize, usize),
) -> Option<()> {
    if m > MAX_ROWS || rhs_rs != 1 {
        return None;
    }
    if m == 0 || n == 0 {
        return Some(());
    }
    // Bounds, once, for every index below.
    assert!(dst.len() >= (m - 1) * dst_rs + n && dst_rs >= n);
    if k == 0 {
        if !accumulate {
            dst.chunks_mut(dst_rs)
                .take(m)
                .for_each(|r| r[..n].fill(T::ZERO));
        }
        return Some(());
    }
    assert!(lhs.len() >= (m - 1) * lhs_rs + k);
    assert!(rhs.len() >= (n - 1) * rhs_cs + k);
    const SPLIT_MACS: usize = 1 << 18;
    let lhs_rows: Vec<&[T]> = (0..m).map(|r| &lhs[r * lhs_rs..][..k]).collect();
    let cols =
        |c0: usize, out: &mut [&mut [T]]| columns(&lhs_rows, rhs, rhs_cs, c0, out, accumulate);
    if threads() < 2 || m * n * k < SPLIT_MACS || n < 2 {
        let mut rows: Vec<&mut [T]> = dst
            .chunks_mut(dst_rs)
            .take(m)
            .map(|r| &mut r[..n])
            .collect();
        cols(0, &mut rows);
        return Some(());
    }
    // Two column ranges, each row of dst cut in two.
    let half = n / 2;
    let (mut left, mut right): (Vec<&mut [T]>, Vec<&mut [T]>) = dst
        .chunks_mut(dst_rs)
        .take(m)
        .map(|r| r[..n].split_at_mut(half))
        .unzip();
    rayon::join(|| cols(0, &mut left), || cols(half, &mut right));
    Some(())
}

/// Output columns `c0 .. c0 + out[r].len()` of every row; column c's weights start at
/// `rhs[c * col_stride]`. Each column's weights are read once for all the rows (the blocks
/// after the first find them in the first-level cache).
fn columns<T: Real>(
    lhs: &[&[T]],
    rhs: &[T],
    col_stride: usize,
    c0: usize,
    out: &mut [&mut [T]],
    accumulate: bool,
) {
    let w = out.first().map_or(0, |r| r.len());
    let k = lhs.first().map_or(0, |r| r.len());
    for c in 0..w {
        let col = &rhs[(c0 + c) * col_stride..][..k];
        for (rows, outs) in lhs.chunks(ROW_BLOCK).zip(out.chunks_mut(ROW_BLOCK)) {
            // The row count as a constant, so that f32's partial sums stay in registers
            // (`dots_f32`, which says why).
            let mut put = |sums: &[T]| {
                for (o, &s) in outs.iter_mut().zip(sums) {
                    o[c] = if accumulate { o[c] + s } else { s };
                }
            };
            match rows.len() {
                4 => put(&dots::<T, 4>(rows.try_into().expect("4 rows"), col)),
                3 => put(&dots::<T, 3>(rows.try_into().expect("3 rows"), col)),
                2 => put(&dots::<T, 2>(rows.try_into().expect("2 rows"), col)),
                _ => put(&dots::<T, 1>(rows.try_into().expect("1 row"), col)),
            }
        }
    }
}

/// The dot products of `R` rows with one column, each row's sum kept in [`LANES`] partial sums
/// (then added in lane order, then the tail past the last whole chunk); the column is read
/// once for all of them.
#[inline(always)]
fn dots<T: Real, const R: usize>(rows: &[&[T]; R], col: &[T]) -> [T; R] {
    #[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
    if std::any::TypeId::of::<T>() == std::any::TypeId::of::<f32>() {
        // SAFETY: T is f32 (checked above), so the casts only rename the element type; FMA
        // (and with it AVX) is enabled at compile time.
        let sums = unsafe {
            let rows: &[&[f32]; R] = &*(rows as *const [&[T]; R]).cast();
            let col: &[f32] = std::slice::from_raw_parts(col.as_ptr().cast(), col.len());
            dots_f32::<R>(rows, col)
        };
        return std::array::from_fn(|r| T::from_f64(sums[r] as f64));
    }
    let k = col.len();
    let whole = k - k % LANES;
    let mut acc = [[T::ZERO; LANES]; R];
    for (j, y) in col[..whole].chunks_exact(LANES).enumerate() {
        let y: &[T; LANES] = y.try_into().expect("a whole chunk");
        for (a, row) in acc.iter_mut().zip(rows) {
            let x: &[T; LANES] = row[j * LANES..][..LANES].try_into().expect("a whole chunk");
            for l in 0..LANES {
                a[l] = x[l].mul_add(y[l], a[l]);
            }
        }
    }
    std::array::from_fn(|r| finish(&acc[r], rows[r], col, whole))
}

/// One row's dot product from its [`LANES`] partial sums: added in lane order, then the tail
/// `whole..` of the row and column, fused-multiply-added in order.
#[inline(always)]
fn finish<T: Real>(lanes: &[T; LANES], row: &[T], col: &[T], whole: usize) -> T {
    let mut s = T::ZERO;
    for &v in lanes {
        s += v;
    }
    for q in whole..col.len() {
        s = row[q].mul_add(col[q], s);
    }
    s
}

/// [`dots`] for f32 in AVX registers: the same partial sums, lane for lane, in the same order,
/// so the results are bit for bit those of the generic loop. (The generic loop, compiled, kept
/// its partial sums on the stack, every multiply-add a load and a store: a rollout step's
/// products ran at half speed, 13% of a PPO training run in a profile, 2026-12-25.)
///
/// # Safety
/// FMA must be available (it is enabled at compile time where this is called).
#[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
#[inline(always)]
unsafe fn dots_f32<const R: usize>(rows: &[&[f32]; R], col: &[f32]) -> [f32; R] {
    use std::arch::x86_64::*;
    const { assert!(LANES == 16) };
    let k = col.len();
    let whole = k - k % LANES;
    for row in rows {
        assert!(row.len() >= k);
    }
    // SAFETY: every load reads 8 f32 at j + 0 or j + 8 for j + 16 <= whole <= k, inside `col`
    // and inside each row (checked above); unaligned loads.
    unsafe {
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        let mut j = 0;
        while j < whole {
            let y0 = _mm256_loadu_ps(col.as_ptr().add(j));
            let y1 = _mm256_loadu_ps(col.as_ptr().add(j + 8));
            for r in 0..R {
                let x = rows[r].as_ptr().add(j);
                acc[r][0] = _mm256_fmadd_ps(_mm256_loadu_ps(x), y0, acc[r][0]);
                acc[r][1] = _mm256_fmadd_ps(_mm256_loadu_ps(x.add(8)), y1, acc[r][1]);
            }
            j += LANES;
        }
        std::array::from_fn(|r| {
            let mut lanes = [0f32; LANES];
            _mm256_storeu_ps(lanes.as_mut_ptr(), acc[r][0]);
            _mm256_storeu_ps(lanes.as_mut_ptr().add(8), acc[r][1]);
            finish(&lanes, rows[r], col, whole)
        })
    }
}

/// `x W^T` for a linear layer's weights `W` (out x in) and a batch `x` (rows x in) of at most
/// [`MAX_ROWS`] rows, with the few-rows product; `None` where it does not apply (more rows,
/// another dtype or device) or does not pay: gemm handles W's layout well except where its row
/// length is a multiple of 256 elements (1 KB of f32), whose packing gathers alias in the cache
/// (measured with 8 rows: 2048 x 512 weights 1.0-1.8 ms in gemm, 0.75 ms here; 512 x 2048
/// 2.2 ms against 0.33; but 2048 x 576 0.53 ms against 0.78).
pub(super) fn linear(x: &Tensor, w: &Tensor) -> Result<Option<Tensor>> {
    let (Ok((m, k)), Ok((_, kw))) = (x.dims2(), w.dims2()) else {
        return Ok(None);
    };
    if m > MAX_ROWS || k != kw || !k.is_multiple_of(256) || !fast_ok(&[x, w]) {
        return Ok(None);
    }
    Ok(Some(x.contiguous()?.apply_op2(&w.contiguous()?, FewRows)?))
}

/// (x (m, k), W (n, k)) -> x W^T (m, n).
struct FewRows;

struct FewRowsFwd((usize, usize, usize));

impl Kernel<2> for FewRowsFwd {
    fn run<T: Real>(&self, [x, w]: [&[T]; 2]) -> Vec<T> {
        let (m, n, k) = self.0;
        let mut out = vec![T::ZERO; m * n];
        product((m, n, k), &mut out, n, false, x, k, w, (1, k)).expect("the weights' layout");
        out
    }
}

impl CustomOp2 for FewRows {
    fn name(&self) -> &'static str {
        "few-rows-linear"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (m, k) = l1.shape().dims2()?;
        let (n, _) = l2.shape().dims2()?;
        let out = dispatch(self.name(), [(s1, l1), (s2, l2)], &FewRowsFwd((m, n, k)))?;
        Ok((out, Shape::from((m, n))))
    }
    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        // d x = g W (W read row by row: gemm's good layout); d W = g^T x.
        Ok((Some(grad.matmul(w)?), Some(grad.t()?.matmul(x)?)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The product by its definition, in f64.
    #[allow(clippy::too_many_arguments)]
    fn reference(
        (m, n, k): (usize, usize, usize),
        dst: &[f64],
        dst_rs: usize,
        accumulate: bool,
        lhs: &[f64],
        lhs_rs: usize,
        rhs: &[f64],
        (rhs_rs, rhs_cs): (usize, usize),
    ) -> Vec<f64> {
        let mut out = dst.to_vec();
        for r in 0..m {
            for c in 0..n {
                let s: f64 = (0..k)
                    .map(|q| lhs[r * lhs_rs + q] * rhs[q * rhs_rs + c * rhs_cs])
                    .sum();
                out[r * dst_rs + c] = if accumulate {
                    dst[r * dst_rs + c] + s
                } else {
                    s
                };
            }
        }
        out
    }

    fn values(len: usize, seed: u64) -> Vec<f64> {
        let mut rng = sim::rng::Rng::new(seed);
        (0..len).map(|_| rng.normal()).collect()
    }

    #[test]
    fn matches_the_definition_in_every_case_of_shape_and_threading() {
        // Odd sizes (tails of the 16 lanes and the 4-row blocks), strided rows of lhs and dst,
        // and a product large enough to be split over two threads.
        for &(m, n, k) in &[
            (1, 1, 1),
            (2, 3, 0),
            (3, 17, 9),
            (5, 33, 70),
            (16, 200, 130),
            (8, 2048, 64),
            (6, 513, 40),
        ] {
            for accumulate in [false, true] {
                let (lhs_rs, dst_rs) = (k + 3, n + 5);
                let lhs = values(m * lhs_rs, 1);
                let dst = values(m * dst_rs, 2);
                let (rhs, strides) = (values(n * (k + 2), 3), (1, k + 2));
                let want = reference(
                    (m, n, k),
                    &dst,
                    dst_rs,
                    accumulate,
                    &lhs,
                    lhs_rs,
                    &rhs,
                    strides,
                );
                let mut got = dst.clone();
                product(
                    (m, n, k),
                    &mut got,
                    dst_rs,
                    accumulate,
                    &lhs,
                    lhs_rs,
                    &rhs,
                    strides,
                )
                .expect("a supported layout");
                for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                    assert!(
                        (g - w).abs() < 1e-9,
                        "{m}x{n}x{k} acc {accumulate} [{i}]: {g} vs {w}"
                    );
                }
            }
        }
    }

    #[test]
    fn f32_sums_are_bit_for_bit_those_of_the_lane_order_loop() {
        // The f32 path (registers, where the target has FMA) against the loop it replaces,
        // written out: 16 lane sums fused-multiply-added in order, added in lane order, then
        // the tail. Every row count of a block (1-4) and two blocks, with and without a tail.
        for &(m, n, k) in &[
            (1, 3, 16),
            (2, 5, 40),
            (3, 4, 7),
            (4, 9, 512),
            (8, 6, 2048),
            (7, 5, 100),
        ] {
            let lhs: Vec<f32> = values(m * k, 4).iter().map(|&v| v as f32).collect();
            let rhs: Vec<f32> = values(n * k, 5).iter().map(|&v| v as f32).collect();
            let mut got = vec![0f32; m * n];
            product((m, n, k), &mut got, n, false, &lhs, k, &rhs, (1, k)).expect("layout");
            let whole = k - k % LANES;
            for r in 0..m {
                for c in 0..n {
                    let (x, y) = (&lhs[r * k..][..k], &rhs[c * k..][..k]);
                    let mut lanes = [0f32; LANES];
                    for j in (0..whole).step_by(LANES) {
                        for l in 0..LANES {
                            lanes[l] = x[j + l].mul_add(y[j + l], lanes[l]);
                        }
                    }
                    let mut s = 0f32;
                    for v in lanes {
                        s += v;
                    }
                    for q in whole..k {
                        s = x[q].mul_add(y[q], s);
                    }
                    assert_eq!(
                        got[r * n + c].to_bits(),
                        s.to_bits(),
                        "{m}x{n}x{k} ({r}, {c})"
                    );
                }
            }
        }
    }

    #[test]
    fn the_linear_op_and_its_gradients_equal_candles_matmul() {
        use candle_core::{DType, Device, Var};
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (5, 512), &dev).unwrap()).unwrap();
        let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (37, 512), &dev).unwrap()).unwrap();
        let g = Tensor::randn(0f64, 1.0, (5, 37), &dev).unwrap();
        let ours = linear(&x, &w)
            .unwrap()
            .expect("few rows, k a multiple of 256");
        let theirs = x.matmul(&w.t().unwrap()).unwrap();
        let diff = |a: &Tensor, b: &Tensor| crate::ops::max_abs_diff(a, b) as f64;
        assert!(diff(&ours, &theirs) < 1e-10);
        let go = (ours * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let gt = (theirs * &g)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for v in [&x, &w] {
            assert!(diff(go.get(v).unwrap(), gt.get(v).unwrap()) < 1e-10);
        }
        // Where it does not apply: more rows, a row length gemm handles well, integers.
        let many = Tensor::zeros((17, 512), DType::F64, &dev).unwrap();
        assert!(linear(&many, &w).unwrap().is_none());
        let odd = Tensor::zeros((2, 576), DType::F64, &dev).unwrap();
        let w576 = Tensor::zeros((3, 576), DType::F64, &dev).unwrap();
        assert!(linear(&odd, &w576).unwrap().is_none());
        let ints = Tensor::zeros((2, 512), DType::U32, &dev).unwrap();
        let wi = Tensor::zeros((3, 512), DType::U32, &dev).unwrap();
        assert!(linear(&ints, &wi).unwrap().is_none());
    }

    #[test]
    fn other_layouts_and_more_rows_are_left_to_the_general_product() {
        let a = vec![1.0f32; 64];
        let mut d = vec![0.0f32; 64];
        assert!(product((2, 2, 2), &mut d, 2, false, &a, 2, &a, (2, 1)).is_none());
        assert!(product((17, 2, 2), &mut d, 2, false, &a, 2, &a, (1, 2)).is_none());
        assert!(d.iter().all(|&v| v == 0.0));
    }
}
