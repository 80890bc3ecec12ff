//! The dataset as training code sees it: the seeded split and the loader that skips and
//! counts bad frames, on a real rendered dataset.

use gatelight_dataset::collection::{Dataset, SampleLoader, SplitFractions};
use gatelight_dataset::synth::{SynthConfig, render_dataset};
use gatelight_vision::grid::GridSpec;

fn render(dir: &std::path::Path) {
    let config = SynthConfig {
        samples: 40,
        levels: vec![100.0, 20.0],
        seed: 21,
        ..SynthConfig::default()
    };
    render_dataset(&config, dir, &|| {}).unwrap();
}

#[test]
fn split_is_deterministic_disjoint_and_per_level() {
    let dir = tempfile::tempdir().unwrap();
    render(dir.path());
    let ds = Dataset::open(dir.path()).unwrap();
    assert_eq!(ds.light_levels(), vec![100.0, 20.0]);
    let f = SplitFractions::default();
    let a = ds.split(7, f);
    assert_eq!(a, ds.split(7, f));
    assert_ne!(a, ds.split(8, f));
    assert_eq!(a.train.len() + a.validation.len() + a.test.len(), 40);
    // 20 frames per level: 4 test and 2 validation each.
    assert_eq!((a.test.len(), a.validation.len()), (8, 4));
    let mut all: Vec<_> = a
        .train
        .iter()
        .chain(&a.validation)
        .chain(&a.test)
        .copied()
        .collect();
    all.sort();
    all.dedup();
    assert_eq!(all.len(), 40, "splits overlap");
}

#[test]
fn loader_skips_and_counts_bad_frames() {
    let dir = tempfile::tempdir().unwrap();
    render(dir.path());
    let seq = dir.path().join("light-020");
    std::fs::write(seq.join("frames").join("000003.png"), b"truncated").unwrap();
    std::fs::remove_file(seq.join("frames").join("000005.png")).unwrap();
    let ds = Dataset::open(dir.path()).unwrap();
    let split = ds.split(
        1,
        SplitFractions {
            validation: 0.0,
            test: 0.0,
        },
    );
    let mut loader = SampleLoader::new(GridSpec::default());
    let samples: Vec<_> = split
        .train
        .iter()
        .filter_map(|&r| loader.load(&ds, r))
        .collect();
    assert_eq!(samples.len(), 38);
    assert_eq!(loader.skipped.len(), 2);
    let reasons: Vec<String> = loader.skipped.iter().map(|i| i.to_string()).collect();
    assert!(
        reasons
            .iter()
            .any(|r| r.contains("000003.png") && r.contains("decode")),
        "{reasons:?}"
    );
    assert!(
        reasons
            .iter()
            .any(|r| r.contains("000005.png") && r.contains("missing")),
        "{reasons:?}"
    );
    let s = &samples[0];
    assert_eq!(s.pencil.len(), 160 * 120);
    assert_eq!(s.grid.len(), 60);
    // Every labelled gate that falls in the grid lights exactly one cell.
    let lit = samples
        .iter()
        .map(|s| s.grid.chunks(5).filter(|c| c[0] == 1.0).count())
        .sum::<usize>();
    assert!(lit > 20, "only {lit} gates in 38 frames");
}
