use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_vision::camera::{Calibration, Extrinsics, KannalaBrandt};

use crate::cli::Size;

#[derive(Debug, Args)]
pub struct CalibArgs {
    /// Calibration file: gatelight TOML, Kalibr camchain YAML (pinhole-equi) or OpenCV
    /// YAML/JSON with K and D. Without it, the lab's default 1440x1080 calibration.
    pub file: Option<PathBuf>,
    /// Scale to another resolution, e.g. 160x120.
    #[arg(long)]
    pub scale: Option<Size>,
    /// Write the result as gatelight TOML to this file instead of printing it.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn run(args: &CalibArgs) -> anyhow::Result<ExitCode> {
    let mut cal = match &args.file {
        Some(p) => Calibration::load(p)?,
        None => Calibration {
            camera: KannalaBrandt::LAB_1440X1080,
            extrinsics: Some(Extrinsics::lab_default()),
        },
    };
    if let Some(s) = args.scale {
        cal.camera = cal.camera.scaled(s.width, s.height);
    }
    let text = cal.to_toml();
    match &args.out {
        Some(p) => {
            gatelight_dataset::sequence::write_atomic(p, text.as_bytes())
                .with_context(|| format!("writing {}", p.display()))?;
            println!("wrote {}", p.display());
        }
        None => print!("{text}"),
    }
    Ok(ExitCode::SUCCESS)
}
