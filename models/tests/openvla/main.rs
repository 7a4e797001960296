//! The OpenVLA tests, one test binary (each integration-test file links its own binary, and linking
//! Burn's wgpu stack costs seconds per binary on a 2-core CI machine):
//! - `parity`: the reduced fixture against OpenVLA's own class, the 7B key tree, sharded directories;
//! - `lora`: adapters, their files, merging;
//! - `pwke`: PWKE's tokens and experts inside the pretrained featurizers;
//! - `prompt`: the prompt and the checkpoint's tokenizer;
//! - `f16`: the frozen weights stored as f16.

#![allow(clippy::unwrap_used)] // Tests may unwrap: a panic is their failure report.

#[allow(dead_code)] // each test module uses part of it
mod common;
mod f16;
mod lora;
mod parity;
mod prompt;
mod pwke;
