//! `host`: inspect, validate, recover, build, report. See `host --help`.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::parser::ValueSource;
use clap::{ArgMatches, Args, CommandFactory, FromArgMatches, Subcommand};
use host::build::video::X264Preset;
use host::build::{BuildOpts, Format, Vcodec, VideoOpts};
use host::check::Expect;
use schemas::latency::Source;
use schemas::preprocess::{ActionConvention, Arms, FtWindow, PreprocessConfig};
use schemas::recording::Label;

/// The data engineer's tool for forceact recordings (MCAP, ros2 profile).
///
/// Typical flow: `host validate SESSION/` after recording, `host recover FILE` for a file
/// left unfinished by a crash, `host build SESSION/ --out ds/` for training sets, and
/// `host report --policy force=ROLLOUTS_A --policy "no force"=ROLLOUTS_B --out report/`
/// for the paper's tables and figures.
#[derive(clap::Parser, Debug)]
#[command(name = "host", version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Channels, counts, rates, duration, gaps, drops and metadata of recordings.
    Inspect {
        /// MCAP files.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// One JSON document per file instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Check recordings or session folders; exit status 1 if any check fails.
    ///
    /// Checks: the file is finished and decodes; F/T, both PSMs and both cameras are
    /// present at their rates; log_time never goes backwards; header stamps equal
    /// log_time; stereo frames pair; the episode is labelled (and agrees with
    /// session.json); session.json lists exactly the files present.
    Validate(ValidateArgs),
    /// Turn an unfinished or damaged MCAP into a valid one with every complete chunk.
    ///
    /// Exit status 0 when nothing was lost, 3 when something was (the report says what),
    /// 2 when nothing was readable (then nothing is written).
    Recover {
        input: PathBuf,
        /// Output file (default: INPUT with `.recovered.mcap`).
        #[arg(short, long)]
        output: Option<PathBuf>,
        #[arg(long)]
        json: bool,
        /// Replace the output if it exists (refused otherwise: it may be a recording).
        #[arg(long)]
        force: bool,
    },
    /// Build training sets (ACT HDF5, LeRobot v3.0 or v2.1) from recordings.
    Build(Box<BuildArgs>),
    /// Merge the LeRobot v3.0 outputs of `host build --shard i/n` into one dataset
    /// (global episode indices and statistics; the same bytes as one build of the
    /// whole input).
    ///
    /// Shards are the build output folders (or their `lerobot/`), in any order; they
    /// must have been built with the same options. Writes OUT/lerobot.
    Merge {
        /// The shards' output folders (`host build -o`), e.g. ds/shard*.
        #[arg(required = true)]
        shards: Vec<PathBuf>,
        /// Output folder (OUT/lerobot must not exist).
        #[arg(short, long)]
        out: PathBuf,
    },
    /// Convert a LeRobot v3.0 dataset into ACT HDF5, for `policy train --data OUT/act`.
    ///
    /// Reads LEROBOT_DIR (the folder holding meta/info.json, data/ and videos/, or a
    /// `host build` output holding lerobot/) and writes, as `host build --format act`:
    ///   OUT/act/episode_N.hdf5       one per episode, N = the dataset's episode_index
    ///   OUT/act/dataset_stats.json   ACT's normalisation statistics
    ///
    /// Example:
    ///   host convert ds/lerobot --out ds2
    ///   policy train --data ds2/act ...
    ///
    /// What goes where:
    ///   observation.state (14)                 -> /observations/qpos
    ///   observation.velocity (14)              -> /observations/qvel (zeros if absent)
    ///   observation.environment_state (6),
    ///     else observation.force (6)           -> /observations/force
    ///   action (14)                            -> /action
    ///   observation.images.left/right (video)  -> /observations/images/left/right (RGB)
    ///   timestamp                              -> /observations/t_ns (ns from the
    ///                                             episode's first frame)
    /// (state, velocity and action: 7 instead of 14 for one arm, `host build --arms`)
    ///
    /// Every episode is kept, failures too, as `host build` keeps them (--success-only
    /// drops them). The attributes (action convention, F/T window, ...) come from
    /// info.json's forceact block; a dataset without it gets `unknown` ones and a
    /// warning: give --action so that `policy train` accepts it. The arms (the `arms`
    /// attribute) are forceact.arms; without it, 14 values are both arms and 7 need
    /// --arms psm1 or --arms psm2.
    ///
    /// Exit status 0 when every episode converted, 2 otherwise; a missing or misshaped
    /// key is named, with what the dataset has instead.
    #[command(verbatim_doc_comment)]
    Convert(ConvertArgs),
    /// Rollouts to the paper's Tables I/II and Figures 3/4 (PNG, SVG, Markdown, CSV).
    Report(host::report::ReportArgs),
    /// Write rosbag2's metadata.yaml into a session folder, so `ros2 bag info` and
    /// `ros2 bag play` (and rosbag2 readers such as `rosbags`) open it as one bag.
    ///
    /// daq writes it while recording; run this after `host recover`, or for a session
    /// recorded before daq did. Unfinished files are left out and named.
    Rosbag {
        /// The session folder (the one holding session.json and the MCAP files).
        dir: PathBuf,
        /// Replace a metadata.yaml that forceact did not write.
        #[arg(long)]
        force: bool,
        /// Instead, write a copy of the session as a bag under dvrk_ros2's own topic
        /// names and types into --out (`/PSM1/measured_js` with six joints,
        /// `/PSM1/jaw/measured_js`, `crtk_msgs/OperatingState`, commands as
        /// `/PSM1/servo_jp` + `/PSM1/jaw/servo_jp`), for tools written for a dVRK's
        /// ROS 2 bags.
        #[arg(long, requires = "out")]
        dvrk_names: bool,
        /// Where the --dvrk-names copy goes (a new or empty folder).
        #[arg(long, requires = "dvrk_names")]
        out: Option<PathBuf>,
    },
    /// Write a synthetic session (values are known functions of time), for tests and
    /// benchmarks.
    Synth {
        /// Parent folder; the session folder is created inside.
        #[arg(short, long)]
        out: PathBuf,
        #[arg(long, default_value = "synth")]
        session: String,
        #[arg(long, default_value_t = 2)]
        episodes: u32,
        /// Seconds per episode.
        #[arg(long, default_value_t = 2.0)]
        duration: f64,
        /// Image size WIDTHxHEIGHT.
        #[arg(long, default_value = "32x24")]
        size: String,
        /// Textured images (camera-like JPEG sizes) instead of solid colours.
        #[arg(long)]
        textured: bool,
    },
}

