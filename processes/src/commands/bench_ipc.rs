//! `gatelight bench ipc`: one-way latency of one hop between two processes, for a
//! 160x120 u8 pencil frame and a 1440x1080 RGB camera frame at 100 Hz, over iceoryx2
//! (zero-copy: the publisher writes into loaned shared memory, the subscriber reads it
//! in place) against a Unix-socket copy in the same run.
//!
//! The receiver is this binary again (`bench ipc-part`); both read `CLOCK_MONOTONIC`, so
//! the latency is the receiver's clock when it has the frame minus the sender's stamp:
//! taken when the frame is sent (iceoryx2: the frame was written into its loan ahead of
//! that, as the camera does; socket: before the write that copies it).

use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{ExitCode, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::{Args, ValueEnum};
use gatelight_ipc::histogram::Histogram;
use gatelight_ipc::messages::{FrameHeader, LAYOUT_VERSION, Stamps, now_ns};
use gatelight_ipc::{Domain, SliceReceiver, SliceSender, Stream};
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use crate::common::pacing::{fill_lead, sleep_until};

#[derive(Debug, Args)]
pub struct IpcBenchArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Frames per case (at 100 Hz).
    #[arg(long, default_value_t = 500)]
    pub frames: usize,
    /// Send rate, Hz.
    #[arg(long, default_value_t = 100.0)]
    pub rate: f64,
    /// Copy each frame into its loan just before sending it, instead of ahead of its
    /// moment as the camera does (to see what the copy's memory traffic costs the hop).
    #[arg(long)]
    pub copy_at_send: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum, Serialize, Deserialize)]
pub enum Transport {
    Iceoryx2,
    UnixSocket,
}

#[derive(Debug, Args)]
pub struct IpcPartArgs {
    #[arg(long, value_enum)]
    pub transport: Transport,
    /// iceoryx2 domain or socket path.
    #[arg(long)]
    pub endpoint: String,
    #[arg(long)]
    pub bytes: usize,
    #[arg(long)]
    pub frames: usize,
}

#[derive(Debug, Serialize, Deserialize)]
struct PartReport {
    received: usize,
    /// Frames sent and never received: overwritten in the latest-wins buffer while the
    /// receiver was not scheduled (from the gaps in their sequence numbers).
    lost: usize,
    p50_us: f64,
    p99_us: f64,
    max_us: f64,
}

#[derive(Debug, Serialize)]
struct Case {
    frame: &'static str,
    bytes: usize,
    iceoryx2: PartReport,
    unix_socket: PartReport,
    /// Unix-socket p50 over iceoryx2's: above 1, iceoryx2 is faster.
    p50_ratio: f64,
    /// iceoryx2's frames were copied into their loans as they were sent, not ahead.
    copied_at_send: bool,
}

fn report(h: &Histogram, received: usize, lost: usize) -> PartReport {
    PartReport {
        received,
        lost,
        p50_us: h.percentile_ns(0.5) as f64 / 1000.0,
        p99_us: h.percentile_ns(0.99) as f64 / 1000.0,
        max_us: h.max_ns() as f64 / 1000.0,
    }
}

/// The receiving side: prints its report as JSON.
pub fn run_part(args: &IpcPartArgs) -> anyhow::Result<ExitCode> {
    let mut h = Histogram::new();
    let (mut received, mut lost, mut next) = (0, 0, 0usize);
    let deadline = Instant::now() + Duration::from_secs(60);
    match args.transport {
        Transport::Iceoryx2 => {
            let domain = Domain::new(&args.endpoint)?;
            let node = domain.node("bench_rx")?;
            let rx = SliceReceiver::<FrameHeader>::open(&node, Stream::Frames)?;
            let ws = crate::common::waitset::waitset()?;
            let guard = ws
                .attach_notification(&rx)
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            println!("ready");
            std::io::stdout().flush()?;
            while next < args.frames && Instant::now() < deadline {
                let _ = ws.wait_and_process_once_with_timeout(
                    |id| {
                        if id.has_event_from(&guard) {
                            let _ = rx.clear_events();
                            while let Ok(Some(s)) = rx.next() {
                                // Touch the payload's ends: the frame is there.
                                let p = s.payload();
                                let _ = (p[0], p[p.len() - 1]);
                                let header = s.user_header();
                                h.record(now_ns().saturating_sub(header.stamps.capture_ns));
                                received += 1;
                                let seq = header.seq as usize;
                                lost += seq.saturating_sub(next);
                                next = next.max(seq + 1);
                            }
                        }
                        CallbackProgression::Continue
                    },
                    Duration::from_millis(100),
                );
            }
        }
        Transport::UnixSocket => {
            let listener = UnixListener::bind(&args.endpoint)
                .with_context(|| format!("binding {}", args.endpoint))?;
            println!("ready");
            std::io::stdout().flush()?;
            let (mut sock, _) = listener.accept()?;
            let mut buf = vec![0u8; args.bytes];
            let mut stamp = [0u8; 8];
            while received < args.frames {
                if sock.read_exact(&mut stamp).is_err() {
                    break;
                }
                sock.read_exact(&mut buf)?;
                h.record(now_ns().saturating_sub(u64::from_le_bytes(stamp)));
                received += 1;
            }
        }
    }
    lost += args.frames.saturating_sub(next.max(received));
    println!("{}", serde_json::to_string(&report(&h, received, lost))?);
    Ok(ExitCode::SUCCESS)
}

