//! Live cameras through GStreamer (docs/SENSORS.md, "Cameras"): the presets a user
//! picks from, the pipeline each expands to and the errors a camera gives (always built,
//! so that `--help`, the docs and the tests can show them). The camera itself, which
//! needs GStreamer, is the `gatelight-live-camera` crate.

use std::fmt;

/// The pixel formats the stack carries. NV12 and I420 are taken by their luma plane,
/// published as GRAY8: what the pencil filter needs, a third of RGB's bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Gray8,
    Rgb,
    Nv12,
}

impl PixelFormat {
    /// GStreamer's name of the format.
    pub fn caps_name(self) -> &'static str {
        match self {
            Self::Gray8 => "GRAY8",
            Self::Rgb => "RGB",
            Self::Nv12 => "NV12",
        }
    }

    /// Bytes per pixel of what is published (the luma plane for NV12).
    pub fn published_channels(self) -> usize {
        match self {
            Self::Rgb => 3,
            Self::Gray8 | Self::Nv12 => 1,
        }
    }
}

/// Where the frames come from.
#[derive(Debug, Clone, PartialEq)]
pub enum Preset {
    /// A USB/UVC camera: `v4l2src device=...`.
    V4l2 { device: String },
    /// A Jetson CSI sensor through the ISP: `nvarguscamerasrc sensor-id=N`, then
    /// `nvvidconv` into system memory.
    Csi { sensor_id: u32 },
    /// GStreamer's test source, live at the given rate: `videotestsrc pattern=...`.
    Test { pattern: String },
    /// A folder of PNG images (`printf` pattern such as `frames/%06d.png`), paced at the
    /// frame rate: a recording replayed through GStreamer.
    Files { location: String },
    /// Any pipeline; it must end in `appsink name=sink` or be one to which
    /// ` ! appsink name=sink ...` can be added.
    Launch(String),
}

/// Size, rate and pixel format asked of a preset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Mode {
    pub width: u32,
    pub height: u32,
    pub fps: u32,
    pub format: PixelFormat,
}

/// The appsink every preset ends in: the newest frame wins, nothing waits on the clock
/// there (a live source is paced by itself; `files` by an `identity sync=true`).
pub const APPSINK: &str = "appsink name=sink max-buffers=1 drop=true sync=false";

fn raw_caps(m: &Mode) -> String {
    format!(
        "video/x-raw,format={},width={},height={},framerate={}/1",
        m.format.caps_name(),
        m.width,
        m.height,
        m.fps
    )
}

/// The pipeline a preset expands to (`gst-launch-1.0` syntax).
pub fn pipeline_description(preset: &Preset, mode: &Mode) -> String {
    let caps = raw_caps(mode);
    match preset {
        Preset::V4l2 { device } => {
            format!("v4l2src device={device} ! videoconvert ! videoscale ! {caps} ! {APPSINK}")
        }
        Preset::Csi { sensor_id } => format!(
            "nvarguscamerasrc sensor-id={sensor_id} ! \
             video/x-raw(memory:NVMM),width={},height={},framerate={}/1 ! \
             nvvidconv ! {caps} ! {APPSINK}",
            mode.width, mode.height, mode.fps
        ),
        Preset::Test { pattern } => {
            format!("videotestsrc is-live=true pattern={pattern} ! {caps} ! {APPSINK}")
        }
        Preset::Files { location } => format!(
            "multifilesrc location=\"{location}\" index=0 caps=\"image/png,framerate={}/1\" ! \
             pngdec ! videoconvert ! videoscale ! {caps} ! identity sync=true ! {APPSINK}",
            mode.fps
        ),
        Preset::Launch(p) if p.contains("appsink") => p.clone(),
        Preset::Launch(p) => format!("{p} ! {APPSINK}"),
    }
}

/// What went wrong with a live camera.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("GStreamer cannot start: {0}")]
    Init(String),
    #[error("the pipeline `{pipeline}` does not parse: {message}")]
    Parse { pipeline: String, message: String },
    #[error("the pipeline has no appsink named `sink`")]
    NoSink,
    #[error("the pipeline would not start playing: {0}")]
    Start(String),
    /// GStreamer's own message: an unplugged camera, a missing element, a bad file.
    #[error("GStreamer error from {source_element}: {message}{}", debug.as_deref().map(|d| format!(" ({d})")).unwrap_or_default())]
    Stream {
        source_element: String,
        message: String,
        debug: Option<String>,
    },
    #[error(
        "the camera gives {format} frames, which the stack does not carry (GRAY8, RGB, NV12, I420)"
    )]
    Format { format: String },
    #[error("a frame's buffer could not be read: {0}")]
    Buffer(String),
}

impl fmt::Display for PixelFormat {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.caps_name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MODE: Mode = Mode {
        width: 1280,
        height: 800,
        fps: 60,
        format: PixelFormat::Gray8,
    };

    #[test]
    fn presets_expand_to_the_pipelines_the_docs_show() {
        let v4l2 = pipeline_description(
            &Preset::V4l2 {
                device: "/dev/video0".into(),
            },
            &MODE,
        );
        assert_eq!(
            v4l2,
            "v4l2src device=/dev/video0 ! videoconvert ! videoscale ! \
             video/x-raw,format=GRAY8,width=1280,height=800,framerate=60/1 ! \
             appsink name=sink max-buffers=1 drop=true sync=false"
        );
        let csi = pipeline_description(&Preset::Csi { sensor_id: 1 }, &MODE);
        assert!(csi.starts_with("nvarguscamerasrc sensor-id=1 ! video/x-raw(memory:NVMM),width=1280,height=800,framerate=60/1 ! nvvidconv ! video/x-raw,format=GRAY8"), "{csi}");
        let files = pipeline_description(
            &Preset::Files {
                location: "rec/frames/%06d.png".into(),
            },
            &MODE,
        );
        assert!(files.contains("multifilesrc location=\"rec/frames/%06d.png\" index=0"));
        assert!(files.contains("identity sync=true ! appsink"), "{files}");
        assert!(
            pipeline_description(
                &Preset::Test {
                    pattern: "ball".into()
                },
                &MODE
            )
            .starts_with("videotestsrc is-live=true pattern=ball ! video/x-raw,format=GRAY8")
        );
    }

    #[test]
    fn a_launch_line_gets_an_appsink_unless_it_has_one() {
        assert_eq!(
            pipeline_description(&Preset::Launch("videotestsrc".into()), &MODE),
            format!("videotestsrc ! {APPSINK}")
        );
        let own = "videotestsrc ! appsink name=sink";
        assert_eq!(
            pipeline_description(&Preset::Launch(own.into()), &MODE),
            own
        );
    }

    #[test]
    fn nv12_is_published_by_its_luma_plane() {
        assert_eq!(PixelFormat::Nv12.published_channels(), 1);
        assert_eq!(PixelFormat::Rgb.published_channels(), 3);
        assert_eq!(PixelFormat::Nv12.caps_name(), "NV12");
    }
}
