//! What the fuzz targets share: a scratch folder per process, the seed recording, and
//! the property every file parser must keep (an error names the file it read).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

/// This crate's folder (the seeds live in `seeds/`).
pub fn crate_dir() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

/// A folder of this process's own, removed when it ends normally (libFuzzer's workers
/// are processes: each has its own).
pub fn scratch() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| tempfile::tempdir().expect("a scratch folder"))
        .path()
}

/// Writes `bytes` to `name` in the scratch folder and returns its path.
pub fn scratch_file(name: &str, bytes: &[u8]) -> PathBuf {
    let path = scratch().join(name);
    std::fs::write(&path, bytes).expect("writing the scratch file");
    path
}

/// A copy of the seed recording (3 frames of 160x120, `seeds/recording`) in the scratch
/// folder, made once; targets overwrite one of its files per input.
pub fn recording_copy() -> &'static Path {
    static COPY: OnceLock<PathBuf> = OnceLock::new();
    COPY.get_or_init(|| {
        let from = crate_dir().join("seeds/recording");
        let to = scratch().join("seq");
        std::fs::create_dir_all(to.join("frames")).expect("the copy's folder");
        for f in SEQUENCE_FILES {
            std::fs::copy(from.join(f), to.join(f)).expect("copying the seed recording");
        }
        for f in std::fs::read_dir(from.join("frames"))
            .expect("the seed's frames")
            .flatten()
        {
            std::fs::copy(f.path(), to.join("frames").join(f.file_name()))
                .expect("copying a seed frame");
        }
        to
    })
}

/// A recorded sequence's text files, as the first byte of a `recorded_sequence` input
/// picks them.
pub const SEQUENCE_FILES: [&str; 4] = ["sequence.toml", "poses.csv", "gates.csv", "labels.jsonl"];

/// The property of every file parser: no panic (libFuzzer catches those), and an error
/// that names the file.
pub fn names_the_file<T, E: std::fmt::Display>(result: Result<T, E>, file: &str) {
    if let Err(e) = result {
        let e = e.to_string();
        assert!(e.contains(file), "the error does not name {file}: {e}");
    }
}

/// The first byte picks one of `n` cases; the rest is the input.
pub fn pick(data: &[u8], n: usize) -> Option<(usize, &[u8])> {
    let (first, rest) = data.split_first()?;
    Some((*first as usize % n, rest))
}
