//! The input as the second frame of a 3-frame recording: a damaged frame is that frame's
//! issue, and the frames around it stay good.
#![no_main]

use gatelight_dataset::sequence::Sequence;
use gatelight_fuzz::recording_copy;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let seq = recording_copy();
    std::fs::write(seq.join("frames/000001.png"), data).expect("writing the input");
    let mut s = Sequence::open(seq).expect("the text files are the seed's");
    s.check_frames();
    assert!(!s.bad_frames.contains(&0) && !s.bad_frames.contains(&2));
});
