//! Scan conversion into a visibility buffer: for every pixel the nearest surface's inverse depth
//! and the id of its triangle set-up. Shading happens once per pixel afterwards (see `shade`).
//!
//! Attributes are planes over centred pixel coordinates (x = u + 0.5 - cx, y = v + 0.5 - cy at
//! pixel centres): 1/d is affine in screen space, and so are u/d and v/d. They are derived in f64
//! from the triangle's plane in camera space, so depth agrees with ray casts to float precision
//! whatever clipping did to the triangle's outline.

use super::camera::{CameraPose, CameraSpec, Intrinsics};
use super::{RenderMesh, Renderer};
use glam::{DVec3, Vec3};

/// Triangles are clipped at this camera-space depth (well below the sensor's minimum range).
pub const NEAR_M: f32 = 0.01;
/// SIMD width of the inner loops (AVX2: 8 x f32).
pub const LANES: usize = 8;
/// Marks a pixel no triangle covers.
pub const NO_TRIANGLE: u32 = u32::MAX;

/// The per-frame constants of one visible triangle.
#[derive(Clone, Copy, Debug)]
pub struct TriSetup {
    /// Planes `a x + b y + c` over centred pixel coordinates: inverse depth, u/d and v/d.
    pub inv_depth: [f32; 3],
    pub u_over_d: [f32; 3],
    pub v_over_d: [f32; 3],
    pub tint: [u16; 3],
    pub texture: u32,
}

/// Buffers reused from frame to frame (one per thread when rendering batches).
#[derive(Default)]
pub struct Scratch {
    pub width: usize,
    pub height: usize,
    /// Inverse z-depth of the nearest surface per pixel (row-major, then LANES of padding); 0
    /// where nothing was drawn.
    pub inv_depth: Vec<f32>,
    /// Index into `setups` per pixel, or [`NO_TRIANGLE`].
    pub tri: Vec<u32>,
    pub setups: Vec<TriSetup>,
    cam_verts: Vec<Vec3>,
}

thread_local! {
    static SCRATCH: std::cell::RefCell<Scratch> = std::cell::RefCell::new(Scratch::default());
}

/// Runs `f` with this thread's scratch buffers, so parallel rendering allocates and page-faults
/// its frame buffers once per thread instead of once per task.
pub fn with_scratch<R>(f: impl FnOnce(&mut Scratch) -> R) -> R {
    SCRATCH.with(|s| f(&mut s.borrow_mut()))
}

impl Scratch {
    fn reset(&mut self, w: usize, h: usize) {
        self.width = w;
        self.height = h;
        self.inv_depth.clear();
        self.inv_depth.resize(w * h + LANES, 0.0);
        self.tri.clear();
        self.tri.resize(w * h + LANES, NO_TRIANGLE);
        self.setups.clear();
    }
}

/// True when the box lies entirely outside one plane of the view frustum (planes through the optical
/// centre, plus the near plane), given its corners in camera space.
fn box_outside(corners: &[Vec3; 8], k: &Intrinsics, w: f32, h: f32) -> bool {
    let outside = |f: &dyn Fn(Vec3) -> f32| corners.iter().all(|c| f(*c) < 0.0);
    // With d = -z: left  u >= 0  <=>  fx x + cx d >= 0, and likewise for the other sides.
    outside(&|c| -c.z - NEAR_M)
        || outside(&|c| k.fx * c.x - k.cx * c.z)
        || outside(&|c| (w - k.cx) * -c.z - k.fx * c.x)
        || outside(&|c| k.cy * -c.z - k.fy * c.y)
        || outside(&|c| (h - k.cy) * -c.z + k.fy * c.y)
}

/// Rasterizes the whole scene seen from `pose` into `scratch`.
pub fn rasterize(r: &Renderer, cam: &CameraSpec, pose: &CameraPose, scratch: &mut Scratch) {
    let (w, h) = (cam.width, cam.height);
    scratch.reset(w, h);
    let k = cam.intrinsics();
    let rot = pose.camera_from_world();
    let mut verts = std::mem::take(&mut scratch.cam_verts);
    for mesh in &r.meshes {
        let (lo, hi) = (mesh.aabb.min, mesh.aabb.max);
        let corners = [0, 1, 2, 3, 4, 5, 6, 7].map(|i| {
            let p = Vec3::new(
                if i & 1 == 0 { lo.x } else { hi.x },
                if i & 2 == 0 { lo.y } else { hi.y },
                if i & 4 == 0 { lo.z } else { hi.z },
            );
            rot * (p - pose.position)
        });
        if box_outside(&corners, &k, w as f32, h as f32) {
            continue;
        }
        verts.clear();
        verts.extend(mesh.positions.iter().map(|p| rot * (*p - pose.position)));
        draw_mesh(mesh, &verts, &k, r.options.cull_backfaces, scratch);
    }
    scratch.cam_verts = verts;
}

