//! The `daq` command line: `daq record`, `daq check`, `daq recover`.

use crate::config::RigConfig;
use crate::live::Live;
use crate::rig::Rig;
use crate::session::hooks::EpisodeHooks;
use crate::session::{self, SessionOptions};
use anyhow::Context;
use clap::{Parser, Subcommand};
use schemas::sim_api::{EpisodeSpec, Material, Ranges};
use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::{Arc, Mutex};

#[derive(Parser, Debug)]
#[command(
    name = "daq",
    version,
    about = "forceact acquisition: record force-aware demonstrations"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Record a session: one MCAP per episode, live monitor, keys / socket / stdin control.
    ///
    /// Keys (terminal): s start/stop, d discard, y success, n failure, q quit.
    /// Lines (stdin whenever the monitor is off, and <out>/<session>/control.sock): start,
    /// stop, discard, success, failure, status, quit; one reply line each.
    Record(Box<RecordArgs>),
    /// Parse and check a rig file, print it with every default filled in.
    Check {
        #[arg(long)]
        rig: PathBuf,
    },
    /// Rewrite the readable part of an unfinished MCAP (crash, kill, full disk) as a
    /// complete one. Exit status as `host recover`: 0 nothing lost, 3 recovered with
    /// losses, 1 nothing readable or an error.
    Recover {
        input: PathBuf,
        output: PathBuf,
        /// Replace OUTPUT if it exists (refused otherwise: it may be a recording).
        #[arg(long)]
        force: bool,
    },
}

