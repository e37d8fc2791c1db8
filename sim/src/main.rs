//! `sim`: the forceact rig simulator.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

use sim::expert::{run_expert, ExpertConfig, Feel, NetRig};
use sim::world::Material;
use sim::{Scenario, Sim};

/// Rig simulator: ATI Net F/T (RDT/UDP 49152 + netftapi2.xml; optionally its CAN board
/// over cannelloni UDP and its serial controller on a pty), dVRK sawSocketStreamer
/// PSM1/PSM2 (telemetry to UDP 48051/48052), stereo MJPEG camera and a tissue-retraction
/// world, all on loopback.
///
/// Dry run with every default: `sim run`   (then, in another shell: `sim expert`)
#[derive(Parser, Debug)]
#[command(name = "sim", version, about, long_about)]
struct Cli {
    #[command(subcommand)]
    cmd: Option<Cmd>,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Start the simulator (all devices, loopback defaults) and run until Ctrl-C.
    ///
    /// Defaults: RDT 127.0.0.1:49152, ATI HTTP 127.0.0.1:8080/netftapi2.xml,
    /// streamerPSM1 → 127.0.0.1:48051, streamerPSM2 → 127.0.0.1:48052,
    /// teleopPSM1/2 → 127.0.0.1:48061/48062, camera http://127.0.0.1:8090/left and /right,
    /// control http://127.0.0.1:8787/.
    Run {
        /// Scenario TOML (every field optional; see `sim scenario`).
        #[arg(short, long)]
        scenario: Option<PathBuf>,
        /// Seed of the first episode.
        #[arg(long)]
        seed: Option<u64>,
        /// Material of the first episode.
        #[arg(long)]
        material: Option<Material>,
        /// RDT output rate, Hz (1..7000).
        #[arg(long)]
        ati_rate: Option<f64>,
        /// Quantise the RDT rate to 7000/N.
        #[arg(long)]
        ati_quantize: bool,
        /// Also serve the NETCANOEM board over cannelloni UDP on this address
        /// (e.g. 127.0.0.1:0; printed as `ati_can`).
        #[arg(long)]
        ati_can: Option<String>,
        /// Also serve the F/T controller (ASCII) on a pseudo-terminal (its path is
        /// printed as `ati_serial`).
        #[arg(long)]
        ati_serial: bool,
        /// Disable the camera.
        #[arg(long)]
        no_camera: bool,
        /// Stop after this many seconds (0 = run until Ctrl-C).
        #[arg(long, default_value_t = 0.0)]
        duration: f64,
    },
    /// Drive a running simulator with the scripted expert over UDP, like teleoperation.
    Expert {
        /// Control endpoint of the running simulator.
        #[arg(long, default_value = "127.0.0.1:8787")]
        control: SocketAddr,
        /// Episodes to run.
        #[arg(short = 'n', long, default_value_t = 1)]
        episodes: u32,
        /// Seed of the first episode (then +1 per episode).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Material.
        #[arg(long, default_value = "seen")]
        material: Material,
        /// Where to feel force: `rdt` takes the RDT stream (one client at a time);
        /// `control` leaves it to a recorder.
        #[arg(long, value_enum, default_value_t = Feel::Rdt)]
        feel: Feel,
        /// Streamers to command PSM1 and PSM2 through.
        #[arg(long, default_value = "teleopPSM1")]
        psm1_streamer: String,
        /// Streamer for PSM2.
        #[arg(long, default_value = "teleopPSM2")]
        psm2_streamer: String,
        /// Do not start episodes: run the expert in the current one.
        #[arg(long)]
        no_episode: bool,
    },
    /// Print the default scenario as TOML.
    Scenario,
}

