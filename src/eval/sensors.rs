//! Sensor noise and denoising applied to what an agent sees (the paper's Table IV):
//! `--noise none | rgb=SIGMA | redwood | rgb=SIGMA,redwood` and `--denoise gaussian | bilateral`.
//! The simulator renders clean frames; this corrupts a copy per environment with that episode's
//! own noise stream, so results do not depend on how episodes are batched.

use anyhow::{bail, Context, Result};
use sim::noise::sensor::{bilateral_rgb, gaussian_blur_rgb, rgb_gaussian, RedwoodModel};
use sim::rng::Rng;
use std::path::Path;
use std::str::FromStr;

/// The shipped Redwood table (habitat-sim's measured data, `assets/noise/README.md`).
pub const REDWOOD_TABLE: &str = "assets/noise/redwood-depth-dist-model.npy";

/// Which noise corrupts the observations.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct NoiseSpec {
    /// Gaussian RGB noise, standard deviation in [0, 1] intensity units.
    pub rgb_sigma: Option<f32>,
    /// Redwood depth noise (multiplier 1, as habitat's default).
    pub redwood: bool,
}

impl FromStr for NoiseSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let mut spec = NoiseSpec::default();
        if s == "none" {
            return Ok(spec);
        }
        for part in s.split(',') {
            if part == "redwood" {
                spec.redwood = true;
            } else if let Some(v) = part.strip_prefix("rgb=") {
                let sigma: f32 = v.parse().map_err(|e| format!("'{part}': {e}"))?;
                if !(sigma.is_finite() && sigma > 0.0 && sigma <= 1.0) {
                    return Err(format!("'{part}': sigma must be in (0, 1]"));
                }
                spec.rgb_sigma = Some(sigma);
            } else {
                return Err(format!(
                    "'{part}': expected none, rgb=SIGMA, redwood or rgb=SIGMA,redwood"
                ));
            }
        }
        Ok(spec)
    }
}

impl std::fmt::Display for NoiseSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match (self.rgb_sigma, self.redwood) {
            (None, false) => write!(f, "none"),
            (Some(s), false) => write!(f, "rgb={s}"),
            (None, true) => write!(f, "redwood"),
            (Some(s), true) => write!(f, "rgb={s},redwood"),
        }
    }
}

/// The RGB denoiser run after the noise (Table IV).
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Denoise {
    /// Gaussian blur, sigma 1 px.
    Gaussian,
    /// Bilateral filter, spatial sigma 2 px, colour sigma 0.1.
    Bilateral,
}

/// Gaussian blur sigma (pixels) and bilateral sigmas (pixels, [0, 1] colour units).
const GAUSSIAN_SIGMA_PX: f32 = 1.0;
const BILATERAL_SPACE_PX: f32 = 2.0;
const BILATERAL_COLOR: f32 = 0.1;

/// Noise and denoising ready to apply.
pub struct Sensors {
    pub spec: NoiseSpec,
    pub denoise: Option<Denoise>,
    redwood: Option<RedwoodModel>,
}

impl Sensors {
    /// Loads the Redwood table when the spec asks for it.
    pub fn new(spec: NoiseSpec, denoise: Option<Denoise>) -> Result<Self> {
        let redwood = if spec.redwood {
            let path =
                crate::paths::existing(Path::new(REDWOOD_TABLE), "the Redwood depth-noise table")?;
            Some(RedwoodModel::load(&path).with_context(|| "loading the Redwood depth noise")?)
        } else {
            None
        };
        if denoise.is_some() && spec.rgb_sigma.is_none() {
            bail!("--denoise filters noisy RGB: give --noise rgb=SIGMA with it");
        }
        Ok(Self {
            spec,
            denoise,
            redwood,
        })
    }

    /// Corrupts (and denoises) one frame in place, drawing from `rng`.
    pub fn apply(&self, rgb: &mut [u8], depth_m: &mut [f32], w: usize, h: usize, rng: &mut Rng) {
        self.apply_to(Some(rgb), depth_m, w, h, rng)
    }

