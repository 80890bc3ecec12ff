//! Scoring a scenario run afterwards: the live AP of each window from infer's trace (the
//! outputs it published, with the model it had), and the remembered AP of the model in
//! use at the window's end on the held-out set.

use gatelight_network::spec::normalise_input;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use gatelight_dataset::sequence::Sequence;
use gatelight_learning::data::SampleSet;
use gatelight_learning::metrics::MetricsBuilder;
use gatelight_network::inference::InferenceNet;
use gatelight_network::spec::PencilNetConfig;
use gatelight_vision::grid::GridSpec;
use serde::Serialize;

use crate::common::trace::TraceRow;
use gatelight_learning::online::published_path;

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Window {
    pub start_s: f64,
    pub end_s: f64,
    /// The light at the window's start.
    pub light_percent: f64,
    /// Frames infer processed in the window.
    pub frames: usize,
    pub gates: usize,
    /// AP on the window's live frames; `None` without a labelled gate.
    pub live_ap: Option<f64>,
    /// AP of the model in use at the window's end on the held-out set.
    pub remembered_ap: Option<f64>,
    pub model_version: u64,
}

/// Splits the trace into windows of `window_s` seconds of recording time and scores the
/// live frames; `remembered` is filled in later.
pub fn live_windows(
    rows: &[TraceRow],
    seq: &Sequence,
    spec: &GridSpec,
    window_s: f64,
    duration_s: f64,
) -> anyhow::Result<Vec<Window>> {
    let rate = seq.meta.frame_rate_hz;
    let count = (duration_s / window_s).ceil().max(1.0) as usize;
    let mut builders: Vec<(MetricsBuilder, usize, Option<u64>)> = (0..count)
        .map(|_| (MetricsBuilder::new(*spec), 0, None))
        .collect();
    let mut grid = vec![0f32; spec.len()];
    for row in rows {
        let t = row.frame as f64 / rate;
        let w = ((t / window_s) as usize).min(count - 1);
        let Some(labels) = seq.frame_labels(row.frame as usize) else {
            continue;
        };
        spec.encode(
            labels,
            seq.meta.camera.width as usize,
            seq.meta.camera.height as usize,
            &mut grid,
        )
        .with_context(|| format!("labels of frame {}", row.frame))?;
        if row.output.len() != grid.len() {
            anyhow::bail!(
                "trace of frame {}: {} outputs, the grid has {}",
                row.frame,
                row.output.len(),
                grid.len()
            );
        }
        let b = &mut builders[w];
        b.0.add(&row.output, &grid);
        b.1 += 1;
        b.2 = Some(row.model_version);
    }
    let mut last_version = 0;
    Ok(builders
        .into_iter()
        .enumerate()
        .map(|(i, (b, frames, version))| {
            let m = b.finish();
            let start_s = i as f64 * window_s;
            last_version = version.unwrap_or(last_version);
            Window {
                start_s,
                end_s: (start_s + window_s).min(duration_s),
                light_percent: seq.meta.light_at(start_s),
                frames,
                gates: m.gates,
                live_ap: (m.gates > 0).then_some(m.ap),
                remembered_ap: None,
                model_version: last_version,
            }
        })
        .collect())
}

/// Frames infer skipped (gaps in the camera's sequence numbers in the trace), in all and
/// next to a frame processed while a model was built or swapped in.
#[derive(Debug, Clone, Copy, Default, Serialize, PartialEq, Eq)]
pub struct Skipped {
    pub total: u64,
    pub at_swaps: u64,
}

pub fn skipped(rows: &[TraceRow]) -> Skipped {
    let mut s = Skipped::default();
    for w in rows.windows(2) {
        let gap = w[1].seq.saturating_sub(w[0].seq + 1);
        s.total += gap;
        if w[0].swap || w[1].swap {
            s.at_swaps += gap;
        }
    }
    s
}

/// Scores models on the held-out set, each version once.
pub struct Remembered {
    set: SampleSet,
    spec: GridSpec,
    config: PencilNetConfig,
    start: PathBuf,
    published: Option<PathBuf>,
    cache: BTreeMap<u64, f64>,
}

