//! `policy`: train ACT with or without force, run it in closed loop, and replay
//! demonstrations through the same loop (the replay check).

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use policy::config::ActConfig;
use policy::device::DeviceChoice;
use policy::model::{ChunkPolicy, NativePolicy, ScriptedPolicy};
use policy::runner::Execution;
use policy::train::{train, TrainOptions};
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(
    version,
    about = "ACT policies for force-aware tissue retraction: train on a `host build` dataset, run on the dVRK",
    long_about = "ACT policies for force-aware tissue retraction.\n\n\
        Train the paper's two policies on the same data:\n  \
        policy train --data datasets/retraction-act --preset tiny --out runs/force\n  \
        policy train --data datasets/retraction-act --preset tiny --no-force --out runs/noforce"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Train ACT on an ACT HDF5 dataset (the folder `host build --format act` wrote), or
    /// on a LeRobot v3.0 dataset (`host build --format lerobot`, `host merge`, or one
    /// from elsewhere with forceact's features), which `host convert` turns into ACT
    /// HDF5 once, in OUT/dataset-act/ (reused by --resume and later runs).
    Train {
        /// Dataset folder: episode_*.hdf5, or a LeRobot v3.0 dataset (meta/info.json).
        #[arg(long)]
        data: PathBuf,
        /// Checkpoint folder (weights, config, statistics, loss history, loss.svg).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Model preset: `tiny` (a CPU trains it in minutes) or `paper` (GPU).
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// A TOML file overriding preset fields (see `policy config --preset tiny`).
        #[arg(long)]
        config: Option<PathBuf>,
        /// Train the no-force baseline (drops the wrench token).
        #[arg(long)]
        no_force: bool,
        /// Image keys in the dataset, in order.
        #[arg(long, value_delimiter = ',', default_value = "left,right")]
        cameras: Vec<String>,
        #[arg(long, default_value_t = 2000)]
        steps: u64,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Validation and checkpoint interval, steps.
        #[arg(long, default_value_t = 200)]
        eval_every: u64,
        /// Validation batches per evaluation.
        #[arg(long, default_value_t = 4)]
        val_batches: usize,
        /// `auto` (CUDA if present), `cpu`, `cuda` or `cuda:N`.
        #[arg(long, default_value = "auto")]
        device: String,
        /// CPU threads for libtorch (0 = libtorch's default).
        #[arg(long, default_value_t = 0)]
        threads: i32,
        /// Continue the run in --out.
        #[arg(long)]
        resume: bool,
        /// Start the backbone from a torchvision ResNet-18 (ImageNet weights, as the
        /// paper): the safetensors file scripts/convert-resnet18.py writes. Needs
        /// backbone_width = 64 (the paper preset); sets backbone_norm = "frozen_batch"
        /// unless the --config file names one.
        #[arg(long)]
        pretrained: Option<PathBuf>,
    },
    /// Run a policy in closed loop on a running `daq record` session (its rings).
    ///
    /// Attaches to the session's F/T, joint and camera rings, answers every left-camera
    /// frame with the policy, blends chunks by temporal ensembling, and streams servo_jp
    /// through daq (which records every command in the episode's MCAP). Holds the arms
    /// on a force above --force-limit, stale data, a missed deadline or a non-finite
    /// output.
    Run {
        /// The daq session to attach to (`daq record --session NAME`).
        #[arg(long)]
        session: String,
        #[command(flatten)]
        policy: PolicyArgs,
        /// Stop after this many policy steps (0 = until Ctrl-C or a hold).
        #[arg(long, default_value_t = 0)]
        steps: u64,
    },
    /// Judged rollouts: start an episode through daq's control socket, run the policy
    /// for --seconds, stop the episode, repeat.
    ///
    /// Each rollout is one episode of the running `daq record` session (its MCAP holds
    /// the sensors and every command with the runner's timing). With `daq record --sim
    /// --no-expert` the simulator resets the tissue at every start and judges every
    /// stop under the paper's three conditions; on the real rig the operator labels.
    /// Prints one JSON line per rollout, then a summary.
    Rollout {
        /// The daq session folder, `<out>/<session>` (holds control.sock, session.json).
        #[arg(long)]
        session_dir: PathBuf,
        #[command(flatten)]
        policy: PolicyArgs,
        /// Number of rollouts.
        #[arg(long, default_value_t = 50)]
        rollouts: u32,
        /// Length of a rollout, seconds.
        #[arg(long, default_value_t = 20.0)]
        seconds: f64,
        /// When done, tell daq to quit (ends its session).
        #[arg(long)]
        quit_daq: bool,
    },
    /// The replay check: send recorded demonstrations' actions through the runner and
    /// daq's command path against the simulator, each on its own seed, and count how
    /// many the simulator judges successful again (no learning involved).
    ///
    /// Start the replay session first, with the demonstrations' seed, material and
    /// ranges: `daq record --sim --no-expert --seed S --out OUT --session replay`. Each
    /// demonstration becomes one episode of it; the runner answers every camera frame
    /// with the demonstration's recorded actions (what `host build` stores) from that
    /// time on, so its ensembling, interpolation and safety gate run as in a rollout.
    /// Prints one JSON line per replay, then `N/M replays succeeded`.
    Replay {
        /// Demonstrations: MCAP files or folders of them (a `daq record` session folder).
        #[arg(long, required = true, num_args = 1..)]
        recording: Vec<PathBuf>,
        /// The replay session's folder, `<out>/<session>` (holds control.sock, rings.json).
        #[arg(long)]
        session_dir: PathBuf,
        /// For demonstrations recorded before daq wrote their seed: the `--seed` of the
        /// session that recorded them (episode k was seeded S + k).
        #[arg(long)]
        demo_seed: Option<u64>,
        /// Seconds to run past each demonstration's length (the last action is held).
        #[arg(long, default_value_t = 1.0)]
        margin: f64,
        /// Chunk length of the replay's answers (the temporal ensembler's window).
        #[arg(long, default_value_t = 100)]
        chunk: usize,
        /// Folder of daq's rings (daq's session.ring_dir; default /dev/shm/forceact-<uid>).
        #[arg(long, default_value_os_t = schemas::rings::default_dir())]
        ring_dir: PathBuf,
        /// Execute whole chunks open-loop instead of temporal ensembling.
        #[arg(long)]
        chunks: bool,
        /// Temporal ensembling coefficient.
        #[arg(long, default_value_t = 0.01)]
        k: f64,
        /// servo_jp rate, Hz.
        #[arg(long, default_value_t = 100.0)]
        command_hz: f64,
        /// Hold when |F| exceeds this, N.
        #[arg(long, default_value_t = 5.0)]
        force_limit: f64,
        /// How long a stream may stay past its age limit, or the loop stay late, before the
        /// gate holds, ms.
        #[arg(long, default_value_t = 100.0, value_name = "MS")]
        stale_grace: f64,
        /// SCHED_FIFO priority of the control thread (0 = normal scheduler).
        #[arg(long, default_value_t = 50)]
        rt_priority: i32,
        /// When done, tell daq to quit (ends its session).
        #[arg(long)]
        quit_daq: bool,
    },
    /// Check train/serve parity on your own data: replay a recording through the
    /// runner's streaming preprocessing and compare every observation with the ACT
    /// episode `host build` made from it (exit 1 if any differs).
    Parity {
        /// The episode's MCAP.
        #[arg(long)]
        recording: PathBuf,
        /// The episode_N.hdf5 built from it.
        #[arg(long)]
        episode: PathBuf,
        /// The image size the dataset was built with (`host build --resize`), WxH.
        #[arg(long)]
        image: String,
        /// `host build --ft-window` (e.g. 50ms, 0.05s, 40).
        #[arg(long, default_value = "50ms")]
        ft_window: String,
        /// `host build --stereo-tolerance-ms`.
        #[arg(long, default_value_t = 10.0)]
        stereo_tolerance_ms: f64,
    },
    /// Print a preset as TOML, to start a config file from.
    Config {
        #[arg(long, default_value = "tiny")]
        preset: String,
        /// A TOML file overriding preset fields, as `policy train --config`: prints the
        /// config that train would use.
        #[arg(long)]
        config: Option<PathBuf>,
        /// The config of the no-force baseline (`policy train --no-force`).
        #[arg(long)]
        no_force: bool,
    },
}

