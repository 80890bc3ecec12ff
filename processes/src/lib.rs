//! gatelight, the one binary: the command line ([`cli`]), one module per command
//! ([`commands`]), one per stage process ([`stages`]), the [`supervisor`] that launches,
//! restarts and monitors the stages, and what commands and stages share ([`common`]).
//! Each command and each stage is a thin `run` over the libraries; commands and stages
//! never import one another.

pub mod cli;
pub mod commands;
pub mod common;
pub mod peers;
pub mod progress;
pub mod stages;
pub mod supervisor;
