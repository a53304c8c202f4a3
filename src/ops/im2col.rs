//! Building blocks of the fast convolution: its sizes, the im2col unfolding and its adjoint, and
//! a strided `gemm` call, shared by the forward pass and both gradients.

use gemm::Parallelism;
use std::cell::Cell;
use std::mem::MaybeUninit;
use std::thread::LocalKey;
/// The sizes of one convolution; everything the kernels need besides the data.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geom {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub oh: usize,
    pub ow: usize,
}

impl Geom {
    /// Sizes from input and weight dims; None where the conv is not valid (candle then reports it).
    pub fn new(
        x: (usize, usize, usize, usize),
        w: (usize, usize, usize, usize),
        stride: usize,
        pad: usize,
    ) -> Option<Geom> {
        let (n, c, h, wd) = x;
        let (o, wc, kh, kw) = w;
        if wc != c || stride == 0 || h + 2 * pad < kh || wd + 2 * pad < kw {
            return None;
        }
        let oh = (h + 2 * pad - kh) / stride + 1;
        let ow = (wd + 2 * pad - kw) / stride + 1;
        Some(Geom {
            n,
            c,
            h,
            w: wd,
            o,
            kh,
            kw,
            stride,
            pad,
            oh,
            ow,
        })
    }
    /// Rows of the im2col matrix (the gemm's inner dimension).
    pub(super) fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }
    /// Output pixels per image (columns of the im2col matrix).
    pub(super) fn p(&self) -> usize {
        self.oh * self.ow
    }
    /// Valid output-column range [lo, hi) for kernel column `kj`: outside it the input index falls
    /// into the zero padding. Computing the range once per row keeps the inner loops branch-free.
    fn ox_range(&self, kj: usize) -> (usize, usize) {
        // ix = ox*s + kj - pad must lie in [0, w).
        let lo = if kj >= self.pad {
            0
        } else {
            (self.pad - kj).div_ceil(self.stride)
        };
        let hi_excl = if self.w + self.pad > kj {
            (self.w + self.pad - kj).div_ceil(self.stride)
        } else {
            0
        };
        (lo.min(self.ow), hi_excl.min(self.ow).max(lo.min(self.ow)))
    }
}

/// The float types the fast path handles (f64 is there so tests can check in double precision).
pub(crate) trait Elem:
    Copy + Send + Sync + 'static + std::ops::AddAssign + std::ops::Add<Output = Self>
{
    const ZERO: Self;
    const ONE: Self;
    /// What [`written`] fills its memory with first in debug builds (the tests): NaN.
    const POISON: Self;
    /// This thread's spare scratch buffer of this type (see [`Reused`]).
    fn spare() -> &'static LocalKey<Cell<Vec<Self>>>;
}

thread_local! {
    static SPARE_F32: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
    static SPARE_F64: Cell<Vec<f64>> = const { Cell::new(Vec::new()) };
}

impl Elem for f32 {
    const ZERO: f32 = 0.0;
    const ONE: f32 = 1.0;
    const POISON: f32 = f32::NAN;
    fn spare() -> &'static LocalKey<Cell<Vec<f32>>> {
        &SPARE_F32
    }
}
impl Elem for f64 {
    const ZERO: f64 = 0.0;
    const ONE: f64 = 1.0;
    const POISON: f64 = f64::NAN;
    fn spare() -> &'static LocalKey<Cell<Vec<f64>>> {
        &SPARE_F64
    }
}

/// A scratch buffer taken from this thread's spare one and handed back when dropped, so that
/// the per-call buffers the convolution writes before it reads them (the unfolded bands, the
/// input gradient's unfolded product) are neither allocated nor zero-filled again on every call:
/// at 128x128 frames the backward pass alone zero-filled 183 of them, 85 MB, per step. Its
/// contents are unspecified (left by an earlier use, or zero); in debug builds, as the tests
/// run, they are NaN-filled when taken, so a read before a write fails the comparisons against
/// plain candle. A nested take on the same thread finds no spare and allocates.
pub(super) struct Reused<T: Elem>(Vec<T>);