/// Which policy to run and how (shared by `run` and `rollout`).
#[derive(clap::Args)]
struct PolicyArgs {
    /// A `policy train` checkpoint folder: its best/ checkpoint (lowest validation L1
    /// at z = 0) is run when it has one, else the folder's own (last) checkpoint. Or a
    /// LeRobot ACT checkpoint trained on a `host build --format lerobot` dataset: its
    /// `pretrained_model/` folder (config.json, model.safetensors, the processors), or
    /// the `lerobot-train` checkpoint folder holding it.
    #[arg(long, conflicts_with = "torchscript")]
    checkpoint: Option<PathBuf>,
    /// Run the last checkpoint of the --checkpoint folder, not its best/ one.
    #[arg(long, requires = "checkpoint")]
    last: bool,
    /// A TorchScript policy (see the contract in the README) ...
    #[arg(long, requires = "stats")]
    torchscript: Option<PathBuf>,
    /// ... and its statistics file (stats.json format).
    #[arg(long)]
    stats: Option<PathBuf>,
    /// Chunk length of the TorchScript policy (a checkpoint knows its own).
    #[arg(long, default_value_t = 100)]
    chunk: usize,
    /// Image size the policy expects, WxH (a checkpoint knows its own).
    #[arg(long, default_value = "640x480")]
    image: String,
    /// Folder of daq's rings (daq's session.ring_dir; default /dev/shm/forceact-<uid>).
    #[arg(long, default_value_os_t = schemas::rings::default_dir())]
    ring_dir: PathBuf,
    /// Execute whole chunks open-loop instead of temporal ensembling.
    #[arg(long)]
    chunks: bool,
    /// With --chunks: execute only the first N rows of each chunk, then query again
    /// (LeRobot's n_action_steps; 0 = the whole chunk).
    #[arg(long, default_value_t = 0, requires = "chunks", value_name = "N")]
    execute_steps: usize,
    /// Temporal ensembling coefficient (ACT: 0.01; oldest prediction weighted most).
    #[arg(long, default_value_t = 0.01)]
    k: f64,
    /// servo_jp rate, Hz.
    #[arg(long, default_value_t = 100.0)]
    command_hz: f64,
    /// Hold when |F| exceeds this, N.
    #[arg(long, default_value_t = 5.0)]
    force_limit: f64,
    /// How long a stream may stay past its age limit, or the 100 Hz loop stay late, before
    /// the gate holds, ms; a late stream meanwhile sends nothing (the arm keeps its last
    /// setpoint). 0: hold at the limit, on the first late tick.
    #[arg(long, default_value_t = 100.0, value_name = "MS")]
    stale_grace: f64,
    #[arg(long, default_value = "auto")]
    device: String,
    /// CPU threads for libtorch (1 is best for the tiny preset on a machine that also
    /// runs daq: more threads fight the control loop and the recorder for cores).
    #[arg(long, default_value_t = 1)]
    threads: i32,
    /// SCHED_FIFO priority of the 100 Hz control thread (0 = normal scheduler). Needs
    /// CAP_SYS_NICE (root, or LimitRTPRIO in a systemd unit); without it a warning
    /// says so and the loop runs unprivileged.
    #[arg(long, default_value_t = 50)]
    rt_priority: i32,
}

