//! Training configuration files (config/train/*.toml): read whole, or only their `[loss]`
//! table (what the online learner's `--loss-from` reads and a scenario writes for it).
//! A bad key or value names the file.

use std::path::{Path, PathBuf};

use thiserror::Error;

use crate::loss::LossWeights;
use crate::train::TrainConfig;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("reading {path}: {source}", path = path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}", path = path.display())]
    Parse { path: PathBuf, message: String },
    #[error("{path}: no `[loss]` table", path = .0.display())]
    NoLoss(PathBuf),
    #[error("writing {path}: {source}", path = path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
}

fn read(path: &Path) -> Result<String, ConfigError> {
    std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    })
}

fn parse_error(path: &Path, e: impl std::fmt::Display) -> ConfigError {
    ConfigError::Parse {
        path: path.to_path_buf(),
        message: e.to_string().trim_end().to_string(),
    }
}

/// A whole training configuration.
pub fn read_train_config(path: &Path) -> Result<TrainConfig, ConfigError> {
    toml::from_str::<TrainConfig>(&read(path)?).map_err(|e| parse_error(path, e))
}

/// A training configuration's `[loss]` table alone; the rest of the file is not read.
#[derive(serde::Serialize, serde::Deserialize)]
struct LossTable {
    loss: Option<LossWeights>,
}

/// The `[loss]` table of a training configuration (a file of that table alone will do).
pub fn read_loss_weights(path: &Path) -> Result<LossWeights, ConfigError> {
    let table: LossTable = toml::from_str(&read(path)?).map_err(|e| parse_error(path, e))?;
    table
        .loss
        .ok_or_else(|| ConfigError::NoLoss(path.to_path_buf()))
}

/// Writes `loss` to `path` as a `[loss]` table, for [`read_loss_weights`].
pub fn write_loss_weights(path: &Path, loss: &LossWeights) -> Result<(), ConfigError> {
    let text =
        toml::to_string(&LossTable { loss: Some(*loss) }).map_err(|e| parse_error(path, e))?;
    gatelight_dataset::sequence::write_atomic(path, text.as_bytes()).map_err(|source| {
        ConfigError::Write {
            path: path.to_path_buf(),
            source,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loss_weights_round_trip_and_errors_name_the_file() {
        let tmp = tempfile::tempdir().unwrap();
        let path = tmp.path().join("loss.toml");
        let loss = LossWeights {
            noobj: 5.0,
            distance: 1.0,
            ..LossWeights::default()
        };
        write_loss_weights(&path, &loss).unwrap();
        assert_eq!(read_loss_weights(&path).unwrap(), loss);
        std::fs::write(&path, "seed = 3\n").unwrap();
        let e = read_loss_weights(&path).unwrap_err();
        assert!(matches!(e, ConfigError::NoLoss(_)), "{e}");
        std::fs::write(&path, "[loss]\nxy = \"five\"\n").unwrap();
        let e = read_loss_weights(&path).unwrap_err();
        assert!(
            e.to_string().contains("loss.toml") && e.to_string().contains("xy"),
            "{e}"
        );
        let e = read_train_config(&tmp.path().join("none.toml")).unwrap_err();
        assert!(matches!(e, ConfigError::Read { .. }), "{e}");
    }

    #[test]
    fn the_shipped_training_configurations_read() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/train");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                read_train_config(&path).unwrap();
                n += 1;
            }
        }
        assert!(n > 0, "no configurations in {}", dir.display());
    }
}
