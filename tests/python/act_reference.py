#!/usr/bin/env python3
"""A PyTorch re-implementation of forceact's ACT (policy/src/act), written from the
ACT/DETR reference code rather than from the Rust, for parity checks and benchmarks.

It loads a forceact checkpoint folder (``config.toml`` + ``model.safetensors``, as
``policy::checkpoint::save`` writes them) *strictly*: every parameter name of the Rust
VarStore must exist here with the same shape, and nothing else. Inference: z = 0 (the
prior mean), eval mode, no dropout, no gradients. Training (``train-serve``, for the
training-speed benchmark): as policy::train's step, z from the CVAE posterior
(ACT's encoder over [CLS, qpos, action chunk], padded steps masked), dropout as DETR
places it, L1 + KL loss, AdamW with the backbone in its own learning-rate group.

Architecture (as ACT's ``detr_vae.py`` + DETR's ``transformer.py``, with forceact's
documented changes):
- ImageNet normalisation inside the model: (x - mean) / std, x in [0, 1];
- ResNet18 trunk (torchvision layout, ``backbone_width`` first-stage channels) with
  DETR's ``FrozenBatchNorm2d`` (eps 1e-5): y = x * w * rsqrt(var + eps) + (b - mean * that),
  or, with ``backbone_norm = "group"``, ``nn.GroupNorm`` (eps 1e-5, affine) with one group
  per 16 channels (at least one, lowered until it divides the channels) under the same
  names; a config.toml without ``backbone_norm`` means frozen batch norm;
  layer4 output (stride 32), then a 1x1 ``input_proj`` conv to ``hidden_dim``;
- each camera through the same backbone; feature maps and their 2-D sine positions
  (DETR ``PositionEmbeddingSine``, normalize=True, scale 2pi, temperature 1e4,
  computed per camera) concatenated along the feature map's width;
- encoder tokens [latent, qpos, (force), image tokens...], with ``additional_pos_embed``
  rows for the first 2 (3 with force) tokens;
- post-norm transformer layers; positions are added to queries and keys, never values;
  the encoder has no final norm, the decoder has DETR's final LayerNorm and ALL its
  layers are used (its output is the last layer's);
- decoder target = zeros, query positions = ``query_embed``; ``action_head`` linear.

Commands (tensors are read from / written to .safetensors files):
  predict CKPT INPUTS OUT     inputs: images (B, cams, 3, H, W), qpos (B, 14), force (B, 6);
                              writes "actions" (B, chunk, 14)
  serve CKPT INPUTS           benchmark server: reads lines from stdin; "N" runs N timed
                              calls on the inputs and answers one JSON line
                              {"ms": [...]}; "out PATH" writes the actions; "quit" exits
  train-serve CKPT BATCH      training-step benchmark server: BATCH holds images, qpos,
                              force, actions (B, chunk, 14) and is_pad (B, chunk, uint8);
                              "N" runs N timed training steps (train mode: dropout, z
                              from the CVAE posterior, L1 + KL, backward, AdamW) and
                              answers {"ms": [...]}; "check S1 S2 ..." runs one step per
                              seed in eval mode (no dropout) after torch.manual_seed(S)
                              and answers {"losses": [[total, l1], ...]} (the loss before
                              each update); "quit" exits
  names CKPT                  prints the parameter names and shapes (sorted)

Options: --threads N (torch.set_num_threads, default: leave torch's), --attn
manual|sdpa (manual: softmax(q k^T / sqrt(d)) v, the same operations as the Rust;
sdpa: torch.nn.functional.scaled_dot_product_attention), --grad-mode
inference|no_grad (torch.inference_mode, as ACT's evaluation, or torch.no_grad),
--adamw default|foreach|fused (train-serve: torch.optim.AdamW's implementation; default
is what it picks itself, the per-tensor loop on a CPU).
"""

import argparse
import json
import math
import sys
import time
import tomllib
from pathlib import Path

