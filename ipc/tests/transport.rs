//! Real iceoryx2 services between real processes, each test in its own domain.
//!
//! The binary is its own harness (`harness = false`, libtest-mimic): started with
//! `GATELIGHT_IPC_ROLE` set, it plays that child process (a publisher, a domain user, a
//! node holder) instead of running the tests, so a child is never counted as a test.

use std::process::{Child, ExitCode};
use std::time::{Duration, Instant};

use gatelight_ipc::messages::{FrameHeader, LAYOUT_VERSION, Stamps, now_ns};
use gatelight_ipc::{Domain, Follow, SliceReceiver, SliceSender, Stream};
use iceoryx2::prelude::*;
use libtest_mimic::{Arguments, Trial};

const CHILD: &str = "GATELIGHT_IPC_CHILD";
const ROLE: &str = "GATELIGHT_IPC_ROLE";

/// A child process's part: it gets the domain's name.
type Role = fn(&str);

/// The child processes the tests start, by role name.
const ROLES: [(&str, Role); 3] = [
    ("frame_publisher", child_frame_publisher),
    ("domain_user", child_domain_user),
    ("node_holder", child_node_holder),
];

fn main() -> ExitCode {
    if let Ok(role) = std::env::var(ROLE) {
        let Some((_, play)) = ROLES.iter().find(|(name, _)| *name == role) else {
            eprintln!("{ROLE}={role}: no such role");
            return ExitCode::FAILURE;
        };
        let Ok(domain) = std::env::var(CHILD) else {
            eprintln!("{ROLE}={role} needs {CHILD}, the domain to use");
            return ExitCode::FAILURE;
        };
        play(&domain);
        return ExitCode::SUCCESS;
    }
    let tests: [(&str, fn()); 7] = [
        (
            "a_second_publisher_neither_feeds_the_stream_nor_makes_it_drop",
            a_second_publisher_neither_feeds_the_stream_nor_makes_it_drop,
        ),
        (
            "frames_cross_processes_through_a_waitset_with_their_headers",
            frames_cross_processes_through_a_waitset_with_their_headers,
        ),
        (
            "a_slow_subscriber_gets_only_the_latest_frame_and_never_slows_the_publisher",
            a_slow_subscriber_gets_only_the_latest_frame_and_never_slows_the_publisher,
        ),
        (
            "domains_do_not_see_each_other_and_leave_nothing_behind",
            domains_do_not_see_each_other_and_leave_nothing_behind,
        ),
        (
            "a_killed_process_is_found_as_a_dead_node_by_name_and_pid_then_cleaned",
            a_killed_process_is_found_as_a_dead_node_by_name_and_pid_then_cleaned,
        ),
        (
            "a_filled_loan_arrives_whole_when_sent_with_its_header",
            a_filled_loan_arrives_whole_when_sent_with_its_header,
        ),
        (
            "padded_rows_arrive_packed_in_one_copy",
            padded_rows_arrive_packed_in_one_copy,
        ),
    ];
    let trials = tests
        .into_iter()
        .map(|(name, test)| {
            Trial::test(name, move || {
                test();
                Ok(())
            })
        })
        .collect();
    libtest_mimic::run(&Arguments::from_args(), trials).exit_code()
}
const W: usize = 160;
const H: usize = 120;

fn domain(test: &str) -> Domain {
    Domain::new(&format!("t{}-{test}", std::process::id())).unwrap()
}

/// Runs this binary as the child `role` with `env`, through `GATELIGHT_EXEC_WRAPPER`
/// (the emulator that runs a cross-built test binary, docs/DEPLOY.md) when it is set.
fn spawn(role: &str, env: &[(&str, String)]) -> Child {
    let exe = std::env::current_exe().unwrap();
    let wrapper = std::env::var("GATELIGHT_EXEC_WRAPPER").unwrap_or_default();
    let mut words = wrapper.split_whitespace();
    let mut c = match words.next() {
        Some(program) => {
            let mut c = std::process::Command::new(program);
            c.args(words).arg(&exe);
            c
        }
        None => std::process::Command::new(&exe),
    };
    c.env(ROLE, role);
    for (k, v) in env {
        c.env(k, v);
    }
    c.spawn().unwrap()
}

