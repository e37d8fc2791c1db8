//! ACT hyper-parameters, with the paper's preset and a `tiny` one for CPUs, as TOML.

use serde::{Deserialize, Serialize};

pub use crate::stats::ActionFrame;

/// Normalisation after each convolution of the ResNet18 backbone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BackboneNorm {
    /// GroupNorm (eps 1e-5, trainable affine) with [`group_count`] groups, as Diffusion
    /// Policy and LeRobot put in backbones trained from scratch.
    Group,
    /// DETR's `FrozenBatchNorm2d`: fixed statistics and affine parameters, as ACT uses
    /// with ImageNet weights (the identity until pretrained statistics are loaded).
    FrozenBatch,
}

impl BackboneNorm {
    /// What a config without `backbone_norm` means (see [`ActConfig::backbone_norm`]).
    pub fn legacy() -> Self {
        BackboneNorm::FrozenBatch
    }
}

/// Groups of the group norm over `channels`: one per 16 channels (Diffusion Policy's
/// `num_features // 16`), at least one, lowered until it divides `channels`.
pub fn group_count(channels: i64) -> i64 {
    let mut g = (channels / 16).max(1);
    while channels % g != 0 {
        g -= 1;
    }
    g
}

/// Everything that shapes an ACT model and its training.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ActConfig {
    /// Feed the 6-axis wrench as its own encoder token (the force policy); `false` is
    /// the paper's no-force baseline, which drops that token.
    pub use_force: bool,
    pub hidden_dim: i64,
    pub dim_feedforward: i64,
    pub n_heads: i64,
    pub enc_layers: i64,
    /// All of them are used (original ACT only ever used its first decoder layer).
    pub dec_layers: i64,
    pub cvae_enc_layers: i64,
    pub latent_dim: i64,
    pub chunk_size: i64,
    /// What the chunk's rows are: `absolute` joint goals (ACT, the paper) or `relative`
    /// to the joints the chunk is predicted from. Recorded in the checkpoint's
    /// statistics, which the runner reads. A config without the key means absolute.
    #[serde(default)]
    pub action_frame: ActionFrame,
    pub dropout: f64,
    pub kl_weight: f64,
    /// ResNet18 channel width of the first stage (64 is torchvision's; the tiny preset
    /// narrows every stage by the same factor to train on a CPU).
    pub backbone_width: i64,
    /// The backbone's normalisation layers. The presets use group norm (a backbone
    /// trained from scratch needs one: frozen batch norm without ImageNet statistics is
    /// the identity); `policy train --pretrained` switches to frozen batch norm. A
    /// config without the key (checkpoints written before it existed) means frozen
    /// batch norm, which those checkpoints were trained with.
    #[serde(default = "BackboneNorm::legacy")]
    pub backbone_norm: BackboneNorm,
    /// Images are resized to this (height, width) before the model sees them.
    pub image_height: i64,
    pub image_width: i64,
    /// Training-time random shift of every image by up to this many pixels (each side
    /// padded by edge replication, then a random crop back to size; DrQ's and
    /// Diffusion Policy's crop augmentation). One shift per sample, the same for every
    /// camera, so the stereo disparity stays. 0 (the default, and what a config
    /// without the key means) trains on the images as they are; never used at
    /// inference.
    #[serde(default)]
    pub image_shift: i64,
    /// Training-time scaling of each sample's wrench by a factor drawn log-uniformly
    /// from this [min, max] (the raw wrench, so zero stays zero): tissues of other
    /// stiffness. [1, 1] (the default, and what a config without the key means) trains
    /// on the forces as recorded; never used at inference. Left out of a written config
    /// when [1, 1], so checkpoints from before the option compare equal under
    /// `scripts/experiment --resume`.
    #[serde(default = "unit_range", skip_serializing_if = "is_unit_range")]
    pub force_scale: [f64; 2],
    pub state_dim: i64,
    pub force_dim: i64,
    pub lr: f64,
    pub lr_backbone: f64,
    pub weight_decay: f64,
    pub batch_size: i64,
    /// Per-camera image normalisation, in camera order (left, right), for a policy
    /// trained elsewhere: a LeRobot checkpoint normalises each camera by its dataset's
    /// statistics. `None` (the default, and what a config without the key means; left
    /// out of a written config) is ImageNet's for every camera, as ACT.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_norm: Option<Vec<ImageNorm>>,
}

