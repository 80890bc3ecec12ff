//! What each process of a running stack holds, sampled at a fixed interval into a CSV:
//! resident memory, open file descriptors and threads from /proc, and the domain's files
//! in shared memory. `gatelight soak` reads it back to tell a leak from a plateau.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// The CSV's header; one row per process per sample.
pub const HEADER: &str = "t_s,process,pid,rss_kib,fds,threads,domain_files";

/// Where the samples go and how often.
#[derive(Debug, Clone)]
pub struct Sampling {
    pub path: PathBuf,
    pub every: Duration,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ProcessSample {
    pub rss_kib: u64,
    pub fds: u64,
    pub threads: u64,
}

/// One process's resident set, threads (from /proc/PID/status) and open descriptors
/// (the entries of /proc/PID/fd); `None` once the process is gone.
pub fn sample_process(pid: u32) -> Option<ProcessSample> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| -> Option<u64> {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))?
            .split_whitespace()
            .next()?
            .parse()
            .ok()
    };
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
    Some(ProcessSample {
        // A zombie has no VmRSS line.
        rss_kib: field("VmRSS:").unwrap_or(0),
        fds,
        threads: field("Threads:")?,
    })
}

/// The open CSV and the time of the next sample.
pub struct ResourceLog {
    out: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    every: Duration,
    started: Instant,
    next: Instant,
}

impl ResourceLog {
    pub fn create(sampling: &Sampling) -> anyhow::Result<Self> {
        let path = &sampling.path;
        let file = std::fs::File::create(path)
            .map_err(|e| anyhow::anyhow!("creating {}: {e}", path.display()))?;
        let mut out = std::io::BufWriter::new(file);
        writeln!(out, "{HEADER}").map_err(|e| write_error(path, e))?;
        let now = Instant::now();
        Ok(Self {
            out,
            path: path.clone(),
            every: sampling.every,
            started: now,
            next: now,
        })
    }

    pub fn due(&self) -> bool {
        Instant::now() >= self.next
    }

    /// One row per process (name, pid) that still lives, flushed, so that the file is
    /// whole up to its last sample whenever the run ends.
    pub fn write(&mut self, processes: &[(&str, u32)], domain_files: usize) -> anyhow::Result<()> {
        let t = self.started.elapsed().as_secs_f64();
        for &(name, pid) in processes {
            if let Some(s) = sample_process(pid) {
                writeln!(
                    self.out,
                    "{t:.3},{name},{pid},{},{},{},{domain_files}",
                    s.rss_kib, s.fds, s.threads
                )
                .map_err(|e| write_error(&self.path, e))?;
            }
        }
        self.out.flush().map_err(|e| write_error(&self.path, e))?;
        // Fixed steps from the start; a late sample does not shift the later ones.
        while self.next <= Instant::now() {
            self.next += self.every;
        }
        Ok(())
    }
}

fn write_error(path: &Path, e: std::io::Error) -> anyhow::Error {
    anyhow::anyhow!("writing {}: {e}", path.display())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn this_process_is_sampled_and_a_gone_one_is_not() {
        let me = sample_process(std::process::id()).expect("our own /proc entry");
        // stdin, stdout and stderr at least; the test harness's threads.
        assert!(me.rss_kib > 0 && me.threads >= 1 && me.fds >= 3, "{me:?}");
        assert!(sample_process(u32::MAX).is_none());
    }

    #[test]
    fn rows_are_written_per_live_process_and_flushed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("r.csv");
        let mut log = ResourceLog::create(&Sampling {
            path: path.clone(),
            every: Duration::from_millis(1),
        })
        .unwrap();
        assert!(log.due());
        log.write(&[("me", std::process::id()), ("gone", u32::MAX)], 3)
            .unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], HEADER);
        assert_eq!(lines.len(), 2, "{text}");
        let f: Vec<&str> = lines[1].split(',').collect();
        assert_eq!((f[1], f[6]), ("me", "3"), "{text}");
        assert_eq!(f[2], std::process::id().to_string());
    }
}
