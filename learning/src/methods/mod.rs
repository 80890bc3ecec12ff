//! The paper's continual-learning methods (docs/STUDY.md, "Methods") behind [`crate::train::Method`]:
//! one file each, chosen by [`MethodKind`] with [`MethodParams`].

mod der;
mod er;
mod featkd;
mod memory;
mod predkd;
mod teacher;

use serde::{Deserialize, Serialize};

pub use der::Der;
pub use er::Er;
pub use featkd::FeatKd;
pub use memory::{Memory, MemoryBuffer};
pub use predkd::PredKd;
pub use teacher::Teacher;

use crate::train::{Method, Plain};

/// Every method of the study.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MethodKind {
    /// Joint training on every task at once: the upper bound.
    Offline,
    /// Plain fine-tuning, task after task.
    Naive,
    PredKd,
    FeatKd,
    Er,
    Der,
    DerPp,
}

impl MethodKind {
    pub const ALL: [MethodKind; 7] = [
        Self::Offline,
        Self::Naive,
        Self::PredKd,
        Self::FeatKd,
        Self::Er,
        Self::Der,
        Self::DerPp,
    ];

    /// The command-line and file name.
    pub fn key(self) -> &'static str {
        match self {
            Self::Offline => "offline",
            Self::Naive => "naive",
            Self::PredKd => "predkd",
            Self::FeatKd => "featkd",
            Self::Er => "er",
            Self::Der => "der",
            Self::DerPp => "derpp",
        }
    }

    /// The paper's name.
    pub fn label(self) -> &'static str {
        match self {
            Self::Offline => "Offline",
            Self::Naive => "Naive",
            Self::PredKd => "PredKD",
            Self::FeatKd => "FeatKD",
            Self::Er => "ER",
            Self::Der => "DER",
            Self::DerPp => "DER++",
        }
    }
}

impl std::fmt::Display for MethodKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.key())
    }
}

impl std::str::FromStr for MethodKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|m| m.key() == s.to_ascii_lowercase() || m.label() == s)
            .ok_or_else(|| {
                let keys: Vec<_> = Self::ALL.iter().map(|m| m.key()).collect();
                format!("`{s}` is not a method: {}", keys.join(", "))
            })
    }
}

/// The methods' weights and sizes; the defaults are the paper's (docs/STUDY.md, "Methods").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MethodParams {
    /// Rehearsal memory, samples (ER, DER, DER++).
    pub buffer: usize,
    /// Samples per replayed batch; 0 = the training batch size.
    pub replay_batch: usize,
    /// DER's weight of the logit replay.
    pub der_alpha: f64,
    /// DER++'s weight of the logit replay.
    pub derpp_alpha: f64,
    /// DER++'s weight of the label replay.
    pub derpp_beta: f64,
    /// PredKD's lambda.
    pub predkd_lambda: f64,
    /// FeatKD's lambda.
    pub featkd_lambda: f64,
    /// FeatKD's distilled blocks (0-based; the feature extractor has six).
    pub featkd_blocks: Vec<usize>,
}

impl Default for MethodParams {
    fn default() -> Self {
        Self {
            buffer: 200,
            replay_batch: 0,
            der_alpha: 0.3,
            derpp_alpha: 0.1,
            derpp_beta: 0.5,
            predkd_lambda: 1.0,
            featkd_lambda: 1.0,
            featkd_blocks: (0..6).collect(),
        }
    }
}

/// The method `kind` for a sequence seeded by `seed` (the buffer's draws).
pub fn build(
    kind: MethodKind,
    params: &MethodParams,
    batch_size: usize,
    seed: u64,
) -> Box<dyn Method> {
    let replay = if params.replay_batch == 0 {
        batch_size
    } else {
        params.replay_batch
    };
    match kind {
        MethodKind::Offline | MethodKind::Naive => Box::new(Plain),
        MethodKind::PredKd => Box::new(PredKd::new(params.predkd_lambda)),
        MethodKind::FeatKd => Box::new(FeatKd::new(
            params.featkd_lambda,
            params.featkd_blocks.clone(),
        )),
        MethodKind::Er => Box::new(Er::new(MemoryBuffer::new(params.buffer, seed), replay)),
        MethodKind::Der => Box::new(Der::new(
            MemoryBuffer::new(params.buffer, seed),
            replay,
            params.der_alpha,
            None,
        )),
        MethodKind::DerPp => Box::new(Der::new(
            MemoryBuffer::new(params.buffer, seed),
            replay,
            params.derpp_alpha,
            Some(params.derpp_beta),
        )),
    }
}
