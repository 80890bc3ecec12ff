//! FeatKD: the distance between the student's and the frozen teacher's block outputs on
//! the current inputs, summed over the chosen blocks.
//!
//! The paper writes the squared L2 distance; each block's term here is that distance
//! divided by the block's size (the mean squared difference). Unnormalised, the first
//! block's 76,800 values per sample would outweigh the gate loss by orders of magnitude
//! and the other blocks would hardly count; `featkd_lambda` scales the sum.

use super::Teacher;
use crate::error::Result;
use crate::train::{Batch, Method, Objective, StepTerms, TrainedModel};

pub struct FeatKd {
    lambda: f64,
    blocks: Vec<usize>,
    teacher: Option<Teacher>,
}

impl FeatKd {
    pub fn new(lambda: f64, blocks: Vec<usize>) -> Self {
        Self {
            lambda,
            blocks,
            teacher: None,
        }
    }
}

impl Method for FeatKd {
    fn start_task(&mut self, task: usize, model: &TrainedModel) -> Result<()> {
        self.teacher = Teacher::for_task(task, model)?;
        Ok(())
    }

    fn terms(&mut self, batch: &Batch<'_>) -> Result<StepTerms> {
        let Some(teacher) = self.teacher.as_mut() else {
            return Ok(StepTerms::default());
        };
        let (_, feats) = teacher.run(batch.images, &self.blocks)?;
        Ok(StepTerms {
            current: self
                .blocks
                .iter()
                .zip(feats)
                .map(|(&block, target)| Objective::Features {
                    block,
                    target,
                    weight: self.lambda,
                })
                .collect(),
            replays: Vec::new(),
        })
    }
}
