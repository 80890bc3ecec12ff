//! The PencilNet output grid (docs/MODEL.md, "Output grid"): rows x cols cells of
//! `[confidence, cx, cy, distance, orientation]`, row-major, channels last.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::labels::GateLabel;

/// Channels per cell.
pub const CHANNELS: usize = 5;

/// Grid geometry over the model input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    pub rows: usize,
    pub cols: usize,
    /// Model input size in pixels.
    pub width: usize,
    pub height: usize,
}

impl Default for GridSpec {
    /// The authors' 3 rows x 4 columns of 40 px cells over 160x120.
    fn default() -> Self {
        Self {
            rows: 3,
            cols: 4,
            width: 160,
            height: 120,
        }
    }
}

/// One decoded cell, in model-input pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detection {
    pub row: usize,
    pub col: usize,
    pub confidence: f32,
    pub u: f32,
    pub v: f32,
    pub distance: f32,
    pub orientation: f32,
}

#[derive(Debug, Error, PartialEq, Eq)]
pub enum GridError {
    #[error("grid buffer holds {got} values, expected {expected} ({rows}x{cols}x{CHANNELS})")]
    Size {
        expected: usize,
        got: usize,
        rows: usize,
        cols: usize,
    },
}

impl GridSpec {
    pub fn len(&self) -> usize {
        self.rows * self.cols * CHANNELS
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn cell_width(&self) -> f64 {
        self.width as f64 / self.cols as f64
    }

    pub fn cell_height(&self) -> f64 {
        self.height as f64 / self.rows as f64
    }

    fn check(&self, got: usize) -> Result<(), GridError> {
        if got == self.len() {
            Ok(())
        } else {
            Err(GridError::Size {
                expected: self.len(),
                got,
                rows: self.rows,
                cols: self.cols,
            })
        }
    }

    /// Encodes labels given in a `label_width x label_height` frame into `grid`.
    /// One gate per cell: the nearest wins. Gates whose centre falls outside are skipped.
    pub fn encode(
        &self,
        labels: &[GateLabel],
        label_width: usize,
        label_height: usize,
        grid: &mut [f32],
    ) -> Result<(), GridError> {
        self.check(grid.len())?;
        grid.fill(0.0);
        let sx = self.width as f64 / label_width as f64;
        let sy = self.height as f64 / label_height as f64;
        let (cw, ch) = (self.cell_width(), self.cell_height());
        let mut nearest = vec![f64::INFINITY; self.rows * self.cols];
        for l in labels {
            let (gx, gy) = (l.u * sx / cw, l.v * sy / ch);
            if !(gx >= 0.0 && gy >= 0.0 && gx < self.cols as f64 && gy < self.rows as f64) {
                continue;
            }
            let (col, row) = (gx.floor() as usize, gy.floor() as usize);
            let cell = row * self.cols + col;
            if l.distance >= nearest[cell] {
                continue;
            }
            nearest[cell] = l.distance;
            let out = &mut grid[cell * CHANNELS..(cell + 1) * CHANNELS];
            out.copy_from_slice(&[
                1.0,
                (gx - col as f64) as f32,
                (gy - row as f64) as f32,
                l.distance as f32,
                l.orientation as f32,
            ]);
        }
        Ok(())
    }

    /// Every cell (all rows and all columns) whose confidence exceeds `threshold`.
    pub fn decode(&self, grid: &[f32], threshold: f32) -> Result<Vec<Detection>, GridError> {
        let mut out = Vec::new();
        self.decode_into(grid, threshold, &mut out)?;
        Ok(out)
    }

    /// As [`decode`](Self::decode), into a caller-owned vector (no allocation once it has
    /// room for every cell).
    pub fn decode_into(
        &self,
        grid: &[f32],
        threshold: f32,
        out: &mut Vec<Detection>,
    ) -> Result<(), GridError> {
        self.check(grid.len())?;
        out.clear();
        let (cw, ch) = (self.cell_width() as f32, self.cell_height() as f32);
        for (cell, c) in grid.chunks_exact(CHANNELS).enumerate() {
            if c[0] > threshold {
                let (row, col) = (cell / self.cols, cell % self.cols);
                out.push(Detection {
                    row,
                    col,
                    confidence: c[0],
                    u: (col as f32 + c[1]) * cw,
                    v: (row as f32 + c[2]) * ch,
                    distance: c[3],
                    orientation: c[4],
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn label(id: u32, u: f64, v: f64, distance: f64) -> GateLabel {
        GateLabel {
            id,
            u,
            v,
            distance,
            orientation: 0.1 * id as f64,
        }
    }

    #[test]
    fn encode_places_offsets_in_the_right_cell() {
        let spec = GridSpec::default();
        let mut grid = vec![0.0; spec.len()];
        // At 320x240 the pixel (250, 130) is (125, 65) at 160x120: row 1, col 3.
        spec.encode(&[label(1, 250.0, 130.0, 3.5)], 320, 240, &mut grid)
            .unwrap();
        let cell = 4 + 3;
        let c = &grid[cell * CHANNELS..cell * CHANNELS + CHANNELS];
        assert_eq!(c[0], 1.0);
        assert!((c[1] - 0.125).abs() < 1e-6 && (c[2] - 0.625).abs() < 1e-6);
        assert_eq!(c[3], 3.5);
        assert!((c[4] - 0.1).abs() < 1e-6);
        assert_eq!(grid.iter().filter(|&&x| x != 0.0).count(), 5);
    }

    #[test]
    fn nearest_gate_wins_a_shared_cell() {
        let spec = GridSpec::default();
        let mut grid = vec![0.0; spec.len()];
        let labels = [
            label(1, 10.0, 10.0, 6.0),
            label(2, 30.0, 30.0, 2.0),
            label(3, 20.0, 5.0, 4.0),
        ];
        spec.encode(&labels, 160, 120, &mut grid).unwrap();
        assert_eq!(grid[3], 2.0);
        assert!((grid[4] - 0.2).abs() < 1e-6);
    }

    #[test]
    fn decode_reads_every_cell_including_the_rightmost_column() {
        let spec = GridSpec::default();
        let mut grid = vec![0.0; spec.len()];
        let labels: Vec<GateLabel> = (0..12)
            .map(|i| {
                label(
                    i,
                    (i % 4) as f64 * 40.0 + 13.0,
                    (i / 4) as f64 * 40.0 + 27.0,
                    1.0 + i as f64,
                )
            })
            .collect();
        spec.encode(&labels, 160, 120, &mut grid).unwrap();
        let dets = spec.decode(&grid, 0.7).unwrap();
        assert_eq!(dets.len(), 12);
        for (d, l) in dets.iter().zip(&labels) {
            assert!((d.u as f64 - l.u).abs() < 1e-4 && (d.v as f64 - l.v).abs() < 1e-4);
            assert!((d.distance as f64 - l.distance).abs() < 1e-6);
            assert!((d.orientation as f64 - l.orientation).abs() < 1e-6);
        }
        assert_eq!(dets[3].col, 3);
    }

    #[test]
    fn threshold_is_strict_and_sizes_are_checked() {
        let spec = GridSpec::default();
        let mut grid = vec![0.0; spec.len()];
        grid[0] = 0.7;
        grid[5] = 0.71;
        let dets = spec.decode(&grid, 0.7).unwrap();
        assert_eq!(dets.len(), 1);
        assert_eq!((dets[0].row, dets[0].col), (0, 1));
        assert!(matches!(
            spec.decode(&grid[1..], 0.7),
            Err(GridError::Size { got: 59, .. })
        ));
    }

    #[test]
    fn outside_gates_are_skipped() {
        let spec = GridSpec::default();
        let mut grid = vec![1.0; spec.len()];
        spec.encode(
            &[label(0, -1.0, 5.0, 1.0), label(1, 160.0, 5.0, 1.0)],
            160,
            120,
            &mut grid,
        )
        .unwrap();
        assert!(grid.iter().all(|&x| x == 0.0));
    }
}
