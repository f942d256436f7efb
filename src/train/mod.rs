//! Training: the paper's overlap-supervised triplet recipe on the inference engine's own layers
//! (`model::backward`), Adam, tuples drawn from overlap ground truth, checkpoints that
//! `describe`, `eval` and `serve` load.

pub mod adam;
pub mod loss;

pub use adam::Adam;
pub use loss::triplet_loss;
