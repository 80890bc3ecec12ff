//! PencilNet's `annotations.json` for a folder of one image, imported as a recorded
//! sequence: the import or an error naming the annotations or the folder.
#![no_main]

use gatelight_dataset::import::import_pencilnet;
use gatelight_fuzz::scratch;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let src = scratch().join("src");
    let images = src.join("images");
    if !images.join("a.png").is_file() {
        std::fs::create_dir_all(&images).expect("the images folder");
        std::fs::copy(
            gatelight_fuzz::crate_dir().join("seeds/pencilnet/a.png"),
            images.join("a.png"),
        )
        .expect("the seed image");
    }
    std::fs::write(src.join("annotations.json"), data).expect("writing the input");
    let out = scratch().join("out");
    let _ = std::fs::remove_dir_all(&out);
    if let Err(e) = import_pencilnet(&src, &out, 100.0, None) {
        let e = e.to_string();
        assert!(e.contains("annotations.json") || e.contains("src"), "{e}");
    }
});
