//! Coarse-to-fine refinement over cue pyramids, and the multi-hypothesis driver that also starts
//! from the action space's nominal motions and keeps whichever pose has the lower robust cost.

use super::lm::refine_pose;
use super::residual::Pair;
use super::RefineConfig;
use crate::vo::cues::CUE_CHANNELS;
use sim::render::Intrinsics;

/// The 2x2 mean of a cue image (CUE_CHANNELS, H, W); depth averages only its valid readings.
pub fn half_cues(c: &[f32], w: usize, h: usize) -> (Vec<f32>, usize, usize) {
    let (w2, h2) = (w / 2, h / 2);
    let mut out = vec![0f32; CUE_CHANNELS * w2 * h2];
    for ch in 0..CUE_CHANNELS {
        let src = &c[ch * w * h..][..w * h];
        let dst = &mut out[ch * w2 * h2..][..w2 * h2];
        for y in 0..h2 {
            for x in 0..w2 {
                let q = [
                    src[2 * y * w + 2 * x],
                    src[2 * y * w + 2 * x + 1],
                    src[(2 * y + 1) * w + 2 * x],
                    src[(2 * y + 1) * w + 2 * x + 1],
                ];
                dst[y * w2 + x] = if ch == 3 {
                    let valid: Vec<f32> = q.iter().copied().filter(|&d| d > 0.0).collect();
                    if valid.is_empty() {
                        0.0
                    } else {
                        valid.iter().sum::<f32>() / valid.len() as f32
                    }
                } else {
                    0.25 * (q[0] + q[1] + q[2] + q[3])
                };
            }
        }
    }
    (out, w2, h2)
}

/// Cue pyramids of a pair, finest first: `levels` levels at most; a level under 16 px on a side
/// is not halved further (64x64 frames, 3 levels: 64, 32, 16).
type Pyramid = Vec<(Vec<f32>, Vec<f32>, usize, usize)>;

fn pyramid(a: &[f32], b: &[f32], w: usize, h: usize, levels: usize) -> Pyramid {
    let mut pyr = vec![(a.to_vec(), b.to_vec(), w, h)];
    for _ in 1..levels.max(1) {
        let (pa, pb, pw, ph) = pyr.last().unwrap();
        if *pw < 16 || *ph < 16 {
            break;
        }
        let (na, nw, nh) = half_cues(pa, *pw, *ph);
        let (nb, _, _) = half_cues(pb, *pw, *ph);
        pyr.push((na, nb, nw, nh));
    }
    pyr
}

/// Refines `m` through the levels of `pyr` from index `from` down to the finest.
fn refine_down(
    pyr: &Pyramid,
    from: usize,
    hfov_deg: f32,
    m: [f32; 3],
    cfg: &RefineConfig,
) -> [f32; 3] {
    let mut m = m;
    for (pa, pb, pw, ph) in pyr[..=from].iter().rev() {
        let intr = Intrinsics::from_hfov(*pw, *ph, hfov_deg);
        m = refine_pose(pa, pb, *pw, *ph, intr, m, cfg);
    }
    m
}

/// The robust costs of poses `m` and `cand` on the pixels both keep valid, when those are at
/// least a quarter of the image (None: too few to compare).
#[allow(clippy::too_many_arguments)]
fn shared_costs(
    a: &[f32],
    b: &[f32],
    w: usize,
    h: usize,
    hfov_deg: f32,
    m: [f32; 3],
    cand: [f32; 3],
    cfg: &RefineConfig,
) -> Option<(f64, f64)> {
    let pair = Pair {
        a,
        b,
        w,
        h,
        intr: Intrinsics::from_hfov(w, h, hfov_deg),
    };
    let (at_m, at_cand, shared) = pair.compare(m, cand, cfg);
    (4 * shared >= w * h).then_some((at_m, at_cand))
}

/// Whether `cand` has a lower robust cost than `best` on the pixels both keep valid (at least
/// a quarter of the image), at pyramid level `level`.
fn beats(
    pyr: &Pyramid,
    level: usize,
    hfov_deg: f32,
    best: [f32; 3],
    cand: [f32; 3],
    cfg: &RefineConfig,
) -> bool {
    let (pa, pb, pw, ph) = &pyr[level];
    shared_costs(pa, pb, *pw, *ph, hfov_deg, best, cand, cfg).is_some_and(|(now, then)| then < now)
}

