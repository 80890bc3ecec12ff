//! Samples in memory and their batches as tensors.

use gatelight_network::spec::input_value;
use std::path::Path;

use candle_core::{Device, Result, Tensor};
use gatelight_dataset::collection::{Dataset, SampleLoader, SampleRef, SplitFractions};
use gatelight_dataset::sequence::Issue;
use gatelight_vision::grid::GridSpec;
use sha2::{Digest, Sha256};

/// Which part of the split.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SplitPart {
    Train,
    Validation,
    Test,
    All,
}

impl std::str::FromStr for SplitPart {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "train" => Ok(Self::Train),
            "val" | "validation" => Ok(Self::Validation),
            "test" => Ok(Self::Test),
            "all" => Ok(Self::All),
            _ => Err(format!("`{s}` is not a split: train, val, test or all")),
        }
    }
}

impl SplitPart {
    pub fn refs(self, split: &gatelight_dataset::collection::Split) -> Vec<SampleRef> {
        match self {
            Self::Train => split.train.clone(),
            Self::Validation => split.validation.clone(),
            Self::Test => split.test.clone(),
            Self::All => {
                let mut all: Vec<SampleRef> = split
                    .train
                    .iter()
                    .chain(&split.validation)
                    .chain(&split.test)
                    .copied()
                    .collect();
                all.sort();
                all
            }
        }
    }
}

/// Loaded samples: pencil images at the model input and label grids.
#[derive(Debug, Clone, Default)]
pub struct SampleSet {
    pub pencil: Vec<Vec<u8>>,
    pub grids: Vec<Vec<f32>>,
    pub light: Vec<f64>,
    /// `(sequence name, frame)` of each sample.
    pub ids: Vec<(String, usize)>,
}

impl SampleSet {
    pub fn len(&self) -> usize {
        self.grids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.grids.is_empty()
    }

    /// Appends copies of `other`'s samples.
    pub fn append(&mut self, other: &SampleSet) {
        self.pencil.extend(other.pencil.iter().cloned());
        self.grids.extend(other.grids.iter().cloned());
        self.light.extend_from_slice(&other.light);
        self.ids.extend(other.ids.iter().cloned());
    }

    /// Loads `refs`, skipping (and recording in `skipped`) the bad frames.
    pub fn load(
        dataset: &Dataset,
        refs: &[SampleRef],
        grid: GridSpec,
        skipped: &mut Vec<Issue>,
    ) -> Self {
        let mut loader = SampleLoader::new(grid);
        let mut set = SampleSet::default();
        for &r in refs {
            if let Some(s) = loader.load(dataset, r) {
                set.pencil.push(s.pencil);
                set.grids.push(s.grid);
                set.light.push(s.light_percent);
                set.ids
                    .push((dataset.sequences[r.sequence].meta.name.clone(), r.frame));
            }
        }
        skipped.append(&mut loader.skipped);
        set
    }

    /// The images of `indices` in [0, 1] and their grids, flat (`[B, H, W]`,
    /// `[B, R, C, 5]`).
    pub fn batch_values(&self, indices: &[usize]) -> (Vec<f32>, Vec<f32>) {
        let (mut x, mut y) = (Vec::new(), Vec::new());
        self.fill_batch(indices, &mut x, &mut y);
        (x, y)
    }

    /// [`Self::batch_values`] into the caller's buffers (a training loop reuses them).
    pub fn fill_batch(&self, indices: &[usize], images: &mut Vec<f32>, grids: &mut Vec<f32>) {
        images.clear();
        grids.clear();
        for &i in indices {
            images.extend(self.pencil[i].iter().map(|&v| input_value(v)));
            grids.extend_from_slice(&self.grids[i]);
        }
    }

    /// The images of `indices` as `[B, 1, H, W]` in [0, 1] and their grids `[B, R, C, 5]`.
    pub fn batch(
        &self,
        indices: &[usize],
        grid: &GridSpec,
        device: &Device,
    ) -> Result<(Tensor, Tensor)> {
        let px = grid.width * grid.height;
        let mut x = Vec::with_capacity(indices.len() * px);
        let mut y = Vec::with_capacity(indices.len() * grid.len());
        for &i in indices {
            x.extend(self.pencil[i].iter().map(|&v| input_value(v)));
            y.extend_from_slice(&self.grids[i]);
        }
        let b = indices.len();
        Ok((
            Tensor::from_vec(x, (b, 1, grid.height, grid.width), device)?,
            Tensor::from_vec(y, (b, grid.rows, grid.cols, 5), device)?,
        ))
    }
}

/// Opens a dataset, keeps the given light levels (all when empty), splits it by
/// `split_seed`.
pub fn open_split(
    root: &Path,
    levels: &[f64],
    split_seed: u64,
    fractions: SplitFractions,
) -> std::result::Result<
    (Dataset, gatelight_dataset::collection::Split),
    gatelight_dataset::collection::DatasetError,
> {
    let mut ds = Dataset::open(root)?;
    if !levels.is_empty() {
        ds.sequences
            .retain(|s| levels.contains(&s.meta.light_percent));
    }
    let split = ds.split(split_seed, fractions);
    Ok((ds, split))
}

/// SHA-256 of `bytes`, as `sha256:HEX`.
pub fn bytes_hash(bytes: &[u8]) -> String {
    format!("sha256:{:x}", Sha256::digest(bytes))
}

/// SHA-256 over every file of the dataset's sequences (names and bytes, sorted), so a
/// provenance record pins the data exactly.
pub fn content_hash(dataset: &Dataset) -> std::io::Result<String> {
    let mut h = Sha256::new();
    for seq in &dataset.sequences {
        let mut files = Vec::new();
        collect_files(&seq.dir, &mut files)?;
        files.sort();
        for f in files {
            let rel = f.strip_prefix(&dataset.root).unwrap_or(&f);
            h.update(rel.to_string_lossy().as_bytes());
            h.update(std::fs::read(&f)?);
        }
    }
    Ok(format!("sha256:{:x}", h.finalize()))
}

fn collect_files(dir: &Path, out: &mut Vec<std::path::PathBuf>) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let p = e?.path();
        if p.is_dir() {
            collect_files(&p, out)?;
        } else {
            out.push(p);
        }
    }
    Ok(())
}