/// A fresh path for a child to say it got somewhere (`GL_DONE`).
fn marker(test: &str) -> std::path::PathBuf {
    let path = std::env::temp_dir().join(format!("gatelight-{test}-{}", std::process::id()));
    let _ = std::fs::remove_file(&path);
    path
}

/// Waits until the child has written `marker` (however slowly it started: under an
/// emulator it takes seconds), then removes it.
fn wait_for(marker: &std::path::Path, what: &str) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !marker.exists() {
        assert!(Instant::now() < deadline, "{what}");
        std::thread::sleep(Duration::from_millis(10));
    }
    let _ = std::fs::remove_file(marker);
}

/// The child side: publishes `GL_FRAMES` pencil frames, frame `i` filled with `i`, one
/// every `GL_PERIOD_MS` (after waiting for a subscriber).
fn child_frame_publisher(name: &str) {
    let d = Domain::new(name).unwrap();
    let frames: u64 = std::env::var("GL_FRAMES").unwrap().parse().unwrap();
    let period: u64 = std::env::var("GL_PERIOD_MS").unwrap().parse().unwrap();
    let node = d.node("camera").unwrap();
    let tx = SliceSender::<FrameHeader>::open(&node, Stream::Pencil, W * H).unwrap();
    std::thread::sleep(Duration::from_millis(300));
    for seq in 0..frames {
        let header = FrameHeader {
            version: LAYOUT_VERSION,
            width: W as u32,
            height: H as u32,
            channels: 1,
            seq,
            stamps: Stamps {
                capture_ns: now_ns(),
                ..Stamps::default()
            },
            ..FrameHeader::default()
        };
        tx.send_with(header, W * H, |buf, _| buf.fill(seq as u8))
            .unwrap();
        std::thread::sleep(Duration::from_millis(period));
    }
    // Says it is done where the parent asked (`GL_DONE`), then stays until the parent has
    // read what it needs.
    if let Ok(done) = std::env::var("GL_DONE") {
        std::fs::write(done, b"").unwrap();
    }
    std::thread::sleep(Duration::from_millis(500));
}

fn frames_cross_processes_through_a_waitset_with_their_headers() {
    let d = domain("frames");
    let node = d.node("pencil").unwrap();
    let rx = SliceReceiver::<FrameHeader>::open(&node, Stream::Pencil).unwrap();
    let mut child = spawn(
        "frame_publisher",
        &[
            (CHILD, d.name().to_string()),
            ("GL_FRAMES", "20".into()),
            ("GL_PERIOD_MS", "20".into()),
        ],
    );
    let waitset = WaitSetBuilder::new().create::<ipc::Service>().unwrap();
    let guard = waitset.attach_notification(&rx).unwrap();
    let mut seen = Vec::new();
    let mut latency = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while seen.len() < 20 && Instant::now() < deadline {
        waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    if id.has_event_from(&guard) {
                        rx.clear_events().unwrap();
                        while let Some(s) = rx.next().unwrap() {
                            let h = *s.user_header();
                            latency.push(now_ns() - h.stamps.capture_ns);
                            assert_eq!((h.version, h.width, h.height), (LAYOUT_VERSION, 160, 120));
                            assert_eq!(s.payload().len(), W * H);
                            assert!(s.payload().iter().all(|&b| b == h.seq as u8));
                            seen.push(h.seq);
                        }
                    }
                    CallbackProgression::Continue
                },
                Duration::from_millis(200),
            )
            .unwrap();
    }
    child.wait().unwrap();
    assert_eq!(
        seen,
        (0..20).collect::<Vec<_>>(),
        "frames lost or reordered at 50 Hz"
    );
    assert_eq!(latency.len(), 20);
}