/// One camera's normalisation: `(pixel - mean) / std` per RGB channel, pixels in [0, 1].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageNorm {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl ImageNorm {
    /// ImageNet's statistics, which ACT applies to every camera.
    pub const IMAGENET: ImageNorm = ImageNorm {
        mean: [0.485, 0.456, 0.406],
        std: [0.229, 0.224, 0.225],
    };
}

impl ActConfig {
    /// The paper's and original ACT's settings (4/7 layers, hidden 512, ff 3200, 8 heads,
    /// chunk 100, lr 1e-5, batch 8, KL weight 10), at 480×640 stereo.
    pub fn paper() -> Self {
        ActConfig {
            use_force: true,
            hidden_dim: 512,
            dim_feedforward: 3200,
            n_heads: 8,
            enc_layers: 4,
            dec_layers: 7,
            cvae_enc_layers: 4,
            latent_dim: 32,
            chunk_size: 100,
            action_frame: ActionFrame::Absolute,
            dropout: 0.1,
            kl_weight: 10.0,
            backbone_width: 64,
            backbone_norm: BackboneNorm::Group,
            image_height: 480,
            image_width: 640,
            image_shift: 0,
            force_scale: unit_range(),
            state_dim: 14,
            force_dim: 6,
            lr: 1e-5,
            lr_backbone: 1e-5,
            weight_decay: 1e-4,
            batch_size: 8,
            image_norm: None,
        }
    }

    /// Small enough to train on a 2-core CPU in minutes, same structure.
    pub fn tiny() -> Self {
        ActConfig {
            hidden_dim: 64,
            dim_feedforward: 256,
            n_heads: 4,
            enc_layers: 2,
            dec_layers: 2,
            cvae_enc_layers: 2,
            latent_dim: 16,
            // The paper's chunk: a 3.3 s chunk spans the expert's unobservable pauses
            // (0.2-0.8 s), where chunk 20 stalled at them on rung 2 of the ladder (0/10
            // lifted vs 5/5 at 100; docs/experiment/ladder.md).
            chunk_size: 100,
            backbone_width: 16,
            image_height: 96,
            image_width: 128,
            // Rung 5 of the ladder with 60 demonstrations: held-out z = 0 L1 0.044
            // against 0.065 without, grasps 7/10 against 4/10 (docs/experiment/ladder.md).
            image_shift: 4,
            // Each sample's wrench up to 3x (a stiffer tissue, never a softer one): on
            // the 120-demonstration study 94 % / 90 % (seen / unseen) against 86 % / 58 %
            // unscaled and 72 % / 64 % with [0.5, 3] (docs/experiment/README.md).
            force_scale: [1.0, 3.0],
            lr: 1e-4,
            lr_backbone: 1e-4,
            batch_size: 8,
            ..Self::paper()
        }
    }

