//! What one step trains towards: the batch as a method sees it, the terms a method adds
//! (replay, distillation), and the groups of images that pass the network together.

use super::*;
use crate::error::Result;

/// A training batch as a method sees it: images `[n, H, W]` in [0, 1] and label grids
/// `[n, rows, cols, 5]`, flat.
pub struct Batch<'a> {
    pub images: &'a [f32],
    pub grids: &'a [f32],
    /// Indices into the training set.
    pub indices: &'a [usize],
}

/// What a set of images is trained towards, with its weight in the step's loss. Methods
/// hand it out owning its targets (`Objective`); a step's groups borrow them
/// (`Objective<&[f32]>`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Objective<D = Vec<f32>> {
    /// The gate loss against label grids (`[n, rows, cols, 5]`); `indicator`
    /// (`[n, rows, cols]`) replaces the labels' confidence as the object indicator
    /// (PredKD, where the teacher's outputs are the labels).
    Gate {
        target: D,
        indicator: Option<D>,
        weight: f64,
    },
    /// The mean squared difference to stored outputs (DER's logit replay).
    Outputs { target: D, weight: f64 },
    /// The mean squared difference of block `block`'s output (`[n, C, H, W]`) to
    /// `target` (FeatKD).
    Features {
        block: usize,
        target: D,
        weight: f64,
    },
}

impl Objective {
    /// The same objective, borrowing its targets.
    pub fn borrowed(&self) -> Objective<&[f32]> {
        match self {
            Objective::Gate {
                target,
                indicator,
                weight,
            } => Objective::Gate {
                target,
                indicator: indicator.as_deref(),
                weight: *weight,
            },
            Objective::Outputs { target, weight } => Objective::Outputs {
                target,
                weight: *weight,
            },
            Objective::Features {
                block,
                target,
                weight,
            } => Objective::Features {
                block: *block,
                target,
                weight: *weight,
            },
        }
    }
}

/// Samples a method adds to a step, and what they are trained towards.
pub struct Replay {
    pub images: Vec<f32>,
    pub objective: Objective,
    /// Joined to the current batch: one forward pass, one set of batch statistics and
    /// one mean loss over both (ER; needs a gate objective of the current batch's weight).
    /// Otherwise the samples get their own forward pass (DER, DER++).
    pub joined: bool,
}

/// What a method adds to one step: further objectives on the current batch
/// (distillation) and replayed samples.
#[derive(Default)]
pub struct StepTerms {
    pub current: Vec<Objective>,
    pub replays: Vec<Replay>,
}

/// Hooks of a continual-learning method; the defaults are plain fine-tuning.
pub trait Method {
    /// Called before training on task `task` (0-based) starts, with the model as the
    /// previous task left it (distillation takes its teacher here).
    fn start_task(&mut self, _task: usize, _model: &TrainedModel) -> Result<()> {
        Ok(())
    }
    /// Extra terms and replayed samples for this step.
    fn terms(&mut self, _batch: &Batch<'_>) -> Result<StepTerms> {
        Ok(StepTerms::default())
    }
    /// Called after the update with the batch's train-mode outputs of this step's
    /// forward pass (before the update); by default the batch is offered to the
    /// rehearsal memory, if the method keeps one.
    fn after_step(&mut self, batch: &Batch<'_>, outputs: &[f32]) -> Result<()> {
        if let Some(memory) = self.memory_mut() {
            memory.offer_batch(batch, outputs);
        }
        Ok(())
    }
    /// The rehearsal memory, for methods that keep one (what a checkpoint must hold).
    fn memory(&self) -> Option<&crate::methods::MemoryBuffer> {
        None
    }
    fn memory_mut(&mut self) -> Option<&mut crate::methods::MemoryBuffer> {
        None
    }
}

/// Plain training (offline, or naive fine-tuning).
pub struct Plain;
impl Method for Plain {}

/// Images that go through the network together (one set of batch statistics), and what
/// they are trained towards.
pub struct Group<'a> {
    pub images: &'a [f32],
    pub objectives: Vec<Objective<&'a [f32]>>,
}

/// Buffers of the current batch with its joined replays (ER), reused across steps.
#[derive(Default)]
pub struct Joined {
    images: Vec<f32>,
    grids: Vec<f32>,
}

/// The groups of one step: the current batch (with any joined replay and the method's
/// terms on it) first, then each other replay in its own group.
pub fn step_groups<'a>(
    images: &'a [f32],
    grids: &'a [f32],
    terms: &'a StepTerms,
    joined: &'a mut Joined,
) -> Result<Vec<Group<'a>>> {
    joined.images.clear();
    joined.grids.clear();
    for r in terms.replays.iter().filter(|r| r.joined) {
        let Objective::Gate {
            target: t,
            indicator: None,
            ..
        } = &r.objective
        else {
            crate::error::bail!("a joined replay needs labels");
        };
        if joined.images.is_empty() {
            joined.images.extend_from_slice(images);
            joined.grids.extend_from_slice(grids);
        }
        joined.images.extend_from_slice(&r.images);
        joined.grids.extend_from_slice(t);
    }
    let joined: &'a Joined = joined;
    let (first_images, first_grids) = if joined.images.is_empty() {
        (images, grids)
    } else {
        (&joined.images[..], &joined.grids[..])
    };
    let mut first = vec![Objective::Gate {
        target: first_grids,
        indicator: None,
        weight: 1.0,
    }];
    first.extend(terms.current.iter().map(Objective::borrowed));
    let mut groups = vec![Group {
        images: first_images,
        objectives: first,
    }];
    for r in terms.replays.iter().filter(|r| !r.joined) {
        groups.push(Group {
            images: &r.images,
            objectives: vec![r.objective.borrowed()],
        });
    }
    Ok(groups)
}
