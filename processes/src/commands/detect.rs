//! `gatelight detect`: the pencil filter and the detector on any picture, a folder of them
//! or a recording, each frame written with what the detector found drawn on it beside its
//! pencil image (and, on a recording with labels, beside the truth), and one JSON line per
//! frame. What a team does first with its own frames, and what a bug report carries.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, anyhow};
use clap::Args;
use gatelight_dataset::sequence::{META_FILE, Sequence};
use gatelight_ipc::messages::MAX_DETECTIONS;
use gatelight_network::detector::Detector;
use gatelight_network::spec::{PencilNetConfig, normalise_input};
use gatelight_vision::grid::{Detection, GridSpec};
use gatelight_vision::pencil::{FrameView, PencilPipeline};
use plotters::prelude::*;
use serde::Serialize;

use super::filter::{images_of, pixels_of};
use crate::common::plots::register_font;

#[derive(Debug, Args)]
pub struct DetectArgs {
    /// Image files (PNG or JPEG, colour or gray), folders of them, or recorded sequences
    /// (a folder with sequence.toml: its frames, with their labels where it has them).
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// PencilNet weights [default: the shipped ones].
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Cells with a confidence above this are detections (as `stage infer`).
    #[arg(long, default_value_t = 0.5)]
    pub threshold: f32,
    /// Folder for the drawn frames (one PNG per input frame, same file stem).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print one JSON object per frame (its detections and any truth) instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// One detection as the JSON lines carry it: in model-input pixels (160 x 120).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct DetectionRow {
    pub row: usize,
    pub col: usize,
    pub confidence: f32,
    pub u_px: f32,
    pub v_px: f32,
    pub distance_m: f32,
    pub yaw_rad: f32,
}

impl From<&Detection> for DetectionRow {
    fn from(d: &Detection) -> Self {
        Self {
            row: d.row,
            col: d.col,
            confidence: d.confidence,
            u_px: d.u,
            v_px: d.v,
            distance_m: d.distance,
            yaw_rad: d.orientation,
        }
    }
}

#[derive(Debug, Serialize)]
pub struct FrameReport {
    pub image: PathBuf,
    /// The frame's index in its recording.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frame: Option<usize>,
    pub detections: Vec<DetectionRow>,
    /// The recording's labels as detections, where it has them.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<Vec<DetectionRow>>,
    /// The drawn frame.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub drawn: Option<PathBuf>,
}

/// One frame to look at: its file, and its recording and index where it has them.
struct Input<'a> {
    path: PathBuf,
    recording: Option<(&'a Sequence, usize)>,
}

