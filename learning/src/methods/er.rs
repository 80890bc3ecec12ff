//! ER: the current batch and a batch drawn from the memory in one forward pass under one
//! mean gate loss; the current batch is offered to the memory.

use super::MemoryBuffer;
use crate::error::Result;
use crate::train::{Batch, Method, Objective, Replay, StepTerms};

pub struct Er {
    memory: MemoryBuffer,
    replay: usize,
}

impl Er {
    pub fn new(memory: MemoryBuffer, replay: usize) -> Self {
        Self { memory, replay }
    }
}

impl Method for Er {
    fn terms(&mut self, _batch: &Batch<'_>) -> Result<StepTerms> {
        let drawn = self.memory.draw(self.replay);
        if drawn.is_empty() {
            return Ok(StepTerms::default());
        }
        Ok(StepTerms {
            current: Vec::new(),
            replays: vec![Replay {
                images: drawn.images,
                objective: Objective::Gate {
                    target: drawn.labels,
                    indicator: None,
                    weight: 1.0,
                },
                joined: true,
            }],
        })
    }

    fn memory(&self) -> Option<&MemoryBuffer> {
        Some(&self.memory)
    }

    fn memory_mut(&mut self) -> Option<&mut MemoryBuffer> {
        Some(&mut self.memory)
    }
}