    /// As [`apply`](Self::apply); `rgb` None for a reader of depth alone, whose RGB noise and
    /// denoising would change nothing it sees (the depth noise then draws from `rng` first).
    pub fn apply_to(
        &self,
        rgb: Option<&mut [u8]>,
        depth_m: &mut [f32],
        w: usize,
        h: usize,
        rng: &mut Rng,
    ) {
        if let Some(rgb) = rgb {
            if let Some(sigma) = self.spec.rgb_sigma {
                rgb_gaussian(rgb, sigma, rng);
            }
            match self.denoise {
                Some(Denoise::Gaussian) => {
                    rgb.copy_from_slice(&gaussian_blur_rgb(rgb, w, h, GAUSSIAN_SIGMA_PX))
                }
                Some(Denoise::Bilateral) => rgb.copy_from_slice(&bilateral_rgb(
                    rgb,
                    w,
                    h,
                    BILATERAL_SPACE_PX,
                    BILATERAL_COLOR,
                )),
                None => {}
            }
        }
        if let Some(model) = &self.redwood {
            depth_m.copy_from_slice(&model.apply(depth_m, w, h, 1.0, rng));
        }
    }

    /// Whether `apply` changes anything.
    pub fn is_clean(&self) -> bool {
        self.spec == NoiseSpec::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_specs_parse_and_print_back() {
        for s in ["none", "rgb=0.05", "redwood", "rgb=0.01,redwood"] {
            assert_eq!(s.parse::<NoiseSpec>().unwrap().to_string(), s);
        }
        let both: NoiseSpec = "redwood,rgb=0.03".parse().unwrap();
        assert_eq!((both.rgb_sigma, both.redwood), (Some(0.03), true));
        for bad in ["gaussian", "rgb=", "rgb=-1", "rgb=nan", "redwood,kinect"] {
            assert!(bad.parse::<NoiseSpec>().is_err(), "{bad}");
        }
    }

    #[test]
    fn redwood_noise_on_a_wall_at_two_metres_keeps_the_table_statistics() {
        let s = Sensors::new("redwood".parse().unwrap(), None).unwrap();
        let (w, h) = (96, 72);
        let (mut rgb, mut depth) = (vec![128u8; w * h * 3], vec![2.0f32; w * h]);
        s.apply(&mut rgb, &mut depth, w, h, &mut Rng::new(1));
        assert!(
            rgb.iter().all(|&v| v == 128),
            "depth noise leaves RGB alone"
        );
        let valid: Vec<f32> = depth.iter().copied().filter(|&d| d > 0.0).collect();
        assert!(valid.len() > w * h / 2, "{} valid", valid.len());
        let mean = valid.iter().sum::<f32>() / valid.len() as f32;
        let mae = valid.iter().map(|d| (d - 2.0).abs()).sum::<f32>() / valid.len() as f32;
        // The real table: nearly unbiased at 2 m, errors of a disparity step or more.
        assert!((mean - 2.0).abs() < 0.04, "mean {mean}");
        assert!(mae > 1e-3 && mae < 0.1, "mae {mae}");
        assert!(depth.contains(&0.0), "the table's border gives holes");
    }

    #[test]
    fn rgb_noise_has_the_asked_spread_and_denoising_reduces_it() {
        let (w, h) = (64, 48);
        let clean = vec![128u8; w * h * 3];
        let spread = |denoise| {
            let s = Sensors::new("rgb=0.05".parse().unwrap(), denoise).unwrap();
            let (mut rgb, mut depth) = (clean.clone(), vec![1.0f32; w * h]);
            s.apply(&mut rgb, &mut depth, w, h, &mut Rng::new(2));
            let var = rgb
                .iter()
                .map(|&v| ((v as f32 - 128.0) / 255.0).powi(2))
                .sum::<f32>()
                / rgb.len() as f32;
            var.sqrt()
        };
        let raw = spread(None);
        assert!((raw - 0.05).abs() < 0.005, "std {raw}");
        assert!(spread(Some(Denoise::Gaussian)) < raw * 0.5);
        assert!(spread(Some(Denoise::Bilateral)) < raw * 0.8);
        assert!(Sensors::new(NoiseSpec::default(), Some(Denoise::Gaussian)).is_err());
    }
}
