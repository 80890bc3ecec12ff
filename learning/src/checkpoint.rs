//! The online learner's checkpoint: what a restarted learner needs to go on exactly
//! where it stood — the weights, the optimiser's moments and step, the rehearsal memory
//! with the outputs stored with each sample, the reservoir's counter and generator, and
//! the learner's own counters. One safetensors file (tensors, and the rest as JSON in its
//! metadata), written whole and renamed into place, so a kill never leaves half of one.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::buffer::{Reservoir, RngState};
use crate::methods::{Memory, MemoryBuffer};
use crate::optim::OptimiserState;

pub const FORMAT: &str = "gatelight-learner-checkpoint/1";
const META_KEY: &str = "gatelight";
const WEIGHTS: &str = "weights/";

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}", path = path.display())]
    Invalid { path: PathBuf, message: String },
}

/// The learner's counters and the memory's bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointMeta {
    pub format: String,
    /// The learning method (`derpp`, `er`, `naive`): a checkpoint of another is refused.
    pub method: String,
    pub step: u64,
    /// The last weights version published, and the publisher's generation: a resumed
    /// learner publishes the next version of the same generation.
    pub weights_version: u64,
    pub generation: u64,
    /// Labelled frames seen (the rhythm of the held-out slice).
    pub frames: u64,
    /// The held-out loss of the last published weights.
    pub published_loss: Option<f64>,
    /// The bookkeeping of each memory by name (e.g. `replay`, `holdout`); filled in by
    /// [`save`].
    #[serde(default)]
    pub memories: BTreeMap<String, MemoryMeta>,
    /// A study run's figures after its finished tasks (`gatelight experiment`); the
    /// learner's checkpoints have none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub sequence: Option<crate::protocol::SequenceState>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MemoryMeta {
    pub capacity: usize,
    pub seen: u64,
    pub rng: RngState,
}

pub struct Checkpoint {
    pub meta: CheckpointMeta,
    pub weights: Vec<(String, Tensor)>,
    pub optimiser: OptimiserState,
    pub memories: BTreeMap<String, MemoryBuffer>,
}

/// A tensor of the checkpoint, its bytes made only when the writer asks for them: a
/// memory's samples are gathered one part at a time as the file is written, never all
/// of them at once (a 200-frame replay memory is 15 MB of images).
enum Part<'a> {
    Tensor(Tensor),
    Floats {
        values: &'a [f32],
        shape: [usize; 1],
    },
    Gathered {
        items: &'a [Memory],
        pick: fn(&Memory) -> &Vec<f32>,
        shape: [usize; 2],
    },
}

fn le_bytes<'v>(values: impl Iterator<Item = &'v f32>) -> Vec<u8> {
    values.flat_map(|v| v.to_le_bytes()).collect()
}

impl safetensors::View for Part<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        match self {
            Part::Tensor(t) => safetensors::View::dtype(t),
            Part::Floats { .. } | Part::Gathered { .. } => safetensors::Dtype::F32,
        }
    }

    fn shape(&self) -> &[usize] {
        match self {
            Part::Tensor(t) => t.dims(),
            Part::Floats { shape, .. } => shape,
            Part::Gathered { shape, .. } => shape,
        }
    }

    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        match self {
            Part::Tensor(t) => safetensors::View::data(t),
            Part::Floats { values, .. } => le_bytes(values.iter()).into(),
            Part::Gathered { items, pick, .. } => {
                le_bytes(items.iter().flat_map(|m| pick(m).iter())).into()
            }
        }
    }

    fn data_len(&self) -> usize {
        match self {
            Part::Tensor(t) => safetensors::View::data_len(t),
            Part::Floats { values, .. } => values.len() * 4,
            Part::Gathered { shape, .. } => shape[0] * shape[1] * 4,
        }
    }
}