impl<T: Elem> Reused<T> {
    pub(super) fn take(n: usize) -> Self {
        let mut v = T::spare().try_with(|c| c.take()).unwrap_or_default();
        if v.len() < n {
            v.resize(n, T::ZERO);
        }
        v.truncate(n);
        if cfg!(debug_assertions) {
            v.fill(T::POISON);
        }
        Reused(v)
    }
}

impl<T: Elem> std::ops::Deref for Reused<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.0
    }
}

impl<T: Elem> std::ops::DerefMut for Reused<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.0
    }
}

impl<T: Elem> Drop for Reused<T> {
    fn drop(&mut self) {
        let mut v = std::mem::take(&mut self.0);
        // Keep the larger of this buffer and a spare a nested take may have left meanwhile.
        let _ = T::spare().try_with(|c| {
            let other = c.take();
            if other.capacity() > v.capacity() {
                v = other;
            }
            c.set(v);
        });
    }
}

/// A vector of `n` elements that `fill` writes, every one of them, into uninitialised memory:
/// for outputs a kernel overwrites in full, which `vec![ZERO; n]` would first zero-fill in a pass
/// of its own (memset was about 7% of a 64x64 training step). In debug builds, as the tests run,
/// the memory is NaN-filled first, so an element that `fill` misses reads NaN there and fails the
/// comparisons against plain candle instead of reading stale memory.
pub(crate) fn written<T: Elem>(n: usize, fill: impl FnOnce(&mut [MaybeUninit<T>])) -> Vec<T> {
    let mut v: Vec<T> = Vec::with_capacity(n);
    let spare = &mut v.spare_capacity_mut()[..n];
    if cfg!(debug_assertions) {
        for e in spare.iter_mut() {
            e.write(T::POISON);
        }
    }
    fill(spare);
    // SAFETY: `fill` initialised all `n` elements (the contract above; every caller writes each
    // output element once: a permutation or an elementwise map).
    unsafe { v.set_len(n) };
    v
}

/// Threads to use: the rayon pool candle also uses for its matmuls.
pub(super) fn threads() -> usize {
    rayon::current_num_threads().max(1)
}

/// A product's destination: initialised elements, or uninitialised ones (see [`written`]) that
/// the product overwrites without reading (gemm reads dst only when accumulating).
pub(super) trait Dst<T> {
    fn len(&self) -> usize;
    fn ptr(&mut self) -> *mut T;
    /// Whether the elements may be read (false: uninitialised, no accumulation into them).
    const INIT: bool;
}
impl<T> Dst<T> for [T] {
    fn len(&self) -> usize {
        <[T]>::len(self)
    }
    fn ptr(&mut self) -> *mut T {
        self.as_mut_ptr()
    }
    const INIT: bool = true;
}
impl<T> Dst<T> for [MaybeUninit<T>] {
    fn len(&self) -> usize {
        <[MaybeUninit<T>]>::len(self)
    }
    fn ptr(&mut self) -> *mut T {
        self.as_mut_ptr().cast()
    }
    const INIT: bool = false;
}

