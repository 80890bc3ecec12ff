//! A recorded sequence whose `sequence.toml`, `poses.csv`, `gates.csv` or `labels.jsonl`
//! (the input's first byte picks) is the input: it opens or fails naming the file, and
//! every row problem it reports names the sequence.
#![no_main]

use gatelight_dataset::sequence::Sequence;
use gatelight_fuzz::{SEQUENCE_FILES, pick, recording_copy};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((which, bytes)) = pick(data, SEQUENCE_FILES.len()) else {
        return;
    };
    let file = SEQUENCE_FILES[which];
    let seq = recording_copy();
    let seed = std::fs::read(
        gatelight_fuzz::crate_dir()
            .join("seeds/recording")
            .join(file),
    )
    .expect("the seed file");
    std::fs::write(seq.join(file), bytes).expect("writing the input");
    match Sequence::open(seq) {
        Ok(mut s) => {
            s.check_frames();
            for i in &s.issues {
                assert!(i.to_string().contains("seq"), "{i}");
            }
        }
        Err(e) => {
            let e = e.to_string();
            assert!(e.contains(file) || e.contains("seq"), "{e}");
        }
    }
    std::fs::write(seq.join(file), seed).expect("restoring the seed file");
});