#[derive(clap::Args, Debug)]
struct RecordArgs {
    /// The rig file (TOML), e.g. daq/rigs/stanford-dvrk.toml.
    #[arg(long, conflicts_with = "sim", required_unless_present = "sim")]
    rig: Option<PathBuf>,
    /// The built-in simulated rig: starts the simulator in this process on loopback
    /// (ephemeral ports) and records it through the real drivers. Implies the scripted
    /// expert unless --no-expert.
    #[arg(long)]
    sim: bool,
    /// With --sim: do not drive episodes with the scripted expert.
    #[arg(long, requires = "sim")]
    no_expert: bool,
    /// With --sim: the fraction of episodes (0 to 1) in which the scripted expert shows a
    /// recovery: it closes the jaws on air just above the flap, opens them and goes on
    /// down to the grasp (the episode still ends in a success). Demonstrations for a
    /// policy that must learn to try again after a missed grasp.
    #[arg(long, default_value_t = 0.0, value_name = "FRACTION",
          conflicts_with = "no_expert", value_parser = fraction)]
    expert_recoveries: f64,
    /// With --sim: how far the scripted expert goes on pressing into the tissue after it
    /// feels the contact, before it closes the jaws, mm, as MIN,MAX or one value (0 to 3;
    /// default 0: it closes at the first felt contact).
    #[arg(long, value_name = "MIN,MAX", conflicts_with = "no_expert")]
    expert_press_mm: Option<String>,
    /// With --sim: how long the scripted expert holds the flap up at the end, s, as
    /// MIN,MAX or one value (1 to 30; default 2.5,4). Demonstrations as long as the
    /// rollouts show a policy what to do until the end.
    #[arg(long, value_name = "MIN,MAX", conflicts_with = "no_expert")]
    expert_hold_s: Option<String>,
    /// With --sim: RDT rate of the simulated F/T sensor, Hz (up to 7000).
    #[arg(long, default_value_t = 800.0, requires = "sim")]
    sim_rate: f64,
    /// With --sim: no simulated camera (wrench and joints only; saves the JPEG work).
    #[arg(long, requires = "sim")]
    no_camera: bool,
    /// With --sim: how daq reaches the simulated arms, `streamer` (sawSocketStreamer,
    /// UDP JSON) or `ros2` (dvrk_ros2's CRTK topics over DDS, in ROS domain
    /// ROS_DOMAIN_ID or 0, under a namespace of this process's own).
    #[arg(long, value_enum, default_value = "streamer", requires = "sim")]
    sim_arms: crate::config::PsmTransport,
    /// With --sim: publish the simulated F/T to ROS 2 as WrenchStamped on this topic
    /// (what `[ati] ros2_topic` does for a rig file), e.g. /netft_data.
    #[arg(long, value_name = "TOPIC", requires = "sim")]
    sim_ft_topic: Option<String>,
    /// With --sim: seed of the first simulated episode (episode k uses seed + k): the
    /// tissue's position, orientation and height are drawn from it.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// With --sim: the simulated tissue, `seen` (55 kPa, the demonstrations' tissue) or
    /// `unseen` (151 kPa, the paper's generalisation test).
    #[arg(long, default_value = "seen", requires = "sim")]
    sim_material: Material,
    /// With --sim: where the tissue may lie, as a preset: `paper` (x, y ±15 mm, yaw
    /// ±30°, height ±10 mm), `small` (x, y ±3 mm, yaw ±5°, height fixed at 0), `height`
    /// (x, y, yaw fixed at 0, height ±10 mm) or `fixed` (everything 0). The --sim-*-mm /
    /// --sim-yaw-deg options below override single axes. Each episode's pose is drawn
    /// from its seed within these ranges; they are written into every episode's metadata.
    /// [default: paper]
    #[arg(long, value_name = "PRESET")]
    sim_ranges: Option<RangesPreset>,
    /// With --sim: range of the board's x offset, mm, as MIN,MAX (e.g. `-3,3`), or one
    /// value for a fixed offset (e.g. `0`).
    #[arg(long, allow_hyphen_values = true, value_name = "MIN,MAX")]
    sim_x_mm: Option<String>,
    /// With --sim: range of the board's y offset, mm (MIN,MAX or one value).
    #[arg(long, allow_hyphen_values = true, value_name = "MIN,MAX")]
    sim_y_mm: Option<String>,
    /// With --sim: range of the board's yaw, degrees (MIN,MAX or one value).
    #[arg(long, allow_hyphen_values = true, value_name = "MIN,MAX")]
    sim_yaw_deg: Option<String>,
    /// With --sim: range of the board's height offset, mm (MIN,MAX or one value).
    #[arg(long, allow_hyphen_values = true, value_name = "MIN,MAX")]
    sim_height_mm: Option<String>,
    /// Unattended: record N episodes of --duration seconds, then quit.
    #[arg(long)]
    episodes: Option<u32>,
    /// Unattended: seconds per episode. With the scripted expert an episode runs on
    /// until the retraction's hold ends (about 15 s; at most 20 s more).
    #[arg(long, default_value_t = 10.0)]
    duration: f64,
    /// Unattended: seconds between episodes.
    #[arg(long, default_value_t = 1.0)]
    pause: f64,
    /// Root folder of the recordings (overrides session.output_dir).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Session name (default: the date and time, YYYYMMDD-HHMMSS).
    #[arg(long)]
    session: Option<String>,
    /// Who records (overrides session.operator; written into every episode).
    #[arg(long)]
    operator: Option<String>,
    /// The tissue phantom (overrides session.tissue; written into every episode).
    #[arg(long)]
    tissue: Option<String>,
    /// Folder of the shared-memory rings (overrides session.ring_dir).
    #[arg(long)]
    ring_dir: Option<PathBuf>,
    /// Share the session with this lab group, a name or a number (overrides
    /// session.group): its members may read the rings and recordings and drive the
    /// control socket; commanding the arm stays with you.
    #[arg(long, value_name = "GROUP", value_parser = crate::ring::group::LabGroup::resolve)]
    group: Option<crate::ring::group::LabGroup>,
    /// Refuse to start, and end, an episode below this much free disk, MiB (overrides
    /// recorder.min_free_mib).
    #[arg(long)]
    min_free_mib: Option<u64>,
    /// Also record the arms under dvrk_ros2's own topic names and types (/PSM1/measured_js
    /// and /PSM1/jaw/measured_js, /PSM1/setpoint_js, /PSM1/measured_cp,
    /// /PSM1/operating_state, /PSM1/servo_jp, ...), beside forceact's, so the lab's tools
    /// written for bags of a dVRK on ROS 2 find them (sets recorder.dvrk_names).
    #[arg(long)]
    dvrk_names: bool,
    /// SCHED_FIFO priority of the driver threads, 1-99, or 0 for the normal scheduler
    /// (overrides session.rt_priority, default 40). Needs CAP_SYS_NICE or LimitRTPRIO;
    /// without, a warning and the drivers run normally.
    #[arg(long, value_parser = clap::value_parser!(i32).range(0..=99))]
    rt_priority: Option<i32>,
    /// Plain status lines even when stdout is a terminal.
    #[arg(long)]
    no_tui: bool,
}