fn draw_mesh(mesh: &RenderMesh, verts: &[Vec3], k: &Intrinsics, cull: bool, s: &mut Scratch) {
    let (w, h) = (s.width as f32, s.height as f32);
    for (ti, tri) in mesh.indices.iter().enumerate() {
        let p = tri.map(|i| verts[i as usize]);
        if p.iter().all(|v| -v.z < NEAR_M) {
            continue;
        }
        // Cheap f32 rejection of clearly back-facing triangles (about half of a closed scene);
        // the f64 test below decides the close calls.
        if cull {
            let n32 = (p[1] - p[0]).cross(p[2] - p[0]);
            if n32.dot(p[0]) > 1e-4 * n32.length() * p[0].length() {
                continue;
            }
        }
        let [a, b, c] = p.map(|v| v.as_dvec3());
        let n = (b - a).cross(c - a);
        // The plane is n . X = plane_d; the optical centre sees the front face when it lies on the
        // side n points to.
        let plane_d = n.dot(a);
        if plane_d.abs() < 1e-12 * n.length().max(1e-30) || (cull && plane_d >= 0.0) {
            continue;
        }
        // Clip the outline at the near plane, then project it.
        let mut poly = [[0f32; 2]; 4];
        let mut np = 0;
        for e in 0..3 {
            let (v0, v1) = (p[e], p[(e + 1) % 3]);
            let (d0, d1) = (-v0.z, -v1.z);
            if d0 >= NEAR_M {
                poly[np] = project(v0, k);
                np += 1;
            }
            if (d0 >= NEAR_M) != (d1 >= NEAR_M) {
                let t = (NEAR_M - d0) / (d1 - d0);
                poly[np] = project(v0 + (v1 - v0) * t, k);
                np += 1;
            }
        }
        let (mut xmin, mut xmax, mut ymin, mut ymax) = (f32::MAX, f32::MIN, f32::MAX, f32::MIN);
        for q in &poly[..np] {
            xmin = xmin.min(q[0]);
            xmax = xmax.max(q[0]);
            ymin = ymin.min(q[1]);
            ymax = ymax.max(q[1]);
        }
        if xmax < 0.0 || ymax < 0.0 || xmin > w || ymin > h {
            continue;
        }
        let j0 = ((ymin - 0.5).ceil().max(0.0)) as usize;
        let j1 = ((ymax - 0.5).floor().min(h - 1.0)) as i64;
        if (j1 as f64) < j0 as f64 {
            continue;
        }
        let edges = Edges::new(&poly[..np]);
        let id = s.setups.len() as u32;
        s.setups.push(setup(mesh, ti, [a, b, c], n, plane_d, k));
        let inv = s.setups[id as usize].inv_depth;
        let mut drawn = false;
        for j in j0..=j1 as usize {
            let py = j as f32 + 0.5;
            let Some((xl, xr)) = edges.span(py) else {
                continue;
            };
            let i0 = ((xl - 0.5).ceil().max(0.0)) as usize;
            let i1 = (xr - 0.5).floor().min(w - 1.0);
            if i1 < i0 as f32 {
                continue;
            }
            let row = j * s.width;
            let rowc = inv[1] * (py - k.cy) + inv[2];
            let n = i1 as usize + 1 - i0;
            let x0 = i0 as f32 + 0.5 - k.cx;
            drawn |= depth_test_span(
                &mut s.inv_depth[row + i0..],
                &mut s.tri[row + i0..],
                n,
                x0,
                inv[0],
                rowc,
                id,
            );
        }
        if !drawn {
            s.setups.pop();
        }
    }
}

