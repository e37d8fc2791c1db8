//! The ACT model (Zhao et al. 2023) as the paper adapts it: shared ResNet18 features of
//! both stereo images with 2-D sine positions, encoder tokens for the latent, the 14
//! joints and — in the force policy — the 6-axis wrench, a transformer encoder and
//! decoder over learned action queries, and at training time a CVAE encoder over the
//! action chunk.

use super::backbone::ResNet18;
use super::position::{sine_2d, sinusoid_table};
use super::transformer::{Decoder, Encoder};
use crate::config::{ActConfig, ImageNorm};
use tch::{nn, nn::Module, Device, Kind, Tensor};

/// What the model predicts, plus the CVAE posterior at training time.
pub struct ActOutput {
    /// (B, chunk, state_dim), normalised.
    pub actions: Tensor,
    /// (B, latent) each; `None` at inference (z = 0, the prior mean).
    pub mu: Option<Tensor>,
    pub logvar: Option<Tensor>,
}

/// Inputs of one batch, all on the model's device.
pub struct ActInput<'a> {
    /// (B, cams, 3, H, W) floats in [0, 1].
    pub images: &'a Tensor,
    /// (B, state_dim), normalised.
    pub qpos: &'a Tensor,
    /// (B, force_dim), normalised; required iff the config uses force.
    pub force: Option<&'a Tensor>,
}

#[derive(Debug)]
pub struct Act {
    cfg: ActConfig,
    backbone: ResNet18,
    input_proj: nn::Conv2D,
    qpos_proj: nn::Linear,
    force_proj: Option<nn::Linear>,
    latent_out_proj: nn::Linear,
    additional_pos: Tensor,
    query_embed: Tensor,
    encoder: Encoder,
    decoder: Decoder,
    action_head: nn::Linear,
    // CVAE encoder
    cls_embed: Tensor,
    enc_qpos_proj: nn::Linear,
    enc_action_proj: nn::Linear,
    latent_proj: nn::Linear,
    cvae: Encoder,
    /// Per camera (mean, std), each (1, 3, 1, 1); one entry means every camera (ACT's
    /// ImageNet statistics).
    img_norm: Vec<(Tensor, Tensor)>,
}