/// Coarse to fine: `levels` pyramid levels (1 = full resolution only), refining at the coarsest
/// first, where a wrong start of several pixels is still inside the basin.
#[allow(clippy::too_many_arguments)]
pub fn refine_pose_pyramid(
    a: &[f32],
    b: &[f32],
    w: usize,
    h: usize,
    hfov_deg: f32,
    init: [f32; 3],
    cfg: &RefineConfig,
    levels: usize,
) -> [f32; 3] {
    let pyr = pyramid(a, b, w, h, levels);
    refine_down(&pyr, pyr.len() - 1, hfov_deg, init, cfg)
}

/// Start poses that cover what one action can do when the network's estimate is off by more
/// than the basin (a turn read the wrong way, a forward step read as none): standing, the
/// forward step, and turns of 1 and 2 nominal steps either way. From the action space, not data.
pub fn action_space_starts(forward_step_m: f32, turn_step_rad: f32) -> Vec<[f32; 3]> {
    let mut v = vec![[0.0, 0.0, 0.0], [0.0, -forward_step_m, 0.0]];
    for k in [1.0f32, 2.0] {
        v.push([0.0, 0.0, k * turn_step_rad]);
        v.push([0.0, 0.0, -k * turn_step_rad]);
    }
    v
}

/// Multi-hypothesis refinement: the network's estimate `init` refined coarse to fine as in
/// [`refine_pose_pyramid`], and every pose of `starts` refined at the coarsest level; the best
/// coarse hypothesis, when it beats the network's there, is refined down too, and of the two
/// final poses the one with the lower robust cost at full resolution wins. Every decision is on
/// the robust photometric cost alone (no labels).
#[allow(clippy::too_many_arguments)]
pub fn refine_pose_multistart(
    a: &[f32],
    b: &[f32],
    w: usize,
    h: usize,
    hfov_deg: f32,
    init: [f32; 3],
    starts: &[[f32; 3]],
    cfg: &RefineConfig,
    levels: usize,
) -> [f32; 3] {
    let pyr = pyramid(a, b, w, h, levels);
    let top = pyr.len() - 1;
    let (pa, pb, pw, ph) = &pyr[top];
    let intr = Intrinsics::from_hfov(*pw, *ph, hfov_deg);
    let coarse = |m: [f32; 3]| refine_pose(pa, pb, *pw, *ph, intr, m, cfg);
    let net_coarse = coarse(init);
    let mut best: Option<[f32; 3]> = None;
    for &s in starts {
        let c = coarse(s);
        let incumbent = best.unwrap_or(net_coarse);
        if beats(&pyr, top, hfov_deg, incumbent, c, cfg) {
            best = Some(c);
        }
    }
    let from_net = if top == 0 {
        net_coarse
    } else {
        refine_down(&pyr, top - 1, hfov_deg, net_coarse, cfg)
    };
    let Some(alt) = best else {
        return from_net;
    };
    let from_alt = if top == 0 {
        alt
    } else {
        refine_down(&pyr, top - 1, hfov_deg, alt, cfg)
    };
    if beats(&pyr, 0, hfov_deg, from_net, from_alt, cfg) {
        from_alt
    } else {
        from_net
    }
}

/// Whether standing still with `m`'s yaw, `[0, 0, m[2]]`, explains the pair at full resolution
/// about as well as `m`: its robust cost is at most `1 + margin` times `m`'s on the pixels both
/// keep valid (at least a quarter of the image). The zero-motion test of a step whose refined
/// translation is within the noise of none (an agent pressed against a wall).
#[allow(clippy::too_many_arguments)]
pub fn standing_explains(
    a: &[f32],
    b: &[f32],
    w: usize,
    h: usize,
    hfov_deg: f32,
    m: [f32; 3],
    cfg: &RefineConfig,
    margin: f64,
) -> bool {
    shared_costs(a, b, w, h, hfov_deg, m, [0.0, 0.0, m[2]], cfg)
        .is_some_and(|(moved, standing)| standing <= moved * (1.0 + margin))
}
