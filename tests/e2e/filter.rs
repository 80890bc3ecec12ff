//! `gatelight filter`: the golden vector, bad files, and bit-exact agreement with an
//! independent implementation (OpenCV + numpy) on photos and rendered frames.

use crate::common::*;

use gatelight_vision::pencil::golden::{GRAY as GOLDEN_G, PENCIL as GOLDEN_P};

#[test]
fn filter_reproduces_the_golden_vector() {
    let dir = tempfile::tempdir().unwrap();
    let input = dir.path().join("golden.png");
    write_gray_png(&input, 8, 6, &GOLDEN_G);
    let out = dir.path().join("out");
    ok(&["filter", path_str(&input), "--out", path_str(&out)]);
    let p = image::open(out.join("golden.png")).unwrap().into_luma8();
    assert_eq!(p.dimensions(), (8, 6));
    assert_eq!(p.as_raw().as_slice(), GOLDEN_P.as_slice());
}

#[test]
fn filter_takes_a_folder_of_images() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    write_gray_png(&frames.join("000001.png"), 8, 6, &GOLDEN_G);
    write_gray_png(&frames.join("000000.png"), 8, 6, &GOLDEN_G);
    std::fs::write(frames.join("notes.txt"), b"not an image").unwrap();
    let out = dir.path().join("out");
    let text = ok(&["filter", path_str(&frames), "--out", path_str(&out)]);
    assert!(text.contains("filtered 2 images"), "{text}");
    for f in ["000000.png", "000001.png"] {
        let p = image::open(out.join(f)).unwrap().into_luma8();
        assert_eq!(p.into_raw(), GOLDEN_P, "{f}");
    }
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let o = run(&["filter", path_str(&empty), "--out", path_str(&out)]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no PNG or JPEG files"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn filter_reports_bad_files_by_name_and_goes_on() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.png");
    write_gray_png(&good, 8, 6, &GOLDEN_G);
    let broken = dir.path().join("broken.png");
    std::fs::write(&broken, b"this is not a PNG").unwrap();
    let missing = dir.path().join("missing.jpg");
    let out = dir.path().join("out");
    let o = run(&[
        "filter",
        path_str(&broken),
        path_str(&good),
        path_str(&missing),
        "--out",
        path_str(&out),
        "--resize",
        "4x3",
    ]);
    assert!(!o.status.success(), "a failed file must fail the command");
    let err = stderr(&o);
    assert!(
        err.contains("broken.png") && err.contains("missing.jpg"),
        "{err}"
    );
    assert!(stdout(&o).contains("filtered 1 images") && stdout(&o).contains("2 failed"));
    let p = image::open(out.join("good.png")).unwrap().into_luma8();
    assert_eq!(p.dimensions(), (4, 3), "--resize resizes before filtering");
    let bad_size = run(&[
        "filter",
        path_str(&good),
        "--out",
        path_str(&out),
        "--resize",
        "4by3",
    ]);
    assert!(!bad_size.status.success());
    assert!(
        stderr(&bad_size).contains("WIDTHxHEIGHT"),
        "{}",
        stderr(&bad_size)
    );
}

#[test]
fn filter_agrees_bit_for_bit_with_opencv_and_numpy() {
    let Some(python) = peer_python() else { return };
    let dir = tempfile::tempdir().unwrap();
    // Photos shipped with matplotlib, converted to PNG by OpenCV so both sides filter the
    // same pixels (JPEG decoders differ), plus rendered frames at every light level.
    let photos = dir.path().join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    let convert = format!(
        "import cv2, glob, os, matplotlib\n\
         d = os.path.join(os.path.dirname(matplotlib.__file__), 'mpl-data', 'sample_data')\n\
         n = 0\n\
         for f in glob.glob(os.path.join(d, '*.jpg')) + glob.glob(os.path.join(d, '*.png')):\n\
         \x20   im = cv2.imread(f, cv2.IMREAD_COLOR)\n\
         \x20   if im is not None and min(im.shape[:2]) >= 5:\n\
         \x20       cv2.imwrite(os.path.join({:?}, os.path.basename(f).rsplit('.', 1)[0] + '.png'), im)\n\
         \x20       n += 1\n\
         print(n)\n",
        path_str(&photos)
    );
    let o = std::process::Command::new(&python)
        .args(["-c", &convert])
        .output()
        .unwrap();
    let n: usize = stdout(&o).trim().parse().unwrap_or(0);
    assert!(n >= 2, "expected sample photos: {}", stderr(&o));
    let data = dir.path().join("data");
    synth(&data, 10, "100,10", 5);
    let mut inputs: Vec<String> = std::fs::read_dir(&photos)
        .unwrap()
        .map(|e| e.unwrap().path().display().to_string())
        .collect();
    for level in ["light-100", "light-010"] {
        inputs.push(
            data.join(level)
                .join("frames")
                .join("000003.png")
                .display()
                .to_string(),
        );
    }
    // Rendered frames share a stem: filter them into their own folders.
    let out = dir.path().join("out");
    let mut args: Vec<&str> = vec!["filter"];
    args.extend(inputs[..n].iter().map(String::as_str));
    args.extend(["--out", path_str(&out)]);
    ok(&args);
    let mut check = vec!["filter", path_str(&out)];
    check.extend(inputs[..n].iter().map(String::as_str));
    let (pass, report) = crosscheck(&python, &check);
    assert!(pass, "{report}");
    for (i, frame) in inputs[n..].iter().enumerate() {
        let o = dir.path().join(format!("frame{i}"));
        ok(&["filter", frame, "--out", path_str(&o)]);
        let (pass, report) = crosscheck(&python, &["filter", path_str(&o), frame]);
        assert!(pass, "{report}");
    }
}
