//! Writing a recorded sequence as frames arrive (`gatelight record`, docs/SENSORS.md):
//! every frame file is written whole or not at all (write, then rename), and only then
//! is its row appended to `poses.csv`, whose rows say how many frames the sequence has.
//! A row that cannot be written whole (a full disk) is cut off again and its frame
//! removed, so that after any write error the folder is a readable sequence of every
//! frame written so far.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use image::{DynamicImage, GrayImage, RgbImage, imageops::FilterType};
use thiserror::Error;

use gatelight_vision::camera::{Extrinsics, KannalaBrandt};
use gatelight_vision::labels::LabelConfig;

use crate::sequence::{
    FORMAT, FRAMES_DIR, GateGeometry, META_FILE, POSES_FILE, POSES_HEADER, Provenance,
    SequenceMeta, TimedPose, frame_path, pose_row, write_atomic, write_meta,
};

#[derive(Debug, Error)]
pub enum RecordError {
    #[error("{}: already holds a recording (sequence.toml); record into a new folder", .0.display())]
    Exists(PathBuf),
    #[error("writing {path}: {source}", path = path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error(
        "a frame of {width}x{height} with {channels} channel(s) and {len} bytes is not an image"
    )]
    Frame {
        width: u32,
        height: u32,
        channels: u32,
        len: usize,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RecordError + '_ {
    move |source| RecordError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What a recording of live or imported frames is, besides its frames and poses.
#[derive(Debug, Clone)]
pub struct RecordingSpec {
    pub name: String,
    pub light_percent: f64,
    /// The camera's calibration at any size of the frames' aspect ratio.
    pub camera: KannalaBrandt,
    pub extrinsics: Extrinsics,
    pub gate: GateGeometry,
    pub label: LabelConfig,
    pub provenance: Provenance,
}

/// The calibration cannot describe the frames: another aspect ratio.
#[derive(Debug, Error)]
#[error(
    "the {width}x{height} calibration cannot describe the {frame_w}x{frame_h} frames (another aspect ratio)"
)]
pub struct AspectMismatch {
    pub width: u32,
    pub height: u32,
    pub frame_w: u32,
    pub frame_h: u32,
}

impl RecordingSpec {
    /// The sequence.toml of frames of size `frame` stored at `stored` (default: as they
    /// come): the calibration scaled to the stored size, the frame rate until
    /// [`SequenceWriter::finish`] measures it.
    pub fn meta(
        &self,
        frame: (u32, u32),
        stored: Option<(u32, u32)>,
    ) -> Result<SequenceMeta, AspectMismatch> {
        let camera = self.camera;
        if !camera.fits(frame.0, frame.1) {
            return Err(AspectMismatch {
                width: camera.width,
                height: camera.height,
                frame_w: frame.0,
                frame_h: frame.1,
            });
        }
        let (w, h) = stored.unwrap_or(frame);
        Ok(SequenceMeta {
            format: FORMAT.into(),
            name: self.name.clone(),
            light_percent: self.light_percent,
            light_steps: Vec::new(),
            frame_rate_hz: 30.0,
            camera: camera.scaled(w, h),
            extrinsics: self.extrinsics.to_file(),
            gate: self.gate,
            label: self.label,
            provenance: self.provenance.clone(),
        })
    }
}

/// A sequence being written.
pub struct SequenceWriter {
    dir: PathBuf,
    meta: SequenceMeta,
    /// `poses.csv`, appended to, and its length up to the last whole row.
    listing: File,
    listed_len: u64,
    frames: usize,
    first_t: Option<u64>,
    last_t: u64,
    bytes: u64,
    last_sync: Instant,
}

/// How often `poses.csv` is synced to the disk while recording.
const SYNC_EVERY: Duration = Duration::from_secs(1);