/// Writes the checkpoint to `path` (streamed into a temporary file beside it, synced,
/// then renamed over it).
pub fn save(
    path: &Path,
    meta: &CheckpointMeta,
    weights: &[(String, Tensor)],
    optimiser: &OptimiserState,
    memories: &[(&str, &MemoryBuffer)],
) -> Result<(), CheckpointError> {
    let invalid = |message: String| CheckpointError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    let tensor_err = |e: candle_core::Error| invalid(e.to_string());
    let mut parts: Vec<(String, Part)> = weights
        .iter()
        .map(|(n, t)| {
            Ok((
                format!("{WEIGHTS}{n}"),
                Part::Tensor(t.to_device(&Device::Cpu)?),
            ))
        })
        .collect::<candle_core::Result<_>>()
        .map_err(tensor_err)?;
    for (name, values) in [("optimiser/m", &optimiser.m), ("optimiser/v", &optimiser.v)] {
        parts.push((
            name.into(),
            Part::Floats {
                values,
                shape: [values.len()],
            },
        ));
    }
    let mut meta = meta.clone();
    meta.memories.clear();
    for (key, mem) in memories {
        let (seen, items, rng) = mem.reservoir().parts();
        if let Some(first) = items.first() {
            type Pick = fn(&Memory) -> &Vec<f32>;
            // Stored under `logits`, the name checkpoints have always used.
            let picks: [(&str, Pick); 3] = [
                ("images", |m| &m.image),
                ("labels", |m| &m.labels),
                ("logits", |m| &m.outputs),
            ];
            for (part, pick) in picks {
                let per = pick(first).len();
                if let Some(m) = items.iter().find(|m| pick(m).len() != per) {
                    return Err(invalid(format!(
                        "memory `{key}`: samples of {} and {per} {part} values",
                        pick(m).len()
                    )));
                }
                parts.push((
                    format!("{key}/{part}"),
                    Part::Gathered {
                        items,
                        pick,
                        shape: [items.len(), per],
                    },
                ));
            }
        }
        meta.memories.insert(
            key.to_string(),
            MemoryMeta {
                capacity: mem.reservoir().capacity(),
                seen,
                rng,
            },
        );
    }
    let mut info = HashMap::new();
    info.insert(
        META_KEY.to_string(),
        serde_json::to_string(&meta).map_err(|e| invalid(e.to_string()))?,
    );
    info.insert("optimiser_step".into(), optimiser.step.to_string());
    let io = |source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    };
    // Streamed by safetensors into a temporary folder of ours beside the checkpoint (its
    // own temporary file goes there too, so a kill leaves nothing that
    // `remove_stale_temporaries` does not know), then synced and renamed into place.
    let tmp_dir = gatelight_dataset::sequence::temporary_beside(path);
    std::fs::create_dir(&tmp_dir).map_err(io)?;
    let tmp = tmp_dir.join("checkpoint.safetensors");
    let written = safetensors::serialize_to_file(parts, Some(info), &tmp).map_err(|e| match e {
        safetensors::SafeTensorError::IoError(source) => io(source),
        other => invalid(other.to_string()),
    });
    let persisted =
        written.and_then(|()| gatelight_dataset::sequence::persist_synced(&tmp, path).map_err(io));
    let _ = std::fs::remove_dir_all(&tmp_dir);
    persisted
}