    /// The no-force baseline of this config: no wrench token, and so nothing for
    /// `force_scale` to scale (left at [1, 1], out of the written config).
    pub fn without_force(self) -> Self {
        ActConfig {
            use_force: false,
            force_scale: unit_range(),
            ..self
        }
    }

    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "paper" => Some(Self::paper()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Checks the combinations a model cannot be built from.
    pub fn validate(&self) -> Result<(), String> {
        let pos = |v: i64, n: &str| {
            if v > 0 {
                Ok(())
            } else {
                Err(format!("{n} must be > 0, is {v}"))
            }
        };
        pos(self.hidden_dim, "hidden_dim")?;
        pos(self.n_heads, "n_heads")?;
        pos(self.chunk_size, "chunk_size")?;
        pos(self.enc_layers, "enc_layers")?;
        pos(self.dec_layers, "dec_layers")?;
        pos(self.cvae_enc_layers, "cvae_enc_layers")?;
        pos(self.latent_dim, "latent_dim")?;
        pos(self.backbone_width, "backbone_width")?;
        if self.hidden_dim % self.n_heads != 0 {
            return Err(format!(
                "hidden_dim {} is not a multiple of n_heads {}",
                self.hidden_dim, self.n_heads
            ));
        }
        if self.hidden_dim % 2 != 0 {
            return Err("hidden_dim must be even (2-D sine position embedding)".into());
        }
        if self.image_shift < 0 || self.image_shift * 4 > self.image_height.min(self.image_width) {
            return Err(format!(
                "image_shift must be 0..={} pixels (a quarter of the smaller image side), is {}",
                self.image_height.min(self.image_width) / 4,
                self.image_shift
            ));
        }
        let [lo, hi] = self.force_scale;
        if !(lo > 0.0 && lo <= hi && hi.is_finite()) {
            return Err(format!(
                "force_scale must be [min, max] with 0 < min <= max, is [{lo}, {hi}]"
            ));
        }
        if let Some(n) = &self.image_norm {
            if n.iter()
                .flat_map(|c| c.std)
                .any(|s| !(s > 0.0 && s.is_finite()))
            {
                return Err("image_norm std must be finite and > 0".into());
            }
        }
        if self.image_height < 32 || self.image_width < 32 {
            return Err("images must be at least 32×32 (the backbone's stride)".into());
        }
        Ok(())
    }
}

fn unit_range() -> [f64; 2] {
    [1.0, 1.0]
}

fn is_unit_range(r: &[f64; 2]) -> bool {
    *r == unit_range()
}

impl Default for ActConfig {
    fn default() -> Self {
        Self::tiny()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_round_trip_through_toml() {
        for c in [ActConfig::paper(), ActConfig::tiny()] {
            c.validate().unwrap();
            let text = toml::to_string(&c).unwrap();
            assert_eq!(toml::from_str::<ActConfig>(&text).unwrap(), c);
        }
        let partial: ActConfig = toml::from_str("use_force = false\nchunk_size = 10").unwrap();
        assert_eq!(partial.chunk_size, 10);
        assert!(!partial.use_force);
        assert!(toml::from_str::<ActConfig>("hiden_dim = 3").is_err());
        let bad = ActConfig {
            n_heads: 3,
            ..ActConfig::tiny()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn force_scale_is_written_only_when_set_and_checked() {
        // The unit range is left out: a checkpoint from before the option reads the same.
        assert!(!toml::to_string(&ActConfig::paper())
            .unwrap()
            .contains("force_scale"));
        // A no-force policy has no wrench to scale, whatever the preset says.
        let noforce = ActConfig::tiny().without_force();
        assert!(!noforce.use_force);
        assert!(!toml::to_string(&noforce).unwrap().contains("force_scale"));
        assert_eq!(ActConfig::tiny().force_scale, [1.0, 3.0]);
        let c = ActConfig {
            force_scale: [0.5, 3.0],
            ..ActConfig::tiny()
        };
        let text = toml::to_string(&c).unwrap();
        assert!(text.contains("force_scale = [0.5, 3.0]"), "{text}");
        assert_eq!(toml::from_str::<ActConfig>(&text).unwrap(), c);
        for bad in [[0.0, 1.0], [2.0, 1.0], [1.0, f64::INFINITY]] {
            let c = ActConfig {
                force_scale: bad,
                ..ActConfig::tiny()
            };
            assert!(c.validate().is_err(), "{bad:?}");
        }
    }

    #[test]
    fn a_config_without_backbone_norm_is_frozen_batch_norm() {
        // The presets train from scratch: group norm.
        assert_eq!(ActConfig::tiny().backbone_norm, BackboneNorm::Group);
        assert_eq!(ActConfig::paper().backbone_norm, BackboneNorm::Group);
        // A checkpoint's config.toml from before the key existed keeps its model.
        let mut old = toml::Table::try_from(ActConfig::tiny()).unwrap();
        old.remove("backbone_norm");
        let c: ActConfig = old.try_into().unwrap();
        assert_eq!(c.backbone_norm, BackboneNorm::FrozenBatch);
        let partial: ActConfig = toml::from_str("use_force = false").unwrap();
        assert_eq!(partial.backbone_norm, BackboneNorm::FrozenBatch);
        let g: ActConfig = toml::from_str("backbone_norm = \"group\"").unwrap();
        assert_eq!(g.backbone_norm, BackboneNorm::Group);
        assert!(toml::from_str::<ActConfig>("backbone_norm = \"batch\"").is_err());
        assert_eq!(
            [8, 16, 24, 32, 64, 128, 512, 50].map(group_count),
            [1, 1, 1, 2, 4, 8, 32, 2]
        );
    }
}
