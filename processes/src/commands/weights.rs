//! `gatelight weights publish`: puts a weights file on a running stack's weights service
//! (what the online learner does), for an operator pushing a model or a test.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use anyhow::Context;
use clap::{Args, Subcommand};
use gatelight_ipc::messages::{LAYOUT_VERSION, WeightsHeader, fnv1a64, now_ns};
use gatelight_ipc::{Domain, SliceSender, Stream};

use crate::common::signals;

#[derive(Debug, Subcommand)]
pub enum WeightsCommand {
    /// Publish a safetensors file as the stack's new weights.
    Publish(PublishArgs),
}

#[derive(Debug, Args)]
pub struct PublishArgs {
    /// The weights (safetensors).
    pub file: PathBuf,
    #[arg(long, default_value = "gatelight")]
    pub domain: String,
    /// Version within the generation (must be newer than the one in use).
    #[arg(long, default_value_t = 1)]
    pub version: u64,
    /// Publisher generation [default: now, so that a restarted publisher is new].
    #[arg(long)]
    pub generation: Option<u64>,
    /// Stay this long so that late subscribers get the weights (0: until interrupted).
    #[arg(long, default_value_t = 2.0)]
    pub hold_s: f64,
    /// Publish a wrong checksum (to see the stack reject it).
    #[arg(long, hide = true)]
    pub bad_checksum: bool,
}

pub fn run(cmd: &WeightsCommand) -> anyhow::Result<ExitCode> {
    let WeightsCommand::Publish(args) = cmd;
    signals::install();
    let bytes = std::fs::read(&args.file)
        .with_context(|| format!("reading the weights {}", args.file.display()))?;
    let domain = Domain::new(&args.domain)?;
    let node = domain.node("weights_publisher")?;
    let tx = SliceSender::<WeightsHeader>::open(&node, Stream::Weights, bytes.len())?;
    let header = WeightsHeader {
        version: LAYOUT_VERSION,
        weights_version: args.version,
        generation: args.generation.unwrap_or_else(now_ns),
        length: bytes.len() as u64,
        checksum: fnv1a64(&bytes) ^ u64::from(args.bad_checksum),
        ..WeightsHeader::default()
    };
    tx.send_copy(header, &bytes)?;
    println!(
        "published {} ({} bytes) as version {} of generation {:#x} on domain {}",
        args.file.display(),
        bytes.len(),
        header.weights_version,
        header.generation,
        args.domain
    );
    let until = (args.hold_s > 0.0).then(|| Instant::now() + Duration::from_secs_f64(args.hold_s));
    while !signals::terminated() && until.is_none_or(|t| Instant::now() < t) {
        tx.update_connections()?;
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(ExitCode::SUCCESS)
}
