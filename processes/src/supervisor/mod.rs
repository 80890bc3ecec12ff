//! The supervisor: starts every stage of config/pipeline.toml as a child in its own
//! process group (that dies with the supervisor), waits for each to report ready,
//! detects a dead stage (its exit, or its dead iceoryx2 node) and a hung one (missed
//! heartbeats), cleans up the dead node's resources and restarts it by policy, and stops
//! everything cleanly.

pub mod config;
pub mod exec;
pub mod resources;
pub mod systemd;

use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::process::Child;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use gatelight_ipc::messages::{GateMap, StageStats, Truth};
use gatelight_ipc::{Domain, Follow, Receiver, Stream};
use gatelight_vision::map::map_error;
use nalgebra::Vector3;
use serde::Serialize;

pub use config::{Pipeline, Restart, StageConfig};

use crate::common::signals;

/// What the run needs besides the pipeline.
pub struct RunSpec {
    pub domain: String,
    pub recording: std::path::PathBuf,
    pub weights: std::path::PathBuf,
    /// What outlives a run ({state}).
    pub state: std::path::PathBuf,
    /// End the run after this long (a live camera has no end of recording).
    pub duration: Option<Duration>,
    /// Sample every process's memory, descriptors and threads, and the domain's files,
    /// into a CSV (`gatelight soak`).
    pub resources: Option<resources::Sampling>,
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Percentiles {
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct StageSummary {
    pub frames_in: u64,
    pub frames_out: u64,
    pub dropped: u64,
    pub bad: u64,
    pub restarts: u32,
    pub latency_us: Percentiles,
    /// The weights version in use at the end (infer), the last published (learner).
    pub model_version: u64,
    pub weights_published: u64,
    pub weights_swapped: u64,
    pub weights_rejected: u64,
    /// Latency of frames with no model being built or swapped in, and of those with one
    /// (infer), in the last incarnation.
    pub steady_latency_us: Percentiles,
    pub swap_latency_us: Percentiles,
    pub swap_frames: u64,
    /// Frames with no drone pose close enough in time (pose, learner).
    pub no_pose: u64,
    /// Deadlines a live source missed: a camera's frames, the odometry's pose stream.
    pub stalls: u64,
    /// The flight controller's clock less the local one, and its jitter (odometry).
    pub clock_offset_ns: i64,
    pub clock_jitter_ns: u64,
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct WeightsSummary {
    pub published: u64,
    pub swapped: u64,
    pub rejected: u64,
}

#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct InferLatency {
    pub steady: Percentiles,
    pub during_swap: Percentiles,
    /// Frames processed while a model was built or swapped in.
    pub swap_frames: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct MapGateSummary {
    pub id: u32,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub yaw: f64,
    pub observations: u32,
    /// Standard deviations of x, y, z (m) and of the yaw (rad): a surveyed gate from a
    /// guess.
    pub sigma_m: [f64; 3],
    pub sigma_yaw_rad: f64,
}

impl MapGateSummary {
    /// From a gate's position, yaw and variances (x, y, z in m², yaw in rad²).
    pub fn new(
        id: u32,
        position: [f64; 3],
        yaw: f64,
        variance: [f64; 4],
        observations: u32,
    ) -> Self {
        let sd = |v: f64| v.max(0.0).sqrt();
        Self {
            id,
            x: position[0],
            y: position[1],
            z: position[2],
            yaw,
            observations,
            sigma_m: [sd(variance[0]), sd(variance[1]), sd(variance[2])],
            sigma_yaw_rad: sd(variance[3]),
        }
    }
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct RunSummary {
    pub frames_captured: u64,
    pub stages: BTreeMap<String, StageSummary>,
    pub end_to_end_us: Percentiles,
    pub map: Vec<MapGateSummary>,
    pub map_error_m: Option<MapError>,
    pub weights: WeightsSummary,
    pub infer_latency_us: InferLatency,
    /// Stages given up after too many restarts.
    pub given_up: Vec<String>,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct MapError {
    pub mean: f64,
    pub max: f64,
}

struct Running {
    config: StageConfig,
    child: Option<Child>,
    /// The process the supervisor started (the stage, or the wrapper around it).
    pid: u32,
    /// The stage's own pid, from its first heartbeat: the child's unless a wrapper
    /// forked it.
    stage_pid: Option<u32>,
    started: Instant,
    last_beat: Option<Instant>,
    /// Restart times within the window.
    restarts: Vec<Instant>,
    total_restarts: u32,
    /// Statistics of earlier incarnations, added up.
    previous: StageSummary,
    last: Option<StageStats>,
    /// The last statistics of the previous incarnation.
    previous_last: Option<StageStats>,
    restart_at: Option<Instant>,
    finished: bool,
}

fn us(ns: u64) -> f64 {
    ns as f64 / 1000.0
}

fn percentiles_us(p50_ns: u64, p99_ns: u64, max_ns: u64) -> Percentiles {
    Percentiles {
        p50: us(p50_ns),
        p99: us(p99_ns),
        max: us(max_ns),
    }
}

impl Running {
    fn summary(&self) -> StageSummary {
        let mut s = self.previous.clone();
        if let Some(l) = &self.last {
            s.frames_in += l.frames_in;
            s.frames_out += l.frames_out;
            s.dropped += l.dropped;
            s.bad += l.bad;
            s.latency_us = percentiles_us(l.latency_p50_ns, l.latency_p99_ns, l.latency_max_ns);
            s.model_version = l.model_version;
            s.weights_published += l.weights_published;
            s.weights_swapped += l.weights_swapped;
            s.weights_rejected += l.weights_rejected;
            s.swap_frames += l.swap_frames;
            s.steady_latency_us = percentiles_us(l.steady_p50_ns, l.steady_p99_ns, l.steady_max_ns);
            s.swap_latency_us = percentiles_us(l.swap_p50_ns, l.swap_p99_ns, l.swap_max_ns);
            s.no_pose += l.no_pose;
            s.stalls += l.stalls;
            s.clock_offset_ns = l.clock_offset_ns;
            s.clock_jitter_ns = l.clock_jitter_ns;
        }
        s.restarts = self.total_restarts;
        s
    }

    fn retire(&mut self) {
        let s = self.summary();
        self.previous = StageSummary { restarts: 0, ..s };
        self.previous_last = self.last.take().or(self.previous_last);
    }
}

/// A stage's arguments with the run's paths in place of `{recording}`, `{weights}`,
/// `{domain}` and `{state}`.
fn stage_args(stage: &StageConfig, spec: &RunSpec) -> Vec<String> {
    stage
        .args
        .iter()
        .map(|a| {
            a.replace("{recording}", &spec.recording.display().to_string())
                .replace("{weights}", &spec.weights.display().to_string())
                .replace("{domain}", &spec.domain)
                .replace("{state}", &spec.state.display().to_string())
        })
        .collect()
}

/// Every file the stages will read, read now with their own loaders: a bad weights file
/// or a missing recording stops the run before any stage starts, naming the stage.
pub fn check_inputs(pipeline: &Pipeline, spec: &RunSpec) -> anyhow::Result<()> {
    for stage in &pipeline.stages {
        let cmd = config::parse_stage(&stage.name, &stage_args(stage, spec))
            .map_err(|e| anyhow::anyhow!("stage {}: {e}", stage.name))?;
        cmd.check_inputs()
            .with_context(|| format!("stage {} cannot start", stage.name))?;
    }
    Ok(())
}

fn spawn(stage: &StageConfig, spec: &RunSpec) -> anyhow::Result<Child> {
    let args = stage_args(stage, spec);
    let mut cmd = exec::current_exe_command().context("finding the gatelight executable")?;
    // systemd's notification socket is the supervisor's to use.
    for var in ["NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"] {
        cmd.env_remove(var);
    }
    cmd.arg("stage")
        .arg(&stage.name)
        .args(["--domain", &spec.domain])
        .args(&args);
    // Made before the fork: nothing is allocated between fork and exec.
    let cpus = (!stage.cpus.is_empty()).then(|| cpu_set(&stage.cpus));
    let realtime = stage
        .realtime_priority
        .map(|p| libc::sched_param { sched_priority: p });
    let nice = stage.nice;
    let idle = stage
        .sched_idle
        .then_some(libc::sched_param { sched_priority: 0 });
    // SAFETY: between fork and exec only async-signal-safe calls: a process group of its
    // own (signals to the supervisor's group do not reach it twice), death with the
    // supervisor, and the stage's CPUs and scheduling, which its threads inherit.
    unsafe {
        cmd.pre_exec(move || {
            libc::setpgid(0, 0);
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            if let Some(set) = &cpus
                && libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), set) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            // PRIO_PROCESS 0 is this (still single-threaded) child; threads inherit it.
            if let Some(n) = nice
                && libc::setpriority(libc::PRIO_PROCESS, 0, n) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            if let Some(param) = &realtime
                && libc::sched_setscheduler(0, libc::SCHED_FIFO, param) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            if let Some(param) = &idle
                && libc::sched_setscheduler(0, libc::SCHED_IDLE, param) != 0
            {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        });
    }
    cmd.spawn().with_context(|| {
        let mut what = format!("starting stage {}", stage.name);
        if !stage.cpus.is_empty() {
            what += &format!(" on cpus {:?}", stage.cpus);
        }
        if let Some(n) = stage.nice {
            what += &format!(" at niceness {n} (below 0 needs CAP_SYS_NICE)");
        }
        if stage.sched_idle {
            what += " under SCHED_IDLE";
        }
        if let Some(p) = stage.realtime_priority {
            what += &format!(
                " at real-time priority {p} (SCHED_FIFO needs CAP_SYS_NICE or \
                 LimitRTPRIO; docs/DEPLOY.md)"
            );
        }
        what
    })
}

fn cpu_set(cpus: &[usize]) -> libc::cpu_set_t {
    // SAFETY: cpu_set_t is a plain bit mask; all zeros is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in cpus {
        // SAFETY: the pipeline's parser keeps every cpu below CPU_SETSIZE.
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    set
}

fn signal_group(pid: u32, sig: libc::c_int) {
    // SAFETY: kill on a process group id we created; harmless if it is gone.
    unsafe {
        libc::kill(-(pid as libc::pid_t), sig);
    }
}

/// Runs the pipeline until the camera finishes its recording, a termination request, or
/// a stage given up; then stops everything and returns what happened.
pub fn run(pipeline: &Pipeline, spec: &RunSpec) -> anyhow::Result<RunSummary> {
    check_inputs(pipeline, spec)?;
    signals::install();
    let mut systemd = systemd::Notifier::from_env();
    let domain = Domain::new(&spec.domain)?;
    tracing::info!(
        "stack on domain {0}: watch it with `gatelight monitor --domain {0}`",
        spec.domain
    );
    // Leftovers of an earlier, killed run of this domain go first.
    domain.alive_nodes()?;
    let mut running: Vec<Running> = Vec::new();
    // However supervising ends (a stage that cannot start included), every stage is
    // stopped and the domain's shared memory removed.
    let result = supervise(pipeline, spec, &domain, &mut running, &mut systemd);
    systemd.stopping();
    stop_all(&mut running, pipeline.supervisor.grace_ms);
    wait_for_nodes_gone(&domain, pipeline.supervisor.grace_ms)?;
    if let Err(e) = domain.tear_down() {
        tracing::warn!("{e}");
    }
    let left = domain.files();
    if !left.is_empty() {
        tracing::warn!("files of domain {} left behind: {left:?}", spec.domain);
    }
    result
}

fn supervise(
    pipeline: &Pipeline,
    spec: &RunSpec,
    domain: &Domain,
    running: &mut Vec<Running>,
    systemd: &mut systemd::Notifier,
) -> anyhow::Result<RunSummary> {
    let node = domain.node("supervisor")?;
    let stats_rx = Receiver::<StageStats>::open(&node, Stream::Stats)?;
    let map_rx = Receiver::<GateMap>::open(&node, Stream::Map)?;
    let truth_rx = Receiver::<Truth>::open(&node, Stream::Truth)?;
    let sup = &pipeline.supervisor;
    let mut last_map: Option<GateMap> = None;
    let mut last_truth: Option<Truth> = None;
    let mut given_up = Vec::new();
    // The mapper's map and the camera's truth, whatever another process on the domain
    // publishes there.
    let mut follows = (Follow::upstream(&["mapper"]), Follow::upstream(&["camera"]));

    let poll = |running: &mut Vec<Running>,
                last_map: &mut Option<GateMap>,
                last_truth: &mut Option<Truth>,
                follow: &mut (Follow, Follow)|
     -> anyhow::Result<()> {
        while let Some(s) = stats_rx.next()? {
            let s = *s.payload();
            // By name, then by the pid its first heartbeat gave: a stage started through a
            // forking wrapper reports a pid of its own.
            let name = s.stage_name();
            if let Some(r) = running.iter_mut().find(|r| {
                r.config.name == name && r.child.is_some() && r.stage_pid.is_none_or(|p| p == s.pid)
            }) {
                r.stage_pid = Some(s.pid);
                r.last_beat = Some(Instant::now());
                r.last = Some(s);
            }
        }
        if let Some(m) = map_rx.newest_followed(&mut follow.0)? {
            *last_map = Some(*m.payload());
        }
        if let Some(t) = truth_rx.newest_followed(&mut follow.1)? {
            *last_truth = Some(*t.payload());
        }
        Ok(())
    };

    // Start in order, each ready before the next.
    for stage in &pipeline.stages {
        let child = spawn(stage, spec)?;
        let pid = child.id();
        running.push(Running {
            config: stage.clone(),
            child: Some(child),
            pid,
            stage_pid: None,
            started: Instant::now(),
            last_beat: None,
            restarts: Vec::new(),
            total_restarts: 0,
            previous: StageSummary::default(),
            last: None,
            previous_last: None,
            restart_at: None,
            finished: false,
        });
        let deadline = Instant::now() + Duration::from_millis(sup.ready_timeout_ms);
        loop {
            systemd.tick();
            poll(running, &mut last_map, &mut last_truth, &mut follows)?;
            let r = running.last_mut().expect("just pushed");
            if r.last_beat.is_some() {
                tracing::info!("stage {} ready (pid {pid})", stage.name);
                break;
            }
            if let Some(status) = r.child.as_mut().and_then(|c| c.try_wait().ok().flatten()) {
                bail!("stage {} exited before it was ready: {status}", stage.name);
            }
            if Instant::now() > deadline || signals::terminated() {
                bail!(
                    "stage {} did not report ready within {} ms",
                    stage.name,
                    sup.ready_timeout_ms
                );
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    systemd.ready(&format!(
        "{} stages running on domain {}",
        running.len(),
        spec.domain
    ));
    let ready = Duration::from_millis(sup.ready_timeout_ms);
    let mut camera_done: Option<Instant> = None;
    let mut last_scan = Instant::now();
    let running_since = Instant::now();
    let mut resource_log = spec
        .resources
        .as_ref()
        .map(resources::ResourceLog::create)
        .transpose()?;
    // `GATELIGHT_FAULT=supervisor:hang:MS` sticks the loop, for the watchdog's test.
    #[cfg(feature = "fault-injection")]
    let fault = crate::stages::fault::Fault::from_env("supervisor");
    while !signals::terminated() {
        #[cfg(feature = "fault-injection")]
        if let Some(f) = fault {
            f.strike(running_since);
        }
        if spec.duration.is_some_and(|d| running_since.elapsed() >= d) {
            tracing::info!("the run's duration is over");
            break;
        }
        std::thread::sleep(Duration::from_millis(20));
        systemd.tick();
        poll(running, &mut last_map, &mut last_truth, &mut follows)?;
        if let Some(log) = resource_log.as_mut().filter(|l| l.due()) {
            let mut processes = vec![("supervisor", std::process::id())];
            processes.extend(
                running
                    .iter()
                    .filter(|r| r.child.is_some())
                    .map(|r| (r.config.name.as_str(), r.stage_pid.unwrap_or(r.pid))),
            );
            log.write(&processes, domain.files().len())?;
        }
        // iceoryx2's dead nodes, a heartbeat period apart: a stage that died while the
        // process started for it lives on (a wrapper that forked it) is seen here.
        let dead = if last_scan.elapsed() >= Duration::from_millis(250) {
            last_scan = Instant::now();
            domain.scan()?.dead
        } else {
            Vec::new()
        };
        if let Some(t) = camera_done
            && t.elapsed() >= Duration::from_millis(sup.drain_ms)
        {
            break;
        }
        let mut give_up = None;
        for r in running.iter_mut() {
            if r.finished {
                continue;
            }
            // A pending restart whose backoff is over.
            if let Some(at) = r.restart_at
                && Instant::now() >= at
            {
                // The dead node's shared memory goes before its successor comes.
                domain.alive_nodes()?;
                let child = spawn(&r.config, spec)?;
                r.pid = child.id();
                r.stage_pid = None;
                r.child = Some(child);
                r.started = Instant::now();
                r.last_beat = None;
                r.restart_at = None;
                tracing::info!("stage {} restarted (pid {})", r.config.name, r.pid);
                continue;
            }
            let Some(child) = r.child.as_mut() else {
                continue;
            };
            let exited = child.try_wait().context("waiting for a stage")?;
            let node_dead = exited.is_none()
                && r.stage_pid.is_some()
                && dead
                    .iter()
                    .any(|d| d.name == r.config.name && d.pid == r.stage_pid);
            // A restarted stage has the ready timeout for its first beat, as at the start
            // (a learner resuming from a large checkpoint), then the heartbeat's.
            let heartbeat_ms = r
                .config
                .heartbeat_timeout_ms
                .unwrap_or(sup.heartbeat_timeout_ms);
            let hung = exited.is_none()
                && !node_dead
                && match r.last_beat {
                    Some(beat) => beat.elapsed() > Duration::from_millis(heartbeat_ms),
                    None => r.started.elapsed() > ready,
                };
            if node_dead {
                tracing::warn!(
                    "stage {} (pid {:?}) is dead by its iceoryx2 node, the process started \
                     for it (pid {}) is not: killing that",
                    r.config.name,
                    r.stage_pid,
                    r.pid
                );
            }
            if hung {
                tracing::warn!(
                    "stage {} (pid {}) missed its heartbeat for {} ms: killing it",
                    r.config.name,
                    r.pid,
                    if r.last_beat.is_some() {
                        heartbeat_ms
                    } else {
                        sup.ready_timeout_ms
                    }
                );
            }
            let failed = hung || node_dead;
            if failed {
                signal_group(r.pid, libc::SIGKILL);
                let _ = child.wait();
            }
            let Some(status) = exited.or(if failed { Some(failed_status()) } else { None }) else {
                continue;
            };
            r.child = None;
            r.retire();
            if r.config.name == "camera" && status.success() && !failed {
                tracing::info!("camera finished its recording");
                r.finished = true;
                camera_done = Some(Instant::now());
                continue;
            }
            let restart = match r.config.restart {
                Restart::Never => false,
                Restart::OnFailure => failed || !status.success(),
                Restart::Always => true,
            };
            if !restart {
                tracing::warn!("stage {} ended ({status}); not restarted", r.config.name);
                r.finished = true;
                continue;
            }
            let window = Duration::from_secs(r.config.window_s);
            r.restarts.retain(|t| t.elapsed() < window);
            if r.restarts.len() as u32 >= r.config.max_restarts {
                tracing::error!(
                    "stage {} failed {} times within {} s: given up",
                    r.config.name,
                    r.restarts.len() + 1,
                    r.config.window_s
                );
                give_up = Some(r.config.name.clone());
                r.finished = true;
                continue;
            }
            let backoff =
                (r.config.backoff_ms << r.restarts.len().min(16)).min(r.config.backoff_max_ms);
            r.restarts.push(Instant::now());
            r.total_restarts += 1;
            tracing::warn!(
                "stage {} ended ({}); restarting in {backoff} ms",
                r.config.name,
                if hung {
                    "hung".to_string()
                } else if node_dead {
                    "dead node".to_string()
                } else {
                    status.to_string()
                }
            );
            r.restart_at = Some(Instant::now() + Duration::from_millis(backoff));
            systemd.status(&format!(
                "stage {} restarting ({} restarts)",
                r.config.name, r.total_restarts
            ));
        }
        if let Some(name) = give_up {
            given_up.push(name);
            break;
        }
    }
    poll(running, &mut last_map, &mut last_truth, &mut follows)?;
    Ok(summarise(running, last_map, last_truth, given_up))
}

fn failed_status() -> std::process::ExitStatus {
    use std::os::unix::process::ExitStatusExt;
    std::process::ExitStatus::from_raw(libc::SIGKILL)
}

/// Waits up to `grace_ms` until no node of the domain is alive (a dead one's resources
/// go with each scan). A stage behind a wrapper that forks it (a container shim) can
/// outlive the wrapper, its node with it; tearing the domain down under it would leave
/// files that it then cannot remove.
fn wait_for_nodes_gone(domain: &Domain, grace_ms: u64) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_millis(grace_ms);
    loop {
        let alive = domain.alive_nodes()?;
        if alive.is_empty() {
            return Ok(());
        }
        if Instant::now() > deadline {
            tracing::warn!("nodes still alive after the stages stopped: {alive:?}");
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// SIGTERM to every stage's group, SIGKILL to what is left after the grace period, and
/// waits until they are gone.
fn stop_all(running: &mut [Running], grace_ms: u64) {
    for r in running.iter() {
        if r.child.is_some() {
            signal_group(r.pid, libc::SIGTERM);
        }
    }
    let deadline = Instant::now() + Duration::from_millis(grace_ms);
    for r in running.iter_mut() {
        if let Some(child) = r.child.as_mut() {
            loop {
                match child.try_wait() {
                    Ok(Some(_)) | Err(_) => break,
                    Ok(None) if Instant::now() > deadline => {
                        tracing::warn!("stage {} ignored SIGTERM: killing it", r.config.name);
                        signal_group(r.pid, libc::SIGKILL);
                        let _ = child.wait();
                        break;
                    }
                    Ok(None) => std::thread::sleep(Duration::from_millis(10)),
                }
            }
            r.child = None;
        }
    }
}

fn summarise(
    running: &[Running],
    map: Option<GateMap>,
    truth: Option<Truth>,
    given_up: Vec<String>,
) -> RunSummary {
    let mut s = RunSummary {
        given_up,
        ..RunSummary::default()
    };
    for r in running {
        let sum = r.summary();
        if r.config.name == "camera" {
            s.frames_captured = sum.frames_out;
        }
        if r.config.name == "mapper" {
            if let Some(l) = r.last.or(r.previous_last) {
                s.end_to_end_us = percentiles_us(
                    l.since_capture_p50_ns,
                    l.since_capture_p99_ns,
                    l.since_capture_max_ns,
                );
            }
        }
        match r.config.name.as_str() {
            "learner" => s.weights.published = sum.weights_published,
            "infer" => {
                s.weights.swapped = sum.weights_swapped;
                s.weights.rejected = sum.weights_rejected;
                s.infer_latency_us = InferLatency {
                    steady: sum.steady_latency_us,
                    during_swap: sum.swap_latency_us,
                    swap_frames: sum.swap_frames,
                };
            }
            _ => {}
        }
        s.stages.insert(r.config.name.clone(), sum);
    }
    if let Some(m) = map {
        let gates = m.filled();
        s.map = gates
            .iter()
            .map(|g| MapGateSummary::new(g.id, g.position, g.yaw, g.variance, g.observations))
            .collect();
        if let Some(t) = truth {
            let truth = t.filled();
            // The map carries its confirmed gates only: each against the nearest true gate.
            let mapped: Vec<Vector3<f64>> =
                gates.iter().map(|g| Vector3::from(g.position)).collect();
            let truth: Vec<Vector3<f64>> =
                truth.iter().map(|t| Vector3::from(t.position)).collect();
            s.map_error_m = map_error(&mapped, &truth).map(|(mean, max)| MapError { mean, max });
        }
    }
    s
}
