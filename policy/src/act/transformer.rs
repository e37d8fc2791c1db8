//! DETR's post-norm transformer, as ACT uses it, written with tch operations:
//! position embeddings are added to queries and keys (never values) in every layer.
//! Tensors are batch-first: (B, tokens, dim).

use tch::{nn, nn::Module, Kind, Tensor};

/// Multi-head attention with an optional key-padding mask (true = ignore that key).
#[derive(Debug)]
pub struct Attention {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    out: nn::Linear,
    heads: i64,
}

impl Attention {
    pub fn new(p: &nn::Path, dim: i64, heads: i64) -> Self {
        let l = |n: &str| nn::linear(p / n, dim, dim, Default::default());
        Attention {
            q: l("q"),
            k: l("k"),
            v: l("v"),
            out: l("out"),
            heads,
        }
    }

    pub fn forward(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        key_pad: Option<&Tensor>,
        dropout: f64,
        train: bool,
    ) -> Tensor {
        let (b, lq, d) = q.size3().expect("attention query is (B, L, D)");
        let lk = k.size()[1];
        let (h, hd) = (self.heads, d / self.heads);
        let split = |t: Tensor, l: i64| t.view([b, l, h, hd]).transpose(1, 2);
        let q = split(self.q.forward(q), lq);
        let k = split(self.k.forward(k), lk);
        let v = split(self.v.forward(v), lk);
        let mut att = q.matmul(&k.transpose(-2, -1)) * (1.0 / (hd as f64).sqrt());
        if let Some(m) = key_pad {
            att = att.masked_fill(&m.view([b, 1, 1, lk]), f64::NEG_INFINITY);
        }
        let att = att.softmax(-1, Kind::Float).dropout(dropout, train);
        let y = att.matmul(&v).transpose(1, 2).contiguous().view([b, lq, d]);
        self.out.forward(&y)
    }
}

#[derive(Debug)]
struct FeedForward {
    l1: nn::Linear,
    l2: nn::Linear,
}

impl FeedForward {
    fn new(p: &nn::Path, dim: i64, ff: i64) -> Self {
        FeedForward {
            l1: nn::linear(p / "linear1", dim, ff, Default::default()),
            l2: nn::linear(p / "linear2", ff, dim, Default::default()),
        }
    }

    fn forward(&self, x: &Tensor, dropout: f64, train: bool) -> Tensor {
        self.l2
            .forward(&self.l1.forward(x).relu().dropout(dropout, train))
    }
}

fn norm(p: &nn::Path, n: &str, dim: i64) -> nn::LayerNorm {
    nn::layer_norm(p / n, vec![dim], Default::default())
}

#[derive(Debug)]
struct EncoderLayer {
    attn: Attention,
    ff: FeedForward,
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
}

/// A stack of post-norm encoder layers.
#[derive(Debug)]
pub struct Encoder {
    layers: Vec<EncoderLayer>,
    dropout: f64,
}

impl Encoder {
    pub fn new(p: &nn::Path, n: i64, dim: i64, heads: i64, ff: i64, dropout: f64) -> Self {
        let layers = (0..n)
            .map(|i| {
                let lp = p / "layers" / i;
                EncoderLayer {
                    attn: Attention::new(&(&lp / "self_attn"), dim, heads),
                    ff: FeedForward::new(&lp, dim, ff),
                    norm1: norm(&lp, "norm1", dim),
                    norm2: norm(&lp, "norm2", dim),
                }
            })
            .collect();
        Encoder { layers, dropout }
    }

    pub fn forward(
        &self,
        src: &Tensor,
        pos: &Tensor,
        key_pad: Option<&Tensor>,
        train: bool,
    ) -> Tensor {
        let d = self.dropout;
        let mut x = src.shallow_clone();
        for l in &self.layers {
            let qk = &x + pos;
            let a = l.attn.forward(&qk, &qk, &x, key_pad, d, train);
            x = l.norm1.forward(&(&x + a.dropout(d, train)));
            let f = l.ff.forward(&x, d, train);
            x = l.norm2.forward(&(&x + f.dropout(d, train)));
        }
        x
    }
}

#[derive(Debug)]
struct DecoderLayer {
    self_attn: Attention,
    cross_attn: Attention,
    ff: FeedForward,
    norm1: nn::LayerNorm,
    norm2: nn::LayerNorm,
    norm3: nn::LayerNorm,
}

/// A stack of post-norm decoder layers with DETR's final layer norm. Every layer is
/// used: the output is the last layer's (original ACT returned the first's).
#[derive(Debug)]
pub struct Decoder {
    layers: Vec<DecoderLayer>,
    norm: nn::LayerNorm,
    dropout: f64,
}

impl Decoder {
    pub fn new(p: &nn::Path, n: i64, dim: i64, heads: i64, ff: i64, dropout: f64) -> Self {
        let layers = (0..n)
            .map(|i| {
                let lp = p / "layers" / i;
                DecoderLayer {
                    self_attn: Attention::new(&(&lp / "self_attn"), dim, heads),
                    cross_attn: Attention::new(&(&lp / "cross_attn"), dim, heads),
                    ff: FeedForward::new(&lp, dim, ff),
                    norm1: norm(&lp, "norm1", dim),
                    norm2: norm(&lp, "norm2", dim),
                    norm3: norm(&lp, "norm3", dim),
                }
            })
            .collect();
        Decoder {
            layers,
            norm: norm(p, "norm", dim),
            dropout,
        }
    }

    pub fn forward(
        &self,
        tgt: &Tensor,
        memory: &Tensor,
        mem_pos: &Tensor,
        query_pos: &Tensor,
        train: bool,
    ) -> Tensor {
        let d = self.dropout;
        let mem_k = memory + mem_pos;
        let mut x = tgt.shallow_clone();
        for l in &self.layers {
            let qk = &x + query_pos;
            let a = l.self_attn.forward(&qk, &qk, &x, None, d, train);
            x = l.norm1.forward(&(&x + a.dropout(d, train)));
            let a = l
                .cross_attn
                .forward(&(&x + query_pos), &mem_k, memory, None, d, train);
            x = l.norm2.forward(&(&x + a.dropout(d, train)));
            let f = l.ff.forward(&x, d, train);
            x = l.norm3.forward(&(&x + f.dropout(d, train)));
        }
        self.norm.forward(&x)
    }
}