/// Named sets of randomisation ranges (`--sim-ranges`), the rungs of the sanity ladder.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum RangesPreset {
    /// The paper's ranges (`Ranges::default()`).
    Paper,
    /// x, y ±3 mm, yaw ±5°, height fixed.
    Small,
    /// Height alone (the paper's ±10 mm); x, y, yaw fixed.
    Height,
    /// Every axis fixed at 0.
    Fixed,
}

impl RangesPreset {
    fn ranges(self) -> Ranges {
        let paper = Ranges::default();
        let zero = [0.0, 0.0];
        match self {
            RangesPreset::Paper => paper,
            RangesPreset::Small => Ranges {
                x_mm: [-3.0, 3.0],
                y_mm: [-3.0, 3.0],
                yaw_deg: [-5.0, 5.0],
                height_mm: zero,
            },
            RangesPreset::Height => Ranges {
                x_mm: zero,
                y_mm: zero,
                yaw_deg: zero,
                height_mm: paper.height_mm,
            },
            RangesPreset::Fixed => Ranges {
                x_mm: zero,
                y_mm: zero,
                yaw_deg: zero,
                height_mm: zero,
            },
        }
    }
}

/// Parses one axis, `MIN,MAX` or a single value (a fixed axis); refuses NaN, infinities
/// and MIN > MAX, naming the option.
fn parse_range(option: &str, text: &str) -> anyhow::Result<[f64; 2]> {
    let num = |s: &str| -> anyhow::Result<f64> {
        let v: f64 = s.trim().parse().map_err(|_| {
            anyhow::anyhow!("{option} {text:?}: {s:?} is not a number; give MIN,MAX, e.g. -3,3")
        })?;
        if !v.is_finite() {
            anyhow::bail!("{option} {text:?}: {s:?} is not a finite number");
        }
        Ok(v)
    };
    let r = match text.split_once(',') {
        Some((a, b)) => [num(a)?, num(b)?],
        None => {
            let v = num(text)?;
            [v, v]
        }
    };
    if r[0] > r[1] {
        anyhow::bail!(
            "{option} {text:?}: MIN {} is above MAX {}; give MIN,MAX",
            r[0],
            r[1]
        );
    }
    Ok(r)
}

/// A fraction, 0 to 1 (`--expert-recoveries`).
fn fraction(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("{s}: a fraction from 0 to 1 (e.g. 0.25)")),
    }
}

