//! The frozen teacher of the distillation methods.

use crate::error::Result;
use gatelight_network::inference::InferenceNet;

use crate::train::TrainedModel;

/// A frozen copy of the model, run in inference mode (running statistics). It owns its
/// weights (folded into its own buffers), so the student's updates never reach it.
pub struct Teacher {
    net: InferenceNet,
    pixels: usize,
    cells: usize,
}

impl Teacher {
    pub fn snapshot(model: &TrainedModel) -> Result<Self> {
        let g = model.config.grid;
        let net = InferenceNet::from_tensors(&model.snapshot()?, &model.config)?;
        Ok(Self {
            net,
            pixels: g.width * g.height,
            cells: g.len(),
        })
    }

    /// The teacher for task `task`: none on the first, the model as it is on later ones.
    pub fn for_task(task: usize, model: &TrainedModel) -> Result<Option<Self>> {
        if task == 0 {
            Ok(None)
        } else {
            Self::snapshot(model).map(Some)
        }
    }

    /// Outputs for `images` (`[n, H, W]`), `[n, rows, cols, 5]`, and, for each block of
    /// `blocks`, its output `[n, C, H, W]`.
    pub fn run(&mut self, images: &[f32], blocks: &[usize]) -> Result<(Vec<f32>, Vec<Vec<f32>>)> {
        let n = images.len() / self.pixels.max(1);
        let mut out = vec![0f32; n * self.cells];
        let mut feats = vec![Vec::new(); blocks.len()];
        for (image, y) in images
            .chunks_exact(self.pixels)
            .zip(out.chunks_exact_mut(self.cells))
        {
            self.net
                .forward_features(image, y, blocks, &mut |b, values| {
                    for (slot, _) in blocks.iter().enumerate().filter(|(_, k)| **k == b) {
                        feats[slot].extend_from_slice(values);
                    }
                })?;
        }
        Ok((out, feats))
    }
}
