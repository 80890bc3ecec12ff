//! What a run renders or writes once and reuses: the shipped weights as a file, and
//! synthetic recordings under a key of their settings, in the user's cache folder.

use std::path::{Path, PathBuf};

use anyhow::Context;
use gatelight_dataset::synth::{self, SynthConfig};

/// The shipped weights (the night lab's detector, all five levels), built into the binary.
pub const SHIPPED_WEIGHTS: &[u8] =
    include_bytes!("../../../models/pencilnet-synth-night.safetensors");

/// The shipped weights as a file in `cache` (written when absent or different), for the
/// stages to load.
pub fn shipped_weights_in(cache: &Path) -> anyhow::Result<PathBuf> {
    std::fs::create_dir_all(cache).with_context(|| format!("creating {}", cache.display()))?;
    let w = cache.join("pencilnet-synth-night.safetensors");
    if std::fs::read(&w).ok().as_deref() != Some(SHIPPED_WEIGHTS) {
        gatelight_dataset::sequence::write_atomic(&w, SHIPPED_WEIGHTS)
            .with_context(|| format!("writing {}", w.display()))?;
    }
    Ok(w)
}

/// `cache`, or the user's cache folder for gatelight.
pub fn cache_dir_or(cache: Option<&Path>) -> PathBuf {
    if let Some(c) = cache {
        return c.to_path_buf();
    }
    std::env::var_os("XDG_CACHE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
        .unwrap_or_else(std::env::temp_dir)
        .join("gatelight")
}

/// A one-level synthetic recording rendered once into `cache`, under a key made of
/// `kind` and a hash of its settings; returns its sequence folder.
pub fn cached_render(cache: &Path, kind: &str, config: &SynthConfig) -> anyhow::Result<PathBuf> {
    config.validate()?;
    anyhow::ensure!(config.levels.len() == 1, "a cached recording has one level");
    let settings = serde_json::to_vec(config)?;
    let key = format!(
        "{kind}-{}-r{}-{:016x}",
        config.samples,
        synth::RENDERER_VERSION,
        gatelight_ipc::messages::fnv1a64(&settings)
    );
    let root = cache.join(key);
    let seq = root.join(synth::sequence_name(config.levels[0]));
    if seq.join(gatelight_dataset::sequence::META_FILE).is_file() && root.join("complete").is_file()
    {
        return Ok(seq);
    }
    tracing::info!(
        "rendering the {kind} ({} frames) into {}",
        config.samples,
        root.display()
    );
    let _ = std::fs::remove_dir_all(&root);
    synth::render_dataset(config, &root, &|| {})
        .with_context(|| format!("rendering into {}", root.display()))?;
    gatelight_dataset::sequence::write_atomic(&root.join("complete"), b"")?;
    Ok(seq)
}
