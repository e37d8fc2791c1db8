//! What a build is asked to do: the inputs and filters, the outputs and the preprocessing.
//! Its own module so that every part of the build reads the options without importing
//! the orchestration (`mod.rs`), which imports them all.

use std::path::PathBuf;

use schemas::latency::Source;
use schemas::preprocess::{ActionConvention, PreprocessConfig};
use schemas::recording::Label;

pub use super::video::{Vcodec, VideoOpts};

/// Which outputs to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    /// ACT HDF5 (`act/`).
    Act,
    /// LeRobot v3.0 with MP4 cameras (`lerobot/`), what LeRobot >= 0.4 reads.
    Lerobot,
    /// LeRobot v2.1 with PNG cameras (`lerobot/`), for tools pinned to LeRobot <= 0.3.
    #[value(name = "lerobot-v2.1")]
    LerobotV21,
    /// ACT HDF5 and LeRobot v3.0.
    Both,
}

/// Options of a build.
#[derive(Clone, Debug)]
pub struct BuildOpts {
    pub inputs: Vec<PathBuf>,
    pub out: PathBuf,
    pub format: Format,
    pub preprocess: PreprocessConfig,
    /// What the action column is.
    pub action: ActionConvention,
    /// Device latencies to use instead of the recorded ones (`--latency`); the last
    /// given for a source wins.
    pub latency: Vec<(Source, u64)>,
    /// Resize every image to (width, height); `None` keeps the camera's size.
    pub resize: Option<(u32, u32)>,
    pub success_only: bool,
    /// Refuse an episode in which a device lost more than this share of a stream
    /// (0.02 = 2 %, `host validate`'s limit).
    pub max_device_loss: f64,
    pub sessions: Vec<String>,
    pub labels: Vec<Label>,
    /// (i, n): keep the episodes whose index is i modulo n.
    pub shard: Option<(usize, usize)>,
    pub fps: u32,
    pub task: String,
    /// LeRobot v3.0 camera encoding.
    pub video: VideoOpts,
    /// Share of the successful episodes put in LeRobot v3.0's `validation` split (the
    /// last ones in input order); 0 puts them all in `train`.
    pub validation: f64,
    /// The dataset card's `license` (a Hugging Face licence identifier).
    pub license: String,
    pub act_sim: bool,
    pub progress: bool,
}

impl BuildOpts {
    /// `host build INPUTS -o OUT` with every other option at the command line's default.
    pub fn new(inputs: Vec<PathBuf>, out: PathBuf) -> Self {
        BuildOpts {
            inputs,
            out,
            format: Format::Both,
            preprocess: PreprocessConfig::default(),
            action: ActionConvention::default(),
            latency: Vec::new(),
            resize: None,
            success_only: false,
            max_device_loss: 0.02,
            sessions: Vec::new(),
            labels: Vec::new(),
            shard: None,
            fps: 30,
            task: "tissue retraction".into(),
            video: VideoOpts::default(),
            validation: 0.0,
            license: "other".into(),
            act_sim: true,
            progress: true,
        }
    }
}