/// dst[m x n] (+)= lhs[m x k] * rhs[k x n], each given as (slice, row stride, column stride) so a
/// transposed operand costs nothing. `accumulate` adds to dst instead of overwriting it (dst
/// must then be initialised).
#[allow(clippy::too_many_arguments)]
pub(super) fn matmul<T: Elem, D: Dst<T> + ?Sized>(
    (m, n, k): (usize, usize, usize),
    dst: &mut D,
    (dst_rs, dst_cs): (usize, usize),
    accumulate: bool,
    lhs: &[T],
    (lhs_rs, lhs_cs): (usize, usize),
    rhs: &[T],
    (rhs_rs, rhs_cs): (usize, usize),
    par: Parallelism,
) {
    // The slices' lengths bound every index the strides can reach; check once so the unsafe call
    // below cannot read or write out of bounds.
    let last = |r: usize, c: usize, rs: usize, cs: usize| {
        if r == 0 || c == 0 {
            0
        } else {
            (r - 1) * rs + (c - 1) * cs + 1
        }
    };
    assert!(
        D::INIT || !accumulate,
        "accumulating into uninitialised memory"
    );
    assert!(dst.len() >= last(m, n, dst_rs, dst_cs));
    assert!(lhs.len() >= last(m, k, lhs_rs, lhs_cs));
    assert!(rhs.len() >= last(k, n, rhs_rs, rhs_cs));
    // SAFETY: bounds checked above; dst does not alias lhs or rhs (distinct borrows); without
    // `accumulate` gemm writes every dst element of the product before it reads any.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.ptr(),
            dst_cs as isize,
            dst_rs as isize,
            accumulate,
            lhs.as_ptr(),
            lhs_cs as isize,
            lhs_rs as isize,
            rhs.as_ptr(),
            rhs_cs as isize,
            rhs_rs as isize,
            // gemm computes dst = alpha*dst + beta*lhs*rhs; alpha only matters when reading dst.
            T::ONE,
            T::ONE,
            false,
            false,
            false,
            par,
        )
    }
}

/// `im2col` into a matrix whose rows are `ld` apart (>= p): the whole batch's unfolding is one
/// [k][n*p] matrix, image i in columns i*p..(i+1)*p.
pub(super) fn im2col_ld<T: Elem>(g: &Geom, x: &[T], col: &mut [T], ld: usize) {
    let mut phases = Vec::new();
    let src = split_phases(g, x, &mut phases);
    im2col_rows(g, x, src, col, ld, 0, g.oh);
}

/// Whether a strided convolution's input splits into whole phase planes (see `split_phases`):
/// input sides multiples of the stride, and an output grid of one pixel per phase-plane pixel
/// ("same" padding, as the 7x7 stem's).
fn phase_planes(g: &Geom) -> bool {
    let s = g.stride;
    g.h.is_multiple_of(s) && g.w.is_multiple_of(s) && g.oh == g.h / s && g.ow == g.w / s
}

/// For a strided convolution, the input split into its stride phases, so that every tap's row
/// of an unfolding is a contiguous copy instead of a strided gather. Where `phase_planes` holds,
/// in both directions: plane (c, r, q) holds rows r, r + s, ... and columns q, q + s, ... of
/// channel c, (h / s) x (w / s), and a tap then reads, for consecutive output rows, one
/// contiguous run of one plane (the stride-1 case's single copy, `shifted_rows`). Otherwise each
/// input row is split into its `stride` column phases (phase r holds columns r, r + s, ...,
/// each `phase_width` long). None where that does not pay (stride 1, where `x` itself is already
/// that, and kernels up to 3 wide). `buf` is the caller's reusable storage.
pub(super) fn split_phases<'b, T: Elem>(g: &Geom, x: &[T], buf: &'b mut Vec<T>) -> Option<&'b [T]> {
    let s = g.stride;
    // Worth a pass over the input only where many taps read each phase row (the 7x7 stem:
    // 42 -> 66 GFLOP/s forward + backward at 128x128, measured together with the banding); a
    // 1x1 or 3x3 strided tap row is gathered directly.
    if s == 1 || g.kw <= 3 {
        return None;
    }
    let pw = g.w.div_ceil(s);
    buf.clear();
    buf.resize(g.c * g.h * s * pw, T::ZERO);
    if phase_planes(g) {
        let plane = (g.h / s) * pw;
        for (line, row) in x.chunks_exact(g.w).enumerate() {
            let (c, iy) = (line / g.h, line % g.h);
            let at = (c * s + iy % s) * s * plane + (iy / s) * pw;
            if s == 2 {
                // The stem's case, pairwise so that it vectorises.
                let (even, odd) = buf[at..].split_at_mut(plane);
                let pairs = even[..pw].iter_mut().zip(odd[..pw].iter_mut());
                for ((e, o), pair) in pairs.zip(row.chunks_exact(2)) {
                    *e = pair[0];
                    *o = pair[1];
                }
                continue;
            }
            for q in 0..s {
                let dst = &mut buf[at + q * plane..][..pw];
                for (d, v) in dst.iter_mut().zip(row.iter().skip(q).step_by(s)) {
                    *d = *v;
                }
            }
        }
        return Some(buf);
    }
    for (row, out) in x.chunks_exact(g.w).zip(buf.chunks_exact_mut(s * pw)) {
        for (r, ph) in out.chunks_exact_mut(pw).enumerate() {
            for (d, v) in ph.iter_mut().zip(row.iter().skip(r).step_by(s)) {
                *d = *v;
            }
        }
    }
    Some(buf)
}

