//! Evaluation with the paper's protocol: KITTI-layout sequences, overlap ground truth, loop
//! closure and place-recognition metrics, and the report (JSON and plots).

pub mod dataset;
pub mod metrics;
pub mod overlap;
pub mod report;
