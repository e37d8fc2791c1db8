//! Training speed of `policy train` against the same model trained by PyTorch from
//! Python, in the same run (issue 11, item 7).
//!
//! For each model config, a random ACT (tch's initialisation) is saved as a checkpoint;
//! the Rust side trains that VarStore through `policy::train::step` (what `policy train`
//! runs per step: dropout on, z sampled from the CVAE posterior, L1 + KL, backward,
//! AdamW with the backbone's own learning-rate group, built by
//! `policy::train::optimizer`). The Python side is tests/python/act_reference.py
//! `train-serve` (an independent re-implementation that loads the checkpoint strictly,
//! with torch.optim.AdamW) on the same checkpoint and the same batch: random data of a
//! dataset's shapes (images in [0, 1], normalised-scale qpos, force and actions, a few
//! padded steps at the end of some chunks).
//!
//! Before timing, both sides run the same three steps in eval mode (no dropout; z from
//! the posterior with the noise drawn right after `manual_seed(s)`, its only random
//! draw, from the same libtorch generator) and report their losses before each update:
//! the first must agree within float tolerance (same weights, same model, same loss),
//! the next two show the optimisers agree. Then both are timed over the same number of
//! training steps in interleaved blocks (which side goes first alternates), with a
//! 50 ms pause between blocks (idle OpenMP threads of the other side stop spinning), so
//! that load from other processes falls on both alike. Each side times whole steps in
//! its own process (`Instant` around `train::step` plus reading the loss;
//! `time.perf_counter` around forward, loss, zero_grad, backward, step and
//! `loss.item()`). Ratios are Rust steps/s over Python steps/s (> 1: Rust faster), per
//! block pair; the median over blocks and its spread (min–max) are reported.
//!
//! The second figure is the data side: `policy train`'s own batch assembly
//! (`train::picks` + `dataset::make_batch`) from an ACT HDF5 dataset written here at the
//! config's image size, chunked one frame per chunk as `host build` writes it (warm page
//! cache), per step, beside the Rust step's median.
//!
//! Run: `cargo bench -p policy --bench train_step [-- OPTIONS]`
//!   --config SPEC          a model to time, repeatable (default `tiny`); SPEC is a preset
//!                          name with optional overrides, e.g.
//!                          `tiny:img=96x72,chunk=50,hidden=128,backbone=32,batch=8`
//!                          (img=WxH, chunk, hidden (ff follows as 4x unless ff= is
//!                          given), ff, heads, backbone, batch, force=0|1)
//!   --threads 1,2          intra-op threads of both sides (default 1,2)
//!   --steps N              timed steps per side (default 40), --warmup N (5)
//!   --block N              steps per interleaved block (default 5)
//!   --data-steps N         timed batch assemblies (default 30)
//!   --attn manual|sdpa     attention of the Python side (default manual: the same
//!                          operations as the Rust)
//!   --adamw default|foreach|fused   torch.optim.AdamW's implementation on the Python side
//!                          (default: what it picks itself, the per-tensor loop on a CPU)
//!   --json PATH            also write the figures as JSON

use policy::act::Act;
use policy::checkpoint::{self, TrainState};
use policy::config::ActConfig;
use policy::dataset::{make_batch, ActDataset, Batch};
use policy::stats::NormStats;
use policy::train;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};
use tch::{nn, Device, Kind, Tensor};

struct Opts {
    configs: Vec<String>,
    threads: Vec<i32>,
    steps: usize,
    warmup: usize,
    block: usize,
    data_steps: usize,
    attn: String,
    adamw: String,
    json: Option<PathBuf>,
}

