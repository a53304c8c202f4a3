//! Denoisers for noisy RGB observations (the paper's Table IV): a separable Gaussian blur and an
//! edge-preserving bilateral filter. Images are interleaved u8 RGB, row-major, top row first.
//! And the hole filler of depth images (`fill_depth_holes`): a depth camera reports "no reading"
//! as 0 (the Redwood model's invalid border, its far range), which a consumer must not read as
//! an obstacle at 0 m.

use rayon::prelude::*;

/// Normalised 1-D Gaussian taps for offsets -r..=r, r = ceil(`reach` * sigma).
fn gaussian_taps(sigma: f32, reach: f32) -> Vec<f32> {
    let r = (reach * sigma).ceil().max(1.0) as i32;
    let taps: Vec<f32> = (-r..=r)
        .map(|k| (-(k * k) as f32 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f32 = taps.iter().sum();
    taps.into_iter().map(|t| t / sum).collect()
}

fn to_u8(v: f32) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

/// Gaussian blur with standard deviation `sigma` pixels (kernel reach 3 sigma); the border is
/// replicated so a constant image stays constant. `sigma <= 0` returns the image unchanged.
pub fn gaussian_blur_rgb(rgb: &[u8], w: usize, h: usize, sigma: f32) -> Vec<u8> {
    assert_eq!(rgb.len(), w * h * 3, "rgb buffer must be w*h*3");
    if sigma <= 0.0 || w == 0 || h == 0 {
        return rgb.to_vec();
    }
    let taps = gaussian_taps(sigma, 3.0);
    let r = (taps.len() / 2) as isize;
    // Horizontal pass kept in f32 so rounding happens once, after the vertical pass.
    let mut tmp = vec![0f32; rgb.len()];
    tmp.par_chunks_mut(w * 3).enumerate().for_each(|(y, row)| {
        let src = &rgb[y * w * 3..(y + 1) * w * 3];
        for x in 0..w {
            for c in 0..3 {
                let mut acc = 0.0;
                for (k, t) in taps.iter().enumerate() {
                    let xs = (x as isize + k as isize - r).clamp(0, w as isize - 1) as usize;
                    acc += t * src[xs * 3 + c] as f32;
                }
                row[x * 3 + c] = acc;
            }
        }
    });
    let mut out = vec![0u8; rgb.len()];
    out.par_chunks_mut(w * 3).enumerate().for_each(|(y, row)| {
        for (i, o) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (k, t) in taps.iter().enumerate() {
                let ys = (y as isize + k as isize - r).clamp(0, h as isize - 1) as usize;
                acc += t * tmp[ys * w * 3 + i];
            }
            *o = to_u8(acc);
        }
    });
    out
}

/// Bilateral filter: each pixel becomes the average of its neighbours within 2 `sigma_space`
/// pixels, weighted by a spatial Gaussian (`sigma_space`, pixels) times a Gaussian of the RGB
/// distance (`sigma_color`, in [0, 1] intensity units, i.e. OpenCV's sigmaColor / 255), so pixels
/// across an edge barely contribute. Non-positive sigmas return the image unchanged.
pub fn bilateral_rgb(
    rgb: &[u8],
    w: usize,
    h: usize,
    sigma_space: f32,
    sigma_color: f32,
) -> Vec<u8> {
    assert_eq!(rgb.len(), w * h * 3, "rgb buffer must be w*h*3");
    if sigma_space <= 0.0 || sigma_color <= 0.0 || w == 0 || h == 0 {
        return rgb.to_vec();
    }
    let r = (2.0 * sigma_space).ceil().max(1.0) as isize;
    let side = (2 * r + 1) as usize;
    let mut spatial = Vec::with_capacity(side * side);
    for dy in -r..=r {
        for dx in -r..=r {
            spatial.push((-((dx * dx + dy * dy) as f32) / (2.0 * sigma_space * sigma_space)).exp());
        }
    }
    // exp(-|dc|^2 / 2 s^2) factorises over channels, so a 256-entry table per |difference| suffices.
    let s255 = sigma_color * 255.0;
    let range: Vec<f32> = (0..256)
        .map(|d| (-((d * d) as f32) / (2.0 * s255 * s255)).exp())
        .collect();
    let mut out = vec![0u8; rgb.len()];
    out.par_chunks_mut(w * 3).enumerate().for_each(|(y, row)| {
        for x in 0..w {
            let centre = &rgb[(y * w + x) * 3..(y * w + x) * 3 + 3];
            let (mut acc, mut wsum) = ([0f32; 3], 0f32);
            for dy in -r..=r {
                let ys = y as isize + dy;
                if ys < 0 || ys >= h as isize {
                    continue;
                }
                for dx in -r..=r {
                    let xs = x as isize + dx;
                    if xs < 0 || xs >= w as isize {
                        continue;
                    }
                    let p = &rgb[(ys as usize * w + xs as usize) * 3..][..3];
                    let mut wt = spatial[((dy + r) as usize) * side + (dx + r) as usize];
                    for c in 0..3 {
                        wt *= range[(p[c] as i32 - centre[c] as i32).unsigned_abs() as usize];
                    }
                    for c in 0..3 {
                        acc[c] += wt * p[c] as f32;
                    }
                    wsum += wt;
                }
            }
            // wsum >= 1: the centre pixel always contributes with weight 1
            for c in 0..3 {
                row[x * 3 + c] = to_u8(acc[c] / wsum);
            }
        }
    });
    out
}

/// Whether a depth reading (metres) is a reading: finite and positive (0 = no reading).
fn is_reading(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

/// Fills the holes of a row-major `w` x `h` depth image (metres; 0, negative or non-finite =
/// no reading) in place: each hole takes the nearest reading on its row (the left one on a
/// tie); a row without any reading copies the nearest row that has one (the upper on a tie).
/// An image without readings is left as it is; one without holes is unchanged.
pub fn fill_depth_holes(depth_m: &mut [f32], w: usize, h: usize) {
    assert_eq!(depth_m.len(), w * h, "depth buffer must be w*h");
    let mut has_reading = vec![false; h];
    // Distance to and value of the nearest reading on the left, sweeping right (one buffer
    // for every row; a row without holes, as every rendered row, is skipped).
    let mut left: Vec<Option<(usize, f32)>> = vec![None; w];
    for (j, row) in depth_m.chunks_mut(w.max(1)).enumerate().take(h) {
        if row.iter().all(|&d| is_reading(d)) {
            has_reading[j] = !row.is_empty();
            continue;
        }
        let mut last = None;
        for (i, &d) in row.iter().enumerate() {
            if is_reading(d) {
                last = Some((i, d));
            }
            left[i] = last;
        }
        has_reading[j] = last.is_some();
        if last.is_none() {
            continue;
        }
        let mut right = None;
        for i in (0..w).rev() {
            if is_reading(row[i]) {
                right = Some((i, row[i]));
                continue;
            }
            row[i] = match (left[i], right) {
                (Some((l, dl)), Some((r, dr))) => {
                    if i - l <= r - i {
                        dl
                    } else {
                        dr
                    }
                }
                (Some((_, d)), None) | (None, Some((_, d))) => d,
                (None, None) => unreachable!("the row has a reading"),
            };
        }
    }
    if has_reading.iter().all(|&r| r) || !has_reading.iter().any(|&r| r) {
        return;
    }
    for j in 0..h {
        if has_reading[j] {
            continue;
        }
        let up = (0..j).rev().find(|&k| has_reading[k]);
        let down = (j + 1..h).find(|&k| has_reading[k]);
        let src = match (up, down) {
            (Some(u), Some(d)) => {
                if j - u <= d - j {
                    u
                } else {
                    d
                }
            }
            (Some(k), None) | (None, Some(k)) => k,
            (None, None) => unreachable!("some row has a reading"),
        };
        depth_m.copy_within(src * w..(src + 1) * w, j * w);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::noise::sensor::rgb_gaussian;
    use crate::rng::Rng;

    fn variance(xs: &[u8]) -> f64 {
        let n = xs.len() as f64;
        let mean = xs.iter().map(|&v| v as f64).sum::<f64>() / n;
        xs.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n
    }

    /// A 40 x 30 image: left half dark, right half bright (a vertical step edge at x = 20).
    fn step_image() -> (Vec<u8>, usize, usize) {
        let (w, h) = (40, 30);
        let img = (0..w * h)
            .flat_map(|k| if k % w < 20 { [50u8; 3] } else { [200u8; 3] })
            .collect();
        (img, w, h)
    }

    #[test]
    fn constant_images_pass_both_filters_unchanged() {
        let (w, h) = (17, 11);
        let img: Vec<u8> = (0..w * h).flat_map(|_| [90u8, 140, 230]).collect();
        assert_eq!(gaussian_blur_rgb(&img, w, h, 1.7), img);
        assert_eq!(bilateral_rgb(&img, w, h, 2.0, 0.1), img);
        assert_eq!(gaussian_blur_rgb(&img, w, h, 0.0), img);
    }

    #[test]
    fn gaussian_blur_cuts_the_noise_variance() {
        let (w, h) = (64, 48);
        let mut img = vec![128u8; w * h * 3];
        rgb_gaussian(&mut img, 0.05, &mut Rng::new(3));
        let before = variance(&img);
        let after = variance(&gaussian_blur_rgb(&img, w, h, 1.5));
        // White noise through a 2-D Gaussian of sigma s keeps 1 / (4 pi s^2) ~ 3.5% of its variance.
        assert!(after < before / 10.0, "variance {before} -> {after}");
    }

    #[test]
    fn bilateral_keeps_a_step_edge_sharper_than_the_gaussian_blur() {
        let (clean, w, h) = step_image();
        let mut noisy = clean.clone();
        rgb_gaussian(&mut noisy, 0.02, &mut Rng::new(4));
        let blur = gaussian_blur_rgb(&noisy, w, h, 2.0);
        let bil = bilateral_rgb(&noisy, w, h, 2.0, 0.1);
        // Mean absolute error against the clean step within 3 px of the edge.
        let edge_err = |img: &[u8]| {
            let (mut sum, mut n) = (0.0, 0);
            for y in 0..h {
                for x in 17..23 {
                    for c in 0..3 {
                        let k = (y * w + x) * 3 + c;
                        sum += (img[k] as f64 - clean[k] as f64).abs();
                        n += 1;
                    }
                }
            }
            sum / n as f64
        };
        let (e_blur, e_bil, e_noisy) = (edge_err(&blur), edge_err(&bil), edge_err(&noisy));
        assert!(
            e_bil < e_blur / 5.0,
            "bilateral {e_bil} vs gaussian {e_blur}"
        );
        assert!(
            e_bil < e_noisy,
            "bilateral {e_bil} still denoises (noisy {e_noisy})"
        );
    }

    #[test]
    fn depth_holes_take_the_nearest_reading_and_whole_images_are_unchanged() {
        let (w, h) = (5, 4);
        let clean: Vec<f32> = (0..w * h).map(|k| 1.0 + k as f32 * 0.1).collect();
        let mut same = clean.clone();
        fill_depth_holes(&mut same, w, h);
        assert_eq!(same, clean, "no holes: unchanged");

        let nan = f32::NAN;
        #[rustfmt::skip]
        let mut d = vec![
            0.0, 2.0, 0.0, 0.0, 3.0, // nearest on the row; a tie takes the left
            0.0, 0.0, 0.0, 0.0, 0.0, // no reading: copies the upper row (a tie)
            nan, -1.0, 4.0, f32::INFINITY, 0.0, // every kind of hole
            0.0, 0.0, 0.0, 0.0, 5.0,
        ];
        fill_depth_holes(&mut d, w, h);
        #[rustfmt::skip]
        let want = vec![
            2.0, 2.0, 2.0, 3.0, 3.0,
            2.0, 2.0, 2.0, 3.0, 3.0,
            4.0, 4.0, 4.0, 4.0, 4.0,
            5.0, 5.0, 5.0, 5.0, 5.0,
        ];
        assert_eq!(d, want);

        let mut empty = vec![0.0f32; w * h];
        fill_depth_holes(&mut empty, w, h);
        assert!(empty.iter().all(|&v| v == 0.0), "nothing to fill from");
    }
}