fn case(
    transport: Transport,
    bytes: usize,
    frames: usize,
    rate: f64,
    copy_at_send: bool,
) -> anyhow::Result<PartReport> {
    let tag = format!("bench{}", std::process::id());
    let endpoint = match transport {
        Transport::Iceoryx2 => tag.clone(),
        Transport::UnixSocket => std::env::temp_dir()
            .join(format!("gatelight-{tag}.sock"))
            .display()
            .to_string(),
    };
    let _ = std::fs::remove_file(&endpoint);
    let mut child = crate::supervisor::exec::current_exe_command()?
        .args(["bench", "ipc-part", "--transport"])
        .arg(match transport {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::UnixSocket => "unix-socket",
        })
        .args(["--endpoint", &endpoint, "--bytes", &bytes.to_string()])
        .args(["--frames", &frames.to_string()])
        .stdout(Stdio::piped())
        .spawn()?;
    let mut out = child.stdout.take().context("the receiver's stdout")?;
    let mut line = [0u8; 6];
    out.read_exact(&mut line)
        .context("waiting for the receiver")?;
    let period = Duration::from_secs_f64(1.0 / rate);
    let payload = vec![7u8; bytes];
    match transport {
        Transport::Iceoryx2 => {
            let domain = Domain::new(&endpoint)?;
            let node = domain.node("bench_tx")?;
            let tx = SliceSender::<FrameHeader>::open(&node, Stream::Frames, bytes)?;
            std::thread::sleep(Duration::from_millis(200));
            let start = Instant::now();
            let lead = if copy_at_send {
                Duration::ZERO
            } else {
                fill_lead(period)
            };
            for i in 0..frames {
                // As the camera does: the frame is copied into its loan ahead of its
                // moment, and the clock starts when it goes (the socket's starts before
                // the write that copies it).
                let due = start + period * i as u32;
                sleep_until(due.checked_sub(lead).unwrap_or(due));
                let loan = tx.loan_copy(&payload)?;
                sleep_until(due);
                loan.send(FrameHeader {
                    version: LAYOUT_VERSION,
                    seq: i as u64,
                    stamps: Stamps {
                        capture_ns: now_ns(),
                        ..Stamps::default()
                    },
                    ..FrameHeader::default()
                })?;
            }
            let mut rest = String::new();
            out.read_to_string(&mut rest)?;
            child.wait()?;
            drop((tx, node));
            let _ = domain.alive_nodes();
            let _ = domain.tear_down();
            parse(&rest)
        }
        Transport::UnixSocket => {
            let mut sock = UnixStream::connect(&endpoint)?;
            let start = Instant::now();
            for i in 0..frames {
                sleep_until(start + period * i as u32);
                sock.write_all(&now_ns().to_le_bytes())?;
                sock.write_all(&payload)?;
            }
            let mut rest = String::new();
            out.read_to_string(&mut rest)?;
            child.wait()?;
            let _ = std::fs::remove_file(&endpoint);
            parse(&rest)
        }
    }
}

fn parse(text: &str) -> anyhow::Result<PartReport> {
    let line = text
        .lines()
        .rev()
        .find(|l| l.starts_with('{'))
        .unwrap_or("");
    let r: PartReport =
        serde_json::from_str(line).with_context(|| format!("the receiver's report: {text}"))?;
    Ok(r)
}

pub fn run(args: &IpcBenchArgs) -> anyhow::Result<ExitCode> {
    if args.frames == 0 || args.rate <= 0.0 {
        bail!("--frames and --rate must be positive");
    }
    let mut cases = Vec::new();
    for (frame, bytes) in [
        ("160x120 u8", 160 * 120),
        ("1440x1080 RGB", 1440 * 1080 * 3),
    ] {
        let iceoryx2 = case(
            Transport::Iceoryx2,
            bytes,
            args.frames,
            args.rate,
            args.copy_at_send,
        )?;
        let unix_socket = case(Transport::UnixSocket, bytes, args.frames, args.rate, false)?;
        cases.push(Case {
            frame,
            bytes,
            p50_ratio: unix_socket.p50_us / iceoryx2.p50_us.max(1e-9),
            copied_at_send: args.copy_at_send,
            iceoryx2,
            unix_socket,
        });
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&cases)?);
    } else {
        println!(
            "{:<14} {:>9} {:>28} {:>28} {:>8}",
            "frame", "bytes", "iceoryx2 p50/p99/max µs", "unix socket p50/p99/max µs", "ratio"
        );
        for c in &cases {
            let f = |r: &PartReport| format!("{:.0} / {:.0} / {:.0}", r.p50_us, r.p99_us, r.max_us);
            println!(
                "{:<14} {:>9} {:>28} {:>28} {:>7.2}x",
                c.frame,
                c.bytes,
                f(&c.iceoryx2),
                f(&c.unix_socket),
                c.p50_ratio
            );
        }
        println!(
            "{} frames per case at {} Hz; ratio = unix socket p50 / iceoryx2 p50; iceoryx2 frames {}",
            args.frames,
            args.rate,
            if args.copy_at_send {
                "copied into their loans as they are sent"
            } else {
                "copied into their loans ahead of their moment, as the camera does"
            }
        );
        let lost: usize = cases.iter().map(|c| c.iceoryx2.lost).sum();
        if lost > 0 {
            println!(
                "{lost} iceoryx2 frames lost (overwritten in the latest-wins buffer while the receiver was not scheduled)"
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
