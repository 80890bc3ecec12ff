//! A GStreamer pipeline ending in an `appsink` that keeps only the newest frame, each
//! frame handed out mapped, with its capture time on CLOCK_MONOTONIC.

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;
use gstreamer_video as gst_video;
use gstreamer_video::prelude::*;

use gatelight_sensors::camera::CameraError;

/// One frame, mapped from its GStreamer buffer: rows of `row_bytes` every `stride`
/// bytes of `data` (the luma plane of NV12 and I420).
pub struct Frame {
    frame: gst_video::VideoFrame<gst_video::video_frame::Readable>,
    pub width: u32,
    pub height: u32,
    /// 1 (GRAY8, or a YUV format's luma) or 3 (RGB).
    pub channels: u32,
    /// The buffer's capture time on CLOCK_MONOTONIC, ns (0 when it had none).
    pub capture_ns: u64,
}

impl Frame {
    pub fn stride(&self) -> usize {
        self.frame.plane_stride()[0] as usize
    }

    pub fn row_bytes(&self) -> usize {
        self.width as usize * self.channels as usize
    }

    /// The first plane's bytes.
    pub fn data(&self) -> &[u8] {
        self.frame.plane_data(0).unwrap_or(&[])
    }
}

/// What waiting for a frame gave.
// Returned by value once per frame and matched at once: a box would allocate for
// every frame.
#[allow(clippy::large_enum_variant)]
pub enum Next {
    Frame(Frame),
    /// Nothing within the wait.
    Nothing,
    /// The source ended (a folder of files played through).
    End,
}

/// A GStreamer pipeline ending in an appsink named `sink`.
pub struct GstCamera {
    pipeline: gst::Pipeline,
    sink: gst_app::AppSink,
}

impl GstCamera {
    /// Parses and starts `description`; with `start_at_ns`, its running time starts
    /// at that CLOCK_MONOTONIC time (so that a replay runs in step with another).
    pub fn start(description: &str, start_at_ns: Option<u64>) -> Result<Self, CameraError> {
        gst::init().map_err(|e| CameraError::Init(e.to_string()))?;
        let element = gst::parse::launch(description).map_err(|e| CameraError::Parse {
            pipeline: description.to_string(),
            message: e.to_string(),
        })?;
        let pipeline = element
            .downcast::<gst::Pipeline>()
            .map_err(|_| CameraError::NoSink)?;
        let sink = pipeline
            .by_name("sink")
            .and_then(|e| e.downcast::<gst_app::AppSink>().ok())
            .ok_or(CameraError::NoSink)?;
        // The system clock on CLOCK_MONOTONIC: buffer times are then that clock's.
        let clock = gst::SystemClock::obtain();
        clock.set_property("clock-type", gst::ClockType::Monotonic);
        pipeline.use_clock(Some(&clock));
        if let Some(at) = start_at_ns {
            pipeline.set_start_time(gst::ClockTime::NONE);
            pipeline.set_base_time(gst::ClockTime::from_nseconds(at));
        }
        let camera = Self { pipeline, sink };
        camera
            .pipeline
            .set_state(gst::State::Playing)
            .map_err(|e| CameraError::Start(format!("{e}{}", camera.bus_error_text())))?;
        Ok(camera)
    }

    fn bus_error_text(&self) -> String {
        match self.bus_error() {
            Some(e) => format!(": {e}"),
            None => String::new(),
        }
    }

    fn bus_error(&self) -> Option<CameraError> {
        let bus = self.pipeline.bus()?;
        while let Some(msg) = bus.pop_filtered(&[gst::MessageType::Error]) {
            if let gst::MessageView::Error(e) = msg.view() {
                return Some(CameraError::Stream {
                    source_element: e
                        .src()
                        .map(|s| s.path_string().to_string())
                        .unwrap_or_else(|| "the pipeline".into()),
                    message: e.error().to_string(),
                    debug: e.debug().map(|d| d.to_string()),
                });
            }
        }
        None
    }

    /// The newest frame, waiting at most `timeout_ms`; an error of the pipeline
    /// (an unplugged camera) is returned with GStreamer's message.
    pub fn next(&mut self, timeout_ms: u64) -> Result<Next, CameraError> {
        if let Some(e) = self.bus_error() {
            return Err(e);
        }
        let Some(sample) = self
            .sink
            .try_pull_sample(gst::ClockTime::from_mseconds(timeout_ms))
        else {
            if let Some(e) = self.bus_error() {
                return Err(e);
            }
            return Ok(if self.sink.is_eos() {
                Next::End
            } else {
                Next::Nothing
            });
        };
        let caps = sample
            .caps()
            .ok_or_else(|| CameraError::Buffer("a sample without caps".into()))?;
        let info = gst_video::VideoInfo::from_caps(caps)
            .map_err(|e| CameraError::Buffer(format!("caps {caps}: {e}")))?;
        let channels = match info.format() {
            gst_video::VideoFormat::Gray8
            | gst_video::VideoFormat::Nv12
            | gst_video::VideoFormat::I420 => 1,
            gst_video::VideoFormat::Rgb => 3,
            other => {
                return Err(CameraError::Format {
                    format: other.to_str().to_string(),
                });
            }
        };
        let buffer = sample
            .buffer_owned()
            .ok_or_else(|| CameraError::Buffer("a sample without a buffer".into()))?;
        let capture_ns = match (buffer.pts(), self.pipeline.base_time()) {
            (Some(pts), Some(base)) => (base + pts).nseconds(),
            _ => 0,
        };
        let frame = gst_video::VideoFrame::from_buffer_readable(buffer, &info)
            .map_err(|_| CameraError::Buffer("the buffer cannot be mapped".into()))?;
        Ok(Next::Frame(Frame {
            width: info.width(),
            height: info.height(),
            channels,
            capture_ns,
            frame,
        }))
    }
}

impl Drop for GstCamera {
    fn drop(&mut self) {
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}