fn a_slow_subscriber_gets_only_the_latest_frame_and_never_slows_the_publisher() {
    let d = domain("latest");
    let node = d.node("infer").unwrap();
    let rx = SliceReceiver::<FrameHeader>::open(&node, Stream::Pencil).unwrap();
    let done = marker("latest");
    let mut child = spawn(
        "frame_publisher",
        &[
            (CHILD, d.name().to_string()),
            ("GL_FRAMES", "30".into()),
            ("GL_PERIOD_MS", "5".into()),
            ("GL_DONE", done.display().to_string()),
        ],
    );
    // Read only after the publisher is done: a latest-wins buffer of one holds the last.
    wait_for(&done, "the publisher never finished");
    let (latest, replaced) = rx.latest().unwrap();
    let latest = latest.expect("the newest frame is there");
    assert_eq!(latest.user_header().seq, 29);
    assert_eq!(
        replaced, 0,
        "the buffer of one already dropped the older frames"
    );
    drop(latest);
    // The publisher sent all 30 while this subscriber slept: it never waited for it.
    assert!(child.wait().unwrap().success());
}

/// The child side of the domain test: uses two domains, then ends.
fn child_domain_user(name: &str) {
    let (a, b) = (
        Domain::new(&format!("{name}a")).unwrap(),
        Domain::new(&format!("{name}b")).unwrap(),
    );
    let na = a.node("camera").unwrap();
    let nb = b.node("pencil").unwrap();
    let tx = SliceSender::<FrameHeader>::open(&na, Stream::Pencil, 16).unwrap();
    let rx_b = SliceReceiver::<FrameHeader>::open(&nb, Stream::Pencil).unwrap();
    let rx_a = SliceReceiver::<FrameHeader>::open(&na, Stream::Pencil).unwrap();
    tx.send_with(FrameHeader::default(), 16, |b, _| b.fill(7))
        .unwrap();
    assert!(
        rx_b.next().unwrap().is_none(),
        "domain b saw domain a's frame"
    );
    let s = rx_a.next().unwrap().expect("domain a gets its own frame");
    assert!(s.payload().iter().all(|&v| v == 7));
}

fn domains_do_not_see_each_other_and_leave_nothing_behind() {
    let name = format!("t{}-dom", std::process::id());
    let status = spawn("domain_user", &[(CHILD, name.clone())])
        .wait()
        .unwrap();
    assert!(status.success(), "the child failed");
    for d in ["a", "b"] {
        let domain = Domain::new(&format!("{name}{d}")).unwrap();
        assert!(domain.alive_nodes().unwrap().is_empty());
        domain.tear_down().unwrap();
        assert!(domain.files().is_empty(), "{:?}", domain.files());
    }
}

/// The child side of the dead-node test: holds a node until it is killed.
fn child_node_holder(name: &str) {
    let d = Domain::new(name).unwrap();
    let _node = d.node("pencil").unwrap();
    std::fs::write(std::env::var("GL_DONE").unwrap(), b"").unwrap();
    std::thread::sleep(Duration::from_secs(60));
}

fn a_killed_process_is_found_as_a_dead_node_by_name_and_pid_then_cleaned() {
    let d = domain("deadnode");
    let ready = marker("deadnode");
    let mut child = spawn(
        "node_holder",
        &[
            (CHILD, d.name().to_string()),
            ("GL_DONE", ready.display().to_string()),
        ],
    );
    wait_for(&ready, "the child never made its node");
    let scan = d.scan().unwrap();
    assert_eq!(scan.alive, ["pencil"]);
    assert!(scan.dead.is_empty());
    child.kill().unwrap();
    child.wait().unwrap();
    let scan = d.scan().unwrap();
    assert!(scan.alive.is_empty(), "{scan:?}");
    assert_eq!(
        scan.dead,
        [gatelight_ipc::domain::DeadNode {
            name: "pencil".into(),
            pid: Some(child.id()),
        }]
    );
    // Its resources went with the first scan.
    assert!(d.scan().unwrap().dead.is_empty());
    d.tear_down().unwrap();
    assert!(d.files().is_empty(), "{:?}", d.files());
}