type Loaded = (Box<dyn ChunkPolicy>, usize, policy::runner::RunConfig);

/// Loads the policy and builds the runner's configuration for `session`.
fn load_policy(a: PolicyArgs, session: &str) -> Result<Loaded> {
    tch::set_num_threads(a.threads.max(1));
    let device = parse_device(&a.device)?
        .resolve()
        .map_err(anyhow::Error::msg)?;
    let (policy, chunk, hw): (Box<dyn ChunkPolicy>, usize, (u32, u32)) =
        match (a.checkpoint, a.torchscript) {
            (Some(dir), _) => {
                let (dir, l) = policy::model::load_checkpoint(&dir, a.last, device)?;
                tracing::info!("policy checkpoint {}", dir.display());
                // Either convention is an absolute joint goal per arm, sent as servo_jp;
                // which one the policy learnt is said where the operator sees it.
                tracing::info!(
                    "actions: {} ({})",
                    l.stats.convention.as_str(),
                    l.stats.convention.describe()
                );
                // A one-arm policy observes and commands that arm only.
                tracing::info!(
                    "arms: {} ({} state and action values)",
                    l.stats.arms.as_str(),
                    l.stats.arms.dim()
                );
                let (c, hw) = (
                    l.config.chunk_size as usize,
                    (l.config.image_width as u32, l.config.image_height as u32),
                );
                (
                    Box::new(NativePolicy {
                        act: l.act,
                        stats: l.stats,
                        vs: l.vs,
                    }),
                    c,
                    hw,
                )
            }
            (None, Some(ts)) => {
                let stats = a.stats.context("--torchscript needs --stats")?;
                (
                    Box::new(ScriptedPolicy::load(&ts, &stats, device)?),
                    a.chunk,
                    parse_hw(&a.image)?,
                )
            }
            (None, None) => {
                bail!(
                    "give --checkpoint DIR (from policy train) or --torchscript FILE --stats FILE"
                )
            }
        };
    let mut cfg = policy::runner::default_config(session, &a.ring_dir, hw);
    cfg.execution = if a.chunks {
        Execution::Chunks {
            steps: a.execute_steps,
        }
    } else {
        Execution::Ensemble { k: a.k }
    };
    cfg.command_hz = a.command_hz;
    cfg.safety.force_limit_n = a.force_limit;
    policy::runner::set_grace(&mut cfg, a.stale_grace);
    cfg.rt_priority = a.rt_priority;
    Ok((policy, chunk, cfg))
}

