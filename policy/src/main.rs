//! `policy`: train ACT with or without force, and run it in closed loop.

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use policy::config::ActConfig;
use policy::device::DeviceChoice;
use policy::train::{train, TrainOptions};
use std::path::PathBuf;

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
    /// Train ACT on an ACT HDF5 dataset (the folder `host build --format act` wrote).
    Train {
        /// Dataset folder with episode_*.hdf5.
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
    },
    /// Print a preset as TOML, to start a config file from.
    Config {
        #[arg(long, default_value = "tiny")]
        preset: String,
    },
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
        Cmd::Config { preset: p } => {
            print!("{}", toml::to_string(&preset(&p)?)?);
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
        } => {
            let mut cfg = preset(&p)?;
            if let Some(path) = config {
                let text = std::fs::read_to_string(&path)
                    .with_context(|| format!("reading {}", path.display()))?;
                // Fields in the file override the preset's.
                let mut table = toml::Table::try_from(&cfg)?;
                let over: toml::Table = toml::from_str(&text)
                    .with_context(|| format!("{}: not valid TOML", path.display()))?;
                table.extend(over);
                cfg = table
                    .try_into()
                    .with_context(|| format!("{}: not a valid ACT config", path.display()))?;
            }
            if no_force {
                cfg.use_force = false;
            }
            if threads > 0 {
                tch::set_num_threads(threads);
            }
            let device = parse_device(&device)?
                .resolve()
                .map_err(anyhow::Error::msg)?;
            let out = out.unwrap_or_else(|| policy::train::default_out(&data, cfg.use_force));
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
            })?;
            let last = state.history.last();
            eprintln!(
                "trained {} steps: train loss {:.4}, validation loss {}; checkpoint in {}",
                state.step,
                last.map(|p| p.train_loss).unwrap_or(f64::NAN),
                last.and_then(|p| p.val_loss)
                    .map(|v| format!("{v:.4}"))
                    .unwrap_or_else(|| "n/a".into()),
                out.display()
            );
        }
    }
    Ok(())
}