/// `loan_copy` writes the bytes straight into the loan, every one of them (no stale byte
/// of an earlier frame in a recycled chunk); nothing arrives until the filled loan is sent,
/// with the header stamped then; a loan dropped unsent goes back to the publisher.
fn a_second_publisher_neither_feeds_the_stream_nor_makes_it_drop() {
    let d = domain("follow");
    follow_with_two_publishers(&d);
    d.tear_down().unwrap();
    assert!(d.files().is_empty(), "{:?}", d.files());
}

fn follow_with_two_publishers(d: &Domain) {
    let upstream = d.node("pencil").unwrap();
    let peer = d.node("peer").unwrap();
    let me = d.node("infer").unwrap();
    let rx = SliceReceiver::<FrameHeader>::open(&me, Stream::Frames).unwrap();
    let tx = SliceSender::<FrameHeader>::open(&upstream, Stream::Frames, 8).unwrap();
    let bad = SliceSender::<FrameHeader>::open(&peer, Stream::Frames, 8).unwrap();
    let header = |seq| FrameHeader {
        version: LAYOUT_VERSION,
        seq,
        ..FrameHeader::default()
    };
    let mut follow = Follow::new();
    for seq in 0..5u64 {
        tx.send_copy(header(seq), &[1; 8]).unwrap();
        // The peer sends after the upstream, every time: latest-wins must not let it
        // replace the upstream's sample.
        bad.send_copy(header(u64::MAX - seq), &[2; 8]).unwrap();
        let s = rx
            .newest_followed(&mut follow)
            .unwrap()
            .expect("the upstream's frame");
        assert_eq!((s.user_header().seq, s.payload()), (seq, &[1u8; 8][..]));
        assert_eq!(follow.take_foreign(), 1, "frame {seq}");
    }
    assert!(follow.take_switched(), "the first publisher is taken on");
    assert!(!follow.take_switched());
    // Silent is not gone (a stream may pause): the peer is still not followed.
    std::thread::sleep(Duration::from_millis(50));
    bad.send_copy(header(6), &[2; 8]).unwrap();
    assert!(rx.newest_followed(&mut follow).unwrap().is_none());
    assert_eq!(follow.take_foreign(), 1);
    // A refused sample gives up its publisher at once: the next one heard is followed.
    follow.refuse();
    bad.send_copy(header(7), &[2; 8]).unwrap();
    assert_eq!(
        rx.newest_followed(&mut follow).unwrap().unwrap().payload(),
        &[2; 8]
    );
    assert!(follow.take_switched());
    tx.send_copy(header(8), &[1; 8]).unwrap();
    assert!(rx.newest_followed(&mut follow).unwrap().is_none());
    assert_eq!(follow.take_foreign(), 1);
    // The followed publisher leaves the service (a stage that ends, or a dead one the
    // supervisor cleaned): the other is taken on.
    drop(bad);
    tx.send_copy(header(9), &[1; 8]).unwrap();
    let s = rx.newest_followed(&mut follow).unwrap().unwrap();
    assert_eq!((s.user_header().seq, s.payload()), (9, &[1u8; 8][..]));
    assert!(follow.take_switched());

    // Following the pencil stage's node only: the peer is never taken on, not even once
    // the upstream has left.
    let bad = SliceSender::<FrameHeader>::open(&peer, Stream::Frames, 8).unwrap();
    let mut follow = Follow::upstream(&["pencil"]);
    bad.send_copy(header(1), &[2; 8]).unwrap();
    assert!(rx.newest_followed(&mut follow).unwrap().is_none());
    tx.send_copy(header(2), &[1; 8]).unwrap();
    assert_eq!(
        rx.newest_followed(&mut follow).unwrap().unwrap().payload(),
        &[1; 8]
    );
    drop(tx);
    bad.send_copy(header(3), &[2; 8]).unwrap();
    assert!(rx.newest_followed(&mut follow).unwrap().is_none());
    assert_eq!(follow.take_foreign(), 2);
}

