//! Helpers shared by the learning tests.

use gatelight_dataset::collection::{Dataset, SplitFractions};
use gatelight_dataset::synth::{SynthConfig, render_dataset};
use gatelight_learning::data::SampleSet;
use gatelight_network::spec::PencilNetConfig;

/// `samples` rendered frames at full light, all in one set (and the folder they live in).
pub fn tiny_set(samples: usize, seed: u64) -> (SampleSet, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let config = SynthConfig {
        samples,
        levels: vec![100.0],
        seed,
        ..SynthConfig::default()
    };
    render_dataset(&config, dir.path(), &|| {}).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    let split = ds.split(
        0,
        SplitFractions {
            validation: 0.0,
            test: 0.0,
        },
    );
    let mut skipped = Vec::new();
    let set = SampleSet::load(
        &ds,
        &split.train,
        PencilNetConfig::default().grid,
        &mut skipped,
    );
    assert!(skipped.is_empty());
    (set, dir)
}