#[derive(Args, Debug)]
struct ValidateArgs {
    /// MCAP files or session folders.
    #[arg(required = true)]
    paths: Vec<PathBuf>,
    /// Nominal PSM joint rate, Hz.
    #[arg(long, default_value_t = 100.0)]
    joint_hz: f64,
    /// Nominal camera rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    camera_hz: f64,
    /// Accepted F/T rate range, Hz, as MIN:MAX.
    #[arg(long, default_value = "100:7500")]
    ft_hz: String,
    /// Allowed relative deviation of joint and camera rates.
    #[arg(long, default_value_t = 0.2)]
    rate_tolerance: f64,
    /// Stereo pairing tolerance, milliseconds.
    #[arg(long, default_value_t = 10.0)]
    stereo_tolerance_ms: f64,
    /// Treat unlabelled episodes as errors.
    #[arg(long)]
    require_label: bool,
    /// Fail an episode when a device lost more than this share of a stream, percent
    /// (samples it sent that never reached daq: F/T sequence gaps, arm Timestamp gaps).
    #[arg(long, default_value_t = 2.0, value_name = "PERCENT")]
    max_device_loss: f64,
    /// Print findings as JSON.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct ConvertArgs {
    /// The LeRobot v3.0 dataset: the folder holding meta/, data/ and videos/.
    #[arg(value_name = "LEROBOT_DIR")]
    input: PathBuf,
    /// Output folder; OUT/act is created (it must not exist or be empty).
    #[arg(short, long)]
    out: PathBuf,
    /// What the dataset's action is, when info.json does not say (a dataset not written
    /// by host build): `next-measured` (the measured joints at the next frame) or
    /// `setpoint` (the commanded joints). Refused if it contradicts the dataset.
    #[arg(long, value_parser = ["next-measured", "setpoint"])]
    action: Option<String>,
    /// Which arms the dataset's state and action hold, when info.json does not say (no
    /// forceact.arms): a 7-wide dataset needs psm1 or psm2 (a 14-wide one is taken as
    /// both). Refused if it contradicts the dataset.
    #[arg(long, value_parser = ["both", "psm1", "psm2"])]
    arms: Option<String>,
    /// Only episodes labelled success (forceact/label), as `host build --success-only`.
    #[arg(long)]
    success_only: bool,
    /// Value of the ACT `sim` attribute (as `host build --act-sim`).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    act_sim: bool,
    /// Worker threads (default: all cores).
    #[arg(short, long)]
    jobs: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

#[derive(Args, Debug)]
struct BuildArgs {
    /// MCAP files or folders (searched recursively; session.json labels are used).
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output folder (act/, lerobot/, build_report.json).
    #[arg(short, long)]
    out: PathBuf,
    #[arg(long, value_enum, default_value_t = Format::Both)]
    format: Format,
    /// F/T moving-average window: `50ms`, `0.05s` (seconds) or `40` (samples).
    #[arg(long, default_value = "50ms")]
    ft_window: String,
    /// Stereo pairing tolerance, milliseconds.
    #[arg(long, default_value_t = 10.0)]
    stereo_tolerance_ms: f64,
    /// What the action is: `next-measured` (the follower's measured joints at the next
    /// frame; the paper's) or `setpoint` (the arms' setpoint_js at the frame: what they
    /// were commanded, as ALOHA and most dVRK projects use).
    #[arg(long, default_value = "next-measured", value_parser = ["next-measured", "setpoint"])]
    action: String,
    /// Which arms' joints the state, velocity and action hold: `both` (14 values, PSM1
    /// then PSM2; the paper's), `psm1` or `psm2` (7 values, that arm alone). Use one arm
    /// when only one moves (the sim's expert drives PSM1, and many tasks use one PSM):
    /// the policy then neither sees nor commands the idle arm. A rig with one PSM needs
    /// psm1 or psm2, as does a recording in which one arm's joints are missing. Written
    /// into the dataset as `arms` (ACT attribute, LeRobot info.json forceact.arms).
    #[arg(long, default_value = "both", value_parser = ["both", "psm1", "psm2"])]
    arms: String,
    /// A device's latency, SOURCE=MS (SOURCE: ft, psm1, psm2 or camera; repeat for
    /// more), used instead of the one the recording says daq took off its stamps (the
    /// rig file's `latency_ms`): the device's samples move by the difference before
    /// they are aligned. For a latency measured after the recording.
    #[arg(long, value_name = "SOURCE=MS", value_parser = parse_latency)]
    latency: Vec<(Source, u64)>,
    /// Resize images to WIDTHxHEIGHT (default: keep the camera's size).
    #[arg(long)]
    resize: Option<String>,
    /// Only episodes labelled success.
    #[arg(long)]
    success_only: bool,
    /// Refuse an episode in which a device lost more than this share of a stream,
    /// percent (as `host validate --max-device-loss`).
    #[arg(long, default_value_t = 2.0, value_name = "PERCENT")]
    max_device_loss: f64,
    /// Only these sessions (repeatable).
    #[arg(long = "session")]
    sessions: Vec<String>,
    /// Only these labels (repeatable): success, failure, unlabelled, discarded.
    #[arg(long = "label")]
    labels: Vec<String>,
    /// Build part I of N (0-based), e.g. `--shard $SLURM_ARRAY_TASK_ID/$N`.
    #[arg(long)]
    shard: Option<String>,
    /// Dataset frame rate written to LeRobot metadata.
    #[arg(long, default_value_t = 30)]
    fps: u32,
    /// Task string (LeRobot tasks).
    #[arg(long, default_value = "tissue retraction")]
    task: String,
    /// LeRobot v3.0 camera codec: av1 (SVT-AV1, LeRobot's default) or h264 (x264).
    #[arg(long, value_enum, default_value_t = Vcodec::Av1)]
    vcodec: Vcodec,
    /// Video quality: constant rate factor (lower = better and larger; LeRobot's 30).
    #[arg(long, default_value_t = 30)]
    crf: u32,
    /// Key frame every N frames (LeRobot's 2: any frame decodes quickly).
    #[arg(long, default_value_t = 2)]
    gop: u32,
    /// SVT-AV1 speed preset, 0 (slowest) to 13 (LeRobot's 12). AV1 only: refused with
    /// --vcodec h264 (use --x264-preset).
    #[arg(long, default_value_t = 12)]
    svt_preset: u32,
    /// x264 speed preset (x264's default, medium, is what LeRobot's encoder gets). A
    /// faster preset encodes faster and writes larger files at the same --crf (a
    /// little lower quality per byte); the output is H.264 all the same, read by the
    /// same decoders. H.264 only: refused with --vcodec av1.
    #[arg(long, value_enum, default_value_t = X264Preset::Medium)]
    x264_preset: X264Preset,
    /// Share of the successful episodes in the LeRobot v3.0 `validation` split (the last
    /// ones in input order), e.g. 0.2; failures are always their own `failure` split.
    #[arg(long, default_value_t = 0.0, value_name = "SHARE")]
    validation: f64,
    /// Licence on the LeRobot dataset card (a Hugging Face identifier, e.g. cc-by-4.0).
    #[arg(long, default_value = "other")]
    license: String,
    /// Value of the ACT `sim` attribute. Default true: our action is already the next
    /// frame's joints, which is what ACT's loader assumes when sim is true.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    act_sim: bool,
    /// Worker threads (default: all cores).
    #[arg(short, long)]
    jobs: Option<usize>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Only read and decode the inputs (MCAP and CDR, no images, no output): the
    /// baseline of the benchmark.
    #[arg(long)]
    read_only: bool,
    /// With --read-only: also decode (and --resize) every camera frame, as build
    /// does, and drop it: the cost of reading and decoding the whole input.
    #[arg(long, requires = "read_only")]
    decode_images: bool,
}

fn main() -> ExitCode {
    // SVT-AV1 prints its whole configuration at info level for every encoder it opens
    // (two per episode); warnings and errors still show. Set before any thread starts.
    if std::env::var_os("SVT_LOG").is_none() {
        std::env::set_var("SVT_LOG", "2");
    }
    match run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("host: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n) = s.split_once('/').context("--shard takes I/N, e.g. 0/4")?;
    let (i, n): (usize, usize) = (i.trim().parse()?, n.trim().parse()?);
    if n == 0 || i >= n {
        bail!("--shard {s}: need 0 <= I < N");
    }
    Ok((i, n))
}

fn run() -> Result<ExitCode> {
    // Cli::parse(), keeping the matches: whether a flag was given, not only its value.
    let matches = Cli::command().get_matches();
    let cli = Cli::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    if let Some(("build", m)) = matches.subcommand() {
        check_encoder_flags(m);
    }
    match cli.cmd {
        Cmd::Inspect { files, json } => inspect(&files, json),
        Cmd::Validate(args) => validate(&args),
        Cmd::Recover {
            input,
            output,
            json,
            force,
        } => recover(input, output, json, force),
        Cmd::Build(args) => build(*args),
        Cmd::Convert(args) => convert(args),
        Cmd::Merge { shards, out } => {
            let t0 = std::time::Instant::now();
            let s = host::build::merge(&shards, &out)?;
            println!(
                "{} shards, {} episodes ({} frames) -> {} in {:.3} s",
                s.shards,
                s.episodes,
                s.frames,
                out.join("lerobot").display(),
                t0.elapsed().as_secs_f64()
            );
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Synth {
            out,
            session,
            episodes,
            duration,
            size,
            textured,
        } => synth(&out, &session, episodes, duration, &size, textured),
        Cmd::Rosbag {
            dir,
            dvrk_names: true,
            out: Some(out),
            ..
        } => {
            let r = host::dvrk_names::export(&dir, &out)?;
            for (f, why) in &r.skipped {
                eprintln!("left out {f}: {why}");
            }
            if r.undecodable > 0 {
                eprintln!(
                    "{} messages did not decode as their topic's type: copied unchanged",
                    r.undecodable
                );
            }
            println!(
                "{}: {} files, {} messages read, {} written under dvrk_ros2's names",
                r.out.display(),
                r.files.len(),
                r.read,
                r.written
            );
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Rosbag { dir, force, .. } => {
            let s = host::rosbag::write_metadata(&dir, force)?;
            for (f, why) in &s.skipped {
                eprintln!("left out {f}: {why}");
            }
            println!(
                "{}: {} files, {} messages",
                s.metadata.display(),
                s.files.len(),
                s.messages
            );
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Report(args) => {
            host::report::run(&args)?;
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn inspect(files: &[PathBuf], json: bool) -> Result<ExitCode> {
    let mut bad = false;
    for f in files {
        let s = host::read::scan_file(f, None)?;
        bad |= s.error.is_some() && s.channels.is_empty();
        if json {
            println!("{}", serde_json::to_string_pretty(&s)?);
        } else {
            println!("{}", host::check::inspect_text(&s));
        }
    }
    Ok(if bad {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}

fn validate(a: &ValidateArgs) -> Result<ExitCode> {
    let (lo, hi) = a.ft_hz.split_once(':').context("--ft-hz takes MIN:MAX")?;
    let ex = Expect {
        ft_hz: (lo.parse()?, hi.parse()?),
        joint_hz: a.joint_hz,
        camera_hz: a.camera_hz,
        rate_tolerance: a.rate_tolerance,
        stereo_tolerance_ns: (a.stereo_tolerance_ms * 1e6) as u64,
        require_label: a.require_label,
        max_device_loss: a.max_device_loss / 100.0,
        ..Expect::default()
    };
    let findings = host::check::validate_paths(&a.paths, &ex)?;
    let failed = findings.iter().filter(|f| !f.errors.is_empty()).count();
    if a.json {
        println!("{}", serde_json::to_string_pretty(&findings)?);
    } else {
        for f in &findings {
            let state = if f.errors.is_empty() { "ok" } else { "FAILED" };
            println!("{}: {state}", f.path.display());
            for e in &f.errors {
                println!("  error: {e}");
            }
            for w in &f.warnings {
                println!("  warning: {w}");
            }
        }
        println!("{} checked, {} failed", findings.len(), failed);
    }
    Ok(if failed > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}

fn recover(input: PathBuf, output: Option<PathBuf>, json: bool, force: bool) -> Result<ExitCode> {
    let output = output.unwrap_or_else(|| input.with_extension("recovered.mcap"));
    if output == input {
        bail!("output would overwrite the input");
    }
    if output.exists() && !force {
        bail!(
            "{} exists; give another --output, or --force to replace it",
            output.display()
        );
    }
    // Exit codes and refusals as `daq recover`'s: 2 and nothing left at the output when
    // nothing could be read, 3 when something was lost, 0 when nothing was.
    let rep = match host::recover::recover_file(&input, &output) {
        Ok(r) => r,
        Err(e) => {
            let _ = std::fs::remove_file(&output);
            return Err(e);
        }
    };
    if rep.messages_kept == 0 && rep.metadata_kept == 0 {
        let _ = std::fs::remove_file(&output);
        bail!(
            "{}: nothing readable (no message and no metadata record){}; nothing written",
            input.display(),
            rep.stopped
                .as_ref()
                .or(rep.damage.first())
                .map(|w| format!(" ({w})"))
                .unwrap_or_default()
        );
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        print!("{}: ", output.display());
        print!("{}", rep.text());
    }
    Ok(if rep.lossless() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(3)
    })
}

/// Refuses one codec's preset flag given with the other codec, as clap refuses a
/// conflict (its message and usage, exit status 2): it would change nothing, and a
/// benchmark or script that relies on it would measure the other encoder's default.
fn check_encoder_flags(m: &ArgMatches) {
    let given = |id: &str| m.value_source(id) == Some(ValueSource::CommandLine);
    let codec = m.get_one::<Vcodec>("vcodec").copied();
    let msg = match codec {
        Some(Vcodec::Av1) if given("x264_preset") => {
            "--x264-preset is x264's (--vcodec h264); the AV1 encoder's is --svt-preset"
        }
        Some(Vcodec::H264) if given("svt_preset") => {
            "--svt-preset is SVT-AV1's (--vcodec av1); the H.264 encoder's is --x264-preset"
        }
        _ => return,
    };
    let mut cmd = Cli::command();
    cmd.build();
    cmd.find_subcommand_mut("build")
        .expect("host has a build subcommand")
        .error(clap::error::ErrorKind::ArgumentConflict, msg)
        .exit()
}

/// `--latency SOURCE=MS`.
fn parse_latency(s: &str) -> std::result::Result<(Source, u64), String> {
    schemas::latency::parse_override(s).map_err(|e| e.to_string())
}

/// `--arms` (clap has checked the value already).
fn parse_arms(s: &str) -> Result<Arms> {
    Arms::parse(s).with_context(|| format!("--arms {s:?}: use both, psm1 or psm2"))
}

/// The build's options from its arguments.
fn build_opts(a: BuildArgs) -> Result<BuildOpts> {
    let ft_window = FtWindow::parse(&a.ft_window)
        .with_context(|| format!("--ft-window {:?}: use 50ms, 0.05s or 40", a.ft_window))?;
    let resize = match a.resize {
        None => None,
        Some(s) => {
            let (w, h) = s.split_once('x').context("--resize takes WIDTHxHEIGHT")?;
            Some((w.parse()?, h.parse()?))
        }
    };
    let labels = a
        .labels
        .iter()
        .map(|l| Label::parse(l).with_context(|| format!("--label {l:?} is not a label")))
        .collect::<Result<Vec<_>>>()?;
    if !(0.0..1.0).contains(&a.validation) {
        bail!("--validation {}: a share in [0, 1)", a.validation);
    }
    Ok(BuildOpts {
        inputs: a.inputs,
        out: a.out,
        format: a.format,
        preprocess: PreprocessConfig {
            ft_window,
            stereo_tolerance_ns: (a.stereo_tolerance_ms * 1e6) as u64,
            arms: parse_arms(&a.arms)?,
        },
        action: ActionConvention::parse(&a.action).context("--action")?,
        latency: a.latency,
        resize,
        success_only: a.success_only,
        max_device_loss: a.max_device_loss / 100.0,
        sessions: a.sessions,
        labels,
        shard: a.shard.as_deref().map(parse_shard).transpose()?,
        fps: a.fps,
        task: a.task,
        video: VideoOpts {
            codec: a.vcodec,
            crf: a.crf,
            gop: a.gop,
            preset: a.svt_preset,
            x264_preset: a.x264_preset,
        },
        validation: a.validation,
        license: a.license,
        act_sim: a.act_sim,
        progress: !a.quiet,
    })
}

fn build(a: BuildArgs) -> Result<ExitCode> {
    let (jobs, read_only, decode_images) = (a.jobs, a.read_only, a.decode_images);
    let opts = build_opts(a)?;
    if let Some(j) = jobs {
        rayon::ThreadPoolBuilder::new()
            .num_threads(j)
            .build_global()?;
    }
    let t0 = std::time::Instant::now();
    let found = host::read::discover(&opts.inputs)?;
    let mb: f64 = found
        .iter()
        .filter_map(|f| std::fs::metadata(&f.path).ok())
        .map(|m| m.len() as f64 / 1e6)
        .sum();
    if read_only {
        let msgs = read_inputs(&found, opts.resize, decode_images);
        let dt = t0.elapsed().as_secs_f64();
        println!(
            "read {} files, {mb:.1} MB in {dt:.3} s: {:.1} MB/s ({msgs} F/T+frame messages)",
            found.len(),
            mb / dt
        );
        return Ok(ExitCode::SUCCESS);
    }
    let s = host::build::build(&opts)?;
    let dt = t0.elapsed().as_secs_f64();
    for o in &s.outcomes {
        if let Some(e) = &o.error {
            eprintln!("host: failed: {e}");
        }
    }
    println!(
        "{} episodes converted ({} frames), {} failed, {} skipped by filters -> {} \
         ({mb:.1} MB in {dt:.3} s: {:.1} MB/s, {:.0} frames/s)",
        s.converted,
        s.frames,
        s.failed,
        s.skipped_by_filter,
        opts.out.display(),
        mb / dt,
        s.frames as f64 / dt
    );
    Ok(if s.failed > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    })
}

fn convert(a: ConvertArgs) -> Result<ExitCode> {
    if let Some(j) = a.jobs {
        rayon::ThreadPoolBuilder::new()
            .num_threads(j)
            .build_global()?;
    }
    let opts = host::build::ConvertOpts {
        action: a
            .action
            .as_deref()
            .map(|s| ActionConvention::parse(s).context("--action"))
            .transpose()?,
        arms: a.arms.as_deref().map(parse_arms).transpose()?,
        act_sim: a.act_sim,
        success_only: a.success_only,
        progress: !a.quiet,
        ..host::build::ConvertOpts::new(a.input, a.out.clone())
    };
    let t0 = std::time::Instant::now();
    let s = host::build::lerobot_to_act(&opts)?;
    for w in &s.warnings {
        eprintln!("host convert: warning: {w}");
    }
    println!(
        "{} episodes ({} frames{}) of {} -> {} in {:.3} s",
        s.episodes.len(),
        s.frames,
        if s.skipped > 0 {
            format!(", {} not labelled success left out", s.skipped)
        } else {
            String::new()
        },
        s.dataset.display(),
        a.out.join("act").display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}

/// `build --read-only`, the benchmark's baseline: reads (and with `decode_images`
/// decodes, at `size` if given) every input and drops it; returns the F/T and left
/// frame messages read.
fn read_inputs(
    found: &[host::read::Found],
    size: Option<(u32, u32)>,
    decode_images: bool,
) -> usize {
    use rayon::prelude::*;
    found
        .par_iter()
        .map(|f| {
            let Ok((_, st)) = host::read::load(&f.path, true) else {
                return 0;
            };
            if decode_images {
                let frames: Vec<_> = st.input.left.iter().chain(&st.input.right).collect();
                // The build's per-thread decoder, into a reused buffer.
                frames.par_iter().for_each_init(Vec::new, |out, fr| {
                    if let host::read::FrameData::Jpeg(b) = &*fr.image {
                        let _ = std::hint::black_box(schemas::frames::with_decoder(|d| {
                            let wh = size.map_or_else(|| d.dimensions(b), Ok)?;
                            out.resize(wh.0 as usize * wh.1 as usize * 3, 0);
                            d.decode_into(b, wh, true, out)
                        }));
                    }
                });
            }
            st.input.wrench.len() + st.input.left.len()
        })
        .sum()
}

fn synth(
    out: &std::path::Path,
    session: &str,
    episodes: u32,
    duration: f64,
    size: &str,
    textured: bool,
) -> Result<ExitCode> {
    let (w, h) = size.split_once('x').context("--size takes WIDTHxHEIGHT")?;
    let specs: Vec<host::synth::SynthSpec> = (0..episodes)
        .map(|i| host::synth::SynthSpec {
            episode: i,
            t0_ns: 1_700_000_000_000_000_000 + i as u64 * 1_000_000_000_000,
            duration_s: duration,
            width: w.parse().unwrap_or(32),
            height: h.parse().unwrap_or(24),
            textured,
            label: if i % 2 == 0 {
                Label::Success
            } else {
                Label::Failure
            },
            ..Default::default()
        })
        .collect();
    let dir = host::synth::write_session(out, session, &specs)?;
    println!("{}", dir.display());
    Ok(ExitCode::SUCCESS)
}
