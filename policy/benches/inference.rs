//! Inference latency of the Rust ACT runner against the same weights run by PyTorch
//! from Python, in the same run (issue 6).
//!
//! For each preset, a random ACT (tch's initialisation) is saved as a checkpoint and
//! loaded back as the runner does (`checkpoint::load` → `NativePolicy`); the inputs are
//! batch 1, two stereo images at the preset's image size, qpos and force. The PyTorch
//! side is tests/python/act_reference.py (an independent re-implementation that loads the
//! checkpoint strictly) started as a server on the same checkpoint and inputs. The
//! first answer of both sides is compared, then both are timed over the same number of
//! calls, in interleaved blocks (Rust block, Python block, ...) with a 50 ms pause
//! between blocks (idle OpenMP threads of the other side stop spinning), so that load
//! from other processes on the machine falls on both alike. Each
//! side times only the model call, in its own process (`Instant` around
//! `ChunkPolicy::predict`; `time.perf_counter` around the module call under
//! `torch.inference_mode`, as ACT's evaluation), both with 2 intra-op threads by default.
//!
//! p50/p99 are nearest-rank percentiles; with few iterations (the paper preset: 5 by
//! default, it takes about a second a call on 2 cores) p99 is the maximum.
//!
//! Run: `cargo bench -p policy --bench inference [-- OPTIONS]`
//!   --presets tiny,paper   which presets (default both)
//!   --iters-tiny N         timed calls per side for tiny (default 200), --warmup-tiny (20)
//!   --iters-paper N        timed calls per side for paper (default 5), --warmup-paper (2)
//!   --threads N            intra-op threads of both sides (default 2)
//!   --attn manual|sdpa     attention of the Python side (default manual: the same
//!                          operations as the Rust; sdpa: scaled_dot_product_attention)
//!   --grad-mode inference|no_grad   the Python side's autograd mode (default inference)
//!   --block N              calls per interleaved block (default iterations / 40, at least 1)
//!   --json PATH            also write the figures as JSON

use policy::checkpoint::{self, TrainState};
use policy::config::ActConfig;
use policy::model::{ChunkPolicy, NativePolicy};
use policy::stats::NormStats;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, ChildStdout, Command, Stdio};
use std::time::{Duration, Instant};
use tch::{nn, Device, Kind, Tensor};

struct Opts {
    presets: Vec<String>,
    iters_tiny: usize,
    warmup_tiny: usize,
    iters_paper: usize,
    warmup_paper: usize,
    threads: i32,
    attn: String,
    grad_mode: String,
    block: Option<usize>,
    json: Option<PathBuf>,
}

fn parse_args() -> Opts {
    let mut o = Opts {
        presets: vec!["tiny".into(), "paper".into()],
        iters_tiny: 200,
        warmup_tiny: 20,
        iters_paper: 5,
        warmup_paper: 2,
        threads: 2,
        attn: "manual".into(),
        grad_mode: "inference".into(),
        block: None,
        json: None,
    };
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut val = || args.next().unwrap_or_else(|| panic!("{a} needs a value"));
        match a.as_str() {
            // cargo bench passes --bench to harness = false targets
            "--bench" => {}
            "--presets" => o.presets = val().split(',').map(str::to_owned).collect(),
            "--iters-tiny" => o.iters_tiny = val().parse().expect("--iters-tiny N"),
            "--warmup-tiny" => o.warmup_tiny = val().parse().expect("--warmup-tiny N"),
            "--iters-paper" => o.iters_paper = val().parse().expect("--iters-paper N"),
            "--warmup-paper" => o.warmup_paper = val().parse().expect("--warmup-paper N"),
            "--threads" => o.threads = val().parse().expect("--threads N"),
            "--attn" => o.attn = val(),
            "--grad-mode" => o.grad_mode = val(),
            "--block" => o.block = Some(val().parse().expect("--block N")),
            "--json" => o.json = Some(PathBuf::from(val())),
            other => panic!("unknown option {other} (see the doc of policy/benches/inference.rs)"),
        }
    }
    o
}

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Nearest-rank percentile of sorted values.
fn percentile(sorted: &[f64], p: f64) -> f64 {
    let rank = ((p / 100.0) * sorted.len() as f64).ceil().max(1.0) as usize;
    sorted[rank.min(sorted.len()) - 1]
}

#[derive(Clone, Copy)]
struct Summary {
    p50: f64,
    p90: f64,
    p99: f64,
    /// Share of calls over a 30 Hz period (33.3 ms).
    over_30hz: f64,
    mean: f64,
    min: f64,
    max: f64,
}

