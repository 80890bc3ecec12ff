//! A domain: the iceoryx2 prefix that separates one deployment (or one test) from every
//! other on the machine.

use iceoryx2::config::Config;
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;

#[derive(Debug, thiserror::Error)]
pub enum DomainError {
    #[error("domain `{0}` is not 1 to 32 characters of a-z, 0-9, `_` and `-`")]
    Name(String),
    #[error("domain `{domain}`: {message}")]
    Iceoryx { domain: String, message: String },
}

#[derive(Debug, Clone)]
pub struct Domain {
    name: String,
    config: Config,
}

/// What [`Domain::scan`] found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct NodeScan {
    /// Names of the nodes whose processes are alive.
    pub alive: Vec<String>,
    pub dead: Vec<DeadNode>,
}

/// A node whose process is gone (its resources now removed).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeadNode {
    pub name: String,
    pub pid: Option<u32>,
}

impl Domain {
    pub fn new(name: &str) -> Result<Self, DomainError> {
        let ok = !name.is_empty()
            && name.len() <= 32
            && name
                .bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-');
        if !ok {
            return Err(DomainError::Name(name.into()));
        }
        // Not `global_config()`: it looks for a config file and warns when there is none.
        let mut config = Config::default();
        config.global.prefix =
            FileName::new(format!("gl_{name}_").as_bytes()).map_err(|e| DomainError::Iceoryx {
                domain: name.into(),
                message: format!("{e:?}"),
            })?;
        Ok(Self {
            name: name.into(),
            config,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn config(&self) -> &Config {
        &self.config
    }

    /// A node of this domain named `name` (the stage). Creating a node also removes the
    /// resources of the domain's dead nodes.
    pub fn node(&self, name: &str) -> Result<Node<ipc::Service>, DomainError> {
        let err = |message: String| DomainError::Iceoryx {
            domain: self.name.clone(),
            message,
        };
        let node_name =
            NodeName::new(name).map_err(|e| err(format!("node name `{name}`: {e:?}")))?;
        let node = NodeBuilder::new()
            .name(&node_name)
            .config(&self.config)
            // Signals are the stage's to handle (a termination request ends its loop).
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| err(format!("creating node `{name}`: {e:?}")))?;
        self.own_node_counter();
        Ok(node)
    }

    /// iceoryx2 creates every segment of a domain for its user alone but the domain's
    /// node counter (16 bytes in /dev/shm) for everyone to write (0666): made the user's
    /// alone too, so that no other local user can touch anything of the domain. Only a
    /// file this user owns is changed; one it cannot change stays as it is.
    fn own_node_counter(&self) {
        use std::os::unix::fs::{MetadataExt, PermissionsExt};
        let prefix = format!("gl_{}_", self.name);
        // SAFETY: geteuid has no preconditions.
        let me = unsafe { libc::geteuid() };
        let Ok(entries) = std::fs::read_dir("/dev/shm") else {
            return;
        };
        for e in entries.flatten() {
            let name = e.file_name();
            let name = name.to_string_lossy();
            if !(name.starts_with(&prefix) && name.ends_with(".global_mgmt")) {
                continue;
            }
            if let Ok(m) = e.metadata()
                && m.uid() == me
                && m.mode() & 0o077 != 0
            {
                let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o600));
            }
        }
    }

    /// Names of the domain's nodes whose processes are alive, and removes the resources
    /// of dead ones (a killed stage's shared memory).
    pub fn alive_nodes(&self) -> Result<Vec<String>, DomainError> {
        Ok(self.scan()?.alive)
    }

    /// The domain's nodes, alive and dead; the resources of the dead ones are removed.
    /// A dead node is a process that ended without removing its node, whoever started
    /// it: the supervisor's second signal of a dead stage beside its child's exit.
    pub fn scan(&self) -> Result<NodeScan, DomainError> {
        let name_of = |details: &Option<iceoryx2::node::NodeDetails>| {
            details
                .as_ref()
                .map(|d| d.name().to_string())
                .unwrap_or_else(|| "?".into())
        };
        let mut scan = NodeScan::default();
        let mut dead = Vec::new();
        Node::<ipc::Service>::list(&self.config, |state| {
            match state {
                NodeState::Alive(view) => scan.alive.push(name_of(view.details())),
                NodeState::Dead(view) => {
                    scan.dead.push(DeadNode {
                        name: name_of(view.details()),
                        pid: view
                            .id()
                            .pid::<ipc::Service>()
                            .ok()
                            .map(|p| p.value() as u32),
                    });
                    dead.push(view);
                }
                _ => {}
            }
            CallbackProgression::Continue
        })
        .map_err(|e| DomainError::Iceoryx {
            domain: self.name.clone(),
            message: format!("listing nodes: {e:?}"),
        })?;
        for view in dead {
            let _ = view.blocking_remove_stale_resources(std::time::Duration::from_secs(1));
        }
        Ok(scan)
    }

    /// Removes what the domain keeps between nodes (its node counter), once no node of it
    /// is alive; the supervisor's last act, so that a stopped stack leaves no file.
    pub fn tear_down(&self) -> Result<(), DomainError> {
        let alive = self.alive_nodes()?;
        if !alive.is_empty() {
            return Err(DomainError::Iceoryx {
                domain: self.name.clone(),
                message: format!("nodes still alive: {}", alive.join(", ")),
            });
        }
        // SAFETY: no process of the domain is alive (just checked); a process that starts
        // one now recreates the segment.
        unsafe { iceoryx2::testing::remove_global_mgmt_segment::<ipc::Service>(&self.config) }
            .map(|_| ())
            .map_err(|e| DomainError::Iceoryx {
                domain: self.name.clone(),
                message: format!("removing the management segment: {e:?}"),
            })
    }

    /// This domain's files in shared memory and iceoryx2's folder: a running stack's,
    /// or what a stop left (a clean stop leaves none).
    pub fn files(&self) -> Vec<std::path::PathBuf> {
        let prefix = format!("gl_{}_", self.name);
        let mut out = Vec::new();
        for dir in [
            "/dev/shm",
            "/tmp/iceoryx2",
            "/tmp/iceoryx2/services",
            "/tmp/iceoryx2/nodes",
        ] {
            if let Ok(entries) = std::fs::read_dir(dir) {
                for e in entries.flatten() {
                    if e.file_name().to_string_lossy().starts_with(&prefix) {
                        out.push(e.path());
                    }
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_checked() {
        assert!(Domain::new("test-1_a").is_ok());
        for bad in ["", "Upper", "a/b", &"x".repeat(33)] {
            assert!(
                matches!(Domain::new(bad), Err(DomainError::Name(_))),
                "{bad}"
            );
        }
    }
}
