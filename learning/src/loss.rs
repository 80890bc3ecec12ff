//! The gate loss (docs/MODEL.md, "Gate loss"), with the authors' Keras reduction: summed over the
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

/// The gate loss on flat `[n, rows, cols, 5]` slices, with its gradient: adds
/// `weight * d loss / d pred` to `grad` and returns the (unweighted) loss. `indicator`
/// (`n * rows * cols`) replaces the target's confidence as the object indicator. The
/// same function as [`gate_loss_with_indicator`] (tested), for the CPU training path.
pub fn gate_loss_grad(
    pred: &[f32],
    target: &[f32],
    indicator: Option<&[f32]>,
    cols: usize,
    w: &LossWeights,
    weight: f64,
    grad: &mut [f32],
) -> f64 {
    // Mean over samples and rows of the per-row sums over the `cols` columns.
    let norm = (pred.len() / CELL / cols.max(1)).max(1) as f64;
    let mut total = 0.0;
    for (i, ((p, t), g)) in pred
        .chunks_exact(CELL)
        .zip(target.chunks_exact(CELL))
        .zip(grad.chunks_exact_mut(CELL))
        .enumerate()
    {
        let ind = indicator.map_or(t[0], |v| v[i]) as f64;
        let d = |c: usize| p[c] as f64 - t[c] as f64;
        let conf_w = ind * w.obj + (1.0 - ind) * w.noobj;
        let chan_w = [
            conf_w,
            ind * w.xy,
            ind * w.xy,
            ind * w.distance,
            ind * w.orientation,
        ];
        for c in 0..CELL {
            let e = d(c);
            total += chan_w[c] * e * e;
            g[c] += (weight * 2.0 * chan_w[c] * e / norm) as f32;
        }
    }
    total / norm
}

/// Mean squared difference of `pred` and `target` (DER's logit replay), adding
/// `weight * d / d pred` to `grad`; returns the unweighted loss.
pub fn mse_grad(pred: &[f32], target: &[f32], weight: f64, grad: &mut [f32]) -> f64 {
    let n = pred.len().max(1) as f64;
    let mut total = 0.0;
    for ((p, t), g) in pred.iter().zip(target).zip(grad.iter_mut()) {
        let e = *p as f64 - *t as f64;
        total += e * e;
        *g += (weight * 2.0 * e / n) as f32;
    }
    total / n
}

/// Values per grid cell.
pub(crate) const CELL: usize = 5;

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

    #[test]
    fn flat_gradients_equal_candle_autograd() {
        use candle_core::Var;
        use rand::{Rng, SeedableRng};
        let dev = Device::Cpu;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let n = 3;
        let p: Vec<f32> = (0..n * 60)
            .map(|_| rng.random::<f32>() * 2.0 - 0.5)
            .collect();
        let mut t = vec![0f32; n * 60];
        for cell in [0, 7, 13, 30] {
            t[cell * 5..cell * 5 + 5].copy_from_slice(&[1.0, 0.3, 0.7, 4.0, -0.2]);
        }
        let ind: Vec<f32> = (0..n * 12).map(|_| rng.random::<f32>()).collect();
        let w = LossWeights {
            xy: 4.0,
            noobj: 0.7,
            ..LossWeights::default()
        };
        for indicator in [None, Some(&ind[..])] {
            let v = Var::from_tensor(&Tensor::from_slice(&p, (n, 3, 4, 5), &dev).unwrap()).unwrap();
            let tt = Tensor::from_slice(&t, (n, 3, 4, 5), &dev).unwrap();
            let l = match indicator {
                None => gate_loss(v.as_tensor(), &tt, &w).unwrap(),
                Some(i) => {
                    let it = Tensor::from_slice(i, (n, 3, 4), &dev).unwrap();
                    gate_loss_with_indicator(v.as_tensor(), &tt, &it, &w).unwrap()
                }
            };
            let want = l
                .backward()
                .unwrap()
                .get(v.as_tensor())
                .unwrap()
                .flatten_all()
                .unwrap();
            let want = want.to_vec1::<f32>().unwrap();
            let mut g = vec![0f32; p.len()];
            let got = gate_loss_grad(&p, &t, indicator, 4, &w, 0.5, &mut g);
            let lv = l.to_scalar::<f32>().unwrap() as f64;
            assert!((got - lv).abs() < 1e-5 * lv.abs().max(1.0), "{got} vs {lv}");
            for (a, b) in g.iter().zip(&want) {
                assert!((a - 0.5 * b).abs() < 1e-6, "{a} vs {}", 0.5 * b);
            }
        }
        let target: Vec<f32> = p.iter().map(|v| v * 0.5).collect();
        let v = Var::from_tensor(&Tensor::from_slice(&p, p.len(), &dev).unwrap()).unwrap();
        let tt = Tensor::from_slice(&target, p.len(), &dev).unwrap();
        let l = (v.as_tensor() - &tt)
            .unwrap()
            .sqr()
            .unwrap()
            .mean_all()
            .unwrap();
        let want = l
            .backward()
            .unwrap()
            .get(v.as_tensor())
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let mut g = vec![0f32; p.len()];
        let got = mse_grad(&p, &target, 0.1, &mut g);
        assert!((got - l.to_scalar::<f32>().unwrap() as f64).abs() < 1e-6);
        for (a, b) in g.iter().zip(&want) {
            assert!((a - 0.1 * b).abs() < 1e-7, "{a} vs {b}");
        }
    }
}
