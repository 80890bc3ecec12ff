//! Import of the PencilNet dataset layout: `images/` and `annotations.json`, whose
//! annotations carry `center_x`, `center_y` (pixels of the image), `distance` (m) and
//! `yaw_relative` (rad). Two shapes of `annotations.json` are read:
//!
//! ```json
//! {"img_0001.png": [{"center_x": 80.5, "center_y": 60.1, "distance": 3.2, "yaw_relative": 0.1}]}
//! [{"image": "img_0001.png", "annotations": [{"center_x": ...}]}]
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use gatelight_vision::camera::{Extrinsics, KannalaBrandt};
use gatelight_vision::labels::{GateLabel, LabelConfig, wrap_half_turn};
use serde::Deserialize;
use thiserror::Error;

use crate::sequence::{
    FORMAT, FRAMES_DIR, FrameLabels, GateGeometry, Issue, Provenance, SequenceMeta, frame_path,
    write_labels, write_meta,
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Annotation {
    center_x: f64,
    center_y: f64,
    distance: f64,
    yaw_relative: f64,
}

#[derive(Debug, Deserialize)]
#[serde(untagged)]
enum AnnotationFile {
    ByImage(BTreeMap<String, Vec<Annotation>>),
    List(Vec<ImageEntry>),
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ImageEntry {
    #[serde(alias = "file", alias = "filename")]
    image: String,
    #[serde(alias = "gates")]
    annotations: Vec<Annotation>,
}

#[derive(Debug, Error)]
pub enum ImportError {
    #[error("{}: missing (the PencilNet layout has images/ and annotations.json)", .0.display())]
    Missing(PathBuf),
    #[error("{path}: {message}", path = path.display())]
    Annotations { path: PathBuf, message: String },
    #[error("writing {path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{dir}: no usable image ({skipped} skipped)", dir = dir.display())]
    NothingImported { dir: PathBuf, skipped: usize },
}

/// What an import did.
#[derive(Debug, Default)]
pub struct ImportReport {
    pub imported: usize,
    pub skipped: Vec<Issue>,
}

/// Imports `src` into a new recorded sequence at `out` tagged with `light_percent`.
/// Without a calibration the lab's, scaled to the images' size, is recorded.
pub fn import_pencilnet(
    src: &Path,
    out: &Path,
    light_percent: f64,
    camera: Option<KannalaBrandt>,
) -> Result<ImportReport, ImportError> {
    let ann_path = src.join("annotations.json");
    let images = src.join("images");
    for p in [&ann_path, &images] {
        if !p.exists() {
            return Err(ImportError::Missing(p.clone()));
        }
    }
    let text = std::fs::read_to_string(&ann_path).map_err(|e| ImportError::Annotations {
        path: ann_path.clone(),
        message: e.to_string(),
    })?;
    let parsed: AnnotationFile =
        serde_json::from_str(&text).map_err(|e| ImportError::Annotations {
            path: ann_path.clone(),
            message: format!(
                "{e}; expected {{\"image.png\": [{{\"center_x\", \"center_y\", \"distance\", \
                 \"yaw_relative\"}}]}} or [{{\"image\", \"annotations\"}}]"
            ),
        })?;
    let entries: Vec<(String, Vec<Annotation>)> = match parsed {
        AnnotationFile::ByImage(m) => m.into_iter().collect(),
        AnnotationFile::List(l) => l.into_iter().map(|e| (e.image, e.annotations)).collect(),
    };
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ImportError::Io { path, source }
    };
    std::fs::create_dir_all(out.join(FRAMES_DIR)).map_err(io(out))?;

    let mut report = ImportReport::default();
    let mut labels = Vec::new();
    let mut size: Option<(u32, u32)> = camera.map(|c| (c.width, c.height));
    for (name, anns) in entries {
        let path = images.join(&name);
        let skip = |report: &mut ImportReport, message: String| {
            report.skipped.push(Issue {
                path: path.clone(),
                line: None,
                frame: None,
                message,
            })
        };
        let img = match image::open(&path) {
            Ok(i) => i.into_rgb8(),
            Err(e) => {
                skip(&mut report, e.to_string());
                continue;
            }
        };
        let dims = img.dimensions();
        match size {
            None => size = Some(dims),
            Some(s) if s != dims => {
                skip(
                    &mut report,
                    format!("is {}x{}, the others are {}x{}", dims.0, dims.1, s.0, s.1),
                );
                continue;
            }
            _ => {}
        }
        let bad = anns.iter().find(|a| {
            let v = [a.center_x, a.center_y, a.distance, a.yaw_relative];
            v.iter().any(|x| !x.is_finite())
                || a.center_x < 0.0
                || a.center_y < 0.0
                || a.center_x >= dims.0 as f64
                || a.center_y >= dims.1 as f64
                || a.distance <= 0.0
        });
        if let Some(a) = bad {
            skip(
                &mut report,
                format!(
                    "annotation ({}, {}, {}, {}) is outside the image or not finite",
                    a.center_x, a.center_y, a.distance, a.yaw_relative
                ),
            );
            continue;
        }
        let frame = report.imported;
        let dst = frame_path(out, frame);
        img.save(&dst)
            .map_err(|e| io(&dst)(std::io::Error::other(e.to_string())))?;
        labels.push(FrameLabels {
            frame,
            gates: anns
                .iter()
                .enumerate()
                .map(|(i, a)| GateLabel {
                    id: i as u32,
                    u: a.center_x,
                    v: a.center_y,
                    distance: a.distance,
                    orientation: wrap_half_turn(a.yaw_relative),
                })
                .collect(),
        });
        report.imported += 1;
    }
    let Some((w, h)) = size.filter(|_| report.imported > 0) else {
        return Err(ImportError::NothingImported {
            dir: src.to_path_buf(),
            skipped: report.skipped.len(),
        });
    };
    let camera = camera.unwrap_or_else(|| KannalaBrandt::LAB_1440X1080.scaled(w, h));
    let meta = SequenceMeta {
        format: FORMAT.into(),
        name: src
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "imported".into()),
        light_percent,
        light_steps: Vec::new(),
        frame_rate_hz: 30.0,
        camera,
        extrinsics: Extrinsics::lab_default().to_file(),
        gate: GateGeometry::default(),
        label: LabelConfig::default(),
        provenance: Provenance {
            source: "imported".into(),
            tool: format!("gatelight {} (PencilNet layout)", env!("CARGO_PKG_VERSION")),
            seed: None,
            notes: Some(format!("from {}", src.display())),
        },
    };
    write_meta(out, &meta).map_err(io(out))?;
    write_labels(out, &labels).map_err(io(out))?;
    Ok(report)
}
