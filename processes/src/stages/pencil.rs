//! The pencil stage: resize each frame to the model input and pencil-filter it, straight
//! into the loaned output.

use anyhow::anyhow;
use clap::Args;
use gatelight_ipc::messages::{FrameHeader, LAYOUT_VERSION, now_ns};
use gatelight_ipc::{Follow, SliceReceiver, SliceSender, Stream};
use gatelight_vision::grid::GridSpec;
use gatelight_vision::pencil::{FrameView, PencilPipeline, PixelFormat};

use super::{Stage, StageCommon, event_loop, waitset};

#[derive(Debug, Args, Clone)]
pub struct PencilArgs {
    #[command(flatten)]
    pub common: StageCommon,
}

pub fn run(args: &PencilArgs) -> anyhow::Result<()> {
    let mut stage = Stage::open("pencil", &args.common)?;
    let spec = GridSpec::default();
    let rx = SliceReceiver::<FrameHeader>::open(&stage.node, Stream::Frames)?;
    let tx =
        SliceSender::<FrameHeader>::open(&stage.node, Stream::Pencil, spec.width * spec.height)?;
    let mut pipeline = PencilPipeline::new(spec.width, spec.height);
    let ws = waitset()?;
    let input = ws
        .attach_notification(&rx)
        .map_err(|e| anyhow!("attaching the frames: {e:?}"))?;
    let mut follow = Follow::upstream(&["camera"]);
    event_loop(&mut stage, &ws, |stage, id| {
        if !id.has_event_from(&input) {
            return Ok(());
        }
        let frame = rx.newest_followed(&mut follow)?;
        stage.foreign_input(&mut follow);
        let Some(frame) = frame else {
            return Ok(());
        };
        let started = now_ns();
        let h = *frame.user_header();
        stage.frame_in_followed(&mut follow, h.seq);
        let format = match h.channels {
            1 => PixelFormat::Mono8,
            3 => PixelFormat::Rgb8,
            c => {
                stage.refuse(
                    &mut follow,
                    format_args!("frame {} has {c} channels", h.seq),
                );
                return Ok(());
            }
        };
        if h.version != LAYOUT_VERSION {
            stage.refuse(
                &mut follow,
                format_args!("frame {} has layout version {}", h.seq, h.version),
            );
            return Ok(());
        }
        let view =
            match FrameView::new(frame.payload(), h.width as usize, h.height as usize, format) {
                Ok(v) => v,
                Err(e) => {
                    stage.refuse(&mut follow, format_args!("frame {}: {e}", h.seq));
                    return Ok(());
                }
            };
        let mut out = h;
        out.width = spec.width as u32;
        out.height = spec.height as u32;
        out.channels = 1;
        let mut failed = None;
        tx.send_with(out, spec.width * spec.height, |buf, header| {
            failed = pipeline.process(&view, buf).err();
            header.stamps.pencil_ns = now_ns();
        })?;
        if let Some(e) = failed {
            stage.refuse(&mut follow, format_args!("frame {}: {e}", h.seq));
            return Ok(());
        }
        stage.frame_out(started, h.stamps.capture_ns);
        Ok(())
    })
}