fn summary(ms: &[f64]) -> Summary {
    let mut s = ms.to_vec();
    s.sort_by(f64::total_cmp);
    Summary {
        p50: percentile(&s, 50.0),
        p90: percentile(&s, 90.0),
        p99: percentile(&s, 99.0),
        over_30hz: s.iter().filter(|&&x| x >= 1000.0 / 30.0).count() as f64 / s.len() as f64,
        mean: s.iter().sum::<f64>() / s.len() as f64,
        min: s[0],
        max: s[s.len() - 1],
    }
}

struct PyServer {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
}

impl PyServer {
    fn start(ckpt: &Path, inputs: &Path, o: &Opts) -> Self {
        let py = repo().join(".venv/bin/python");
        assert!(py.exists(), "{} missing: run scripts/setup", py.display());
        let mut child = Command::new(py)
            .arg(repo().join("tests/python/act_reference.py"))
            .arg("serve")
            .arg(ckpt)
            .arg(inputs)
            .args(["--threads", &o.threads.to_string()])
            .args(["--attn", &o.attn])
            .args(["--grad-mode", &o.grad_mode])
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("start act_reference.py");
        let stdin = child.stdin.take().unwrap();
        let stdout = BufReader::new(child.stdout.take().unwrap());
        let mut s = PyServer {
            child,
            stdin,
            stdout,
        };
        let ready = s.read();
        assert_eq!(ready["ready"], true, "act_reference.py: {ready}");
        eprintln!(
            "  python: torch {} with {} threads",
            ready["torch"], ready["threads"]
        );
        s
    }

    fn read(&mut self) -> serde_json::Value {
        let mut line = String::new();
        self.stdout.read_line(&mut line).unwrap();
        serde_json::from_str(&line)
            .unwrap_or_else(|e| panic!("act_reference.py answered {line:?}: {e}"))
    }

    fn send(&mut self, cmd: &str) -> serde_json::Value {
        writeln!(self.stdin, "{cmd}").unwrap();
        self.stdin.flush().unwrap();
        self.read()
    }

    fn time(&mut self, n: usize) -> Vec<f64> {
        let v = self.send(&n.to_string());
        v["ms"]
            .as_array()
            .unwrap_or_else(|| panic!("act_reference.py: {v}"))
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    }

    fn stop(mut self) {
        let _ = writeln!(self.stdin, "quit");
        drop(self.stdin);
        let _ = self.child.wait();
    }
}

struct Result {
    preset: String,
    iters: usize,
    warmup: usize,
    max_diff: f64,
    rust: Summary,
    python: Summary,
}

fn bench_preset(name: &str, iters: usize, warmup: usize, o: &Opts) -> Result {
    let cfg = ActConfig::preset(name).unwrap_or_else(|| panic!("no preset {name}"));
    eprintln!(
        "{name}: hidden {} ff {} enc {} dec {} chunk {} backbone width {}, 2 cameras {}x{}, \
         batch 1; {warmup} warm-up + {iters} timed calls per side",
        cfg.hidden_dim,
        cfg.dim_feedforward,
        cfg.enc_layers,
        cfg.dec_layers,
        cfg.chunk_size,
        cfg.backbone_width,
        cfg.image_height,
        cfg.image_width
    );
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ckpt");
    {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let _act = policy::act::Act::new(&vs.root(), &cfg).unwrap();
        let state = TrainState {
            step: 0,
            seed: 1,
            dataset: PathBuf::from("none"),
            cameras: vec!["left".into(), "right".into()],
            history: vec![],
        };
        checkpoint::save(
            &ckpt,
            &vs,
            &cfg,
            &NormStats::identity(schemas::preprocess::Arms::Both),
            &state,
        )
        .unwrap();
    }
    let l = checkpoint::load(&ckpt, Device::Cpu).unwrap();
    let policy = NativePolicy {
        act: l.act,
        stats: l.stats,
        vs: l.vs,
    };

    tch::manual_seed(2);
    let f = (Kind::Float, Device::Cpu);
    let images = Tensor::rand([1, 2, 3, cfg.image_height, cfg.image_width], f);
    let qpos = Tensor::randn([1, 14], f);
    let force = Tensor::randn([1, 6], f);
    let inputs = dir.path().join("inputs.safetensors");
    Tensor::write_safetensors(
        &[("images", &images), ("qpos", &qpos), ("force", &force)],
        &inputs,
    )
    .unwrap();

    let mut py = PyServer::start(&ckpt, &inputs, o);
    let call = || policy.predict(&images, &qpos, &force).unwrap();

    // Same answer on both sides.
    let got = call();
    let out = dir.path().join("py_out.safetensors");
    py.send(&format!("out {}", out.display()));
    let want = Tensor::read_safetensors(&out).unwrap().remove(0).1;
    let max_diff = (&got - &want).abs().max().double_value(&[]);
    eprintln!("  max |rust - python| of the action chunk: {max_diff:.2e}");

    for _ in 0..warmup {
        let _ = call();
    }
    py.time(warmup);

    let block = o.block.unwrap_or(iters / 40).max(1);
    let (mut rust, mut python) = (Vec::new(), Vec::new());
    while rust.len() < iters {
        let k = block.min(iters - rust.len());
        std::thread::sleep(Duration::from_millis(50));
        for _ in 0..k {
            let t0 = Instant::now();
            let a = call();
            rust.push(t0.elapsed().as_secs_f64() * 1e3);
            drop(a);
        }
        std::thread::sleep(Duration::from_millis(50));
        python.extend(py.time(k));
    }
    py.stop();
    Result {
        preset: name.into(),
        iters,
        warmup,
        max_diff,
        rust: summary(&rust),
        python: summary(&python),
    }
}

