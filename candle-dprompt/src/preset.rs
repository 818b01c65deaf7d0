//! The presets: the two official models (NYUv2, KITTI DC) and the small test architecture,
//! with everything that follows from choosing one: the network, its test-time preprocessing,
//! the training crop and augmentation, the depth range of loss and metrics, the usual 16-bit
//! depth PNG scale of its sensors and the weights file name. The CLI, the API and the
//! benchmarks all take this one type.

use std::fmt;
use std::str::FromStr;

use crate::api::input::{Fit, InputSpec};
use crate::config::DepthPromptConfig;
use crate::tuning::{AugmentConfig, Crop, ResizeBase};

/// A model preset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Preset {
    /// NYU Depth v2 (indoor, 10 m range; propagate then re-impose).
    Nyu,
    /// KITTI depth completion (outdoor LiDAR, 80 m; re-impose then propagate).
    Kitti,
    /// [`DepthPromptConfig::tiny`] (a small Swin, narrow prompt branch, k = 3; indoor order
    /// and 10 m range) at [`TINY_WORKING_SIZE`]: for tests and the demo, with weights trained
    /// here or procedural ones, never the official checkpoints.
    Tiny,
}

/// The network input (height, width) of [`Preset::Tiny`], at test time and in training: what
/// the committed tiny weights were trained on and what `dprompt demo` renders.
pub const TINY_WORKING_SIZE: (usize, usize) = (64, 96);

impl Preset {
    /// Every preset, in the order the CLI lists them.
    pub const ALL: [Preset; 3] = [Preset::Nyu, Preset::Kitti, Preset::Tiny];

    /// The name on the command line, in reports and in file metadata.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Nyu => "nyu",
            Preset::Kitti => "kitti",
            Preset::Tiny => "tiny",
        }
    }

    /// One line for `--help`.
    pub fn description(self) -> &'static str {
        match self {
            Preset::Nyu => "indoor, the official NYUv2 model: 228x304 input, 10 m, depth PNGs in mm",
            Preset::Kitti => {
                "outdoor LiDAR, the official KITTI DC model: 352x1216 input, 80 m, depth PNGs in 1/256 m"
            }
            Preset::Tiny => {
                "the small test architecture (the committed demo weights): 64x96 input, 10 m, depth PNGs in mm"
            }
        }
    }

    /// Whether official checkpoints exist for it.
    pub fn is_official(self) -> bool {
        !matches!(self, Preset::Tiny)
    }

    /// The model's configuration.
    pub fn config(self) -> DepthPromptConfig {
        match self {
            Preset::Nyu => DepthPromptConfig::nyu(),
            Preset::Kitti => DepthPromptConfig::kitti(),
            Preset::Tiny => DepthPromptConfig::tiny(),
        }
    }

    /// The preprocessing of its test protocol.
    pub fn input_spec(self) -> InputSpec {
        match self {
            Preset::Nyu => InputSpec::nyu(),
            Preset::Kitti => InputSpec::kitti(),
            Preset::Tiny => InputSpec {
                working_size: TINY_WORKING_SIZE,
                fit: Fit::Letterbox,
                ..InputSpec::nyu()
            },
        }
    }

    /// The training crop (height, width): the reference's for nyu and kitti.
    pub fn train_size(self) -> (usize, usize) {
        match self {
            Preset::Nyu => (228, 304),
            Preset::Kitti => (240, 1216),
            Preset::Tiny => TINY_WORKING_SIZE,
        }
    }

    /// The upper depth bound (m) of the loss and of the metrics, as the reference's training
    /// and test scripts set `max_depth`.
    pub fn max_depth(self) -> f64 {
        match self {
            Preset::Nyu | Preset::Tiny => 10.0,
            Preset::Kitti => 80.0,
        }
    }

    /// The farthest sparse point taken as a measurement, metres: twice the preset's depth
    /// range (NYU and tiny 20 m, KITTI 160 m, beyond a Velodyne HDL-64's 120 m). Farther
    /// points are sensor errors or bad units; `dprompt infer` drops them and says how many.
    pub fn max_sparse_depth(self) -> f32 {
        match self {
            Preset::Nyu | Preset::Tiny => 20.0,
            Preset::Kitti => 160.0,
        }
    }

    /// The usual 16-bit depth PNG scale (units per metre) of the preset's sensors.
    pub fn depth_scale(self) -> f32 {
        match self {
            Preset::Nyu | Preset::Tiny => 1000.0,
            Preset::Kitti => 256.0,
        }
    }

    /// The training augmentation for frames cropped to `size` (height, width): the
    /// reference's own at its training crops, with the crop moved to `size` otherwise; tiny
    /// takes NYU's, scaled to `size` (short side `int(H * s)`, `s ~ U(1, 1.5)`, +-5 degrees,
    /// flip, colour jitter, centre crop).
    pub fn augment(self, size: (usize, usize)) -> AugmentConfig {
        match self {
            Preset::Nyu if size == (228, 304) => AugmentConfig::nyu(),
            Preset::Kitti if size == (240, 1216) => AugmentConfig::kitti(),
            Preset::Kitti => AugmentConfig {
                crop: Crop::Random {
                    height: size.0,
                    width: size.1,
                },
                ..AugmentConfig::kitti()
            },
            Preset::Tiny | Preset::Nyu => AugmentConfig {
                resize_base: ResizeBase::Fixed(size.0),
                crop: Crop::Center {
                    height: size.0,
                    width: size.1,
                },
                ..AugmentConfig::nyu()
            },
        }
    }

    /// The safetensors file name looked up in `$DPROMPT_WEIGHTS` and the cache folder (what
    /// `convert-weights` writes for `Depthprompting_depthformer_{nyu,kitti}.tar`; for the
    /// tiny preset, what `dprompt finetune` writes).
    pub fn file_name(self) -> &'static str {
        match self {
            Preset::Nyu => "depthprompting_depthformer_nyu.safetensors",
            Preset::Kitti => "depthprompting_depthformer_kitti.safetensors",
            Preset::Tiny => "depthprompting_tiny.safetensors",
        }
    }
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A name that is not a preset's.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown preset '{0}' (expected nyu, kitti or tiny)")]
pub struct UnknownPreset(pub String);

impl FromStr for Preset {
    type Err = UnknownPreset;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Preset::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| UnknownPreset(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_names_are_refused() {
        for p in Preset::ALL {
            assert_eq!(p.name().parse::<Preset>(), Ok(p));
            assert_eq!(p.to_string(), p.name());
        }
        let err = "nuscenes".parse::<Preset>().expect_err("not a preset");
        assert!(err.to_string().contains("'nuscenes'"), "{err}");
    }

    #[test]
    fn facts_agree_with_the_config_and_the_input_spec() {
        for p in Preset::ALL {
            let cfg = p.config();
            let df = cfg
                .foundation
                .depthformer
                .as_ref()
                .expect("a DepthFormer preset");
            assert_eq!(df.max_depth, p.max_depth(), "{p}");
        }
        assert_eq!(Preset::Tiny.input_spec().working_size, TINY_WORKING_SIZE);
        assert_eq!(Preset::Nyu.input_spec().working_size, (228, 304));
        // The description states the working size and the depth range it has.
        for p in Preset::ALL {
            let (h, w) = p.input_spec().working_size;
            let d = p.description();
            assert!(d.contains(&format!("{h}x{w}")), "{p}: {d}");
            assert!(d.contains(&format!("{} m", p.max_depth())), "{p}: {d}");
        }
    }
}