/// The session name of a session folder, `<out>/<session>`.
fn session_name(session_dir: &std::path::Path) -> Result<String> {
    Ok(session_dir
        .file_name()
        .and_then(|n| n.to_str())
        .with_context(|| {
            format!(
                "--session-dir {}: give <out>/<session>",
                session_dir.display()
            )
        })?
        .to_owned())
}

/// `cfg` with the fields of the TOML file at `path` over it; and whether the file names
/// `backbone_norm`.
/// The config `policy train` trains and `policy config` prints: the preset, the file's
/// fields over it, and for the no-force baseline `without_force` (one function, so the two
/// commands cannot disagree; `scripts/experiment --resume` compares them).
fn train_config(p: &str, path: Option<&Path>, no_force: bool) -> Result<(ActConfig, bool)> {
    let (cfg, norm_given) = with_overrides(preset(p)?, path)?;
    Ok((if no_force { cfg.without_force() } else { cfg }, norm_given))
}

fn with_overrides(cfg: ActConfig, path: Option<&Path>) -> Result<(ActConfig, bool)> {
    let Some(path) = path else {
        return Ok((cfg, false));
    };
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut table = toml::Table::try_from(&cfg)?;
    let over: toml::Table =
        toml::from_str(&text).with_context(|| format!("{}: not valid TOML", path.display()))?;
    let norm_given = over.contains_key("backbone_norm");
    table.extend(over);
    let cfg = table
        .try_into()
        .with_context(|| format!("{}: not a valid ACT config", path.display()))?;
    Ok((cfg, norm_given))
}
fn parse_device(s: &str) -> Result<DeviceChoice> {
    Ok(match s {
        "auto" => DeviceChoice::Auto,
        "cpu" => DeviceChoice::Cpu,
        "cuda" => DeviceChoice::Cuda(0),
        _ => match s.strip_prefix("cuda:").and_then(|n| n.parse().ok()) {
            Some(n) => DeviceChoice::Cuda(n),
            None => bail!("--device {s}: use auto, cpu, cuda or cuda:N"),
        },
    })
}