fn a_filled_loan_arrives_whole_when_sent_with_its_header() {
    let d = domain("copy");
    {
        let node = d.node("camera").unwrap();
        let tx = SliceSender::<FrameHeader>::open(&node, Stream::Frames, W * H).unwrap();
        let rx = SliceReceiver::<FrameHeader>::open(&node, Stream::Frames).unwrap();
        for seq in 0..6u64 {
            let bytes: Vec<u8> = (0..W * H).map(|i| (i as u64 * 31 + seq) as u8).collect();
            let loan = tx.loan_copy(&bytes).unwrap();
            assert_eq!(loan.len(), W * H);
            assert!(
                rx.next().unwrap().is_none(),
                "frame {seq} arrived before its send"
            );
            let header = FrameHeader {
                version: LAYOUT_VERSION,
                seq,
                stamps: Stamps {
                    capture_ns: 1000 + seq,
                    ..Stamps::default()
                },
                ..FrameHeader::default()
            };
            loan.send(header).unwrap();
            let s = rx.next().unwrap().expect("the frame just sent");
            assert_eq!(s.user_header().seq, seq);
            assert_eq!(s.user_header().stamps.capture_ns, 1000 + seq);
            assert_eq!(s.payload(), &bytes[..], "frame {seq}");
        }
        // More unsent loans than the publisher can hold at once: each came back.
        for _ in 0..16 {
            drop(tx.loan_copy(&[9; 8]).unwrap());
        }
        tx.send_copy(FrameHeader::default(), &[5; 8]).unwrap();
        let s = rx
            .next()
            .unwrap()
            .expect("the frame after the dropped loans");
        assert_eq!(s.payload(), &[5; 8]);
        assert!(rx.next().unwrap().is_none(), "a dropped loan was sent");
    }
    d.tear_down().unwrap();
    assert!(d.files().is_empty(), "{:?}", d.files());
}

fn padded_rows_arrive_packed_in_one_copy() {
    let d = domain("rows");
    {
        let node = d.node("camera").unwrap();
        let tx = SliceSender::<FrameHeader>::open(&node, Stream::Frames, 64).unwrap();
        let rx = SliceReceiver::<FrameHeader>::open(&node, Stream::Frames).unwrap();
        // 3 rows of 5 bytes, 8 bytes apart (GStreamer pads rows to 4-byte multiples);
        // the last row needs no padding after it.
        let src: Vec<u8> = (0..21u8).collect();
        tx.loan_rows(&src, 5, 8, 3)
            .unwrap()
            .send(FrameHeader::default())
            .unwrap();
        let s = rx.next().unwrap().expect("the frame just sent");
        assert_eq!(
            s.payload(),
            &[0, 1, 2, 3, 4, 8, 9, 10, 11, 12, 16, 17, 18, 19, 20]
        );
        drop(s);
        // Packed rows are one slice.
        tx.loan_rows(&src[..10], 5, 5, 2)
            .unwrap()
            .send(FrameHeader::default())
            .unwrap();
        assert_eq!(rx.next().unwrap().unwrap().payload(), &src[..10]);
        // A source shorter than its rows, or rows longer than their stride: refused.
        let e = tx.loan_rows(&src[..20], 5, 8, 3).err().unwrap().to_string();
        assert!(e.contains("has 20 bytes") && e.contains("need 21"), "{e}");
        assert!(tx.loan_rows(&src, 9, 8, 2).is_err());
    }
    d.tear_down().unwrap();
    assert!(d.files().is_empty(), "{:?}", d.files());
}
