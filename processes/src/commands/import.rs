use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_dataset::import::import_pencilnet;
use gatelight_vision::camera::Calibration;

#[derive(Debug, Args)]
pub struct PencilnetArgs {
    /// Folder with images/ and annotations.json.
    pub src: PathBuf,
    /// New recorded sequence to write.
    #[arg(long)]
    pub out: PathBuf,
    /// Light level of the recording, percent.
    #[arg(long)]
    pub light: f64,
    /// Calibration of the images (TOML, Kalibr YAML or OpenCV YAML); default: the lab's
    /// lens scaled to the images' size.
    #[arg(long)]
    pub camera: Option<PathBuf>,
}

pub fn run(args: &PencilnetArgs) -> anyhow::Result<ExitCode> {
    let camera = args
        .camera
        .as_ref()
        .map(|p| Calibration::load(p).map(|c| c.camera))
        .transpose()?;
    let report = import_pencilnet(&args.src, &args.out, args.light, camera)
        .with_context(|| format!("importing {}", args.src.display()))?;
    for issue in &report.skipped {
        eprintln!("skipped: {issue}");
    }
    println!(
        "imported {} images into {}; skipped {}",
        report.imported,
        args.out.display(),
        report.skipped.len()
    );
    Ok(ExitCode::SUCCESS)
}
