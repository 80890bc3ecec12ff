//! PredKD: the gate loss between the student's and the frozen teacher's outputs on the
//! current inputs, the teacher's confidences clamped at 0 as the object indicator.

use super::Teacher;
use crate::error::Result;
use crate::train::{Batch, Method, Objective, StepTerms, TrainedModel};

pub struct PredKd {
    lambda: f64,
    teacher: Option<Teacher>,
}

impl PredKd {
    pub fn new(lambda: f64) -> Self {
        Self {
            lambda,
            teacher: None,
        }
    }
}

impl Method for PredKd {
    fn start_task(&mut self, task: usize, model: &TrainedModel) -> Result<()> {
        self.teacher = Teacher::for_task(task, model)?;
        Ok(())
    }

    fn terms(&mut self, batch: &Batch<'_>) -> Result<StepTerms> {
        let Some(teacher) = self.teacher.as_mut() else {
            return Ok(StepTerms::default());
        };
        let (target, _) = teacher.run(batch.images, &[])?;
        let indicator = target.chunks_exact(5).map(|c| c[0].max(0.0)).collect();
        Ok(StepTerms {
            current: vec![Objective::Gate {
                target,
                indicator: Some(indicator),
                weight: self.lambda,
            }],
            replays: Vec::new(),
        })
    }
}