fn parse_args() -> Opts {
    let mut o = Opts {
        configs: vec![],
        threads: vec![1, 2],
        steps: 40,
        warmup: 5,
        block: 5,
        data_steps: 30,
        attn: "manual".into(),
        adamw: "default".into(),
        json: None,
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = || args.next().unwrap_or_else(|| panic!("{a} needs a value"));
        match a.as_str() {
            // cargo bench passes --bench to harness = false targets
            "--bench" => {}
            "--config" => o.configs.push(val()),
            "--threads" => {
                o.threads = val()
                    .split(',')
                    .map(|t| t.parse().expect("--threads N,M"))
                    .collect()
            }
            "--steps" => o.steps = val().parse().expect("--steps N"),
            "--warmup" => o.warmup = val().parse().expect("--warmup N"),
            "--block" => o.block = val().parse::<usize>().expect("--block N").max(1),
            "--data-steps" => o.data_steps = val().parse().expect("--data-steps N"),
            "--attn" => o.attn = val(),
            "--adamw" => o.adamw = val(),
            "--json" => o.json = Some(PathBuf::from(val())),
            other => {
                panic!("unknown option {other} (see the doc of policy/benches/train_step.rs)")
            }
        }
    }
    if o.configs.is_empty() {
        o.configs.push("tiny".into());
    }
    o
}