/// Output rows `oy0..oy1` of one image's unfolding: col row (c, ki, kj) holds, for those output
/// pixels, the input value the tap multiplies (zero in the padding); rows are `ld` apart.
/// `phases` is `split_phases` of `x` (None: read `x` directly).
pub(super) fn im2col_rows<T: Elem>(
    g: &Geom,
    x: &[T],
    phases: Option<&[T]>,
    col: &mut [T],
    ld: usize,
    oy0: usize,
    oy1: usize,
) {
    let s = g.stride;
    let pw = g.w.div_ceil(s);
    for c in 0..g.c {
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = ((c * g.kh + ki) * g.kw + kj) * ld;
                let (lo, hi) = g.ox_range(kj);
                let dst = &mut col[row..row + (oy1 - oy0) * g.ow];
                // Input offsets of this tap (output pixel (oy, ox) reads (oy*s + dy, ox*s + dx)).
                let (dy, dx) = (ki as isize - g.pad as isize, kj as isize - g.pad as isize);
                if s == 1 && g.ow == g.w && phases.is_none() {
                    let plane = &x[c * g.h * g.w..][..g.h * g.w];
                    shifted_rows(plane, (g.h, g.w), dst, (dy, dx), (lo, hi), (oy0, oy1));
                    continue;
                }
                if let Some(ph) = phases.filter(|_| phase_planes(g)) {
                    // This tap's phase plane; it reads there at (oy + dy / s, ox + dx / s).
                    let (si, plane) = (s as isize, (g.h / s) * pw);
                    let (r, q) = (dy.rem_euclid(si) as usize, dx.rem_euclid(si) as usize);
                    let src = &ph[((c * s + r) * s + q) * plane..][..plane];
                    let shift = (dy.div_euclid(si), dx.div_euclid(si));
                    shifted_rows(src, (g.h / s, pw), dst, shift, (lo, hi), (oy0, oy1));
                    continue;
                }
                for oy in oy0..oy1 {
                    let at = row + (oy - oy0) * g.ow;
                    let dst = &mut col[at..at + g.ow];
                    let iy = (oy * s + ki) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize {
                        dst.fill(T::ZERO);
                        continue;
                    }
                    dst[..lo].fill(T::ZERO);
                    dst[hi..].fill(T::ZERO);
                    if lo == hi {
                        continue; // this tap reads only padding on this row
                    }
                    let ix0 = lo * s + kj - g.pad;
                    let line = c * g.h + iy as usize;
                    match phases {
                        Some(ph) => {
                            let src = &ph[(line * s + ix0 % s) * pw + ix0 / s..];
                            dst[lo..hi].copy_from_slice(&src[..hi - lo]);
                        }
                        None if s == 1 => {
                            dst[lo..hi].copy_from_slice(&x[line * g.w + ix0..][..hi - lo]);
                        }
                        None => {
                            let src = &x[line * g.w..];
                            for (i, d) in dst[lo..hi].iter_mut().enumerate() {
                                *d = src[ix0 + i * s];
                            }
                        }
                    }
                }
            }
        }
    }
}

