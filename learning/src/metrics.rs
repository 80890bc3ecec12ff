//! The paper's detection metrics (docs/STUDY.md, "Metrics") from output and label grids.
//!
//! - Per-gate errors over the label cells that hold a gate: `E_c` = |du| + |dv| in pixels
//!   of the model input, `E_d` in metres, `E_theta` in radians.
//! - The authors' cell-averaged figures: the same absolute errors times the object
//!   indicator, averaged over every cell (empty ones included), x and y in cell units.
//! - `AP`: cells ranked by predicted confidence; a cell predicted positive is a true
//!   positive when its label cell holds a gate; a threshold at every distinct confidence;
//!   `AP = sum (R(n) - R(n-1)) P(n)`. `AP_centre` also needs the predicted centre within
//!   half a cell (Euclidean) of the label's.

use std::collections::BTreeMap;

use gatelight_vision::grid::{CHANNELS, GridSpec};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Metrics {
    pub samples: usize,
    pub gates: usize,
    #[serde(rename = "E_c_px")]
    pub e_c_px: f64,
    #[serde(rename = "E_d_m")]
    pub e_d_m: f64,
    #[serde(rename = "E_theta_rad")]
    pub e_theta_rad: f64,
    #[serde(rename = "E_c_cells")]
    pub e_c_cells: f64,
    #[serde(rename = "E_d_cells")]
    pub e_d_cells: f64,
    #[serde(rename = "E_theta_cells")]
    pub e_theta_cells: f64,
    #[serde(rename = "AP")]
    pub ap: f64,
    #[serde(rename = "AP_centre")]
    pub ap_centre: f64,
}

/// Accumulates predictions, then computes the metrics.
#[derive(Debug, Clone)]
pub struct MetricsBuilder {
    grid: GridSpec,
    samples: usize,
    gates: usize,
    sum_c_px: f64,
    sum_d: f64,
    sum_theta: f64,
    sum_c_cells: f64,
    cells: usize,
    /// (confidence, label holds a gate, centre within half a cell)
    ranked: Vec<(f32, bool, bool)>,
}

impl MetricsBuilder {
    pub fn new(grid: GridSpec) -> Self {
        Self {
            grid,
            samples: 0,
            gates: 0,
            sum_c_px: 0.0,
            sum_d: 0.0,
            sum_theta: 0.0,
            sum_c_cells: 0.0,
            cells: 0,
            ranked: Vec::new(),
        }
    }

    /// Adds one sample's output grid and label grid (`rows * cols * 5` each).
    pub fn add(&mut self, output: &[f32], label: &[f32]) {
        let (cw, ch) = (self.grid.cell_width(), self.grid.cell_height());
        self.samples += 1;
        for (o, l) in output
            .chunks_exact(CHANNELS)
            .zip(label.chunks_exact(CHANNELS))
        {
            self.cells += 1;
            let gate = l[0] > 0.5;
            let du = (o[1] - l[1]).abs() as f64;
            let dv = (o[2] - l[2]).abs() as f64;
            let centre_ok =
                gate && ((du * cw).powi(2) + (dv * ch).powi(2)).sqrt() <= cw.min(ch) / 2.0;
            self.ranked.push((o[0], gate, centre_ok));
            if gate {
                self.gates += 1;
                self.sum_c_px += du * cw + dv * ch;
                self.sum_c_cells += du + dv;
                self.sum_d += (o[3] - l[3]).abs() as f64;
                self.sum_theta += (o[4] - l[4]).abs() as f64;
            }
        }
    }

    pub fn finish(&self) -> Metrics {
        let g = self.gates.max(1) as f64;
        let c = self.cells.max(1) as f64;
        Metrics {
            samples: self.samples,
            gates: self.gates,
            e_c_px: self.sum_c_px / g,
            e_d_m: self.sum_d / g,
            e_theta_rad: self.sum_theta / g,
            e_c_cells: self.sum_c_cells / c,
            e_d_cells: self.sum_d / c,
            e_theta_cells: self.sum_theta / c,
            ap: average_precision(&self.ranked, self.gates, |r| r.1),
            ap_centre: average_precision(&self.ranked, self.gates, |r| r.2),
        }
    }
}

