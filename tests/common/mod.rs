//! Helpers for the end-to-end tests: run the real binary, make data, find the peers.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

pub fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_gatelight"));
    c.env("RUST_LOG", "warn");
    c
}

pub fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Runs the binary with `args`, returning its output.
pub fn run(args: &[&str]) -> Output {
    bin()
        .args(args)
        .output()
        .expect("the gatelight binary runs")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs and asserts success, returning stdout.
pub fn ok(args: &[&str]) -> String {
    let o = run(args);
    assert!(
        o.status.success(),
        "gatelight {args:?} failed\nstdout:\n{}\nstderr:\n{}",
        stdout(&o),
        stderr(&o)
    );
    stdout(&o)
}

pub fn path_str(p: &Path) -> &str {
    p.to_str().expect("temporary paths are UTF-8")
}

/// Renders a small synthetic dataset into `dir`.
pub fn synth(dir: &Path, samples: usize, levels: &str, seed: u64) {
    ok(&[
        "synth",
        "--out",
        path_str(dir),
        "--samples",
        &samples.to_string(),
        "--levels",
        levels,
        "--seed",
        &seed.to_string(),
    ]);
}

/// Renders one continuous 30 Hz flight of `frames` frames at full light (seed 7) into
/// `dir` (the night lab, as `gatelight synth` renders by default): `gatelight run`'s
/// default recording, in `dir/light-100`.
pub fn synth_flight(dir: &Path, frames: usize) -> PathBuf {
    let frames = frames.to_string();
    ok(&[
        "synth",
        "--out",
        path_str(dir),
        "--samples",
        &frames,
        "--levels",
        "100",
        "--seed",
        "7",
        "--frame-rate",
        "30",
        "--clip-frames",
        &frames,
    ]);
    dir.join("light-100")
}

/// What `make` writes into a folder, made once for all the test binaries of one build
/// and read only after: a render or a study costs tens of CPU seconds, and many tests
/// read the same one. It lies in target/test-outputs/NAME-STAMP, STAMP the binary's
/// build (a rebuilt binary makes it anew and the old ones are removed), made in a
/// temporary folder and renamed into place, so that a test killed while making it
/// leaves nothing half made.
pub fn shared_output(name: &str, make: impl FnOnce(&Path)) -> PathBuf {
    static MADE: std::sync::Mutex<Vec<(String, PathBuf)>> = std::sync::Mutex::new(Vec::new());
    let mut made = MADE.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, p)) = made.iter().find(|(n, _)| n == name) {
        return p.clone();
    }
    let exe = std::fs::metadata(env!("CARGO_BIN_EXE_gatelight")).unwrap();
    let built = exe
        .modified()
        .unwrap()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos();
    let stamp = format!("{built:x}-{:x}", exe.len());
    let root = workspace().join("target").join("test-outputs");
    let dir = root.join(format!("{name}-{stamp}"));
    if !dir.is_dir() {
        std::fs::create_dir_all(&root).unwrap();
        for old in std::fs::read_dir(&root).unwrap().flatten() {
            if !old.file_name().to_string_lossy().ends_with(&stamp) {
                let _ = std::fs::remove_dir_all(old.path());
            }
        }
        let tmp = root.join(format!(".{name}-{}.tmp-{stamp}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        make(&tmp);
        if let Err(e) = std::fs::rename(&tmp, &dir) {
            // Another build's tests made it first.
            assert!(dir.is_dir(), "renaming {} into place: {e}", tmp.display());
            let _ = std::fs::remove_dir_all(&tmp);
        }
    }
    made.push((name.to_string(), dir.clone()));
    dir
}

/// `synth_flight(frames)` made once (`shared_output`), read only: a test that writes
/// into its recording renders its own.
pub fn shared_flight(frames: usize) -> PathBuf {
    shared_output(&format!("flight-{frames}"), |dir| {
        synth_flight(dir, frames);
    })
    .join("light-100")
}

/// Python with OpenCV, numpy and matplotlib (for its sample photos), in the workspace's
/// `target/peers-venv`; `None` only when GATELIGHT_SKIP_PEERS is set.
pub fn peer_python() -> Option<PathBuf> {
    static PYTHON: OnceLock<Result<PathBuf, String>> = OnceLock::new();
    if std::env::var_os("GATELIGHT_SKIP_PEERS").is_some() {
        eprintln!("GATELIGHT_SKIP_PEERS is set: skipping the check against OpenCV");
        return None;
    }
    let r = PYTHON.get_or_init(|| {
        let venv = workspace().join("target").join("peers-venv");
        let o = bin()
            .args(["bench", "peers", "--crosscheck"])
            .env("GATELIGHT_PEERS_VENV", &venv)
            .output()
            .map_err(|e| e.to_string())?;
        if !o.status.success() {
            return Err(stderr(&o));
        }
        let python = PathBuf::from(stdout(&o).trim());
        Ok(python)
    });
    match r {
        Ok(p) => Some(p.clone()),
        Err(e) => panic!(
            "the OpenCV peer could not be set up ({e}); set GATELIGHT_SKIP_PEERS=1 to skip \
             the checks against OpenCV on a machine without PyPI"
        ),
    }
}

/// Runs tools/peers/crosscheck.py, returning its JSON report and whether it passed.
pub fn crosscheck(python: &Path, args: &[&str]) -> (bool, serde_json::Value) {
    let script = workspace()
        .join("tools")
        .join("peers")
        .join("crosscheck.py");
    let o = Command::new(python)
        .arg(script)
        .args(args)
        .output()
        .expect("python runs");
    let report: serde_json::Value = serde_json::from_slice(&o.stdout)
        .unwrap_or_else(|e| panic!("crosscheck printed no JSON ({e}): {}", stderr(&o)));
    (o.status.success(), report)
}

/// Writes an 8-bit gray PNG.
pub fn write_gray_png(path: &Path, w: u32, h: u32, data: &[u8]) {
    image::GrayImage::from_raw(w, h, data.to_vec())
        .expect("buffer size")
        .save(path)
        .expect("writing a PNG");
}

/// Pids of the processes running `stage NAME` in `domain`.
pub fn stage_pids(domain: &str, name: &str) -> Vec<i32> {
    let mut pids = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        let Ok(cmd) = std::fs::read(e.path().join("cmdline")) else {
            continue;
        };
        let args: Vec<String> = cmd
            .split(|b| *b == 0)
            .map(|a| String::from_utf8_lossy(a).into_owned())
            .collect();
        let has = |w: &[&str]| args.windows(w.len()).any(|x| x == w);
        if has(&["stage", name]) && has(&["--domain", domain]) {
            // A zombie has an empty cmdline, so this is a live process.
            pids.push(pid);
        }
    }
    pids
}

