//! The integration tests, one module per file, in one test binary: built and linked once rather
//! than once per file, and their tests run side by side on the test threads. (`tests/cluster.rs`,
//! whose nodes must see each other's writes within a second, is a binary of its own, so that
//! the training tests here do not share its cores.) `cargo test --release --test integration
//! city_e2e::` runs one file's tests.

mod common;

mod bf16_accuracy;
mod city_e2e;
mod cli;
mod eval_e2e;
mod eval_parity;
mod fuzz_smoke;
mod invariance;
mod model_parity;
mod page;
mod pose;
mod pose_service;
mod projection_parity;
mod quickstart;
mod rest_errors;
mod server;
mod store_contract;
mod train_e2e;
mod train_gradcheck;
mod train_library;
mod train_parity;
mod under_fire;
