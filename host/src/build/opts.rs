//! What a build is asked to do: the inputs and filters, the outputs and the preprocessing.
//! Its own module so that every part of the build reads the options without importing
//! the orchestration (`mod.rs`), which imports them all.

use std::path::PathBuf;

use schemas::preprocess::PreprocessConfig;
use schemas::recording::Label;

/// Which outputs to write.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Act,
    Lerobot,
    Both,
}

/// Options of a build.
#[derive(Clone, Debug)]
pub struct BuildOpts {
    pub inputs: Vec<PathBuf>,
    pub out: PathBuf,
    pub format: Format,
    pub preprocess: PreprocessConfig,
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
    pub act_sim: bool,
    pub progress: bool,
}