fn main() {
    let o = parse_args();
    tch::set_num_threads(o.threads);
    eprintln!(
        "ACT inference latency, CPU, {} intra-op threads each side (Rust: tch 0.27; python attention {}, {})",
        o.threads,
        o.attn,
        o.grad_mode
    );
    let mut results = Vec::new();
    for p in &o.presets {
        let (iters, warmup) = match p.as_str() {
            "paper" => (o.iters_paper, o.warmup_paper),
            _ => (o.iters_tiny, o.warmup_tiny),
        };
        results.push(bench_preset(p, iters, warmup, &o));
    }

    println!();
    println!(
        "{:<6} {:>5} {:>10} {:>10} {:>10} {:>10} {:>9} {:>9}",
        "preset", "calls", "rust p50", "rust p99", "py p50", "py p99", "p50 r/py", "p99 r/py"
    );
    for r in &results {
        println!(
            "{:<6} {:>5} {:>8.2}ms {:>8.2}ms {:>8.2}ms {:>8.2}ms {:>9.3} {:>9.3}",
            r.preset,
            r.iters,
            r.rust.p50,
            r.rust.p99,
            r.python.p50,
            r.python.p99,
            r.rust.p50 / r.python.p50,
            r.rust.p99 / r.python.p99
        );
    }
    for r in &results {
        println!(
            "{}: rust p90 {:.2} mean {:.2} min {:.2} max {:.2} ms; python p90 {:.2} mean {:.2} \
             min {:.2} max {:.2} ms; outputs differ by at most {:.2e}",
            r.preset,
            r.rust.p90,
            r.rust.mean,
            r.rust.min,
            r.rust.max,
            r.python.p90,
            r.python.mean,
            r.python.min,
            r.python.max,
            r.max_diff
        );
        println!(
            "{}: target (Rust p50 <= Python p50): {}",
            r.preset,
            if r.rust.p50 <= r.python.p50 {
                "met"
            } else {
                "NOT met"
            }
        );
        if r.preset == "tiny" {
            println!(
                "tiny: calls over 33.3 ms: rust {:.1}%, python {:.1}%",
                100.0 * r.rust.over_30hz,
                100.0 * r.python.over_30hz
            );
            println!(
                "tiny: 30 Hz loop (p99 < 33.3 ms): rust {}, python {}",
                if r.rust.p99 < 1000.0 / 30.0 {
                    "fits"
                } else {
                    "does NOT fit"
                },
                if r.python.p99 < 1000.0 / 30.0 {
                    "fits"
                } else {
                    "does NOT fit"
                }
            );
        }
    }
    if let Some(path) = &o.json {
        let s = |x: &Summary| {
            serde_json::json!({"p50_ms": x.p50, "p90_ms": x.p90, "p99_ms": x.p99,
                               "share_over_33ms": x.over_30hz, "mean_ms": x.mean,
                               "min_ms": x.min, "max_ms": x.max})
        };
        let v: Vec<_> = results
            .iter()
            .map(|r| {
                serde_json::json!({
                    "preset": r.preset, "iters": r.iters, "warmup": r.warmup,
                    "threads": o.threads, "python_attn": o.attn, "python_grad_mode": o.grad_mode,
                    "max_abs_diff": r.max_diff, "rust": s(&r.rust), "python": s(&r.python),
                    "p50_ratio": r.rust.p50 / r.python.p50,
                })
            })
            .collect();
        std::fs::write(path, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
    }
}