import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

# Defaults of policy::config::ActConfig::tiny() (the Default a partial config.toml uses;
# a missing backbone_norm is "frozen_batch", what checkpoints from before the key have).
TINY = dict(
    backbone_norm="frozen_batch",
    use_force=True,
    hidden_dim=64,
    dim_feedforward=256,
    n_heads=4,
    enc_layers=2,
    dec_layers=2,
    cvae_enc_layers=2,
    latent_dim=16,
    chunk_size=20,
    dropout=0.1,
    kl_weight=10.0,
    backbone_width=16,
    image_height=96,
    image_width=128,
    state_dim=14,
    force_dim=6,
    lr=1e-4,
    lr_backbone=1e-4,
    weight_decay=1e-4,
    batch_size=8,
)


class FrozenBatchNorm2d(nn.Module):
    """DETR's FrozenBatchNorm2d: fixed statistics and affine parameters (buffers)."""

    def __init__(self, n):
        super().__init__()
        self.register_buffer("weight", torch.ones(n))
        self.register_buffer("bias", torch.zeros(n))
        self.register_buffer("running_mean", torch.zeros(n))
        self.register_buffer("running_var", torch.ones(n))

    def forward(self, x):
        w = self.weight.reshape(1, -1, 1, 1)
        b = self.bias.reshape(1, -1, 1, 1)
        rv = self.running_var.reshape(1, -1, 1, 1)
        rm = self.running_mean.reshape(1, -1, 1, 1)
        eps = 1e-5
        scale = w * (rv + eps).rsqrt()
        bias = b - rm * scale
        return x * scale + bias


def group_count(c):
    """policy::config::group_count: Diffusion Policy's c // 16, at least 1, dividing c."""
    g = max(c // 16, 1)
    while c % g:
        g -= 1
    return g


def make_norm(c, kind):
    if kind == "frozen_batch":
        return FrozenBatchNorm2d(c)
    if kind == "group":
        return nn.GroupNorm(group_count(c), c, eps=1e-5)
    raise ValueError(f"backbone_norm {kind!r}: group or frozen_batch")


def conv3x3(cin, cout, stride=1):
    return nn.Conv2d(cin, cout, 3, stride=stride, padding=1, bias=False)


class BasicBlock(nn.Module):
    """torchvision.models.resnet.BasicBlock."""

    def __init__(self, cin, cout, stride, norm):
        super().__init__()
        self.conv1 = conv3x3(cin, cout, stride)
        self.bn1 = make_norm(cout, norm)
        self.conv2 = conv3x3(cout, cout)
        self.bn2 = make_norm(cout, norm)
        self.downsample = None
        if stride != 1 or cin != cout:
            self.downsample = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride=stride, bias=False),
                make_norm(cout, norm),
            )

    def forward(self, x):
        identity = x if self.downsample is None else self.downsample(x)
        out = torch.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return torch.relu(out + identity)