impl Remembered {
    /// `start`: the weights of version 0; `published`: the learner's
    /// `--keep-published` folder, where version `v` is.
    pub fn new(set: SampleSet, start: &Path, published: Option<&Path>) -> Self {
        let config = PencilNetConfig::default();
        Self {
            set,
            spec: config.grid,
            config,
            start: start.to_path_buf(),
            published: published.map(Path::to_path_buf),
            cache: BTreeMap::new(),
        }
    }

    pub fn ap(&mut self, version: u64) -> anyhow::Result<f64> {
        if let Some(ap) = self.cache.get(&version) {
            return Ok(*ap);
        }
        let path = match (&self.published, version) {
            (Some(dir), v) if v > 0 => published_path(dir, v),
            _ => self.start.clone(),
        };
        let bytes = std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let mut net = InferenceNet::from_safetensors(&bytes, &self.config)
            .with_context(|| format!("loading {}", path.display()))?;
        let mut b = MetricsBuilder::new(self.spec);
        let mut x = vec![0f32; self.spec.width * self.spec.height];
        let mut y = vec![0f32; self.spec.len()];
        for (pencil, grid) in self.set.pencil.iter().zip(&self.set.grids) {
            normalise_input(pencil, &mut x);
            net.forward(&x, &mut y)?;
            b.add(&y, grid);
        }
        let ap = b.finish().ap;
        self.cache.insert(version, ap);
        Ok(ap)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaps_in_the_sequence_are_skipped_frames() {
        let row = |seq: u64, swap: bool| TraceRow {
            seq,
            frame: seq as u32,
            model_version: 0,
            model_generation: 0,
            latency_ns: 1,
            swap,
            output: vec![0.0],
        };
        let rows = [
            row(0, false),
            row(1, false),
            row(4, false),
            row(5, true),
            row(7, false),
        ];
        assert_eq!(
            skipped(&rows),
            Skipped {
                total: 3,
                at_swaps: 1
            }
        );
    }

    #[test]
    fn windows_follow_the_recording_clock_and_keep_the_last_version() {
        let dir = tempfile::tempdir().unwrap();
        let config = gatelight_dataset::synth::SynthConfig {
            samples: 12,
            levels: vec![100.0],
            frame_rate_hz: 2.0,
            clip_frames: 12,
            light_steps: vec![
                gatelight_dataset::sequence::LightStep {
                    from_s: 0.0,
                    percent: 100.0,
                },
                gatelight_dataset::sequence::LightStep {
                    from_s: 3.0,
                    percent: 20.0,
                },
            ],
            ..Default::default()
        };
        gatelight_dataset::synth::render_dataset(&config, dir.path(), &|| {}).unwrap();
        let seq = Sequence::open(&dir.path().join("light-100")).unwrap();
        let spec = PencilNetConfig::default().grid;
        // A perfect detector: the label grid itself, then its opposite after frame 7.
        let mut rows = Vec::new();
        for f in 0..12u32 {
            let mut grid = vec![0f32; spec.len()];
            spec.encode(seq.frame_labels(f as usize).unwrap(), 320, 240, &mut grid)
                .unwrap();
            if f >= 8 {
                for c in grid.chunks_exact_mut(5) {
                    c[0] = 1.0 - c[0];
                }
            }
            rows.push(TraceRow {
                seq: f as u64,
                frame: f,
                model_version: u64::from(f / 4),
                model_generation: 1,
                latency_ns: 1,
                swap: false,
                output: grid,
            });
        }
        // Frames 0..5 (0-2.5 s), 6..11 (3-5.5 s).
        let w = live_windows(&rows, &seq, &spec, 3.0, 6.0).unwrap();
        assert_eq!(w.len(), 2);
        assert_eq!((w[0].frames, w[1].frames), (6, 6));
        assert_eq!((w[0].light_percent, w[1].light_percent), (100.0, 20.0));
        assert_eq!((w[0].model_version, w[1].model_version), (1, 2));
        assert!(w[0].gates > 0 && w[1].gates > 0, "{w:?}");
        assert_eq!(w[0].live_ap, Some(1.0));
        assert!(w[1].live_ap.unwrap() < 1.0, "{w:?}");
    }
}
