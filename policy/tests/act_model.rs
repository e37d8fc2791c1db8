//! The ACT model builds in both variants, has the shapes ACT has, and learns: a few
//! AdamW steps on one fixed batch lower the loss. The backbone's group norm (the
//! presets') is trainable where frozen batch norm is not.

use policy::act::{act_loss, Act, ActInput};
use policy::config::{ActConfig, BackboneNorm};
use tch::{nn, nn::OptimizerConfig, Device, Kind, Tensor};

fn small(use_force: bool) -> ActConfig {
    ActConfig {
        use_force,
        image_height: 64,
        image_width: 64,
        chunk_size: 8,
        backbone_norm: BackboneNorm::FrozenBatch,
        ..ActConfig::tiny()
    }
}

fn batch(cfg: &ActConfig, b: i64) -> (Tensor, Tensor, Tensor, Tensor, Tensor) {
    tch::manual_seed(7);
    let opts = (Kind::Float, Device::Cpu);
    let images = Tensor::rand([b, 2, 3, cfg.image_height, cfg.image_width], opts);
    let qpos = Tensor::randn([b, 14], opts);
    let force = Tensor::randn([b, 6], opts);
    let actions = Tensor::randn([b, cfg.chunk_size, 14], opts);
    let is_pad = Tensor::zeros([b, cfg.chunk_size], (Kind::Bool, Device::Cpu));
    let _ = is_pad.narrow(1, cfg.chunk_size - 2, 2).fill_(1);
    (images, qpos, force, actions, is_pad)
}

#[test]
fn shapes_and_variants() {
    for use_force in [true, false] {
        let cfg = small(use_force);
        let vs = nn::VarStore::new(Device::Cpu);
        let act = Act::new(&vs.root(), &cfg).unwrap();
        let (images, qpos, force, actions, is_pad) = batch(&cfg, 2);
        let input = ActInput {
            images: &images,
            qpos: &qpos,
            force: use_force.then_some(&force),
        };
        let out = act.forward(&input, Some((&actions, &is_pad)), true);
        assert_eq!(out.actions.size(), vec![2, cfg.chunk_size, 14]);
        assert_eq!(out.mu.as_ref().unwrap().size(), vec![2, cfg.latent_dim]);
        let infer = tch::no_grad(|| act.forward(&input, None, false));
        assert!(infer.mu.is_none());
        // Inference is deterministic (z = 0, no dropout).
        let again = tch::no_grad(|| act.forward(&input, None, false));
        assert!(infer.actions.allclose(&again.actions, 0.0, 0.0, false));
        let names: Vec<String> = vs.variables().into_keys().collect();
        assert_eq!(
            names.iter().any(|n| n.starts_with("input_proj_force")),
            use_force
        );
        assert!(names
            .iter()
            .any(|n| n == "backbone.layer4.1.bn2.running_mean"));
        // All decoder layers exist (and are used: see the next test).
        assert!(names
            .iter()
            .any(|n| n.starts_with(&format!("decoder.layers.{}", cfg.dec_layers - 1))));
    }
}

#[test]
fn learns_a_fixed_batch_and_every_decoder_layer_gets_gradient() {
    let cfg = small(true);
    tch::manual_seed(1);
    let vs = nn::VarStore::new(Device::Cpu);
    let act = Act::new(&vs.root(), &cfg).unwrap();
    let mut opt = nn::AdamW::default().build(&vs, 1e-3).unwrap();
    let (images, qpos, force, actions, is_pad) = batch(&cfg, 4);
    let input = ActInput {
        images: &images,
        qpos: &qpos,
        force: Some(&force),
    };
    let mut first = None;
    let mut last = 0.0;
    for step in 0..30 {
        let out = act.forward(&input, Some((&actions, &is_pad)), true);
        let (loss, _, _) = act_loss(&out, &actions, &is_pad, cfg.kl_weight);
        opt.zero_grad();
        loss.backward();
        if step == 0 {
            let vars = vs.variables();
            let last_layer = format!("decoder.layers.{}.linear2.weight", cfg.dec_layers - 1);
            let g = vars[&last_layer].grad();
            assert!(
                g.defined() && g.abs().sum(Kind::Float).double_value(&[]) > 0.0,
                "last decoder layer gets no gradient"
            );
            // Frozen batch norm: no gradient, not trainable.
            assert!(!vars["backbone.bn1.running_var"].requires_grad());
        }
        opt.step();
        last = loss.double_value(&[]);
        first.get_or_insert(last);
    }
    let first = first.unwrap();
    assert!(last < 0.5 * first, "loss {first} -> {last}");
}

#[test]
fn loss_ignores_padded_steps() {
    let cfg = small(false);
    let (_, _, _, actions, is_pad) = batch(&cfg, 2);
    let pred = actions.copy();
    // Wreck only the padded steps: the L1 term must not change.
    let _ = pred.narrow(1, cfg.chunk_size - 2, 2).fill_(100.0);
    let out = policy::act::ActOutput {
        actions: pred,
        mu: None,
        logvar: None,
    };
    let (_, l1, kl) = act_loss(&out, &actions, &is_pad, 10.0);
    assert_eq!(l1.double_value(&[]), 0.0);
    assert_eq!(kl.double_value(&[]), 0.0);
}

#[test]
fn the_group_norm_backbone_is_trained() {
    let cfg = ActConfig {
        backbone_norm: BackboneNorm::Group,
        ..small(true)
    };
    tch::manual_seed(1);
    let vs = nn::VarStore::new(Device::Cpu);
    let act = Act::new(&vs.root(), &cfg).unwrap();
    let names: Vec<String> = vs.variables().into_keys().collect();
    assert!(!names.iter().any(|n| n.contains("running")));
    let (images, qpos, force, actions, is_pad) = batch(&cfg, 2);
    let input = ActInput {
        images: &images,
        qpos: &qpos,
        force: Some(&force),
    };
    let out = act.forward(&input, Some((&actions, &is_pad)), true);
    act_loss(&out, &actions, &is_pad, cfg.kl_weight)
        .0
        .backward();
    let vars = vs.variables();
    for n in ["backbone.bn1.weight", "backbone.layer4.1.bn2.bias"] {
        let g = vars[n].grad();
        assert!(
            vars[n].requires_grad()
                && g.defined()
                && g.abs().sum(Kind::Float).double_value(&[]) > 0.0,
            "{n} is not trained"
        );
    }
}
