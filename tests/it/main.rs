//! Integration tests: the real `mcr` binary and library against real libtorch, with PyTorch and
//! torchvision (in the setup script's venv) as the independent reference.
//!
//! One test binary with a module per area keeps link time down.

// Test code: a failed expect is the test failing, with its message; and a float compared
// exactly is a zero or a value passed through, which must arrive unchanged.
#![allow(clippy::expect_used, clippy::unwrap_used, clippy::float_cmp)]

mod architecture;
mod bundle;
mod centricity;
mod cli;
mod common;
mod convert;
mod encoder;
mod export;
mod failsafe;
mod head;
mod install;
mod int8;
mod lerobot;
mod pretrain;
mod record;
mod ros;
mod safety;
mod sim;
mod sim_ros;
mod split;
mod table;
mod teleop;
mod train;
mod view;
mod vit;