/// AP over every distinct confidence threshold. `positives`: label cells with a gate.
pub fn average_precision(
    ranked: &[(f32, bool, bool)],
    positives: usize,
    is_tp: impl Fn(&(f32, bool, bool)) -> bool,
) -> f64 {
    if positives == 0 {
        return 0.0;
    }
    let mut order: Vec<&(f32, bool, bool)> = ranked.iter().collect();
    order.sort_by(|a, b| b.0.total_cmp(&a.0));
    let (mut tp, mut fp) = (0usize, 0usize);
    let mut ap = 0.0;
    let mut last_recall = 0.0;
    let mut i = 0;
    while i < order.len() {
        // Every cell with the same confidence enters at the same threshold.
        let conf = order[i].0;
        while i < order.len() && order[i].0 == conf {
            if is_tp(order[i]) {
                tp += 1;
            } else {
                fp += 1;
            }
            i += 1;
        }
        let recall = tp as f64 / positives as f64;
        let precision = tp as f64 / (tp + fp) as f64;
        ap += (recall - last_recall) * precision;
        last_recall = recall;
    }
    ap
}

/// Metrics of every sample and per light level.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    #[serde(flatten)]
    pub overall: Metrics,
    pub params: usize,
    pub per_level: BTreeMap<String, Metrics>,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cells(list: &[(usize, [f32; 5])]) -> Vec<f32> {
        let mut g = vec![0f32; 60];
        for (i, c) in list {
            g[i * 5..i * 5 + 5].copy_from_slice(c);
        }
        g
    }

    #[test]
    fn ap_by_hand() {
        // Ranked: 0.9 TP, 0.8 FP, 0.7 TP, 0.6 FP; 3 positives (one never predicted high).
        // thresholds: 0.9: P=1, R=1/3; 0.8: P=1/2, R=1/3; 0.7: P=2/3, R=2/3; 0.6: P=2/4, R=2/3;
        // rest (0.0): 1 TP of 3 + 8 FP... all remaining cells have conf 0.
        let ranked = vec![
            (0.9, true, true),
            (0.8, false, false),
            (0.7, true, false),
            (0.6, false, false),
            (0.0, true, true),
        ];
        let ap = average_precision(&ranked, 3, |r| r.1);
        let expect = (1.0 / 3.0) * 1.0 + (1.0 / 3.0) * (2.0 / 3.0) + (1.0 / 3.0) * (3.0 / 5.0);
        assert!((ap - expect).abs() < 1e-12, "{ap} vs {expect}");
        let ap_c = average_precision(&ranked, 3, |r| r.2);
        let expect_c = (1.0 / 3.0) * 1.0 + (1.0 / 3.0) * (2.0 / 5.0);
        assert!((ap_c - expect_c).abs() < 1e-12, "{ap_c} vs {expect_c}");
    }

    #[test]
    fn ties_enter_together() {
        let ranked = vec![(0.5, true, true), (0.5, false, false)];
        assert!((average_precision(&ranked, 1, |r| r.1) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn perfect_predictions() {
        let label = cells(&[
            (0, [1.0, 0.5, 0.5, 3.0, 0.2]),
            (7, [1.0, 0.1, 0.9, 6.0, -0.3]),
        ]);
        let mut b = MetricsBuilder::new(GridSpec::default());
        b.add(&label, &label);
        let m = b.finish();
        assert_eq!((m.samples, m.gates), (1, 2));
        assert_eq!((m.e_c_px, m.e_d_m, m.e_theta_rad), (0.0, 0.0, 0.0));
        assert!((m.ap - 1.0).abs() < 1e-12 && (m.ap_centre - 1.0).abs() < 1e-12);
    }

    #[test]
    fn errors_by_hand() {
        let label = cells(&[
            (0, [1.0, 0.5, 0.5, 3.0, 0.2]),
            (7, [1.0, 0.1, 0.9, 6.0, -0.3]),
        ]);
        let out = cells(&[
            (0, [0.9, 0.6, 0.3, 3.5, 0.1]),  // du 4 px, dv 8 px, dd 0.5, dth 0.1
            (7, [0.2, 0.1, 0.9, 5.0, -0.3]), // dd 1.0
            (3, [0.95, 0.5, 0.5, 2.0, 0.0]), // a false positive
        ]);
        let mut b = MetricsBuilder::new(GridSpec::default());
        b.add(&out, &label);
        let m = b.finish();
        assert!((m.e_c_px - 6.0).abs() < 1e-5, "{}", m.e_c_px);
        assert!((m.e_d_m - 0.75).abs() < 1e-6);
        assert!((m.e_theta_rad - 0.05).abs() < 1e-6);
        assert!((m.e_c_cells - 0.3 / 12.0).abs() < 1e-6);
        // ranking: 0.95 FP, 0.9 TP, 0.2 TP, then 9 cells at 0 (FP).
        let expect = 0.5 * 0.5 + 0.5 * (2.0 / 3.0);
        assert!((m.ap - expect).abs() < 1e-9, "{} vs {expect}", m.ap);
    }
}
