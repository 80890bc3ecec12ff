//! DER and DER++: `alpha` times the mean squared difference between the outputs on a
//! memory batch and the outputs stored with it; DER++ adds `beta` times the gate loss on
//! a second, independent memory batch with its stored labels. Each replayed batch gets
//! its own forward pass (three per DER++ step).

use super::MemoryBuffer;
use crate::error::Result;
use crate::train::{Batch, Method, Objective, Replay, StepTerms};

pub struct Der {
    memory: MemoryBuffer,
    replay: usize,
    alpha: f64,
    /// DER++'s label replay; `None` for DER.
    beta: Option<f64>,
}

impl Der {
    pub fn new(memory: MemoryBuffer, replay: usize, alpha: f64, beta: Option<f64>) -> Self {
        Self {
            memory,
            replay,
            alpha,
            beta,
        }
    }
}

impl Method for Der {
    fn terms(&mut self, _batch: &Batch<'_>) -> Result<StepTerms> {
        let mut replays = Vec::new();
        let drawn = self.memory.draw(self.replay);
        if drawn.is_empty() {
            return Ok(StepTerms::default());
        }
        replays.push(Replay {
            images: drawn.images,
            objective: Objective::Outputs {
                target: drawn.outputs,
                weight: self.alpha,
            },
            joined: false,
        });
        if let Some(beta) = self.beta {
            let labels = self.memory.draw(self.replay);
            replays.push(Replay {
                images: labels.images,
                objective: Objective::Gate {
                    target: labels.labels,
                    indicator: None,
                    weight: beta,
                },
                joined: false,
            });
        }
        Ok(StepTerms {
            current: Vec::new(),
            replays,
        })
    }

    fn memory(&self) -> Option<&MemoryBuffer> {
        Some(&self.memory)
    }

    fn memory_mut(&mut self) -> Option<&mut MemoryBuffer> {
        Some(&mut self.memory)
    }
}
