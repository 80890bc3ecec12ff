use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::Context;
use clap::Args;
use gatelight_vision::pencil::{FrameView, PencilPipeline, PixelFormat};

use crate::cli::Size;

#[derive(Debug, Args)]
pub struct FilterArgs {
    /// Image files (PNG or JPEG; colour or gray), or folders of them (their `.png`,
    /// `.jpg` and `.jpeg` files, in name order; a recording's `frames/`, for one).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Folder for the filtered images (8-bit gray PNG, same file stem).
    #[arg(long)]
    pub out: PathBuf,
    /// Resize (bilinear) to WxH before filtering, as the onboard stage does (160x120).
    #[arg(long)]
    pub resize: Option<Size>,
}

pub fn run(args: &FilterArgs) -> anyhow::Result<ExitCode> {
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut written = 0;
    let mut failed = 0;
    let mut used = std::collections::HashSet::new();
    for input in &images_of(&args.inputs)? {
        match filter_file(input, &args.out, args.resize, &mut used) {
            Ok(out) => {
                tracing::debug!("{} -> {}", input.display(), out.display());
                written += 1;
            }
            Err(e) => {
                eprintln!("error: {}: {e:#}", input.display());
                failed += 1;
            }
        }
    }
    println!(
        "filtered {written} images into {}; {failed} failed",
        args.out.display()
    );
    Ok(if failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// Each input as given, a folder replaced by the images in it.
pub(crate) fn images_of(inputs: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let is_image = |p: &Path| {
        p.extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| ["png", "jpg", "jpeg"].contains(&e.to_ascii_lowercase().as_str()))
    };
    let mut images = Vec::new();
    for input in inputs {
        if !input.is_dir() {
            images.push(input.clone());
            continue;
        }
        let mut found = Vec::new();
        for entry in
            std::fs::read_dir(input).with_context(|| format!("reading {}", input.display()))?
        {
            let path = entry
                .with_context(|| format!("reading {}", input.display()))?
                .path();
            if path.is_file() && is_image(&path) {
                found.push(path);
            }
        }
        anyhow::ensure!(
            !found.is_empty(),
            "{}: no PNG or JPEG files in it",
            input.display()
        );
        found.sort();
        images.extend(found);
    }
    Ok(images)
}

/// A picture's pixels as the pencil filter takes them: 8-bit RGB, or gray where it has
/// no colour; with the width and height.
pub(crate) fn pixels_of(img: image::DynamicImage) -> (Vec<u8>, PixelFormat, u32, u32) {
    if img.color().has_color() {
        let rgb = img.into_rgb8();
        let (w, h) = rgb.dimensions();
        (rgb.into_raw(), PixelFormat::Rgb8, w, h)
    } else {
        let gray = img.into_luma8();
        let (w, h) = gray.dimensions();
        (gray.into_raw(), PixelFormat::Mono8, w, h)
    }
}

fn filter_file(
    input: &Path,
    out_dir: &Path,
    resize: Option<Size>,
    used: &mut std::collections::HashSet<PathBuf>,
) -> anyhow::Result<PathBuf> {
    let img = image::open(input).context("cannot read as an image")?;
    let (data, format, w, h) = pixels_of(img);
    let frame = FrameView::new(&data, w as usize, h as usize, format)?;
    let size = resize.unwrap_or(Size {
        width: w,
        height: h,
    });
    let mut pipeline = PencilPipeline::new(size.width as usize, size.height as usize);
    let mut out = vec![0; pipeline.output_len()];
    pipeline.process(&frame, &mut out)?;
    let stem = input
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_else(|| "image".into());
    let mut path = out_dir.join(format!("{stem}.png"));
    let mut k = 1;
    while !used.insert(path.clone()) {
        path = out_dir.join(format!("{stem}-{k}.png"));
        k += 1;
    }
    image::GrayImage::from_raw(size.width, size.height, out)
        .context("output buffer size")?
        .save(&path)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}