/// `preset[:key=value,...]` (see the module doc).
fn parse_config(spec: &str) -> ActConfig {
    let (name, over) = spec.split_once(':').unwrap_or((spec, ""));
    let mut c = ActConfig::preset(name).unwrap_or_else(|| panic!("no preset {name}"));
    let mut ff = None;
    for kv in over.split(',').filter(|s| !s.is_empty()) {
        let (k, v) = kv
            .split_once('=')
            .unwrap_or_else(|| panic!("{kv}: key=value"));
        let n = || {
            v.parse::<i64>()
                .unwrap_or_else(|_| panic!("{kv}: a number"))
        };
        match k {
            "img" => {
                let (w, h) = v.split_once('x').expect("img=WxH");
                c.image_width = w.parse().expect("img=WxH");
                c.image_height = h.parse().expect("img=WxH");
            }
            "chunk" => c.chunk_size = n(),
            "hidden" => c.hidden_dim = n(),
            "ff" => ff = Some(n()),
            "heads" => c.n_heads = n(),
            "backbone" => c.backbone_width = n(),
            "batch" => c.batch_size = n(),
            "force" => c.use_force = n() != 0,
            other => panic!("{spec}: unknown key {other}"),
        }
    }
    c.dim_feedforward = ff.unwrap_or(4 * c.hidden_dim);
    c.validate().unwrap_or_else(|e| panic!("{spec}: {e}"));
    c
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The project's virtual environment: .cargo/config.toml's VIRTUAL_ENV (a worktree
/// shares the main checkout's), else `<repo>/.venv`.
fn python() -> PathBuf {
    let venv = std::env::var_os("VIRTUAL_ENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".venv"));
    let py = venv.join("bin/python");
    assert!(py.exists(), "{} missing: run scripts/setup", py.display());
    py
}

/// Nearest-rank percentile of sorted values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    let rank = ((p / 100.0) * sorted.len() as f64).ceil().max(1.0) as usize;
    sorted[rank.min(sorted.len()) - 1]
}

fn sorted(v: &[f64]) -> Vec<f64> {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s
}

fn median(v: &[f64]) -> f64 {
    percentile(&sorted(v), 50.0)
}

/// Step times (ms) → p10, p50, p90.
#[derive(Clone, Copy)]
struct Spread {
    p10: f64,
    p50: f64,
    p90: f64,
}

fn spread(ms: &[f64]) -> Spread {
    let s = sorted(ms);
    Spread {
        p10: percentile(&s, 10.0),
        p50: percentile(&s, 50.0),
        p90: percentile(&s, 90.0),
    }
}

struct PyServer {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl PyServer {
    fn start(ckpt: &Path, batch: &Path, threads: i32, o: &Opts) -> Self {
        let mut child = Command::new(python())
            .arg(repo().join("tests/python/act_reference.py"))
            .arg("train-serve")
            .arg(ckpt)
            .arg(batch)
            .args(["--threads", &threads.to_string()])
            .args(["--attn", &o.attn])
            .args(["--adamw", &o.adamw])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("start act_reference.py");
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = BufReader::new(child.stdout.take().expect("piped stdout"));
        let mut s = PyServer {
            child,
            stdin,
            stdout,
        };
        let ready = s.read();
        assert_eq!(ready["ready"], true, "act_reference.py: {ready}");
        assert_eq!(
            ready["threads"], threads,
            "act_reference.py runs another thread count: {ready}"
        );
        eprintln!(
            "    python: torch {} with {} threads",
            ready["torch"], ready["threads"]
        );
        s
    }

    fn read(&mut self) -> serde_json::Value {
        let mut line = String::new();
        self.stdout
            .read_line(&mut line)
            .expect("read act_reference.py");
        serde_json::from_str(&line)
            .unwrap_or_else(|e| panic!("act_reference.py answered {line:?}: {e}"))
    }

    fn send(&mut self, cmd: &str) -> serde_json::Value {
        writeln!(self.stdin, "{cmd}").expect("write act_reference.py");
        self.stdin.flush().expect("write act_reference.py");
        self.read()
    }

    fn time(&mut self, n: usize) -> Vec<f64> {
        let v = self.send(&n.to_string());
        v["ms"]
            .as_array()
            .unwrap_or_else(|| panic!("act_reference.py: {v}"))
            .iter()
            .map(|x| x.as_f64().expect("ms are numbers"))
            .collect()
    }

    /// Losses (total, l1) before each of the eval-mode steps seeded by `seeds`.
    fn check(&mut self, seeds: &[i64]) -> Vec<(f64, f64)> {
        let cmd = seeds
            .iter()
            .fold("check".to_string(), |c, s| format!("{c} {s}"));
        let v = self.send(&cmd);
        v["losses"]
            .as_array()
            .unwrap_or_else(|| panic!("act_reference.py: {v}"))
            .iter()
            .map(|p| (p[0].as_f64().expect("loss"), p[1].as_f64().expect("loss")))
            .collect()
    }

    fn stop(mut self) {
        let _ = writeln!(self.stdin, "quit");
        drop(self.stdin);
        let _ = self.child.wait();
    }
}

/// A batch of the dataset's shapes: (B, 2, 3, H, W) images in [0, 1], qpos, force and
/// actions of unit scale (normalised), and sample b's chunk padded in its last b steps
/// (at most half the chunk), as near an episode's end.
fn random_batch(cfg: &ActConfig) -> Batch {
    tch::manual_seed(2);
    let f = (Kind::Float, Device::Cpu);
    let (b, k) = (cfg.batch_size, cfg.chunk_size);
    let images = Tensor::rand([b, 2, 3, cfg.image_height, cfg.image_width], f);
    let pad: Vec<bool> = (0..b)
        .flat_map(|i| (0..k).map(move |j| j >= k - i.min(k / 2)))
        .collect();
    Batch {
        images,
        qpos: Tensor::randn([b, cfg.state_dim], f),
        force: Tensor::randn([b, cfg.force_dim], f),
        actions: Tensor::randn([b, k, cfg.state_dim], f),
        is_pad: Tensor::from_slice(&pad).view([b, k]),
    }
}

/// Loss before an eval-mode step (dropout off), the posterior's noise drawn after
/// `manual_seed(seed)`; then the step (backward, AdamW).
fn check_step(
    act: &Act,
    opt: &mut nn::Optimizer,
    b: &Batch,
    cfg: &ActConfig,
    seed: i64,
) -> (f64, f64) {
    tch::manual_seed(seed);
    let (loss, l1) = train::loss_of(act, b, cfg, false);
    opt.backward_step(&loss);
    (loss.double_value(&[]), l1.double_value(&[]))
}

/// An ACT HDF5 dataset as `host build` writes it (images chunked one frame per chunk)
/// at the config's image size, so that `make_batch` resizes nothing.
fn write_dataset(dir: &Path, cfg: &ActConfig, episodes: usize, frames: usize) {
    std::fs::create_dir_all(dir).expect("dataset folder");
    let (h, w) = (cfg.image_height as usize, cfg.image_width as usize);
    for e in 0..episodes {
        let f = hdf5::File::create(dir.join(format!("episode_{e}.hdf5"))).expect("hdf5 file");
        let row = |t: usize, k: usize| ((t as f32) * 0.05 + e as f32 + k as f32).sin();
        let arr = |dim: usize, shift: usize, scale: f32| {
            ndarray::Array2::from_shape_fn((frames, dim), |(t, k)| scale * row(t + shift, k))
        };
        f.create_group("observations/images").expect("groups");
        let put = |name: &str, a: ndarray::Array2<f32>| {
            f.new_dataset_builder()
                .with_data(&a)
                .create(name)
                .expect("dataset");
        };
        put("observations/qpos", arr(14, 0, 1.0));
        put("observations/qvel", arr(14, 0, 0.0));
        put("observations/force", arr(6, 0, 0.1));
        put("action", arr(14, 1, 1.0));
        for (c, cam) in ["left", "right"].iter().enumerate() {
            let img = ndarray::Array4::from_shape_fn((frames, h, w, 3), |(t, y, x, ch)| {
                ((t * 7 + y * 3 + x * 5 + ch * 40 + c * 11) % 256) as u8
            });
            f.new_dataset_builder()
                .chunk((1, h, w, 3))
                .with_data(&img)
                .create(format!("observations/images/{cam}").as_str())
                .expect("image dataset");
        }
    }
}

struct Run {
    spec: String,
    threads: i32,
    params: i64,
    first_loss: (f64, f64),
    check_rust: Vec<(f64, f64)>,
    check_python: Vec<(f64, f64)>,
    rust: Spread,
    python: Spread,
    /// Rust steps/s over Python steps/s per block pair.
    ratios: Vec<f64>,
    data: Spread,
}

fn bench_config(spec: &str, o: &Opts) -> Vec<Run> {
    let cfg = parse_config(spec);
    eprintln!(
        "{spec}: hidden {} ff {} heads {} enc {} dec {} cvae {} chunk {} backbone width {} ({:?}), \
         2 cameras {}x{}, batch {}, force {}",
        cfg.hidden_dim,
        cfg.dim_feedforward,
        cfg.n_heads,
        cfg.enc_layers,
        cfg.dec_layers,
        cfg.cvae_enc_layers,
        cfg.chunk_size,
        cfg.backbone_width,
        cfg.backbone_norm,
        cfg.image_width,
        cfg.image_height,
        cfg.batch_size,
        cfg.use_force
    );
    let dir = tempfile::tempdir().expect("temp dir");
    let batch = random_batch(&cfg);
    let batch_file = dir.path().join("batch.safetensors");
    let is_pad_u8 = batch.is_pad.to_kind(Kind::Uint8);
    Tensor::write_safetensors(
        &[
            ("images", &batch.images),
            ("qpos", &batch.qpos),
            ("force", &batch.force),
            ("actions", &batch.actions),
            ("is_pad", &is_pad_u8),
        ],
        &batch_file,
    )
    .expect("write the batch");

    let data_dir = dir.path().join("data");
    write_dataset(&data_dir, &cfg, 4, 150);
    let cameras = vec!["left".to_string(), "right".to_string()];
    let ds = ActDataset::open(&data_dir, &cameras).expect("open the bench dataset");
    let stats = ds.stats(
        policy::stats::ActionFrame::Absolute,
        cfg.chunk_size as usize,
    );
    let episodes: Vec<usize> = (0..ds.episodes.len()).collect();

    let mut runs = Vec::new();
    for &threads in &o.threads {
        tch::set_num_threads(threads);
        // A fresh model per thread count: both sides start from the same weights.
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let act = Act::new(&vs.root(), &cfg).expect("valid config");
        let params: i64 = vs
            .trainable_variables()
            .iter()
            .map(|t| t.numel() as i64)
            .sum();
        let ckpt = dir.path().join(format!("ckpt-{threads}"));
        let state = TrainState {
            step: 0,
            seed: 1,
            dataset: PathBuf::from("none"),
            cameras: cameras.clone(),
            history: vec![],
        };
        checkpoint::save(
            &ckpt,
            &vs,
            &cfg,
            &NormStats::identity(schemas::preprocess::Arms::Both),
            &state,
        )
        .expect("save checkpoint");
        let mut opt = train::optimizer(&vs, &cfg).expect("optimizer");
        eprintln!("  {threads} thread(s), {params} trainable parameters");
        let mut py = PyServer::start(&ckpt, &batch_file, threads, o);

        let seeds = [11, 12, 13];
        let check_rust: Vec<_> = seeds
            .iter()
            .map(|&s| check_step(&act, &mut opt, &batch, &cfg, s))
            .collect();
        let check_python = py.check(&seeds);
        for (i, (r, p)) in check_rust.iter().zip(&check_python).enumerate() {
            eprintln!(
                "    eval-mode step {i}: loss rust {:.6} python {:.6} (|diff| {:.1e}), \
                 L1 rust {:.6} python {:.6}",
                r.0,
                p.0,
                (r.0 - p.0).abs(),
                r.1,
                p.1
            );
        }
        let (r, p) = (check_rust[0], check_python[0]);
        assert!(
            (r.0 - p.0).abs() <= 1e-4 * p.0.abs().max(1.0)
                && (r.1 - p.1).abs() <= 1e-4 * p.1.abs().max(1.0),
            "first loss differs: rust {r:?}, python {p:?}"
        );

        let mut rust_step = || {
            let t0 = Instant::now();
            let (loss, _l1) = train::step(&act, &mut opt, &batch, &cfg);
            // `policy train` reads the loss every step.
            let _ = loss.double_value(&[]);
            t0.elapsed().as_secs_f64() * 1e3
        };
        for _ in 0..o.warmup {
            rust_step();
        }
        py.time(o.warmup);
        let (mut rust, mut python, mut ratios) = (Vec::new(), Vec::new(), Vec::new());
        let mut i = 0;
        while rust.len() < o.steps {
            let k = o.block.min(o.steps - rust.len());
            let mut r = Vec::new();
            let mut p = Vec::new();
            for side in 0..2 {
                std::thread::sleep(Duration::from_millis(50));
                if (side + i) % 2 == 0 {
                    r = (0..k).map(|_| rust_step()).collect();
                } else {
                    p = py.time(k);
                }
            }
            ratios.push(median(&p) / median(&r));
            rust.extend(r);
            python.extend(p);
            i += 1;
        }
        py.stop();

        // The data side: batch assembly as `policy train` does it, per step.
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut data = Vec::new();
        for n in 0..o.data_steps + 2 {
            let t0 = Instant::now();
            let p = train::picks(&ds, &episodes, cfg.batch_size as usize, &mut rng);
            let b = make_batch(
                &ds,
                &p,
                cfg.chunk_size as usize,
                (cfg.image_height, cfg.image_width),
                &stats,
                Device::Cpu,
            )
            .expect("make_batch");
            let ms = t0.elapsed().as_secs_f64() * 1e3;
            drop(b);
            if n >= 2 {
                data.push(ms);
            }
        }
        let run = Run {
            spec: spec.into(),
            threads,
            params,
            first_loss: check_rust[0],
            check_rust,
            check_python,
            rust: spread(&rust),
            python: spread(&python),
            ratios,
            data: spread(&data),
        };
        eprintln!(
            "    step p50: rust {:.1} ms, python {:.1} ms; steps/s ratio rust/python {:.3} \
             (blocks {:.3}..{:.3}); batch assembly p50 {:.1} ms",
            run.rust.p50,
            run.python.p50,
            median(&run.ratios),
            sorted(&run.ratios)[0],
            sorted(&run.ratios)[run.ratios.len() - 1],
            run.data.p50
        );
        runs.push(run);
    }
    runs
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "n/a".into())
}

fn main() {
    let o = parse_args();
    let load_start = load_average();
    eprintln!(
        "ACT training steps, CPU (Rust: tch 0.27, policy::train::step; python: attention {}, \
         AdamW {}); {} timed + {} warm-up steps per side in blocks of {}; load average {}",
        o.attn, o.adamw, o.steps, o.warmup, o.block, load_start
    );
    let mut runs = Vec::new();
    for spec in &o.configs {
        runs.extend(bench_config(spec, &o));
    }
    let load_end = load_average();

    println!();
    println!("Training step (steps/s from the median step; ratio = rust/python steps/s, median over block pairs, min..max)");
    println!(
        "{:<44} {:>3} {:>9} {:>10} {:>10} {:>7} {:>15} {:>17} {:>17}",
        "config",
        "thr",
        "params",
        "rust st/s",
        "py st/s",
        "ratio",
        "ratio spread",
        "rust ms p10-p90",
        "py ms p10-p90"
    );
    for r in &runs {
        let rs = sorted(&r.ratios);
        println!(
            "{:<44} {:>3} {:>9} {:>10.2} {:>10.2} {:>7.3} {:>7.3}..{:<7.3} {:>8.1}-{:<8.1} {:>8.1}-{:<8.1}",
            r.spec,
            r.threads,
            r.params,
            1e3 / r.rust.p50,
            1e3 / r.python.p50,
            median(&r.ratios),
            rs[0],
            rs[rs.len() - 1],
            r.rust.p10,
            r.rust.p90,
            r.python.p10,
            r.python.p90
        );
    }
    println!();
    println!("Data side: `policy train`'s batch assembly (picks + make_batch from HDF5, warm page cache) per step");
    println!(
        "{:<44} {:>3} {:>12} {:>16} {:>13} {:>15}",
        "config", "thr", "batch ms p50", "batch ms p10-p90", "step ms p50", "batch / step"
    );
    for r in &runs {
        println!(
            "{:<44} {:>3} {:>12.2} {:>7.2}-{:<8.2} {:>13.1} {:>14.1}%",
            r.spec,
            r.threads,
            r.data.p50,
            r.data.p10,
            r.data.p90,
            r.rust.p50,
            100.0 * r.data.p50 / r.rust.p50
        );
    }
    println!();
    for r in &runs {
        println!(
            "{} ({} threads): first loss rust {:.6} / python {:.6}; after 1 and 2 steps rust {:.6} {:.6}, python {:.6} {:.6}; target (Rust >= Python): {}",
            r.spec,
            r.threads,
            r.first_loss.0,
            r.check_python[0].0,
            r.check_rust[1].0,
            r.check_rust[2].0,
            r.check_python[1].0,
            r.check_python[2].0,
            if median(&r.ratios) >= 1.0 { "met" } else { "NOT met" }
        );
    }
    println!("load average (1, 5, 15 min) at the start: {load_start}; at the end: {load_end}");
    if let Some(path) = &o.json {
        let s = |x: &Spread| serde_json::json!({"p10_ms": x.p10, "p50_ms": x.p50, "p90_ms": x.p90});
        let v: Vec<_> = runs
            .iter()
            .map(|r| {
                serde_json::json!({
                    "config": r.spec, "threads": r.threads, "params": r.params,
                    "steps": o.steps, "block": o.block, "python_attn": o.attn,
                    "python_adamw": o.adamw,
                    "rust_step": s(&r.rust), "python_step": s(&r.python),
                    "rust_steps_per_s": 1e3 / r.rust.p50,
                    "python_steps_per_s": 1e3 / r.python.p50,
                    "block_ratios": r.ratios, "ratio_median": median(&r.ratios),
                    "batch_assembly": s(&r.data),
                    "check_rust": r.check_rust, "check_python": r.check_python,
                })
            })
            .collect();
        std::fs::write(path, serde_json::to_vec_pretty(&v).expect("json")).expect("write --json");
    }
}
