//! The visual cues of the reprojection loss (paper eq. 4): RGB, depth and vertical edges (RGB
//! correlated with the x-derivative of a Gaussian, theta = pi/2, sigma = 1). They are computed from
//! sensor data, outside autograd: the network's pose is what the loss differentiates.

use serde::{Deserialize, Serialize};

/// Channels of a frame's cue image: RGB in [0, 1], depth in metres, then the three edge maps.
pub const CUE_CHANNELS: usize = 7;
pub const RGB: std::ops::Range<usize> = 0..3;
pub const DEPTH: std::ops::Range<usize> = 3..4;
pub const EDGE: std::ops::Range<usize> = 4..7;

/// Which cues an input or a loss uses (the paper's ablation axis).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum CueSet {
    #[serde(rename = "rgb")]
    Rgb,
    #[serde(rename = "rgbd")]
    Rgbd,
    #[serde(rename = "rgbd+e")]
    RgbdEdge,
}

impl CueSet {
    pub fn depth(self) -> bool {
        self != CueSet::Rgb
    }
    pub fn edge(self) -> bool {
        self == CueSet::RgbdEdge
    }
    /// Channels of one frame in this set, in cue-image order.
    pub fn channels(self) -> usize {
        match self {
            CueSet::Rgb => 3,
            CueSet::Rgbd => 4,
            CueSet::RgbdEdge => 7,
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            CueSet::Rgb => "rgb",
            CueSet::Rgbd => "rgbd",
            CueSet::RgbdEdge => "rgbd+e",
        }
    }
}

/// The separable derivative-of-Gaussian kernel: `dx[r + q]` (x-derivative taps, normalised so a
/// ramp of slope 1 gives exactly 1) and `g[r + q]` (the smoothing taps across, summing to 1).
pub fn edge_kernel(sigma: f32) -> (Vec<f32>, Vec<f32>) {
    let r = (3.0 * sigma).ceil().max(1.0) as i32;
    let gauss: Vec<f32> = (-r..=r)
        .map(|q| (-(q * q) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let gsum: f32 = gauss.iter().sum();
    let g: Vec<f32> = gauss.iter().map(|v| v / gsum).collect();
    let raw: Vec<f32> = (-r..=r).zip(&gauss).map(|(q, v)| q as f32 * v).collect();
    let norm: f32 = (-r..=r).zip(&raw).map(|(q, v)| q as f32 * v).sum();
    (raw.iter().map(|v| v / norm).collect(), g)
}

/// Vertical-edge maps of a planar image `img` (C, H, W): the derivative along x of the
/// Gaussian-smoothed image, replicating the border. Returns (C, H, W).
pub fn vertical_edges(img: &[f32], c: usize, h: usize, w: usize, sigma: f32) -> Vec<f32> {
    let (dx, g) = edge_kernel(sigma);
    let r = (dx.len() / 2) as isize;
    let mut tmp = vec![0f32; h * w];
    let mut out = vec![0f32; c * h * w];
    for ch in 0..c {
        let plane = &img[ch * h * w..][..h * w];
        // Smooth along y.
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for (k, gk) in g.iter().enumerate() {
                    let yy = (y as isize + k as isize - r).clamp(0, h as isize - 1) as usize;
                    acc += gk * plane[yy * w + x];
                }
                tmp[y * w + x] = acc;
            }
        }
        // Differentiate along x.
        let o = &mut out[ch * h * w..][..h * w];
        for y in 0..h {
            let row = &tmp[y * w..][..w];
            for x in 0..w {
                let mut acc = 0.0;
                for (k, dk) in dx.iter().enumerate() {
                    let xx = (x as isize + k as isize - r).clamp(0, w as isize - 1) as usize;
                    acc += dk * row[xx];
                }
                o[y * w + x] = acc;
            }
        }
    }
    out
}

/// The 7-channel cue image (CUE_CHANNELS, H, W) of one RGB-D frame: `rgb` interleaved u8 (H, W, 3),
/// `depth_m` (H, W) in metres.
pub fn frame_cues(rgb: &[u8], depth_m: &[f32], h: usize, w: usize, sigma: f32) -> Vec<f32> {
    let n = h * w;
    let mut out = vec![0f32; CUE_CHANNELS * n];
    for p in 0..n {
        for ch in 0..3 {
            out[ch * n + p] = rgb[3 * p + ch] as f32 / 255.0;
        }
        out[3 * n + p] = depth_m[p];
    }
    let edges = vertical_edges(&out[..3 * n], 3, h, w, sigma);
    out[4 * n..].copy_from_slice(&edges);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramp_gives_its_slope_and_flat_gives_zero() {
        let (h, w) = (9, 13);
        let img: Vec<f32> = (0..h * w).map(|p| 0.3 + 0.05 * (p % w) as f32).collect();
        let e = vertical_edges(&img, 1, h, w, 1.0);
        for y in 0..h {
            for x in 3..w - 3 {
                assert!((e[y * w + x] - 0.05).abs() < 1e-6, "{}", e[y * w + x]);
            }
        }
        // A horizontal edge (varying along y only) is not a vertical edge.
        let img: Vec<f32> = (0..h * w).map(|p| (p / w) as f32 * 0.1).collect();
        assert!(vertical_edges(&img, 1, h, w, 1.0)
            .iter()
            .all(|v| v.abs() < 1e-6));
    }

    /// On sin(k x) the filter approximates the derivative of the Gaussian-smoothed signal,
    /// k cos(k x) exp(-k^2 sigma^2 / 2), up to the truncation and normalisation of the kernel.
    #[test]
    fn matches_the_analytic_derivative_of_a_sinusoid() {
        let (h, w, k, sigma) = (5usize, 64usize, 0.3f32, 1.0f32);
        let img: Vec<f32> = (0..h * w).map(|p| ((p % w) as f32 * k).sin()).collect();
        let e = vertical_edges(&img, 1, h, w, sigma);
        // The ramp normalisation makes the gain exactly 1 as k -> 0; at k = 0.3 the discrete
        // kernel's gain is within 0.5% of the continuous one.
        let gain = (-k * k * sigma * sigma / 2.0).exp();
        for x in 4..w - 4 {
            let want = k * (x as f32 * k).cos() * gain;
            assert!(
                (e[2 * w + x] - want).abs() < 0.005 * k,
                "x {x}: {} vs {want}",
                e[2 * w + x]
            );
        }
    }

    #[test]
    fn cue_image_layout() {
        let (h, w) = (2, 3);
        let rgb: Vec<u8> = (0..h * w * 3).map(|i| (i * 10) as u8).collect();
        let depth: Vec<f32> = (0..h * w).map(|i| 1.0 + i as f32).collect();
        let c = frame_cues(&rgb, &depth, h, w, 1.0);
        assert_eq!(c.len(), CUE_CHANNELS * h * w);
        assert_eq!(c[w + 1], rgb[3 * (w + 1)] as f32 / 255.0);
        assert_eq!(c[h * w + 2], rgb[3 * 2 + 1] as f32 / 255.0);
        assert_eq!(c[3 * h * w + 4], 5.0);
    }
}