/// The session's ranges: the preset, then each axis given on the command line.
fn sim_ranges(a: &RecordArgs) -> anyhow::Result<Ranges> {
    let given = [&a.sim_x_mm, &a.sim_y_mm, &a.sim_yaw_deg, &a.sim_height_mm];
    if !a.sim
        && (a.expert_recoveries != 0.0 || a.expert_press_mm.is_some() || a.expert_hold_s.is_some())
    {
        anyhow::bail!(
            "--expert-recoveries, --expert-press-mm and --expert-hold-s shape the simulated \
             rig's scripted expert; they go with --sim, not with a rig file"
        );
    }
    if !a.sim && (a.sim_ranges.is_some() || given.iter().any(|g| g.is_some())) {
        // Checked here, not by clap: `requires = "sim"` is met by the flag's default.
        anyhow::bail!(
            "--sim-ranges, --sim-x-mm, --sim-y-mm, --sim-yaw-deg and --sim-height-mm place \
             the simulated tissue; they go with --sim, not with a rig file"
        );
    }
    let mut r = a.sim_ranges.unwrap_or(RangesPreset::Paper).ranges();
    for (option, given, axis) in [
        ("--sim-x-mm", &a.sim_x_mm, &mut r.x_mm),
        ("--sim-y-mm", &a.sim_y_mm, &mut r.y_mm),
        ("--sim-yaw-deg", &a.sim_yaw_deg, &mut r.yaw_deg),
        ("--sim-height-mm", &a.sim_height_mm, &mut r.height_mm),
    ] {
        if let Some(text) = given {
            *axis = parse_range(option, text)?;
        }
    }
    Ok(r)
}

/// The ranges as one line, for the rig text and the log.
fn describe_ranges(r: &Ranges) -> String {
    format!(
        "x {:?} mm, y {:?} mm, yaw {:?} deg, height {:?} mm",
        r.x_mm, r.y_mm, r.yaw_deg, r.height_mm
    )
}

/// `daq` entry point: a one-line error and exit code 1 on failure.
pub fn main() -> ExitCode {
    // Recordings, logs and session folders belong to the owner and the lab's group,
    // whatever umask the shell had (at 000 another user could drive a session): files
    // 0640, folders 0750; the control socket and the rings are 0600 on their own.
    // SAFETY: umask(2) only swaps the process's file-mode mask.
    unsafe { libc::umask(0o027) };
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            // One line: the cause chain joined.
            let mut msg = e.to_string();
            for c in e.chain().skip(1) {
                let s = c.to_string();
                if !msg.contains(&s) {
                    msg.push_str(": ");
                    msg.push_str(&s);
                }
            }
            crate::logging::stderr_line(&format!("daq: error: {}", msg.replace('\n', " ")));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    match cli.cmd {
        Cmd::Check { rig } => {
            let (cfg, _) = RigConfig::load(&rig)?;
            write!(std::io::stdout(), "{}", toml::to_string_pretty(&cfg)?)?;
            crate::logging::stderr_line(&format!("daq: {} is a valid rig file", rig.display()));
            Ok(ExitCode::SUCCESS)
        }
        Cmd::Recover {
            input,
            output,
            force,
        } => match recover_cmd(&input, &output, force) {
            Ok(code) => Ok(code),
            // As `host recover`: 2 for an error, 3 for a recovery with losses.
            Err(e) => {
                crate::logging::stderr_line(&format!("daq: error: {e:#}"));
                Ok(ExitCode::from(2))
            }
        },
        Cmd::Record(a) => record(*a).map(|()| ExitCode::SUCCESS),
    }
}

/// `daq recover INPUT OUTPUT [--force]`: 0 nothing lost, 3 recovered with losses.
fn recover_cmd(input: &Path, output: &Path, force: bool) -> anyhow::Result<ExitCode> {
    if output == input {
        anyhow::bail!("the output would overwrite the input {}", input.display());
    }
    if output.exists() && !force {
        anyhow::bail!(
            "{} exists; give another output, or --force to replace it",
            output.display()
        );
    }
    let r = match crate::recorder::recover::recover(input, output) {
        Ok(r) => r,
        Err(e) => {
            // Nothing half-written is left where the user asked for a recording.
            let _ = std::fs::remove_file(output);
            anyhow::bail!(e);
        }
    };
    if r.messages == 0 && r.metadata == 0 {
        let _ = std::fs::remove_file(output);
        anyhow::bail!(
            "{}: nothing readable (no message and no metadata record){}; nothing written",
            input.display(),
            r.distrusted
                .as_ref()
                .map(|w| format!(" ({w})"))
                .unwrap_or_default()
        );
    }
    writeln!(
        std::io::stdout(),
        "{} messages, {} metadata records -> {}{}",
        r.messages,
        r.metadata,
        output.display(),
        match (&r.distrusted, &r.unfinished, r.lossy) {
            (Some(why), _, _) => format!(" (read up to a damaged record: {why})"),
            (None, Some(why), _) => format!(
                " (the input was unfinished: {why}; an open chunk, if there was one, is lost)"
            ),
            (None, None, true) => " (a record of the input did not read: the rest is lost)".into(),
            (None, None, false) => String::new(),
        }
    )?;
    Ok(if r.lossy {
        ExitCode::from(3)
    } else {
        ExitCode::SUCCESS
    })
}

