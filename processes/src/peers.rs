//! The peers we measure against, run from a local Python virtual environment
//! (OpenCV for the pencil filter; TensorFlow and ONNX Runtime come with the model bench).

use std::path::PathBuf;
use std::process::Command;

use thiserror::Error;

/// Packages of the OpenCV peer.
pub const OPENCV_PACKAGES: &[&str] = &["opencv-python-headless", "numpy"];
/// The OpenCV peer plus matplotlib, whose sample photos the cross-checks filter,
/// safetensors, which reads our weights files from Python, iceoryx2 of the stack's
/// version, for docs/IPC.md's Python client, mcap-ros2-support, which writes the
/// rosbag2 flights that `gatelight import mcap` is tested on, and eclipse-zenoh of the
/// bridge's Zenoh version with rosbags (CDR and type hashes in pure Python), the ROS 2
/// graph's side of `gatelight stage ros2` in its tests.
pub const CROSSCHECK_PACKAGES: &[&str] = &[
    "opencv-python-headless",
    "numpy",
    "matplotlib",
    "safetensors",
    "iceoryx2==0.10.*",
    "mcap-ros2-support",
    "eclipse-zenoh==1.10.*",
    "rosbags",
];

#[derive(Debug, Error)]
pub enum PeerError {
    #[error("`{command}` failed: {detail}")]
    Command { command: String, detail: String },
}

/// Where the venv lives: `$GATELIGHT_PEERS_VENV`, else `.venv-peers` in the current folder.
pub fn venv_dir() -> PathBuf {
    std::env::var_os("GATELIGHT_PEERS_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(".venv-peers"))
}

fn run(cmd: &mut Command) -> Result<String, PeerError> {
    let shown = format!("{cmd:?}");
    let out = cmd.output().map_err(|e| PeerError::Command {
        command: shown.clone(),
        detail: e.to_string(),
    })?;
    if out.status.success() {
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    } else {
        let err = String::from_utf8_lossy(&out.stderr);
        let tail: Vec<&str> = err.lines().rev().take(4).collect();
        Err(PeerError::Command {
            command: shown,
            detail: tail.into_iter().rev().collect::<Vec<_>>().join(" | "),
        })
    }
}

/// The venv's python with `packages` importable (as `imports`), creating or extending
/// the venv when needed.
pub fn python_with(packages: &[&str], imports: &[&str]) -> Result<PathBuf, PeerError> {
    let dir = venv_dir();
    let python = dir.join("bin").join("python");
    if !python.is_file() {
        let system = std::env::var("GATELIGHT_PYTHON").unwrap_or_else(|_| "python3".into());
        tracing::info!("creating the peers' venv at {}", dir.display());
        run(Command::new(system).args(["-m", "venv"]).arg(&dir))?;
    }
    let probe = format!("import {}", imports.join(", "));
    if run(Command::new(&python).args(["-c", &probe])).is_err() {
        tracing::info!("installing {} into {}", packages.join(" "), dir.display());
        run(Command::new(&python)
            .args([
                "-m",
                "pip",
                "install",
                "--quiet",
                "--disable-pip-version-check",
            ])
            .args(packages))?;
        run(Command::new(&python).args(["-c", &probe]))?;
    }
    Ok(python)
}

/// Python with OpenCV and numpy.
pub fn opencv_python() -> Result<PathBuf, PeerError> {
    python_with(OPENCV_PACKAGES, &["cv2", "numpy"])
}

/// Python for the test suite's cross-checks.
pub fn crosscheck_python() -> Result<PathBuf, PeerError> {
    python_with(
        CROSSCHECK_PACKAGES,
        &[
            "cv2",
            "numpy",
            "matplotlib",
            "safetensors",
            "iceoryx2",
            "mcap_ros2",
            "zenoh",
            "rosbags",
        ],
    )
}

/// Runs an embedded Python script with arguments, returning its stdout.
pub fn run_script(python: &PathBuf, script: &str, args: &[String]) -> Result<String, PeerError> {
    run(Command::new(python).arg("-c").arg(script).args(args))
}