/// Depth test of `n` pixels of a span: where `a x + c` (x = x0, x0 + 1, ...) is nearer than the
/// buffer, store it and `id`. Returns whether any pixel passed. The buffers must extend [`LANES`]
/// entries past the span (the scratch buffers carry that padding); lanes past `n` are masked off.
#[inline(always)]
fn depth_test_span(
    z: &mut [f32],
    t: &mut [u32],
    n: usize,
    x0: f32,
    a: f32,
    c: f32,
    id: u32,
) -> bool {
    assert!(z.len() >= n.div_ceil(LANES) * LANES && t.len() >= n.div_ceil(LANES) * LANES);
    #[cfg(target_feature = "avx2")]
    // SAFETY: AVX2 is enabled at compile time; every 8-lane load and store stays inside `z` and
    // `t` by the assertion above.
    unsafe {
        use std::arch::x86_64::*;
        let lane = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
        let lane_i = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let (va, vc, vid) = (
            _mm256_set1_ps(a),
            _mm256_set1_ps(c),
            _mm256_set1_epi32(id as i32),
        );
        let mut any = _mm256_setzero_si256();
        for k in (0..n).step_by(LANES) {
            let x = _mm256_add_ps(_mm256_set1_ps(x0 + k as f32), lane);
            let q = _mm256_fmadd_ps(va, x, vc);
            let zp = z.as_mut_ptr().add(k);
            let tp = t.as_mut_ptr().add(k) as *mut __m256i;
            let old = _mm256_loadu_ps(zp);
            let inside = _mm256_cmpgt_epi32(_mm256_set1_epi32((n - k) as i32), lane_i);
            let closer = _mm256_and_si256(
                _mm256_castps_si256(_mm256_cmp_ps::<_CMP_GT_OQ>(q, old)),
                inside,
            );
            _mm256_storeu_ps(zp, _mm256_blendv_ps(old, q, _mm256_castsi256_ps(closer)));
            _mm256_storeu_si256(tp, _mm256_blendv_epi8(_mm256_loadu_si256(tp), vid, closer));
            any = _mm256_or_si256(any, closer);
        }
        _mm256_testz_si256(any, any) == 0
    }
    #[cfg(not(target_feature = "avx2"))]
    {
        let mut any = false;
        for m in 0..n {
            let q = a * (x0 + m as f32) + c;
            if q > z[m] {
                z[m] = q;
                t[m] = id;
                any = true;
            }
        }
        any
    }
}

#[inline]
fn project(v: Vec3, k: &Intrinsics) -> [f32; 2] {
    let d = -v.z;
    [k.cx + k.fx * v.x / d, k.cy - k.fy * v.y / d]
}

/// The edges of a convex screen polygon, for the x-extent of each row it covers. Each edge's
/// endpoints are put in a canonical order, so two triangles sharing an edge compute bit-identical
/// crossings and no pixel between them is lost.
struct Edges {
    /// (y_top, y_bottom, x at y_top, dx/dy)
    e: [[f32; 4]; 4],
    n: usize,
}

impl Edges {
    fn new(poly: &[[f32; 2]]) -> Self {
        let mut e = [[0f32; 4]; 4];
        let mut n = 0;
        for k in 0..poly.len() {
            let (mut p, mut q) = (poly[k], poly[(k + 1) % poly.len()]);
            if (p[1], p[0]) > (q[1], q[0]) {
                std::mem::swap(&mut p, &mut q);
            }
            if p[1] < q[1] {
                e[n] = [p[1], q[1], p[0], (q[0] - p[0]) / (q[1] - p[1])];
                n += 1;
            }
        }
        Self { e, n }
    }

    #[inline]
    fn span(&self, py: f32) -> Option<(f32, f32)> {
        let (mut xl, mut xr) = (f32::MAX, f32::MIN);
        for &[y0, y1, x0, slope] in &self.e[..self.n] {
            if py >= y0 && py <= y1 {
                let x = x0 + (py - y0) * slope;
                xl = xl.min(x);
                xr = xr.max(x);
            }
        }
        (xl <= xr).then_some((xl, xr))
    }
}

/// Attribute planes of one triangle (see the module comment).
fn setup(
    mesh: &RenderMesh,
    ti: usize,
    p: [DVec3; 3],
    n: DVec3,
    plane_d: f64,
    k: &Intrinsics,
) -> TriSetup {
    let (fx, fy) = (k.fx as f64, k.fy as f64);
    // Ray through centred pixel coords (x, y): r = (x/fx, -y/fy, -1); on the plane d = plane_d / (n.r).
    let ray_plane = |g: DVec3| [g.x / fx, -g.y / fy, -g.z];
    let inv = ray_plane(n / plane_d);
    let [ia, ib, ic] = mesh.indices[ti];
    let uv = [
        mesh.uvs[ia as usize],
        mesh.uvs[ib as usize],
        mesh.uvs[ic as usize],
    ];
    let (e1, e2) = (p[1] - p[0], p[2] - p[0]);
    let nn = n.length_squared();
    // u(X) = g . X + g0 on the plane: g is built from the dual basis of (e1, e2) within the plane.
    let attr = |c: usize| {
        let (a0, a1, a2) = (uv[0][c] as f64, uv[1][c] as f64, uv[2][c] as f64);
        let g = (e2.cross(n) * (a1 - a0) + n.cross(e1) * (a2 - a0)) / nn;
        let g0 = a0 - g.dot(p[0]);
        // u/d = g . r + g0 / d
        let gr = ray_plane(g);
        [
            gr[0] + g0 * inv[0],
            gr[1] + g0 * inv[1],
            gr[2] + g0 * inv[2],
        ]
        .map(|v| v as f32)
    };
    TriSetup {
        inv_depth: inv.map(|v| v as f32),
        u_over_d: attr(0),
        v_over_d: attr(1),
        tint: mesh.tint[ti],
        texture: mesh.texture,
    }
}
