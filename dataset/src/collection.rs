//! A dataset: a set of recorded sequences, each tagged with its light level, and its
//! deterministic train / validation / test split.

use std::path::{Path, PathBuf};

use gatelight_vision::grid::GridSpec;
use gatelight_vision::pencil::{FrameView, PencilPipeline, PixelFormat};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::sequence::{Issue, OpenError, Sequence, load_frame};

#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("{}: no recorded sequence here or in its sub-folders", .0.display())]
    Empty(PathBuf),
    #[error("reading {path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(transparent)]
    Open(#[from] OpenError),
}

/// Sequences found under a root folder (the root itself, or its direct sub-folders).
#[derive(Debug, Clone)]
pub struct Dataset {
    pub root: PathBuf,
    pub sequences: Vec<Sequence>,
}

impl Dataset {
    pub fn open(root: &Path) -> Result<Self, DatasetError> {
        let mut dirs = Vec::new();
        if root.join(crate::sequence::META_FILE).is_file() {
            dirs.push(root.to_path_buf());
        } else {
            let entries = std::fs::read_dir(root).map_err(|source| DatasetError::Io {
                path: root.to_path_buf(),
                source,
            })?;
            for e in entries.flatten() {
                let p = e.path();
                if p.join(crate::sequence::META_FILE).is_file() {
                    dirs.push(p);
                }
            }
        }
        if dirs.is_empty() {
            return Err(DatasetError::Empty(root.to_path_buf()));
        }
        dirs.sort();
        let sequences = dirs
            .iter()
            .map(|d| Sequence::open(d))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            root: root.to_path_buf(),
            sequences,
        })
    }

    /// Every frame of every sequence, in order (bad frames included: loading skips
    /// and counts them).
    pub fn all_frames(&self) -> Vec<SampleRef> {
        self.sequences
            .iter()
            .enumerate()
            .flat_map(|(si, s)| {
                (0..s.frame_count).map(move |frame| SampleRef {
                    sequence: si,
                    frame,
                })
            })
            .collect()
    }

    /// The distinct light levels, brightest first.
    pub fn light_levels(&self) -> Vec<f64> {
        let mut levels: Vec<f64> = self
            .sequences
            .iter()
            .map(|s| s.meta.light_percent)
            .collect();
        levels.sort_by(|a, b| b.total_cmp(a));
        levels.dedup();
        levels
    }

    /// Every problem found while opening, in sequence order.
    pub fn issues(&self) -> impl Iterator<Item = &Issue> {
        self.sequences.iter().flat_map(|s| s.issues.iter())
    }

    /// Splits each light level's good, labelled frames by `seed`: the same seed and data
    /// give the same split, and each level is split on its own.
    pub fn split(&self, seed: u64, fractions: SplitFractions) -> Split {
        let mut split = Split::default();
        for level in self.light_levels() {
            let mut refs: Vec<SampleRef> = self
                .sequences
                .iter()
                .enumerate()
                .filter(|(_, s)| s.meta.light_percent == level && s.labels.is_some())
                .flat_map(|(si, s)| {
                    (0..s.frame_count)
                        .filter(|f| !s.bad_frames.contains(f))
                        .map(move |frame| SampleRef {
                            sequence: si,
                            frame,
                        })
                })
                .collect();
            // The level enters the seed so that levels are shuffled independently.
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (level * 1000.0) as u64);
            refs.shuffle(&mut rng);
            let n = refs.len();
            let n_test = (n as f64 * fractions.test).round() as usize;
            let n_val = (n as f64 * fractions.validation).round() as usize;
            let test = refs.split_off(n - n_test);
            let val = refs.split_off(n - n_test - n_val);
            split.test.extend(test);
            split.validation.extend(val);
            split.train.extend(refs);
        }
        split
    }
}

/// Fractions of each level's frames held out.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SplitFractions {
    pub validation: f64,
    pub test: f64,
}

impl Default for SplitFractions {
    /// 20 % of each level for testing and 10 % for validation.
    fn default() -> Self {
        Self {
            validation: 0.1,
            test: 0.2,
        }
    }
}

/// One frame of one sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SampleRef {
    pub sequence: usize,
    pub frame: usize,
}

#[derive(Debug, Clone, Default, PartialEq)]
pub struct Split {
    pub train: Vec<SampleRef>,
    pub validation: Vec<SampleRef>,
    pub test: Vec<SampleRef>,
}

/// A training sample: the pencil image at the model input and its label grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub pencil: Vec<u8>,
    pub grid: Vec<f32>,
    pub light_percent: f64,
}

/// Loads samples, skipping and counting the bad ones.
pub struct SampleLoader {
    spec: GridSpec,
    pipeline: PencilPipeline,
    pub skipped: Vec<Issue>,
}

impl SampleLoader {
    pub fn new(spec: GridSpec) -> Self {
        Self {
            spec,
            pipeline: PencilPipeline::new(spec.width, spec.height),
            skipped: Vec::new(),
        }
    }

    /// The sample, or `None` (with the reason recorded in `skipped`) for a bad frame.
    pub fn load(&mut self, dataset: &Dataset, r: SampleRef) -> Option<Sample> {
        let seq = &dataset.sequences[r.sequence];
        let path = seq.frame_path(r.frame);
        let skip = |loader: &mut Self, message: String| {
            loader.skipped.push(Issue {
                path: path.clone(),
                line: None,
                frame: Some(r.frame),
                message,
            });
            None
        };
        let Some(labels) = seq.frame_labels(r.frame) else {
            return skip(self, "no labels".into());
        };
        let img = match load_frame(&path, &seq.meta.camera) {
            Ok(img) => img,
            Err(e) => return skip(self, e.to_string()),
        };
        let frame = match FrameView::new(
            img.as_raw(),
            img.width() as usize,
            img.height() as usize,
            PixelFormat::Rgb8,
        ) {
            Ok(f) => f,
            Err(e) => return skip(self, e.to_string()),
        };
        let mut pencil = vec![0; self.pipeline.output_len()];
        if let Err(e) = self.pipeline.process(&frame, &mut pencil) {
            return skip(self, e.to_string());
        }
        let mut grid = vec![0.0; self.spec.len()];
        if let Err(e) = self.spec.encode(
            labels,
            seq.meta.camera.width as usize,
            seq.meta.camera.height as usize,
            &mut grid,
        ) {
            return skip(self, e.to_string());
        }
        Some(Sample {
            pencil,
            grid,
            light_percent: seq.meta.light_at(r.frame as f64 / seq.meta.frame_rate_hz),
        })
    }
}
