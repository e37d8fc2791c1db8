//! ACT written with tch operations.

mod backbone;
mod model;
mod position;
mod transformer;

pub use backbone::{load_pretrained, PretrainedError, ResNet18, PREFIX as BACKBONE_PREFIX};
pub use model::{act_loss, Act, ActInput, ActOutput};
pub use position::sinusoid_table;
