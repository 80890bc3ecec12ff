//! The shipped training configurations parse, and bad ones name the key.

use gatelight_learning::optim::Schedule;
use gatelight_learning::train::TrainConfig;

fn load(name: &str) -> TrainConfig {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config/train")
        .join(name);
    toml::from_str(&std::fs::read_to_string(&path).unwrap())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

#[test]
fn shipped_configs_parse_and_match_the_named_schedules() {
    let authors = load("authors.toml");
    assert_eq!(authors, TrainConfig::default());
    assert_eq!(load("paper.toml").schedule, Schedule::paper());
    assert_eq!(load("small-data.toml").schedule.lr_at(30), 1e-4);
}

#[test]
fn unknown_keys_are_named() {
    let text = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/train/authors.toml"),
    )
    .unwrap()
    .replace("patience", "patient");
    let err = toml::from_str::<TrainConfig>(&text)
        .unwrap_err()
        .to_string();
    assert!(err.contains("patient"), "{err}");
}
