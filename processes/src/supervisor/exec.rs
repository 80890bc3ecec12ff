//! Starting another process of the stack from the binary that is running.
//!
//! A stage or a bench peer is the running executable started again. On a
//! machine that runs a foreign-architecture binary under qemu-user without binfmt_misc
//! (a cross-built aarch64 gatelight on an x86-64 host, docs/DEPLOY.md), the kernel cannot
//! execute that file itself: `GATELIGHT_EXEC_WRAPPER` names the command that runs it
//! (`qemu-aarch64-static -L /usr/aarch64-linux-gnu`), and every child goes through it.
//! qemu-user runs in the child's own process (so does taskset or chrt); a wrapper that
//! forks the stage instead is fine too: the supervisor knows a stage by the pid of its
//! heartbeats and by its iceoryx2 node, not by its child's pid.

use std::path::Path;
use std::process::Command;

pub const EXEC_WRAPPER_ENV: &str = "GATELIGHT_EXEC_WRAPPER";

/// A command that runs `exe`, through `GATELIGHT_EXEC_WRAPPER` when it is set.
pub fn command(exe: &Path) -> Command {
    command_with(exe, std::env::var(EXEC_WRAPPER_ENV).ok().as_deref())
}

/// A command that runs the executable of this process.
pub fn current_exe_command() -> std::io::Result<Command> {
    Ok(command(&std::env::current_exe()?))
}

fn command_with(exe: &Path, wrapper: Option<&str>) -> Command {
    let mut words = wrapper.unwrap_or("").split_whitespace();
    match words.next() {
        Some(program) => {
            let mut c = Command::new(program);
            c.args(words).arg(exe);
            c
        }
        None => Command::new(exe),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn argv(c: &Command) -> Vec<String> {
        std::iter::once(c.get_program())
            .chain(c.get_args())
            .map(|s| s.to_string_lossy().into_owned())
            .collect()
    }

    #[test]
    fn a_wrapper_goes_in_front_of_the_executable() {
        let exe = Path::new("/opt/gatelight/bin/gatelight");
        assert_eq!(
            argv(&command_with(exe, None)),
            ["/opt/gatelight/bin/gatelight"]
        );
        assert_eq!(
            argv(&command_with(exe, Some("  "))),
            ["/opt/gatelight/bin/gatelight"]
        );
        assert_eq!(
            argv(&command_with(
                exe,
                Some("qemu-aarch64-static  -L /usr/aarch64-linux-gnu")
            )),
            [
                "qemu-aarch64-static",
                "-L",
                "/usr/aarch64-linux-gnu",
                "/opt/gatelight/bin/gatelight"
            ]
        );
    }

    #[test]
    fn the_wrapped_command_really_runs() {
        // `env` as the wrapper runs `true` given as the executable.
        let status = command_with(Path::new("true"), Some("env"))
            .status()
            .unwrap();
        assert!(status.success());
        let status = command_with(Path::new("false"), Some("env"))
            .status()
            .unwrap();
        assert!(!status.success());
    }
}
