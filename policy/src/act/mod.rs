//! ACT written with tch operations.

mod backbone;
mod model;
mod position;
mod transformer;

pub use model::{act_loss, Act, ActInput, ActOutput};