impl SequenceWriter {
    /// Creates `dir` (or takes an empty one) with `frames/` and `sequence.toml`.
    pub fn create(dir: &Path, meta: SequenceMeta) -> Result<Self, RecordError> {
        if dir.join(META_FILE).exists() {
            return Err(RecordError::Exists(dir.to_path_buf()));
        }
        let frames = dir.join(FRAMES_DIR);
        std::fs::create_dir_all(&frames).map_err(io(&frames))?;
        write_meta(dir, &meta).map_err(io(&dir.join(META_FILE)))?;
        // An empty listing: the folder is a sequence of no frames until the first.
        let path = dir.join(POSES_FILE);
        write_atomic(&path, POSES_HEADER.as_bytes()).map_err(io(&path))?;
        let listing = File::options()
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            meta,
            listing,
            listed_len: POSES_HEADER.len() as u64,
            frames: 0,
            first_t: None,
            last_t: 0,
            bytes: 0,
            last_sync: Instant::now(),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Frames written.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Bytes of frames written.
    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    /// Writes one frame (`height` rows of `width * channels` bytes, 1 gray or 3 RGB),
    /// resized to the recording's size, and its drone pose; returns the bytes written.
    pub fn append(
        &mut self,
        pixels: Vec<u8>,
        width: u32,
        height: u32,
        channels: u32,
        pose: TimedPose,
    ) -> Result<u64, RecordError> {
        let bad = |len| RecordError::Frame {
            width,
            height,
            channels,
            len,
        };
        let len = pixels.len();
        let image = match channels {
            1 => GrayImage::from_raw(width, height, pixels).map(DynamicImage::ImageLuma8),
            3 => RgbImage::from_raw(width, height, pixels).map(DynamicImage::ImageRgb8),
            _ => None,
        }
        .ok_or_else(|| bad(len))?;
        let (w, h) = (self.meta.camera.width, self.meta.camera.height);
        let image = if (image.width(), image.height()) == (w, h) {
            image
        } else {
            image.resize_exact(w, h, FilterType::Triangle)
        };
        let mut png = Vec::new();
        image
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .map_err(|e| bad(e.to_string().len()))?;
        let path = frame_path(&self.dir, self.frames);
        write_atomic(&path, &png).map_err(|e| {
            // No half-written frame stays behind.
            let _ = std::fs::remove_file(path.with_extension("tmp"));
            io(&path)(e)
        })?;
        let row = pose_row(&pose);
        if let Err(e) = self.listing.write_all(row.as_bytes()) {
            // Cut the listing back to its last whole row, and drop the frame it lacks.
            let _ = self.listing.set_len(self.listed_len);
            let _ = std::fs::remove_file(&path);
            return Err(io(&self.dir.join(POSES_FILE))(e));
        }
        self.listed_len += row.len() as u64;
        self.frames += 1;
        self.first_t.get_or_insert(pose.t_ns);
        self.last_t = pose.t_ns;
        self.bytes += png.len() as u64;
        if self.last_sync.elapsed() >= SYNC_EVERY {
            self.last_sync = Instant::now();
            self.listing
                .sync_data()
                .map_err(io(&self.dir.join(POSES_FILE)))?;
        }
        Ok(png.len() as u64)
    }

    /// Syncs the listing and writes the measured frame rate into `sequence.toml`.
    pub fn finish(mut self) -> Result<PathBuf, RecordError> {
        let _ = self.listing.sync_data();
        if let Some(first) = self.first_t
            && self.last_t > first
        {
            self.meta.frame_rate_hz =
                (self.frames - 1) as f64 / ((self.last_t - first) as f64 / 1e9);
            let path = self.dir.join(META_FILE);
            write_meta(&self.dir, &self.meta).map_err(|e| {
                let _ = std::fs::remove_file(path.with_extension("tmp"));
                io(&path)(e)
            })?;
        }
        Ok(self.dir)
    }
}

/// Free bytes for an unprivileged writer on the filesystem of `path`.
pub fn free_bytes(path: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(path.as_os_str().as_bytes()).ok()?;
    let mut s: libc::statvfs = unsafe { std::mem::zeroed() };
    // SAFETY: statvfs fills the struct it is given from a NUL-terminated path.
    (unsafe { libc::statvfs(c.as_ptr(), &mut s) } == 0)
        .then(|| s.f_bavail as u64 * s.f_frsize as u64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sequence::Sequence;
    use gatelight_vision::labels::Pose;

    fn meta() -> SequenceMeta {
        crate::sequence::test_meta()
    }

    fn pose(t_ns: u64) -> TimedPose {
        TimedPose {
            t_ns,
            pose: Pose::identity(),
        }
    }

    #[test]
    fn frames_are_resized_listed_and_read_back_as_a_sequence() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("rec");
        let mut w = SequenceWriter::create(&dir, meta()).unwrap();
        // Readable at once, with no frame.
        assert_eq!(Sequence::open(&dir).unwrap().frame_count, 0);
        for i in 0..3u64 {
            w.append(vec![i as u8 * 40; 64 * 48], 64, 48, 1, pose(i * 50_000_000))
                .unwrap();
        }
        w.append(vec![200; 32 * 24 * 3], 32, 24, 3, pose(150_000_000))
            .unwrap();
        let dir = w.finish().unwrap();
        let mut seq = Sequence::open(&dir).unwrap();
        assert_eq!(seq.frame_count, 4);
        seq.check_frames();
        assert!(seq.issues.is_empty(), "{:?}", seq.issues);
        assert!(
            (seq.meta.frame_rate_hz - 20.0).abs() < 1e-9,
            "{}",
            seq.meta.frame_rate_hz
        );
        assert!(matches!(
            SequenceWriter::create(&dir, meta()),
            Err(RecordError::Exists(_))
        ));
    }

    #[test]
    fn a_frame_that_is_not_an_image_is_refused() {
        let tmp = tempfile::tempdir().unwrap();
        let mut w = SequenceWriter::create(tmp.path(), meta()).unwrap();
        let e = w.append(vec![0; 10], 64, 48, 1, pose(0)).unwrap_err();
        assert!(e.to_string().contains("64x48"), "{e}");
        assert_eq!(w.frames(), 0);
    }

    #[test]
    fn free_space_is_known() {
        assert!(free_bytes(Path::new("/")).is_some_and(|b| b > 0));
        assert_eq!(free_bytes(Path::new("/no/such/place")), None);
    }
}