class ResNet18(nn.Module):
    """torchvision's resnet18 up to layer4 (no avgpool/fc), first stage `width` wide."""

    def __init__(self, width, norm="frozen_batch"):
        super().__init__()
        self.conv1 = nn.Conv2d(3, width, 7, stride=2, padding=3, bias=False)
        self.bn1 = make_norm(width, norm)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        cin = width
        for i, mult in enumerate((1, 2, 4, 8)):
            cout = width * mult
            stride = 1 if i == 0 else 2
            self.add_module(
                f"layer{i + 1}",
                nn.Sequential(BasicBlock(cin, cout, stride, norm), BasicBlock(cout, cout, 1, norm)),
            )
            cin = cout
        self.out_channels = cin

    def forward(self, x):
        x = self.maxpool(torch.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def position_embedding_sine(dim, h, w, device):
    """DETR PositionEmbeddingSine(num_pos_feats=dim/2, temperature=1e4, normalize=True,
    scale=2pi) of an unmasked (1, h, w) feature map: (1, dim, h, w)."""
    npf = dim // 2
    scale = 2 * math.pi
    not_mask = torch.ones(1, h, w, device=device)
    y_embed = not_mask.cumsum(1, dtype=torch.float32)
    x_embed = not_mask.cumsum(2, dtype=torch.float32)
    eps = 1e-6
    y_embed = y_embed / (y_embed[:, -1:, :] + eps) * scale
    x_embed = x_embed / (x_embed[:, :, -1:] + eps) * scale
    dim_t = torch.arange(npf, dtype=torch.float32, device=device)
    dim_t = 10000 ** (2 * (dim_t // 2) / npf)
    pos_x = x_embed[:, :, :, None] / dim_t
    pos_y = y_embed[:, :, :, None] / dim_t
    pos_x = torch.stack((pos_x[:, :, :, 0::2].sin(), pos_x[:, :, :, 1::2].cos()), dim=4).flatten(3)
    pos_y = torch.stack((pos_y[:, :, :, 0::2].sin(), pos_y[:, :, :, 1::2].cos()), dim=4).flatten(3)
    return torch.cat((pos_y, pos_x), dim=3).permute(0, 3, 1, 2)


class Attention(nn.Module):
    """Multi-head attention with separate q/k/v/out projections (batch-first)."""

    def __init__(self, dim, heads, attn="manual", dropout=0.0):
        super().__init__()
        self.dropout = dropout
        self.q = nn.Linear(dim, dim)
        self.k = nn.Linear(dim, dim)
        self.v = nn.Linear(dim, dim)
        self.out = nn.Linear(dim, dim)
        self.heads = heads
        self.attn = attn

    def forward(self, q, k, v, key_pad=None):
        """key_pad: (B, Lk) bool, True = ignore that key (training's CVAE encoder)."""
        b, lq, d = q.shape
        lk = k.shape[1]
        h, hd = self.heads, d // self.heads
        q = self.q(q).view(b, lq, h, hd).transpose(1, 2)
        k = self.k(k).view(b, lk, h, hd).transpose(1, 2)
        v = self.v(v).view(b, lk, h, hd).transpose(1, 2)
        p = self.dropout if self.training else 0.0
        if self.attn == "sdpa":
            mask = None if key_pad is None else ~key_pad.view(b, 1, 1, lk)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=p)
        else:
            att = q @ k.transpose(-2, -1) / math.sqrt(hd)
            if key_pad is not None:
                att = att.masked_fill(key_pad.view(b, 1, 1, lk), float("-inf"))
            att = F.dropout(torch.softmax(att, dim=-1), p, self.training)
            y = att @ v
        return self.out(y.transpose(1, 2).reshape(b, lq, d))


class EncoderLayer(nn.Module):
    """DETR TransformerEncoderLayer.forward_post."""

    def __init__(self, dim, heads, ff, attn, dropout=0.0):
        super().__init__()
        self.self_attn = Attention(dim, heads, attn, dropout)
        self.linear1 = nn.Linear(dim, ff)
        self.linear2 = nn.Linear(ff, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        # DETR's dropout, dropout1, dropout2 (identities in eval mode).
        self.drop = nn.Dropout(dropout)
        self.drop1 = nn.Dropout(dropout)
        self.drop2 = nn.Dropout(dropout)

    def forward(self, src, pos, key_pad=None):
        q = k = src + pos
        src = self.norm1(src + self.drop1(self.self_attn(q, k, src, key_pad)))
        src2 = self.linear2(self.drop(torch.relu(self.linear1(src))))
        src = self.norm2(src + self.drop2(src2))
        return src


class DecoderLayer(nn.Module):
    """DETR TransformerDecoderLayer.forward_post."""

    def __init__(self, dim, heads, ff, attn, dropout=0.0):
        super().__init__()
        self.self_attn = Attention(dim, heads, attn, dropout)
        self.cross_attn = Attention(dim, heads, attn, dropout)
        self.linear1 = nn.Linear(dim, ff)
        self.linear2 = nn.Linear(ff, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.norm3 = nn.LayerNorm(dim)
        self.drop = nn.Dropout(dropout)
        self.drop1 = nn.Dropout(dropout)
        self.drop2 = nn.Dropout(dropout)
        self.drop3 = nn.Dropout(dropout)

    def forward(self, tgt, memory, pos, query_pos):
        q = k = tgt + query_pos
        tgt = self.norm1(tgt + self.drop1(self.self_attn(q, k, tgt)))
        tgt = self.norm2(tgt + self.drop2(self.cross_attn(tgt + query_pos, memory + pos, memory)))
        tgt2 = self.linear2(self.drop(torch.relu(self.linear1(tgt))))
        tgt = self.norm3(tgt + self.drop3(tgt2))
        return tgt


class Encoder(nn.Module):
    def __init__(self, n, dim, heads, ff, attn, dropout=0.0):
        super().__init__()
        self.layers = nn.ModuleList(EncoderLayer(dim, heads, ff, attn, dropout) for _ in range(n))

    def forward(self, src, pos, key_pad=None):
        for layer in self.layers:
            src = layer(src, pos, key_pad)
        return src


class Decoder(nn.Module):
    def __init__(self, n, dim, heads, ff, attn, dropout=0.0):
        super().__init__()
        self.layers = nn.ModuleList(DecoderLayer(dim, heads, ff, attn, dropout) for _ in range(n))
        self.norm = nn.LayerNorm(dim)

    def forward(self, tgt, memory, pos, query_pos):
        for layer in self.layers:
            tgt = layer(tgt, memory, pos, query_pos)
        return self.norm(tgt)


class Act(nn.Module):
    def __init__(self, cfg, attn="manual"):
        super().__init__()
        self.cfg = cfg
        d = cfg["hidden_dim"]
        heads, ff = cfg["n_heads"], cfg["dim_feedforward"]
        sd, fd, ld = cfg["state_dim"], cfg["force_dim"], cfg["latent_dim"]
        self.backbone = ResNet18(cfg["backbone_width"], cfg["backbone_norm"])
        self.input_proj = nn.Conv2d(self.backbone.out_channels, d, 1)
        self.input_proj_robot_state = nn.Linear(sd, d)
        self.use_force = bool(cfg["use_force"])
        if self.use_force:
            self.input_proj_force = nn.Linear(fd, d)
        self.latent_out_proj = nn.Linear(ld, d)
        self.additional_pos_embed = nn.Parameter(torch.zeros(3 if self.use_force else 2, d))
        self.query_embed = nn.Parameter(torch.zeros(cfg["chunk_size"], d))
        p = cfg["dropout"]
        self.encoder = Encoder(cfg["enc_layers"], d, heads, ff, attn, p)
        self.decoder = Decoder(cfg["dec_layers"], d, heads, ff, attn, p)
        self.action_head = nn.Linear(d, sd)
        # CVAE encoder: loaded (strictly); unused at inference (z = 0), used by training.
        self.cls_embed = nn.Parameter(torch.zeros(1, 1, d))
        self.encoder_joint_proj = nn.Linear(sd, d)
        self.encoder_action_proj = nn.Linear(sd, d)
        self.latent_proj = nn.Linear(d, 2 * ld)
        self.cvae_encoder = Encoder(cfg["cvae_enc_layers"], d, heads, ff, attn, p)
        self.register_buffer("img_mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("img_std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def posterior(self, qpos, actions, is_pad):
        """ACT's CVAE encoder: [CLS, qpos, actions...] with the sinusoid table, padded
        actions masked out of the keys; (mu, logvar) from the CLS output."""
        b, k = actions.shape[:2]
        d, ld = self.cfg["hidden_dim"], self.cfg["latent_dim"]
        cls = self.cls_embed.expand(b, 1, d)
        q = self.encoder_joint_proj(qpos).unsqueeze(1)
        a = self.encoder_action_proj(actions)
        x = torch.cat([cls, q, a], dim=1)
        pos = sinusoid_table(k + 2, d).to(x.device)
        pad = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=x.device), is_pad], dim=1)
        out = self.cvae_encoder(x, pos, pad)
        stats = self.latent_proj(out[:, 0])
        return stats[:, :ld], stats[:, ld:]

    def forward(self, images, qpos, force, actions=None, is_pad=None):
        """Normalised actions (B, chunk, state_dim); with actions and is_pad (training)
        z is sampled from the CVAE posterior and (actions, mu, logvar) returned."""
        b = qpos.shape[0]
        d = self.cfg["hidden_dim"]
        mu = logvar = None
        if actions is not None:
            mu, logvar = self.posterior(qpos, actions, is_pad)
            z = mu + (logvar * 0.5).exp() * torch.randn_like(mu)
        else:
            z = torch.zeros(b, self.cfg["latent_dim"], device=qpos.device)
        feats, poss = [], []
        for c in range(images.shape[1]):
            x = (images[:, c] - self.img_mean) / self.img_std
            f = self.input_proj(self.backbone(x))
            feats.append(f)
            poss.append(position_embedding_sine(d, f.shape[2], f.shape[3], f.device))
        src = torch.cat(feats, dim=3).flatten(2).permute(0, 2, 1)  # (B, N, D)
        pos = torch.cat(poss, dim=3).flatten(2).permute(0, 2, 1)  # (1, N, D)
        extra = [self.latent_out_proj(z), self.input_proj_robot_state(qpos)]
        if self.use_force:
            extra.append(self.input_proj_force(force))
        src = torch.cat([torch.stack(extra, dim=1), src], dim=1)
        pos = torch.cat([self.additional_pos_embed.unsqueeze(0), pos], dim=1)
        memory = self.encoder(src, pos)
        query_pos = self.query_embed.unsqueeze(0)
        tgt = torch.zeros(b, self.cfg["chunk_size"], d, device=qpos.device)
        hs = self.decoder(tgt, memory, pos, query_pos)
        if actions is not None:
            return self.action_head(hs), mu, logvar
        return self.action_head(hs)


def sinusoid_table(n, dim):
    """ACT's get_sinusoid_encoding_table(n, dim): (1, n, dim), computed in float64."""
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    j = torch.arange(dim, dtype=torch.float64)[None, :]
    angle = pos / torch.pow(10000.0, 2 * torch.div(j, 2, rounding_mode="floor") / dim)
    table = torch.where(j.long() % 2 == 0, angle.sin(), angle.cos())
    return table.float().unsqueeze(0)


def act_loss(pred, mu, logvar, actions, is_pad, kl_weight):
    """ACT's loss: L1 with padded steps zeroed (mean over all elements) + kl_weight x
    KL(posterior || N(0, I)) summed over latent dims, averaged over the batch."""
    keep = (~is_pad).unsqueeze(-1).float()
    l1 = ((pred - actions).abs() * keep).mean()
    kl = ((logvar.exp() + mu * mu - logvar - 1) * 0.5).sum(1).mean()
    return l1 + kl * kl_weight, l1


def make_optimizer(model, cfg, impl="default"):
    """ACT's AdamW (betas 0.9/0.999, eps 1e-8, the config's weight decay on every
    trainable tensor), the backbone in its own group with lr_backbone."""
    backbone = [p for n, p in model.named_parameters() if n.startswith("backbone.")]
    rest = [p for n, p in model.named_parameters() if not n.startswith("backbone.")]
    kw = {"foreach": True} if impl == "foreach" else {"fused": True} if impl == "fused" else {}
    return torch.optim.AdamW(
        [{"params": rest, "lr": cfg["lr"]}, {"params": backbone, "lr": cfg["lr_backbone"]}],
        lr=cfg["lr"],
        betas=(0.9, 0.999),
        eps=1e-8,
        weight_decay=cfg["weight_decay"],
        **kw,
    )


def train_serve(a):
    """The training-step server (see the module doc, train-serve)."""
    model = load_checkpoint(a.ckpt, a.attn)
    cfg = model.cfg
    t = load_file(a.inputs)
    images, qpos, force = t["images"].float(), t["qpos"].float(), t["force"].float()
    actions, is_pad = t["actions"].float(), t["is_pad"].bool()
    opt = make_optimizer(model, cfg, a.adamw)

    def step(train=True):
        model.train(train)
        pred, mu, logvar = model(images, qpos, force, actions, is_pad)
        loss, l1 = act_loss(pred, mu, logvar, actions, is_pad, cfg["kl_weight"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        return loss.item(), l1.item()

    print(json.dumps({"ready": True, "threads": torch.get_num_threads(), "torch": torch.__version__}), flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd:
            continue
        if cmd[0] == "quit":
            break
        if cmd[0] == "check":
            # Deterministic steps (dropout off; the posterior sample drawn after
            # torch.manual_seed(seed), its only random draw) for the parity check.
            losses = []
            for seed in cmd[1:]:
                torch.manual_seed(int(seed))
                losses.append(step(train=False))
            print(json.dumps({"losses": losses}), flush=True)
            continue
        ms = []
        for _ in range(int(cmd[0])):
            t0 = time.perf_counter()
            step()
            ms.append((time.perf_counter() - t0) * 1e3)
        print(json.dumps({"ms": ms}), flush=True)
    return 0


def load_checkpoint(folder, attn="manual"):
    folder = Path(folder)
    cfg = dict(TINY)
    with open(folder / "config.toml", "rb") as f:
        cfg.update(tomllib.load(f))
    model = Act(cfg, attn)
    state = load_file(str(folder / "model.safetensors"))
    model.load_state_dict(state, strict=True)
    model.eval()
    return model


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=["predict", "serve", "train-serve", "names"])
    ap.add_argument("ckpt")
    ap.add_argument("inputs", nargs="?")
    ap.add_argument("out", nargs="?")
    ap.add_argument("--threads", type=int)
    ap.add_argument("--attn", choices=["manual", "sdpa"], default="manual")
    ap.add_argument("--grad-mode", choices=["inference", "no_grad"], default="inference")
    ap.add_argument("--adamw", choices=["default", "foreach", "fused"], default="default")
    a = ap.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.command == "train-serve":
        return train_serve(a)
    model = load_checkpoint(a.ckpt, a.attn)
    if a.command == "names":
        for k, v in sorted(model.state_dict().items()):
            print(k, tuple(v.shape))
        return 0
    t = load_file(a.inputs)
    images, qpos = t["images"].float(), t["qpos"].float()
    force = t["force"].float()
    grad_ctx = torch.inference_mode if a.grad_mode == "inference" else torch.no_grad

    def run():
        with grad_ctx():
            return model(images, qpos, force)

    if a.command == "predict":
        save_file({"actions": run().contiguous()}, a.out)
        return 0
    # serve
    print(json.dumps({"ready": True, "threads": torch.get_num_threads(), "torch": torch.__version__}), flush=True)
    for line in sys.stdin:
        cmd = line.split()
        if not cmd:
            continue
        if cmd[0] == "quit":
            break
        if cmd[0] == "out":
            save_file({"actions": run().contiguous()}, cmd[1])
            print(json.dumps({"ok": True}), flush=True)
            continue
        ms = []
        for _ in range(int(cmd[0])):
            t0 = time.perf_counter()
            run()
            ms.append((time.perf_counter() - t0) * 1e3)
        print(json.dumps({"ms": ms}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