pub fn wait_for_pid(domain: &str, name: &str) -> i32 {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        if let Some(p) = stage_pids(domain, name).first() {
            return *p;
        }
        assert!(Instant::now() < deadline, "stage {name} never started");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Field `n` (1-based, as proc(5) counts) of /proc/PID/stat.
pub fn stat_field(pid: i32, n: usize) -> i64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // After the command's closing parenthesis come fields 3 on.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    rest.split(' ').nth(n - 3).unwrap().parse().unwrap()
}

pub fn leftovers(domain: &str) -> Vec<PathBuf> {
    gatelight_ipc::Domain::new(domain).unwrap().files()
}

pub fn kill(pid: i32, sig: i32) {
    // SAFETY: a signal to a process the test found by its command line.
    unsafe {
        libc::kill(pid, sig);
    }
}

// The stack tests' helpers.

pub fn weights() -> PathBuf {
    workspace().join("models/pencilnet-synth-night.safetensors")
}

pub fn domain(test: &str) -> String {
    format!("s{}-{test}", std::process::id())
}

/// The shipped pipeline with `edit` applied, written into `dir`.
pub fn pipeline(dir: &Path, edit: impl Fn(String) -> String) -> PathBuf {
    let text = std::fs::read_to_string(workspace().join("config/pipeline.toml")).unwrap();
    let path = dir.join("pipeline.toml");
    std::fs::write(&path, edit(text)).unwrap();
    path
}

/// The shipped pipeline with `edit` applied and stage `name` before the camera, with
/// `args` (a TOML array's items), restarted on failure.
pub fn pipeline_with_stage(
    dir: &Path,
    name: &str,
    args: &str,
    edit: impl Fn(String) -> String,
) -> PathBuf {
    pipeline(dir, |t| {
        edit(t).replace(
            "[[stage]]\nname = \"camera\"",
            &format!(
                "[[stage]]\nname = \"{name}\"\nargs = [{args}]\nrestart = \"on-failure\"\n\n[[stage]]\nname = \"camera\""
            ),
        )
    })
}

/// `gatelight run --check` of `pipeline` on `recording`.
pub fn check_pipeline(pipeline: &Path, recording: &Path) -> Output {
    run(&[
        "run",
        "--check",
        "--pipeline",
        pipeline.to_str().unwrap(),
        "--recording",
        recording.to_str().unwrap(),
    ])
}