/// Reads a checkpoint written by [`save`], checking its format and its parts.
pub fn load(path: &Path) -> Result<Checkpoint, CheckpointError> {
    let invalid = |message: String| CheckpointError::Invalid {
        path: path.to_path_buf(),
        message,
    };
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let (_, st_meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| invalid(format!("not a checkpoint: {e}")))?;
    let info = st_meta.metadata().clone().unwrap_or_default();
    let meta: CheckpointMeta = serde_json::from_str(
        info.get(META_KEY)
            .ok_or_else(|| invalid(format!("no `{META_KEY}` metadata")))?,
    )
    .map_err(|e| invalid(format!("metadata: {e}")))?;
    if meta.format != FORMAT {
        return Err(invalid(format!(
            "format `{}`, this version reads `{FORMAT}`",
            meta.format
        )));
    }
    let optimiser_step: u64 = info
        .get("optimiser_step")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| invalid("no `optimiser_step` metadata".into()))?;
    let mut tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| invalid(e.to_string()))?;
    let mut take = |name: &str| -> Result<Vec<f32>, CheckpointError> {
        let t = tensors
            .remove(name)
            .ok_or_else(|| invalid(format!("no tensor `{name}`")))?;
        t.to_dtype(DType::F32)
            .and_then(|t| t.flatten_all())
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| invalid(format!("`{name}`: {e}")))
    };
    let optimiser = OptimiserState {
        step: optimiser_step,
        m: take("optimiser/m")?,
        v: take("optimiser/v")?,
    };
    if optimiser.m.len() != optimiser.v.len() {
        return Err(invalid("the optimiser's moments differ in length".into()));
    }
    let mut memories = BTreeMap::new();
    for (key, m) in &meta.memories {
        let n = m.seen.min(m.capacity as u64) as usize;
        let items = if n == 0 {
            Vec::new()
        } else {
            let (images, labels, logits) = (
                take(&format!("{key}/images"))?,
                take(&format!("{key}/labels"))?,
                take(&format!("{key}/logits"))?,
            );
            if images.len() % n != 0 || labels.len() % n != 0 || logits.len() % n != 0 {
                return Err(invalid(format!("memory `{key}` does not hold {n} samples")));
            }
            let (px, cells, outs) = (images.len() / n, labels.len() / n, logits.len() / n);
            (0..n)
                .map(|i| Memory {
                    image: images[i * px..(i + 1) * px].to_vec(),
                    labels: labels[i * cells..(i + 1) * cells].to_vec(),
                    outputs: logits[i * outs..(i + 1) * outs].to_vec(),
                })
                .collect()
        };
        let r = Reservoir::from_parts(m.capacity, m.seen, items, &m.rng)
            .map_err(|e| invalid(format!("memory `{key}`: {e}")))?;
        memories.insert(key.clone(), MemoryBuffer::from_reservoir(r));
    }
    let mut weights: Vec<(String, Tensor)> = tensors
        .into_iter()
        .filter_map(|(n, t)| n.strip_prefix(WEIGHTS).map(|s| (s.to_string(), t)))
        .collect();
    weights.sort_by(|a, b| a.0.cmp(&b.0));
    if weights.is_empty() {
        return Err(invalid("no weights".into()));
    }
    Ok(Checkpoint {
        meta,
        weights,
        optimiser,
        memories,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::Batch;

    #[test]
    fn a_checkpoint_round_trips_and_the_memory_goes_on_identically() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("learner.ckpt");
        let mut mem = MemoryBuffer::new(3, 5);
        let (px, cells) = (4, 2);
        for k in 0..5 {
            let images: Vec<f32> = (0..2 * px).map(|i| (i + k) as f32 / 7.0).collect();
            let grids: Vec<f32> = (0..2 * cells).map(|i| (i * k) as f32).collect();
            let outs: Vec<f32> = grids.iter().map(|g| g + 0.5).collect();
            let batch = Batch {
                images: &images,
                grids: &grids,
                indices: &[0, 1],
            };
            mem.offer_batch(&batch, &outs);
        }
        let weights = vec![(
            "block1.conv.weight".to_string(),
            Tensor::new(&[1.5f32, -2.0], &Device::Cpu).unwrap(),
        )];
        let opt = OptimiserState {
            step: 17,
            m: vec![0.1, 0.2],
            v: vec![0.3, 0.4],
        };
        let meta = CheckpointMeta {
            format: FORMAT.into(),
            method: "derpp".into(),
            step: 40,
            weights_version: 4,
            generation: 99,
            frames: 51,
            published_loss: Some(2.5),
            memories: BTreeMap::new(),
            sequence: None,
        };
        let empty = MemoryBuffer::new(4, 1);
        save(
            &path,
            &meta,
            &weights,
            &opt,
            &[("replay", &mem), ("holdout", &empty)],
        )
        .unwrap();
        let mut back = load(&path).unwrap();
        assert_eq!((back.meta.step, back.meta.frames), (40, 51));
        assert_eq!(back.meta.published_loss, Some(2.5));
        assert_eq!(back.meta.memories["replay"].seen, 10);
        assert!(back.memories["holdout"].reservoir().is_empty());
        assert_eq!(back.optimiser, opt);
        assert_eq!(back.weights[0].0, "block1.conv.weight");
        assert_eq!(
            back.weights[0].1.to_vec1::<f32>().unwrap(),
            vec![1.5f32, -2.0]
        );
        let restored = back.memories.get_mut("replay").unwrap();
        assert_eq!(restored.reservoir().items(), mem.reservoir().items());
        assert_eq!(restored.draw(2), mem.draw(2));

        std::fs::write(&path, b"not a checkpoint").unwrap();
        let e = load(&path).err().unwrap().to_string();
        assert!(
            e.contains("learner.ckpt") && e.contains("not a checkpoint"),
            "{e}"
        );
    }
}