fn parse_hw(s: &str) -> Result<(u32, u32)> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("--image {s}: use WIDTHxHEIGHT"))?;
    Ok((w.parse()?, h.parse()?))
}

fn preset(name: &str) -> Result<ActConfig> {
    ActConfig::preset(name).with_context(|| format!("--preset {name}: use tiny or paper"))
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().cmd {
        Cmd::Run {
            session,
            policy: a,
            steps,
        } => {
            let (policy, chunk, mut cfg) = load_policy(a, &session)?;
            cfg.max_steps = steps;
            let stop = std::sync::atomic::AtomicBool::new(false);
            let summary = policy::runner::run(policy.as_ref(), chunk, &cfg, &stop)?;
            println!("{}", serde_json::to_string_pretty(&summary)?);
        }
        Cmd::Rollout {
            session_dir,
            policy: a,
            rollouts,
            seconds,
            quit_daq,
        } => {
            let session = session_name(&session_dir)?;
            let (policy, chunk, cfg) = load_policy(a, &session)?;
            let opts = policy::rollout::RolloutOptions {
                session_dir: session_dir.clone(),
                rollouts,
                seconds,
            };
            let stop = std::sync::atomic::AtomicBool::new(false);
            let results =
                policy::rollout::rollouts(policy.as_ref(), chunk, &cfg, &opts, &stop, |r| {
                    println!("{}", serde_json::to_string(r).unwrap_or_default());
                })?;
            let ok = results.iter().filter(|r| r.label == "success").count();
            let misses: u64 = results.iter().map(|r| r.runner.deadline_misses).sum();
            let held = results.iter().filter(|r| r.runner.held.is_some()).count();
            eprintln!(
                "policy rollout: {} rollouts, {ok} successful, {held} held by the safety gate, \
                 {misses} missed control deadlines",
                results.len()
            );
            if quit_daq {
                let ctl = policy::rollout::DaqControl::connect(
                    &session_dir,
                    std::time::Duration::from_secs(5),
                )?;
                eprintln!("daq: {}", ctl.send("quit")?);
            }
        }
        Cmd::Replay {
            recording,
            session_dir,
            demo_seed,
            margin,
            chunk,
            ring_dir,
            chunks,
            k,
            command_hz,
            force_limit,
            stale_grace,
            rt_priority,
            quit_daq,
        } => {
            let session = session_name(&session_dir)?;
            let demos = policy::replay::load_demos(&recording, demo_seed)?;
            // The replay ignores the images: decode them small.
            let mut cfg = policy::runner::default_config(&session, &ring_dir, (64, 48));
            cfg.execution = if chunks {
                Execution::Chunks { steps: 0 }
            } else {
                Execution::Ensemble { k }
            };
            cfg.command_hz = command_hz;
            cfg.safety.force_limit_n = force_limit;
            policy::runner::set_grace(&mut cfg, stale_grace);
            cfg.rt_priority = rt_priority;
            let opts = policy::replay::ReplayOptions {
                session_dir: session_dir.clone(),
                margin_s: margin,
                chunk,
            };
            let stop = std::sync::atomic::AtomicBool::new(false);
            let results = policy::replay::replays(&demos, &cfg, &opts, &stop, |r| {
                println!("{}", serde_json::to_string(r).unwrap_or_default());
            })?;
            let ok = results.iter().filter(|r| r.success).count();
            let demo_ok = results
                .iter()
                .filter(|r| r.demo_label.as_deref() == Some("success"))
                .count();
            let held = results.iter().filter(|r| r.runner.held.is_some()).count();
            println!("{ok}/{} replays succeeded", results.len());
            eprintln!(
                "policy replay: {ok}/{} replays succeeded ({demo_ok} of the demonstrations \
                 were successful when recorded; {held} replays held by the safety gate)",
                results.len()
            );
            if quit_daq {
                let ctl = policy::rollout::DaqControl::connect(
                    &session_dir,
                    std::time::Duration::from_secs(5),
                )?;
                eprintln!("daq: {}", ctl.send("quit")?);
            }
        }
        Cmd::Parity {
            recording,
            episode,
            image,
            ft_window,
            stereo_tolerance_ms,
        } => {
            let pre = schemas::preprocess::PreprocessConfig {
                ft_window: schemas::preprocess::FtWindow::parse(&ft_window)
                    .with_context(|| format!("--ft-window {ft_window}: use 50ms, 0.05s or 40"))?,
                stereo_tolerance_ns: (stereo_tolerance_ms * 1e6) as u64,
                ..Default::default()
            };
            let rep = policy::parity::check(&recording, &episode, pre, parse_hw(&image)?)?;
            println!("{}", serde_json::to_string_pretty(&rep)?);
            if !rep.holds(1e-6) {
                bail!("the runner would not see what the dataset holds (see the figures above)");
            }
        }
        Cmd::Config {
            preset: p,
            config,
            no_force,
        } => {
            let (cfg, _) = train_config(&p, config.as_deref(), no_force)?;
            print!("{}", toml::to_string(&cfg)?);
        }
        Cmd::Train {
            data,
            out,
            preset: p,
            config,
            no_force,
            cameras,
            steps,
            seed,
            eval_every,
            val_batches,
            device,
            threads,
            resume,
            pretrained,
        } => {
            let (mut cfg, norm_given) = train_config(&p, config.as_deref(), no_force)?;
            if pretrained.is_some() && !norm_given {
                // ImageNet weights come with their batch-norm statistics (ACT's way).
                cfg.backbone_norm = policy::config::BackboneNorm::FrozenBatch;
            }
            if threads > 0 {
                tch::set_num_threads(threads);
            }
            let device = parse_device(&device)?
                .resolve()
                .map_err(anyhow::Error::msg)?;
            let out = out.unwrap_or_else(|| policy::train::default_out(&data, cfg.use_force));
            let data = if policy::lerobot_data::is_v3(&data) {
                policy::lerobot_data::prepare(&data, &out)?
            } else {
                data
            };
            let state = train(&TrainOptions {
                data,
                cameras,
                out: out.clone(),
                config: cfg,
                steps,
                seed,
                device,
                eval_every: eval_every.max(1),
                val_batches,
                resume,
                progress: std::io::IsTerminal::is_terminal(&std::io::stderr()),
                pretrained,
            })?;
            let f = |v: Option<f64>| v.map_or_else(|| "n/a".into(), |v| format!("{v:.4}"));
            let last = state.history.last();
            eprintln!(
                "trained {} steps: train loss {:.4}; last validation: loss {} (posterior z), \
                 L1 at z = 0 {}, copy-current-joints L1 {}; checkpoint in {}",
                state.step,
                last.map(|p| p.train_loss).unwrap_or(f64::NAN),
                f(last.and_then(|p| p.val_loss)),
                f(last.and_then(|p| p.val_l1_z0)),
                f(last.and_then(|p| p.baseline_l1)),
                out.display()
            );
            match state.best() {
                Some(b) => eprintln!(
                    "best: step {} with L1 at z = 0 {} (copy-current-joints {}), in {}; \
                     `policy run/rollout --checkpoint {}` runs it (add --last for step {})",
                    b.step,
                    f(b.val_l1_z0),
                    f(b.baseline_l1),
                    out.join(policy::checkpoint::BEST).display(),
                    out.display(),
                    state.step
                ),
                None => eprintln!("no validation at z = 0: no best checkpoint, the last is run"),
            }
        }
    }
    Ok(())
}
