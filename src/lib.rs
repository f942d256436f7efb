//! overlapd: LiDAR place recognition with OverlapTransformer (Ma et al., "OverlapTransformer: An
//! Efficient and Yaw-Angle-Invariant Transformer Network for LiDAR-Based Place Recognition",
//! RA-L 2022).
//!
//! The data path: bytes -> [`scan::decode`] -> [`scan::project`] -> [`model::Model`] ->
//! 256-float descriptors. See ARCHITECTURE.md for the whole service.

pub mod api;
pub mod clock;
pub mod engine;
pub mod error;
pub mod eval;
pub mod fuzzing;
pub mod index;
pub mod model;
pub mod pose;
pub mod profile;
pub mod scan;
pub mod sim;
pub mod simd;
pub mod store;
pub mod train;

pub use error::{Error, Result};