/// One tap's unfolded rows `oy0..oy1` where output pixel (oy, ox) reads `plane[oy + dy][ox +
/// dx]` of an `h` x `w` plane whose rows are as wide as the output's (a stride-1 convolution with
/// "same" padding, whose plane is the input channel, or one phase plane of a strided one, see
/// `split_phases`). There the tap's values for consecutive output rows are one contiguous run of
/// the plane, shifted by the tap's offset. So the whole run is one copy, after which the entries
/// that wrapped around a row end (the columns outside `lo..hi`, which read the padding) are
/// zeroed; rows whose plane row lies outside the plane are zero. Per-row copies of 8-32 values
/// each were most of the stride-1 unfolding's time before.
fn shifted_rows<T: Elem>(
    plane: &[T],
    (h, w): (usize, usize),
    dst: &mut [T],
    (dy, dx): (isize, isize),
    (lo, hi): (usize, usize),
    (oy0, oy1): (usize, usize),
) {
    // Output rows whose plane row oy + dy lies inside the plane.
    let va = oy0.max((-dy).max(0) as usize).min(oy1);
    let vb = oy1.min((h as isize - dy).max(0) as usize).max(va);
    if va == vb || lo == hi {
        dst.fill(T::ZERO);
        return;
    }
    dst[..(va - oy0) * w].fill(T::ZERO);
    dst[(vb - oy0) * w..].fill(T::ZERO);
    let d0 = (va - oy0) * w + lo;
    let d1 = (vb - 1 - oy0) * w + hi;
    // lo + dx >= 0 and hi - 1 + dx < w (the valid columns), so the run stays inside the plane.
    let s0 = ((va as isize + dy) * w as isize + lo as isize + dx) as usize;
    dst[d0..d1].copy_from_slice(&plane[s0..s0 + (d1 - d0)]);
    for oy in va..vb {
        let r = &mut dst[(oy - oy0) * w..][..w];
        r[..lo].fill(T::ZERO);
        r[hi..].fill(T::ZERO);
    }
}

/// The adjoint of `im2col`: adds every col entry back onto the input pixel it was read from.
pub(super) fn col2im<T: Elem>(g: &Geom, col: &[T], x: &mut [T]) {
    col2im_ld(g, col, x, g.p())
}

/// `col2im` from a matrix whose rows are `ld` apart (see `im2col_ld`).
pub(super) fn col2im_ld<T: Elem>(g: &Geom, col: &[T], x: &mut [T], ld: usize) {
    let (p, s) = (ld, g.stride);
    x.fill(T::ZERO);
    for c in 0..g.c {
        for ki in 0..g.kh {
            for kj in 0..g.kw {
                let row = ((c * g.kh + ki) * g.kw + kj) * p;
                let (lo, hi) = g.ox_range(kj);
                for oy in 0..g.oh {
                    let iy = (oy * s + ki) as isize - g.pad as isize;
                    if iy < 0 || iy >= g.h as isize || lo == hi {
                        continue;
                    }
                    let src = &col[row + oy * g.ow..row + (oy + 1) * g.ow];
                    let dst = &mut x[(c * g.h + iy as usize) * g.w..][..g.w];
                    let ix0 = lo * s + kj - g.pad;
                    for (i, v) in src[lo..hi].iter().enumerate() {
                        dst[ix0 + i * s] += *v;
                    }
                }
            }
        }
    }
}

/// How to spread work over the threads: across images when there are enough of them (no
/// synchronisation inside gemm), otherwise inside each gemm.
pub(super) fn split_over_batch(n: usize) -> bool {
    n >= threads()
}
pub(super) fn inner_par(batched: bool) -> Parallelism {
    if batched || threads() == 1 {
        Parallelism::None
    } else {
        Parallelism::Rayon(threads())
    }
}
