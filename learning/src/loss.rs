//! The gate loss (REFERENCE §3), with the authors' Keras reduction: summed over the
//! columns, averaged over rows and batch.

use candle_core::{D, Result, Tensor};
use serde::{Deserialize, Serialize};

/// Weights of the loss terms (defaults 5, 5, 0.5, 5, 5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    pub xy: f64,
    pub obj: f64,
    pub noobj: f64,
    pub distance: f64,
    pub orientation: f64,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            xy: 5.0,
            obj: 5.0,
            noobj: 0.5,
            distance: 5.0,
            orientation: 5.0,
        }
    }
}

fn channel(t: &Tensor, c: usize) -> Result<Tensor> {
    t.narrow(D::Minus1, c, 1)?.squeeze(D::Minus1)
}

/// Gate loss of `pred` against `target` (both `[N, rows, cols, 5]`), with the target's
/// confidence as the object indicator.
pub fn gate_loss(pred: &Tensor, target: &Tensor, w: &LossWeights) -> Result<Tensor> {
    let indicator = channel(target, 0)?;
    gate_loss_with_indicator(pred, target, &indicator, w)
}

/// Gate loss with an explicit object indicator `[N, rows, cols]` (PredKD uses the
/// teacher's confidences clamped at 0).
pub fn gate_loss_with_indicator(
    pred: &Tensor,
    target: &Tensor,
    indicator: &Tensor,
    w: &LossWeights,
) -> Result<Tensor> {
    let sq = |c: usize| -> Result<Tensor> { (channel(target, c)? - channel(pred, c)?)?.sqr() };
    let xy = (sq(1)? + sq(2)?)?;
    let conf = sq(0)?;
    let empty = indicator.affine(-1.0, 1.0)?;
    let per_cell = ((indicator
        * ((xy * w.xy)?
            + (conf.clone() * w.obj)?
            + (sq(3)? * w.distance)?
            + (sq(4)? * w.orientation)?)?)?
        + (empty * (conf * w.noobj)?)?)?;
    per_cell.sum(D::Minus1)?.mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn grid(cells: &[[f32; 5]], n: usize) -> Tensor {
        let v: Vec<f32> = cells.iter().flatten().copied().collect();
        Tensor::from_vec(v, (n, 3, 4, 5), &Device::Cpu).unwrap()
    }

    #[test]
    fn hand_computed_values() {
        // One sample; a gate in cell (0, 0), nothing elsewhere.
        let mut t = vec![[0f32; 5]; 12];
        t[0] = [1.0, 0.5, 0.25, 3.0, 0.1];
        let mut p = vec![[0f32; 5]; 12];
        p[0] = [0.8, 0.4, 0.45, 2.5, -0.1];
        p[5] = [0.6, 0.3, 0.3, 1.0, 1.0];
        // cell 0: xy = 0.01 + 0.04 = 0.05, obj = 0.04, d = 0.25, theta = 0.04
        //   5 * (0.05 + 0.04 + 0.25 + 0.04) = 1.9
        // cell 5: noobj = 0.36 -> 0.5 * 0.36 = 0.18 (its other channels are ignored)
        // sum over columns per row: row 0 = 1.9, row 1 = 0.18, row 2 = 0; mean over rows.
        let l = gate_loss(&grid(&p, 1), &grid(&t, 1), &LossWeights::default())
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((l - (1.9 + 0.18) / 3.0).abs() < 1e-6, "{l}");
    }

    #[test]
    fn averages_over_batch_and_weights_apply() {
        let mut t = vec![[0f32; 5]; 24];
        t[0] = [1.0, 0.5, 0.5, 2.0, 0.0];
        let mut p = t.clone();
        p[0][3] = 3.0; // distance off by 1 in sample 0
        p[12 + 11][0] = 1.0; // a false positive in sample 1
        let w = LossWeights {
            distance: 2.0,
            noobj: 1.0,
            ..LossWeights::default()
        };
        let l = gate_loss(&grid(&p, 2), &grid(&t, 2), &w)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        // (2 * 1 + 1 * 1) over 2 samples x 3 rows.
        assert!((l - 3.0 / 6.0).abs() < 1e-6, "{l}");
        let perfect = gate_loss(&grid(&t, 2), &grid(&t, 2), &w)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(perfect, 0.0);
    }
}
