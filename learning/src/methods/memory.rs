//! The rehearsal memory of ER, DER and DER++: a reservoir of samples with their labels
//! and the outputs they had when they were stored.

use crate::buffer::{Offer, Reservoir};
use crate::train::Batch;

/// One stored sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Memory {
    /// The input as the network saw it, `[H, W]` in [0, 1].
    pub image: Vec<f32>,
    /// Its label grid, `[rows, cols, 5]`, f32.
    pub labels: Vec<f32>,
    /// The train-mode outputs of the step that offered it (before that step's update);
    /// never refreshed.
    pub outputs: Vec<f32>,
}

/// Samples drawn from the memory, flat.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Drawn {
    pub images: Vec<f32>,
    pub labels: Vec<f32>,
    pub outputs: Vec<f32>,
}

impl Drawn {
    pub fn is_empty(&self) -> bool {
        self.images.is_empty()
    }
}

pub struct MemoryBuffer {
    reservoir: Reservoir<Memory>,
}

impl MemoryBuffer {
    pub fn new(capacity: usize, seed: u64) -> Self {
        Self {
            reservoir: Reservoir::new(capacity, seed),
        }
    }

    pub fn reservoir(&self) -> &Reservoir<Memory> {
        &self.reservoir
    }

    /// Offers every sample of the batch with its outputs.
    pub fn offer_batch(&mut self, batch: &Batch<'_>, outputs: &[f32]) {
        let n = batch.indices.len();
        if n == 0 {
            return;
        }
        let (px, cells) = (batch.images.len() / n, batch.grids.len() / n);
        for i in 0..n {
            let _: Offer = self.reservoir.offer(Memory {
                image: batch.images[i * px..(i + 1) * px].to_vec(),
                labels: batch.grids[i * cells..(i + 1) * cells].to_vec(),
                outputs: outputs[i * cells..(i + 1) * cells].to_vec(),
            });
        }
    }

    /// A memory continuing where the one that gave `reservoir`'s parts stood.
    pub fn from_reservoir(reservoir: Reservoir<Memory>) -> Self {
        Self { reservoir }
    }

    /// Offers one sample.
    pub fn offer(&mut self, memory: Memory) -> Offer {
        self.reservoir.offer(memory)
    }

    /// Stores one sample in place of the oldest (see [`Reservoir::offer_newest`]).
    pub fn offer_newest(&mut self, memory: Memory) -> Offer {
        self.reservoir.offer_newest(memory)
    }

    /// Up to `k` distinct samples, uniform without replacement.
    pub fn draw(&mut self, k: usize) -> Drawn {
        let slots = self.reservoir.sample(k);
        let mut d = Drawn::default();
        for s in slots {
            let m = &self.reservoir.items()[s];
            d.images.extend_from_slice(&m.image);
            d.labels.extend_from_slice(&m.labels);
            d.outputs.extend_from_slice(&m.outputs);
        }
        d
    }
}