impl Act {
    /// Builds the model under `root`; the backbone's variables are in optimiser group 1
    /// (its own learning rate), everything else in group 0.
    pub fn new(root: &nn::Path, cfg: &ActConfig) -> Result<Self, String> {
        cfg.validate()?;
        let d = cfg.hidden_dim;
        let lin = |p: nn::Path, i: i64, o: i64| nn::linear(p, i, o, Default::default());
        let backbone = ResNet18::new(
            &(root.set_group(1) / "backbone"),
            cfg.backbone_width,
            cfg.backbone_norm,
        );
        let n_extra = if cfg.use_force { 3 } else { 2 };
        let dev = root.device();
        Ok(Act {
            input_proj: nn::conv2d(
                root / "input_proj",
                backbone.out_channels(),
                d,
                1,
                Default::default(),
            ),
            backbone,
            qpos_proj: lin(root / "input_proj_robot_state", cfg.state_dim, d),
            force_proj: cfg
                .use_force
                .then(|| lin(root / "input_proj_force", cfg.force_dim, d)),
            latent_out_proj: lin(root / "latent_out_proj", cfg.latent_dim, d),
            additional_pos: root.var(
                "additional_pos_embed",
                &[n_extra, d],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            ),
            query_embed: root.var(
                "query_embed",
                &[cfg.chunk_size, d],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            ),
            encoder: Encoder::new(
                &(root / "encoder"),
                cfg.enc_layers,
                d,
                cfg.n_heads,
                cfg.dim_feedforward,
                cfg.dropout,
            ),
            decoder: Decoder::new(
                &(root / "decoder"),
                cfg.dec_layers,
                d,
                cfg.n_heads,
                cfg.dim_feedforward,
                cfg.dropout,
            ),
            action_head: lin(root / "action_head", d, cfg.state_dim),
            cls_embed: root.var(
                "cls_embed",
                &[1, 1, d],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 1.0,
                },
            ),
            enc_qpos_proj: lin(root / "encoder_joint_proj", cfg.state_dim, d),
            enc_action_proj: lin(root / "encoder_action_proj", cfg.state_dim, d),
            latent_proj: lin(root / "latent_proj", d, 2 * cfg.latent_dim),
            cvae: Encoder::new(
                &(root / "cvae_encoder"),
                cfg.cvae_enc_layers,
                d,
                cfg.n_heads,
                cfg.dim_feedforward,
                cfg.dropout,
            ),
            img_norm: cfg
                .image_norm
                .as_deref()
                .unwrap_or(std::slice::from_ref(&ImageNorm::IMAGENET))
                .iter()
                .map(|n| {
                    let t = |v: &[f32; 3]| Tensor::from_slice(v).view([1, 3, 1, 1]).to_device(dev);
                    (t(&n.mean), t(&n.std))
                })
                .collect(),
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &ActConfig {
        &self.cfg
    }

    fn device(&self) -> Device {
        self.query_embed.device()
    }

    /// Image tokens of all cameras, concatenated along the feature map's width as ACT
    /// does, with their 2-D sine positions: ((B, N, D), (1, N, D)).
    fn image_tokens(&self, images: &Tensor) -> (Tensor, Tensor) {
        let cams = images.size()[1];
        let mut feats = Vec::new();
        let mut poss = Vec::new();
        for c in 0..cams {
            // Per-camera statistics come with a checkpoint that names its cameras, and the
            // loader checks they are the runner's two.
            let (mean, std) = self
                .img_norm
                .get(c as usize)
                .unwrap_or_else(|| self.img_norm.last().expect("at least one"));
            let x = (images.select(1, c) - mean) / std;
            let f = self.input_proj.forward(&self.backbone.forward(&x));
            let (h, w) = (f.size()[2], f.size()[3]);
            poss.push(sine_2d(self.cfg.hidden_dim, h, w, self.device()));
            feats.push(f);
        }
        let src = Tensor::cat(&feats, 3).flatten(2, 3).permute([0, 2, 1]);
        let pos = Tensor::cat(&poss, 3).flatten(2, 3).permute([0, 2, 1]);
        (src, pos)
    }

    /// CVAE posterior over the (normalised) action chunk: (mu, logvar).
    fn posterior(
        &self,
        qpos: &Tensor,
        actions: &Tensor,
        is_pad: &Tensor,
        train: bool,
    ) -> (Tensor, Tensor) {
        let b = qpos.size()[0];
        let k = actions.size()[1];
        let cls = self.cls_embed.expand([b, 1, self.cfg.hidden_dim], false);
        let q = self.enc_qpos_proj.forward(qpos).unsqueeze(1);
        let a = self.enc_action_proj.forward(actions);
        let x = Tensor::cat(&[cls, q, a], 1);
        let pos = sinusoid_table(k + 2, self.cfg.hidden_dim, self.device());
        let pad = Tensor::cat(
            &[
                Tensor::zeros([b, 2], (Kind::Bool, self.device())),
                is_pad.shallow_clone(),
            ],
            1,
        );
        let out = self.cvae.forward(&x, &pos, Some(&pad), train);
        let stats = self.latent_proj.forward(&out.select(1, 0));
        let mu = stats.narrow(1, 0, self.cfg.latent_dim);
        let logvar = stats.narrow(1, self.cfg.latent_dim, self.cfg.latent_dim);
        (mu, logvar)
    }

    /// Runs the model. With `target = Some((actions, is_pad))` (training) z is sampled
    /// from the CVAE posterior; without it z = 0.
    pub fn forward(
        &self,
        input: &ActInput<'_>,
        target: Option<(&Tensor, &Tensor)>,
        train: bool,
    ) -> ActOutput {
        let b = input.qpos.size()[0];
        let (z, mu, logvar) = match target {
            Some((actions, is_pad)) => {
                let (mu, logvar) = self.posterior(input.qpos, actions, is_pad, train);
                let eps = mu.randn_like();
                let z = &mu + (&logvar * 0.5).exp() * eps;
                (z, Some(mu), Some(logvar))
            }
            None => (
                Tensor::zeros([b, self.cfg.latent_dim], (Kind::Float, self.device())),
                None,
                None,
            ),
        };
        let mut extra = vec![
            self.latent_out_proj.forward(&z),
            self.qpos_proj.forward(input.qpos),
        ];
        if let Some(fp) = &self.force_proj {
            let f = input
                .force
                .expect("the force policy needs the wrench input (ActInput::force)");
            extra.push(fp.forward(f));
        }
        let extra = Tensor::stack(&extra, 1);
        let (img, img_pos) = self.image_tokens(input.images);
        let src = Tensor::cat(&[extra, img], 1);
        let pos = Tensor::cat(&[self.additional_pos.unsqueeze(0), img_pos], 1);
        let memory = self.encoder.forward(&src, &pos, None, train);
        let query_pos = self.query_embed.unsqueeze(0);
        let tgt = Tensor::zeros(
            [b, self.cfg.chunk_size, self.cfg.hidden_dim],
            (Kind::Float, self.device()),
        );
        let hs = self.decoder.forward(&tgt, &memory, &pos, &query_pos, train);
        ActOutput {
            actions: self.action_head.forward(&hs),
            mu,
            logvar,
        }
    }
}

/// ACT's loss: L1 over the chunk with padded steps zeroed (mean over all elements, as
/// ACT), plus `kl_weight` × KL(posterior ‖ N(0, I)) summed over latent dims and
/// averaged over the batch. Returns (total, l1, kl).
pub fn act_loss(
    out: &ActOutput,
    actions: &Tensor,
    is_pad: &Tensor,
    kl_weight: f64,
) -> (Tensor, Tensor, Tensor) {
    let keep = is_pad.logical_not().unsqueeze(-1).to_kind(Kind::Float);
    let l1 = ((&out.actions - actions).abs() * keep).mean(Kind::Float);
    let kl = match (&out.mu, &out.logvar) {
        (Some(mu), Some(lv)) => {
            let k = (lv.exp() + mu * mu - lv - 1.0) * 0.5;
            k.sum_dim_intlist(1, false, Kind::Float).mean(Kind::Float)
        }
        _ => Tensor::zeros([], (Kind::Float, actions.device())),
    };
    let total = &l1 + &kl * kl_weight;
    (total, l1, kl)
}