fn sim_rig_config() -> RigConfig {
    RigConfig {
        name: "sim".into(),
        ..Default::default()
    }
}

fn record(a: RecordArgs) -> anyhow::Result<()> {
    // Checked before anything starts: a typo must not cost a session.
    let ranges = sim_ranges(&a)?;
    let (mut cfg, rig_toml, cfg_path) = match &a.rig {
        Some(p) => {
            let (cfg, text) = RigConfig::load(p)?;
            (cfg, text, p.clone())
        }
        None => {
            let cfg = sim_rig_config();
            // What the simulator serves, said truly (the TOML below has no [[psm]] or
            // [[camera]]: the simulator sets its devices up in-process).
            let text = format!(
                "# built-in simulated rig (daq record --sim): sim::rig::Sim in-process on \
                 ephemeral loopback ports, RDT at {} Hz, PSM1/PSM2 {} at 100 Hz, {}\n# tissue \
                 pose ranges: {}; material {}; episode k seeded {} + k\n{}",
                a.sim_rate,
                match a.sim_arms {
                    crate::config::PsmTransport::Streamer => "over sawSocketStreamer",
                    crate::config::PsmTransport::Ros2 => "over ROS 2 (dvrk_ros2's CRTK topics)",
                },
                if a.no_camera {
                    "no camera"
                } else {
                    "stereo MJPEG camera"
                },
                describe_ranges(&ranges),
                a.sim_material,
                a.seed,
                toml::to_string(&cfg).unwrap_or_default()
            );
            (cfg, text, PathBuf::from("(built-in sim rig)"))
        }
    };
    if a.sim && !(a.sim_rate > 0.0 && a.sim_rate <= 7000.0) {
        anyhow::bail!("--sim-rate {} must be in (0, 7000]", a.sim_rate);
    }
    if let Some(o) = &a.out {
        cfg.session.output_dir = o.clone();
    }
    if let Some(m) = a.min_free_mib {
        if m > crate::config::MAX_MIN_FREE_MIB {
            anyhow::bail!(
                "--min-free-mib {m} must be at most {}",
                crate::config::MAX_MIN_FREE_MIB
            );
        }
        cfg.recorder.min_free_mib = m;
    }
    if a.dvrk_names {
        cfg.recorder.dvrk_names = true;
    }
    if let Some(r) = &a.ring_dir {
        cfg.session.ring_dir = r.clone();
    }
    if let Some(g) = &a.group {
        cfg.session.group = Some(g.clone());
        cfg.session
            .check_group()
            .map_err(|e| anyhow::anyhow!("--group: {e}"))?;
    }
    if let Some(p) = a.rt_priority {
        cfg.session.rt_priority = p;
    }

    let session = match &a.session {
        Some(s) => {
            if s.is_empty()
                || !s
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
            {
                anyhow::bail!(
                    "--session {s:?}: use letters, digits, '-', '_' and '.' only (it names \
                     files and rings)"
                );
            }
            s.clone()
        }
        None => date_name(schemas::clock::wall_now_ns()),
    };
    let dir = cfg.session.output_dir.join(&session);
    let tui = !a.no_tui && std::io::stdout().is_terminal() && std::io::stdin().is_terminal();
    crate::logging::init(tui, &dir)?;

    let operator = a.operator.clone().unwrap_or(cfg.session.operator.clone());
    let tissue = a.tissue.clone().unwrap_or(cfg.session.tissue.clone());
    crate::drivers::set_driver_priority(cfg.session.rt_priority);
    let (rig, world) = if a.sim {
        start_simulated(&cfg, &session, &a)?
    } else {
        (Rig::start(&cfg, &cfg_path, &session)?, None)
    };
    if let Some(c) = rig.sim_control() {
        tracing::info!("simulator control endpoint http://{c}");
        tracing::info!("tissue pose ranges: {}", describe_ranges(&ranges));
    }
    let opts = SessionOptions {
        session,
        dir,
        operator,
        tissue,
        rig_name: cfg.name.clone(),
        rig_toml,
        episodes: a.episodes,
        duration_s: a.duration,
        pause_s: a.pause,
        world_spec: EpisodeSpec {
            seed: a.seed,
            material: a.sim_material,
            ranges,
        },
        tui,
        // Without the monitor (no terminal, or --no-tui) stdin takes protocol lines.
        stdin_commands: !tui,
    };
    let live = Arc::new(Mutex::new(Live::default()));
    let idx =
        session::run(&cfg, rig, opts, world, live).context("the session ended with an error")?;
    tracing::info!(
        "session {}: {} episode(s) recorded",
        idx.session,
        idx.episodes.len()
    );
    Ok(())
}