pub fn run(args: &DetectArgs) -> anyhow::Result<ExitCode> {
    anyhow::ensure!(args.threshold.is_finite(), "--threshold must be a number");
    let config = PencilNetConfig::default();
    let bytes = match &args.weights {
        Some(w) => std::fs::read(w).with_context(|| format!("reading {}", w.display()))?,
        None => crate::common::render_cache::SHIPPED_WEIGHTS.to_vec(),
    };
    let mut net =
        Detector::load(&bytes, &config, &candle_core::Device::Cpu).with_context(|| {
            format!(
                "loading the weights {}",
                args.weights
                    .as_deref()
                    .map_or("(shipped)".into(), |w| w.display().to_string())
            )
        })?;
    // Every input opened first (a bad recording or folder stops before any frame is
    // looked at), then looked at in the order given.
    let recordings: Vec<Option<Sequence>> = args
        .inputs
        .iter()
        .map(|input| {
            input
                .join(META_FILE)
                .is_file()
                .then(|| {
                    Sequence::open(input).with_context(|| format!("opening {}", input.display()))
                })
                .transpose()
        })
        .collect::<anyhow::Result<_>>()?;
    let mut inputs: Vec<Input> = Vec::new();
    for (input, seq) in args.inputs.iter().zip(&recordings) {
        match seq {
            Some(seq) => inputs.extend((0..seq.frame_count).map(|frame| Input {
                path: seq.frame_path(frame),
                recording: Some((seq, frame)),
            })),
            None => inputs.extend(images_of(std::slice::from_ref(input))?.into_iter().map(
                |path| Input {
                    path,
                    recording: None,
                },
            )),
        }
    }
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        register_font()?;
    }
    let bar = crate::progress::bar(inputs.len() as u64, "detect");
    let mut looker = Looker::new(config.grid, args.threshold);
    let (mut frames, mut found, mut failed) = (0usize, 0usize, 0usize);
    let mut used = std::collections::HashSet::new();
    for input in &inputs {
        bar.inc(1);
        let report = looker.look(&mut net, input, args.out.as_deref(), &mut used);
        match report {
            Ok(r) => {
                frames += 1;
                found += r.detections.len();
                if args.json {
                    println!("{}", serde_json::to_string(&r)?);
                } else {
                    print_row(&r);
                }
            }
            Err(e) => {
                bar.suspend(|| eprintln!("error: {}: {e:#}", input.path.display()));
                failed += 1;
            }
        }
    }
    bar.finish_and_clear();
    if !args.json {
        println!(
            "{frames} frames, {found} detections{}; {failed} failed",
            args.out
                .as_ref()
                .map_or(String::new(), |o| format!(", drawn into {}", o.display()))
        );
    }
    Ok(if failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

fn print_row(r: &FrameReport) {
    let what: Vec<String> = r
        .detections
        .iter()
        .map(|d| {
            format!(
                "({:.0}, {:.0}) px {:.2} {:.1} m {:+.0}°",
                d.u_px,
                d.v_px,
                d.confidence,
                d.distance_m,
                d.yaw_rad.to_degrees()
            )
        })
        .collect();
    let truth = r
        .truth
        .as_ref()
        .map_or(String::new(), |t| format!(" (truth: {} gates)", t.len()));
    println!(
        "{}: {} detections{truth}{}{}",
        r.image.display(),
        r.detections.len(),
        if what.is_empty() { "" } else { ": " },
        what.join(", ")
    );
}

/// The buffers of one frame's look, reused from frame to frame.
struct Looker {
    spec: GridSpec,
    threshold: f32,
    pencil: Vec<u8>,
    input: Vec<f32>,
    out: Vec<f32>,
    cells: Vec<Detection>,
    truth: Vec<Detection>,
}

impl Looker {
    fn new(spec: GridSpec, threshold: f32) -> Self {
        Self {
            spec,
            threshold,
            pencil: vec![0; spec.width * spec.height],
            input: vec![0.0; spec.width * spec.height],
            out: vec![0.0; spec.len()],
            cells: Vec::new(),
            truth: Vec::new(),
        }
    }

    fn look(
        &mut self,
        net: &mut Detector,
        input: &Input,
        out_dir: Option<&Path>,
        used: &mut std::collections::HashSet<PathBuf>,
    ) -> anyhow::Result<FrameReport> {
        let img = image::open(&input.path).context("cannot read as an image")?;
        let rgb = img.to_rgb8();
        let (data, format, w, h) = pixels_of(img);
        let frame = FrameView::new(&data, w as usize, h as usize, format)?;
        let mut pipeline = PencilPipeline::new(self.spec.width, self.spec.height);
        pipeline.process(&frame, &mut self.pencil)?;
        normalise_input(&self.pencil, &mut self.input);
        net.forward(&self.input, &mut self.out)?;
        self.spec
            .decode_into(&self.out, self.threshold, &mut self.cells)?;
        let truth = match input.recording {
            Some((seq, frame)) if seq.labels.is_some() => {
                seq.label_detections(frame, &self.spec, MAX_DETECTIONS, &mut self.truth);
                Some(self.truth.iter().map(DetectionRow::from).collect())
            }
            _ => None,
        };
        let drawn = match out_dir {
            Some(dir) => {
                let stem = input
                    .path
                    .file_stem()
                    .map_or_else(|| "image".into(), |s| s.to_string_lossy().into_owned());
                let mut path = dir.join(format!("{stem}.png"));
                let mut k = 1;
                while !used.insert(path.clone()) {
                    path = dir.join(format!("{stem}-{k}.png"));
                    k += 1;
                }
                let truth = truth.is_some().then_some(self.truth.as_slice());
                draw(&path, &rgb, &self.pencil, &self.spec, &self.cells, truth)?;
                Some(path)
            }
            None => None,
        };
        Ok(FrameReport {
            image: input.path.clone(),
            frame: input.recording.map(|(_, f)| f),
            detections: self.cells.iter().map(DetectionRow::from).collect(),
            truth,
            drawn,
        })
    }
}

/// Each panel's size: the model's input, four times.
const SCALE: u32 = 4;

/// The frame (resized to the panels' size) with the detections, its pencil image with the
/// grid and the detections, and where there is truth, the pencil image with the truth.
fn draw(
    path: &Path,
    frame: &image::RgbImage,
    pencil: &[u8],
    spec: &GridSpec,
    detections: &[Detection],
    truth: Option<&[Detection]>,
) -> anyhow::Result<()> {
    let (pw, ph) = (spec.width as u32 * SCALE, spec.height as u32 * SCALE);
    let panels = if truth.is_some() { 3 } else { 2 };
    let (w, h) = (pw * panels, ph);
    let mut pixels = vec![255u8; (w * h * 3) as usize];
    let photo = image::imageops::resize(frame, pw, ph, image::imageops::FilterType::Triangle);
    let put = |pixels: &mut [u8], panel: u32, x: u32, y: u32, rgb: [u8; 3]| {
        let i = ((y * w + panel * pw + x) * 3) as usize;
        pixels[i..i + 3].copy_from_slice(&rgb);
    };
    for y in 0..ph {
        for x in 0..pw {
            put(&mut pixels, 0, x, y, photo.get_pixel(x, y).0);
            let p = pencil[(y / SCALE) as usize * spec.width + (x / SCALE) as usize];
            for panel in 1..panels {
                put(&mut pixels, panel, x, y, [p, p, p]);
            }
        }
    }
    {
        let root = BitMapBackend::with_buffer(&mut pixels, (w, h)).into_drawing_area();
        let areas = root.split_evenly((1, panels as usize));
        let err = |e: DrawingAreaErrorKind<_>| anyhow!("drawing {}: {e}", path.display());
        // The grid, faintly, on the pencil panels.
        for area in &areas[1..] {
            let faint = BLUE.mix(0.25);
            for c in 1..spec.cols {
                let x = (c * spec.width / spec.cols) as i32 * SCALE as i32;
                area.draw(&PathElement::new(vec![(x, 0), (x, ph as i32)], faint))
                    .map_err(err)?;
            }
            for r in 1..spec.rows {
                let y = (r * spec.height / spec.rows) as i32 * SCALE as i32;
                area.draw(&PathElement::new(vec![(0, y), (pw as i32, y)], faint))
                    .map_err(err)?;
            }
        }
        let predicted = RGBColor(230, 40, 40);
        for area in &areas[..2] {
            for d in detections {
                mark(area, d, predicted).map_err(err)?;
            }
        }
        if let Some(truth) = truth {
            for d in truth {
                mark(&areas[2], d, RGBColor(20, 160, 60)).map_err(err)?;
            }
        }
        let label = ("sans-serif", 18).into_font();
        let titles = ["frame: detections", "pencil: detections", "pencil: truth"];
        for (area, title) in areas.iter().zip(titles) {
            area.draw(&Text::new(
                title,
                (8, 6),
                label.color(&RGBColor(250, 200, 0)),
            ))
            .map_err(err)?;
        }
        root.present().map_err(err)?;
    }
    image::save_buffer(path, &pixels, w, h, image::ExtendedColorType::Rgb8)
        .with_context(|| format!("writing {}", path.display()))
}

/// A detection: a ring at its centre, a line along its yaw (the gate's normal seen from
/// above, 0 facing the camera), and its confidence, distance and yaw.
fn mark<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    d: &Detection,
    colour: RGBColor,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let (x, y) = ((d.u * SCALE as f32) as i32, (d.v * SCALE as f32) as i32);
    let style = colour.stroke_width(2);
    area.draw(&Circle::new((x, y), 10, style))?;
    let (s, c) = d.orientation.sin_cos();
    let end = (x + (24.0 * s) as i32, y - (24.0 * c) as i32);
    area.draw(&PathElement::new(vec![(x, y), end], style))?;
    let text = format!(
        "{:.2} {:.1} m {:+.0} deg",
        d.confidence,
        d.distance,
        d.orientation.to_degrees()
    );
    area.draw(&Text::new(
        text,
        (x + 12, y + 10),
        ("sans-serif", 16).into_font().color(&colour),
    ))
}
