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

/// What replayed samples are trained towards.
pub enum ReplayTarget {
    /// Label grids, under the gate loss (ER, DER++'s second term).
    Labels(Vec<f32>),
    /// Stored outputs, under the mean squared difference (DER's logit replay).
    Outputs(Vec<f32>),
}

/// Samples a method adds to a step.
pub struct Replay {
    pub images: Vec<f32>,
    pub target: ReplayTarget,
    pub weight: f64,
    /// Joined to the current batch: one forward pass, one set of batch statistics and
    /// one mean loss over both (ER; needs `Labels`, and the weight of the current batch).
    /// Otherwise the samples get their own forward pass (DER, DER++).
    pub joined: bool,
}

/// Further terms on the current batch (distillation).
pub enum CurrentTerm {
    /// The gate loss towards `target` (`[n, rows, cols, 5]`) with `indicator`
    /// (`[n, rows, cols]`) as the object indicator (PredKD).
    Gate {
        target: Vec<f32>,
        indicator: Option<Vec<f32>>,
        weight: f64,
    },
    /// The mean squared difference of block `block`'s output to `target` (FeatKD).
    Features {
        block: usize,
        target: Vec<f32>,
        weight: f64,
    },
}

/// What a method adds to one step.
#[derive(Default)]
pub struct StepTerms {
    pub current: Vec<CurrentTerm>,
    pub replays: Vec<Replay>,
}

/// Hooks of a continual-learning method; the defaults are plain fine-tuning.
pub trait Method {
    /// Called before training on task `task` (0-based) starts, with the model as the
    /// previous task left it (distillation takes its teacher here).
    fn start_task(&mut self, _task: usize, _model: &TrainableModel) -> Result<()> {
        Ok(())
    }
    /// Extra terms and replayed samples for this step.
    fn terms(&mut self, _batch: &Batch<'_>) -> Result<StepTerms> {
        Ok(StepTerms::default())
    }
    /// Called after the update with the batch's train-mode outputs of this step's
    /// forward pass (before the update), to offer the batch to a replay buffer.
    fn after_step(&mut self, _batch: &Batch<'_>, _outputs: &[f32]) -> Result<()> {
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

/// What one group of a step is trained towards.
pub enum Objective<'a> {
    /// The gate loss against label grids; `indicator` (`n * rows * cols`) replaces the
    /// labels' confidence as the object indicator.
    Gate {
        target: &'a [f32],
        indicator: Option<&'a [f32]>,
        weight: f64,
    },
    /// The mean squared difference to stored outputs.
    Outputs { target: &'a [f32], weight: f64 },
    /// The mean squared difference of block `block`'s output (`[n, C, H, W]`) to
    /// `target`.
    Features {
        block: usize,
        target: &'a [f32],
        weight: f64,
    },
}

/// Images that go through the network together (one set of batch statistics), and what
/// they are trained towards.
pub struct Group<'a> {
    pub images: &'a [f32],
    pub objectives: Vec<Objective<'a>>,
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
        let ReplayTarget::Labels(t) = &r.target else {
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
    for t in &terms.current {
        first.push(match t {
            CurrentTerm::Gate {
                target,
                indicator,
                weight,
            } => Objective::Gate {
                target,
                indicator: indicator.as_deref(),
                weight: *weight,
            },
            CurrentTerm::Features {
                block,
                target,
                weight,
            } => Objective::Features {
                block: *block,
                target,
                weight: *weight,
            },
        });
    }
    let mut groups = vec![Group {
        images: first_images,
        objectives: first,
    }];
    for r in terms.replays.iter().filter(|r| !r.joined) {
        groups.push(Group {
            images: &r.images,
            objectives: vec![match &r.target {
                ReplayTarget::Labels(t) => Objective::Gate {
                    target: t,
                    indicator: None,
                    weight: r.weight,
                },
                ReplayTarget::Outputs(t) => Objective::Outputs {
                    target: t,
                    weight: r.weight,
                },
            }],
        });
    }
    Ok(groups)
}