fn main() -> Result<()> {
    init_tracing();
    let cli = Cli::parse();
    match cli.cmd.unwrap_or(Cmd::Run {
        scenario: None,
        seed: None,
        material: None,
        ati_rate: None,
        ati_quantize: false,
        ati_can: None,
        ati_serial: false,
        no_camera: false,
        duration: 0.0,
    }) {
        Cmd::Run {
            scenario,
            seed,
            material,
            ati_rate,
            ati_quantize,
            ati_can,
            ati_serial,
            no_camera,
            duration,
        } => {
            let mut sc = match scenario {
                Some(p) => {
                    Scenario::from_file(&p).with_context(|| format!("scenario {}", p.display()))?
                }
                None => Scenario::default(),
            };
            if let Some(s) = seed {
                sc.episode.seed = s;
            }
            if let Some(m) = material {
                sc.episode.material = m;
            }
            if let Some(r) = ati_rate {
                sc.ati.rate_hz = r;
            }
            sc.ati.quantize |= ati_quantize;
            if let Some(a) = ati_can {
                sc.ati.can_addr = a;
            }
            sc.ati.serial |= ati_serial;
            if no_camera {
                sc.camera.enabled = false;
            }
            serve(sc, duration)
        }
        Cmd::Expert {
            control,
            episodes,
            seed,
            material,
            feel,
            psm1_streamer,
            psm2_streamer,
            no_episode,
        } => {
            let cfg = ExpertConfig::default();
            let streamers = [psm1_streamer.as_str(), psm2_streamer.as_str()];
            let mut ok = 0;
            for i in 0..episodes.max(1) {
                let s = seed + i as u64;
                if !no_episode {
                    start_episode(control, s, material)?;
                }
                if expert_episode(control, feel, streamers, s, material, &cfg)? {
                    ok += 1;
                }
            }
            eprintln!("success {ok}/{}", episodes.max(1));
            Ok(())
        }
        Cmd::Scenario => {
            print!("{}", toml::to_string_pretty(&Scenario::default())?);
            Ok(())
        }
    }
}

fn init_tracing() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// `sim run`: serves `sc` for `duration` seconds (0: until shutdown), printing the ports.
fn serve(sc: Scenario, duration: f64) -> Result<()> {
    let mut sim = Sim::start(sc).context("starting the simulator")?;
    let p = sim.ports().clone();
    println!("{}", serde_json::to_string_pretty(&p)?);
    // Ctrl-C ends the process (the simulator keeps nothing worth saving).
    let flag = sim.shared().shutdown.clone();
    if duration > 0.0 {
        let end = std::time::Instant::now() + Duration::from_secs_f64(duration);
        while std::time::Instant::now() < end && !flag.load(Ordering::Relaxed) {
            std::thread::sleep(Duration::from_millis(50));
        }
    } else {
        sim.wait();
    }
    sim.shutdown();
    Ok(())
}

/// Starts episode `seed` of `material` through the control endpoint.
fn start_episode(control: SocketAddr, seed: u64, material: Material) -> Result<()> {
    let body = serde_json::json!({"seed": seed, "material": material});
    let (st, b) = sim::http::request(
        control,
        "POST",
        "/episode/start",
        body.to_string().as_bytes(),
        Duration::from_secs(2),
    )?;
    if st != 200 {
        bail!("episode start: {st} {}", String::from_utf8_lossy(&b));
    }
    Ok(())
}

/// Runs the expert through the streamers in the current episode, stops the episode and
/// prints one JSON line; returns the judge's success.
fn expert_episode(
    control: SocketAddr,
    feel: Feel,
    streamers: [&str; 2],
    seed: u64,
    material: Material,
    cfg: &ExpertConfig,
) -> Result<bool> {
    let mut rig = NetRig::connect(control, feel, streamers)?;
    if !rig.wait_telemetry(cfg.arm, Duration::from_secs(2)) {
        bail!("no telemetry from {}", streamers[0]);
    }
    let report = run_expert(&mut rig, seed, cfg)?;
    drop(rig);
    let (_, b) = sim::http::request(
        control,
        "POST",
        "/episode/stop",
        b"",
        Duration::from_secs(2),
    )?;
    let outcome: serde_json::Value = serde_json::from_slice(&b)?;
    println!(
        "{}",
        serde_json::json!({"seed": seed, "material": material, "expert": report, "outcome": outcome})
    );
    Ok(outcome["success"] == true)
}
