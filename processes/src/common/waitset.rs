//! The waitset every event loop of the binary waits on.

use iceoryx2::prelude::*;

/// A waitset that leaves signals to the binary's own handler (`common::signals`).
pub fn waitset() -> anyhow::Result<WaitSet<ipc::Service>> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("creating a waitset: {e:?}"))
}