/// At most three stacks at once: each is six processes with a real-time camera, and on
/// a 2-core machine more would starve their heartbeats into false hangs. A test whose
/// inputs come from a real-time peer of its own (the ROS 2 graph's poses) takes all three
/// (`Slot::alone`): beside two other stacks its peer's poses came more than the pose
/// stage's 100 ms late.
pub struct Slot(usize);

const SLOTS: usize = 3;

static RUNNING: (std::sync::Mutex<usize>, std::sync::Condvar) =
    (std::sync::Mutex::new(0), std::sync::Condvar::new());

impl Slot {
    pub fn take() -> Self {
        Self::take_n(1)
    }

    /// Every slot: the stack runs with no other beside it.
    pub fn alone() -> Self {
        Self::take_n(SLOTS)
    }

    fn take_n(k: usize) -> Self {
        let mut n = RUNNING.0.lock().unwrap_or_else(|e| e.into_inner());
        while *n + k > SLOTS {
            n = RUNNING.1.wait(n).unwrap_or_else(|e| e.into_inner());
        }
        *n += k;
        Slot(k)
    }
}

impl Drop for Slot {
    fn drop(&mut self) {
        *RUNNING.0.lock().unwrap_or_else(|e| e.into_inner()) -= self.0;
        // A waiter for every slot and waiters for one may both be waiting.
        RUNNING.1.notify_all();
    }
}

pub fn summary(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

/// `gatelight run --domain D --weights (shipped) --pipeline P --summary-json DIR/summary.json`
/// and `extra` arguments, to its end; asserts a clean exit that leaves no file of the
/// domain behind, and returns the summary with what the run printed.
pub fn run_stack(
    domain: &str,
    pipeline: &Path,
    dir: &Path,
    extra: &[&std::ffi::OsStr],
) -> (serde_json::Value, String) {
    let sum = dir.join("summary.json");
    let out = bin()
        .env("RUST_LOG", "info")
        .args(["run", "--domain", domain, "--weights"])
        .arg(weights())
        .arg("--pipeline")
        .arg(pipeline)
        .arg("--summary-json")
        .arg(&sum)
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .output()
        .unwrap();
    let text = format!("{}\n{}", stdout(&out), stderr(&out));
    assert!(out.status.success(), "{text}");
    assert!(leftovers(domain).is_empty(), "{:?}", leftovers(domain));
    (summary(&sum), text)
}

/// Whether `program` runs here (`program arg` succeeds). In CI it must: .ci/run installs
/// its Debian `package`; elsewhere the caller skips `what` and says so.
pub fn tool_found(program: &str, arg: &str, package: &str, what: &str) -> bool {
    let found = Command::new(program)
        .arg(arg)
        .output()
        .is_ok_and(|o| o.status.success());
    if !found {
        assert!(
            std::env::var_os("CI").is_none(),
            "{program} is needed (Debian: apt-get install {package})"
        );
        eprintln!("{program} not found: {what} is not tested here");
    }
    found
}

/// A tmpfs of `kb` kilobytes mounted at `dir` (root only), unmounted when dropped: a disk
/// that fills.
pub struct SmallDisk(pub PathBuf);

impl SmallDisk {
    /// The disk, or `None` (saying so) where mounting is refused; CI runs as root and
    /// must mount it.
    pub fn mount_or_skip(dir: &Path, kb: u64) -> Option<Self> {
        std::fs::create_dir_all(dir).unwrap();
        let ok = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={kb}k"), "tmpfs"])
            .arg(dir)
            .status()
            .is_ok_and(|s| s.success());
        if !ok {
            eprintln!("cannot mount a tmpfs here (not root?): the full-disk test needs one");
            assert!(
                std::env::var_os("CI").is_none(),
                "CI runs as root and must run this test"
            );
        }
        ok.then(|| Self(dir.to_path_buf()))
    }

    /// Fills what is left of the disk with a file, to its last few bytes.
    pub fn fill(&self) {
        use std::io::Write;
        let mut filler = std::fs::File::create(self.0.join("filler")).unwrap();
        let block = vec![0u8; 64 * 1024];
        while filler.write_all(&block).is_ok() {}
        while filler.write_all(&[0u8; 512]).is_ok() {}
    }
}

/// The files under `dir` (at any depth) named `*.tmp`: what an unfinished write leaves.
pub fn temporaries(dir: &Path) -> Vec<PathBuf> {
    let mut found = Vec::new();
    for e in std::fs::read_dir(dir).unwrap().flatten() {
        let p = e.path();
        if p.is_dir() {
            found.extend(temporaries(&p));
        } else if p.extension().is_some_and(|x| x == "tmp") {
            found.push(p);
        }
    }
    found
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        let _ = std::process::Command::new("umount").arg(&self.0).status();
    }
}
