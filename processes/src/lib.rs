//! gatelight, the one binary: the command line, and (as the stack grows) the supervisor
//! and one module per stage process. Each command is a thin `run` over the libraries.

pub mod cli;
pub mod commands;
pub mod common;
pub mod peers;
pub mod progress;
pub mod stages;
pub mod supervisor;