/// The built-in simulated rig and its episode hooks (the judge; the expert unless
/// `--no-expert`).
#[cfg(feature = "sim")]
fn start_simulated(
    cfg: &RigConfig,
    session: &str,
    a: &RecordArgs,
) -> anyhow::Result<(Rig, Option<Box<dyn EpisodeHooks>>)> {
    let opts = crate::simulated::SimOptions {
        ati_rate_hz: a.sim_rate,
        camera: !a.no_camera,
        arms: a.sim_arms,
        ft_topic: a.sim_ft_topic.clone().unwrap_or_default(),
    };
    let rig = crate::simulated::start(cfg, session, &opts)?;
    let press_mm = match &a.expert_press_mm {
        Some(text) => {
            let r = parse_range("--expert-press-mm", text)?;
            if r[0] < 0.0 || r[1] > 3.0 {
                anyhow::bail!("--expert-press-mm {text:?}: give millimetres from 0 to 3");
            }
            r
        }
        None => [0.0, 0.0],
    };
    let hold_s = match &a.expert_hold_s {
        Some(text) => {
            let r = parse_range("--expert-hold-s", text)?;
            if r[0] < 1.0 || r[1] > 30.0 {
                anyhow::bail!("--expert-hold-s {text:?}: give seconds from 1 to 30");
            }
            Some(r)
        }
        None => None,
    };
    let hooks = crate::simulated::SimEpisodes::new(
        &rig,
        (!a.no_expert)
            .then(|| crate::simulated::expert::config(a.expert_recoveries, press_mm, hold_s)),
    )
    .map_err(anyhow::Error::msg)?;
    Ok((rig, Some(Box::new(hooks))))
}

#[cfg(not(feature = "sim"))]
fn start_simulated(
    _: &RigConfig,
    _: &str,
    _: &RecordArgs,
) -> anyhow::Result<(Rig, Option<Box<dyn EpisodeHooks>>)> {
    anyhow::bail!(
        "this daq was built without the simulated rig; build it with the `sim` feature \
         (on by default) to use --sim"
    )
}

/// `YYYYMMDD-HHMMSS` (UTC) of a Unix time in ns.
pub fn date_name(unix_ns: u64) -> String {
    let secs = (unix_ns / 1_000_000_000) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil from days (H. Hinnant).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}-{:02}{:02}{:02}",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    #[test]
    fn date_names() {
        assert_eq!(super::date_name(0), "19700101-000000");
        assert_eq!(
            super::date_name(1_765_700_000 * 1_000_000_000),
            "20251214-081320"
        );
    }
}
